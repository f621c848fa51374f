"""What the importers (sr28.py, fdc.py, bundle.py) share: replacing a release, bulk inserts
(PostgreSQL COPY, executemany elsewhere), nutrient definitions, densities, the search index.

Every importer loads one release inside one transaction: the old rows of a release with the
same name are deleted first, so importing twice leaves the same rows (idempotent), and a
failed import leaves the previous state.
"""

from __future__ import annotations

import hashlib
import logging
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from itertools import islice
from pathlib import Path

from sqlalchemy import Connection, delete, func, insert, select, update
from sqlalchemy.exc import IntegrityError
from tqdm import tqdm

from core.errors import DataImportError
from nutrient_db.composition import Proximates
from nutrient_db.density import (
    DensityEstimate,
    FaoDensities,
    FoodForDensity,
    Portion,
    assign_densities,
    parse_volume_measure,
)
from nutrient_db.density_kinds import FoodForKinds, assign_kind_densities
from nutrient_db.models import (
    Food,
    FoodDensity,
    FoodNutrient,
    FoodPortion,
    MeasureUnit,
    Nutrient,
    NutrientRelease,
    utcnow,
)
from nutrient_db.search import rebuild_search_index

log = logging.getLogger(__name__)

DATA_DIR = Path(__file__).resolve().parent / "data"
FAO_COMPACT = DATA_DIR / "fao_density.json"

# The nutrients a FoodRecord needs (and the bundle ships), by SR nutrient number; a lower
# priority wins when a food has several. FDC energy: 1008 (SR 208) before 2048 (Atwater
# specific factors, how SR computed 208) before 2047 (Atwater general factors).
CORE_BY_NBR: dict[str, tuple[str, int]] = {
    "208": ("energy_kcal", 0),
    "958": ("energy_kcal", 1),
    "957": ("energy_kcal", 2),
    "203": ("protein_g", 0),
    "204": ("fat_g", 0),
    "298": ("fat_g", 1),
    "205": ("carbohydrate_g", 0),
    "205.2": ("carbohydrate_g", 1),
    "291": ("fibre_g", 0),
    "269": ("sugars_g", 0),
    "269.3": ("sugars_g", 1),
    "255": ("water_g", 0),
    "207": ("ash_g", 0),
    "221": ("alcohol_g", 0),
}
CORE_BY_FDC_ID: dict[int, tuple[str, int]] = {2048: ("energy_kcal", 1), 2047: ("energy_kcal", 2)}
CORE_UNITS = {
    "energy_kcal": "kcal",
    "protein_g": "g",
    "fat_g": "g",
    "carbohydrate_g": "g",
    "fibre_g": "g",
    "sugars_g": "g",
    "water_g": "g",
    "ash_g": "g",  # with the ones above, the proximates of the composition densities
    "alcohol_g": "g",
}
CORE_NAMES = tuple(CORE_UNITS)


@dataclass(frozen=True)
class ImportSummary:
    release: str
    version: str
    foods: int
    nutrient_values: int
    portions: int
    densities: dict[str, int]  # envelope densities per method
    seconds: float
    densities_by_kind: dict[str, dict[str, int]] = field(default_factory=dict)  # kind -> method -> count


def sha256_of(paths: Sequence[Path]) -> str:
    h = hashlib.sha256()
    for p in sorted(paths):
        h.update(p.name.encode())
        with open(p, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
    return h.hexdigest()


def core_of(source: str, source_id: int, nutrient_nbr: str | None, unit_name: str) -> tuple[str | None, int | None]:
    """(core name, priority) of a nutrient definition, or (None, None); checks the unit."""
    hit = CORE_BY_NBR.get((nutrient_nbr or "").strip())
    if hit is None and source == "fdc":
        hit = CORE_BY_FDC_ID.get(source_id)
    if hit is None:
        return None, None
    expected = CORE_UNITS[hit[0]]
    if unit_name.strip().lower() != expected:
        if hit[0] == "energy_kcal":
            return None, None  # e.g. FDC 1062 Energy in kJ shares no number, but be safe
        raise DataImportError(
            f"nutrient {source_id} ({nutrient_nbr}) is {hit[0]} but its unit is {unit_name!r}, expected {expected!r}"
        )
    return hit


def chunks(rows: Iterable[tuple], size: int) -> Iterator[list[tuple]]:
    it = iter(rows)
    while batch := list(islice(it, size)):
        yield batch


def bulk_insert(
    conn: Connection,
    table,
    columns: Sequence[str],
    rows: Iterable[tuple],
    *,
    chunk: int = 50_000,
    progress: tqdm | None = None,
) -> int:
    """Insert tuples fast: COPY on PostgreSQL, DB-API executemany elsewhere. Returns the count."""
    n = 0
    cols = ", ".join(columns)
    if conn.dialect.name == "postgresql":
        import psycopg

        raw = conn.connection.driver_connection
        try:
            with raw.cursor() as cur, cur.copy(f"COPY {table.name} ({cols}) FROM STDIN") as copy:
                for row in rows:
                    copy.write_row(row)
                    n += 1
                    if progress is not None and n % 10_000 == 0:
                        progress.update(10_000)
        except psycopg.errors.IntegrityError as exc:  # raw COPY: wrap it as SQLAlchemy would
            raise IntegrityError(f"COPY {table.name}", None, exc) from exc
        if progress is not None:
            progress.update(n % 10_000)
        return n
    marks = (
        ", ".join("?" for _ in columns)
        if conn.dialect.paramstyle == "qmark"
        else ", ".join(f"%({c})s" for c in columns)
    )
    sql = f"INSERT INTO {table.name} ({cols}) VALUES ({marks})"
    for batch in chunks(rows, chunk):
        if conn.dialect.paramstyle != "qmark":
            batch = [dict(zip(columns, r)) for r in batch]
        conn.exec_driver_sql(sql, batch)
        n += len(batch)
        if progress is not None:
            progress.update(len(batch))
    return n


def begin_release(
    conn: Connection, *, name: str, version: str, source: str, source_path: str | None, source_sha256: str | None
) -> int:
    """Record the new release called `name`, delete any old one (and its foods); the new id.

    The new row is inserted while the old one still exists, so its id is higher than every id
    before it on SQLite too (which hands the highest rowid out again once its row is deleted):
    the lookup cache (nutrient_db.repository) sees a replaced release by its id, whatever the
    clock of the host that replaced it."""
    old = conn.execute(select(NutrientRelease.id).where(NutrientRelease.name == name)).scalar_one_or_none()
    if old is not None:
        # out of the way of the unique name until it is deleted below
        conn.execute(update(NutrientRelease).where(NutrientRelease.id == old).values(name=f"(being replaced) {old}"))
    new = conn.execute(
        insert(NutrientRelease)
        .values(
            name=name,
            version=version,
            source=source,
            source_path=source_path,
            source_sha256=source_sha256,
            loaded_at=utcnow(),
        )
        .returning(NutrientRelease.id)
    ).scalar_one()
    if old is not None:
        foods = select(Food.id).where(Food.release_id == old).scalar_subquery()
        for table in (FoodDensity, FoodNutrient, FoodPortion):
            conn.execute(delete(table).where(table.food_id.in_(foods)))
        conn.execute(delete(Food).where(Food.release_id == old))
        conn.execute(delete(NutrientRelease).where(NutrientRelease.id == old))
        log.info("replacing release %r", name)
    return new


def finish_release(conn: Connection, release_id: int) -> tuple[int, int, int]:
    """Store the release's row counts and rebuild the search index."""
    foods = select(Food.id).where(Food.release_id == release_id).scalar_subquery()
    n_food = conn.execute(select(func.count()).select_from(Food).where(Food.release_id == release_id)).scalar_one()
    n_nut = conn.execute(
        select(func.count()).select_from(FoodNutrient).where(FoodNutrient.food_id.in_(foods))
    ).scalar_one()
    n_por = conn.execute(
        select(func.count()).select_from(FoodPortion).where(FoodPortion.food_id.in_(foods))
    ).scalar_one()
    conn.execute(
        NutrientRelease.__table__.update()
        .where(NutrientRelease.id == release_id)
        .values(food_count=n_food, nutrient_value_count=n_nut, portion_count=n_por)
    )
    rebuild_search_index(conn)
    return n_food, n_nut, n_por


def upsert_nutrients(conn: Connection, source: str, rows: Iterable[dict]) -> dict[int, int]:
    """Insert or update nutrient definitions of one source; {source_id: nutrient.id}.

    rows: dicts with source_id, nutrient_nbr, name, unit_name, tagname, rank.
    """
    existing = dict(conn.execute(select(Nutrient.source_id, Nutrient.id).where(Nutrient.source == source)).all())
    table = Nutrient.__table__
    for r in rows:
        core, priority = core_of(source, r["source_id"], r.get("nutrient_nbr"), r["unit_name"])
        values = dict(r, source=source, core=core, core_priority=priority)
        if r["source_id"] in existing:
            conn.execute(table.update().where(table.c.id == existing[r["source_id"]]).values(**values))
        else:
            existing[r["source_id"]] = conn.execute(insert(table).values(**values).returning(table.c.id)).scalar_one()
    return existing


def upsert_measure_units(conn: Connection, units: dict[int, str]) -> None:
    table = MeasureUnit.__table__
    have = set(conn.execute(select(table.c.id)).scalars())
    for uid, name in units.items():
        if uid in have:
            conn.execute(table.update().where(table.c.id == uid).values(name=name))
        else:
            conn.execute(insert(table).values(id=uid, name=name))


def food_ids(conn: Connection, release_id: int, key: str) -> dict:
    """{ndb_number or fdc_id: food.id} of one release."""
    column = Food.ndb_number if key == "ndb_number" else Food.fdc_id
    return dict(conn.execute(select(column, Food.id).where(Food.release_id == release_id)).all())


def portion_volume_ml(amount: float | None, text: str) -> float | None:
    m = parse_volume_measure(amount, text)
    return None if m is None else m.volume_ml


def load_fao(path: str | Path | None = None) -> FaoDensities:
    """The FAO/INFOODS densities: a .js transcription if given, else the compact shipped copy."""
    import json

    if path is not None:
        return FaoDensities.from_js(path)
    if not FAO_COMPACT.exists():
        raise DataImportError(
            f"{FAO_COMPACT} is missing; run `foodvol db build-bundle` or pass the FAO density .js file"
        )
    return FaoDensities.from_compact(json.loads(FAO_COMPACT.read_text(encoding="utf-8"))["entries"])


# Proximates by SR nutrient number (FDC's nutrient_nbr is the same); a lower rank wins.
PROXIMATE_NBRS: dict[str, tuple[str, int]] = {
    "255": ("water_g", 0),
    "203": ("protein_g", 0),
    "204": ("fat_g", 0),
    "298": ("fat_g", 1),
    "205": ("carbohydrate_g", 0),
    "205.2": ("carbohydrate_g", 1),
    "291": ("fibre_g", 0),
    "207": ("ash_g", 0),
    "221": ("alcohol_g", 0),
}


def release_proximates(conn: Connection, release_id: int) -> dict[int, Proximates]:
    """{food.id: Proximates} for the foods of a release that have water, protein, fat and
    carbohydrate (fibre and alcohol 0 when missing, ash by difference)."""
    rows = conn.execute(
        select(FoodNutrient.food_id, Nutrient.nutrient_nbr, FoodNutrient.amount)
        .join(Nutrient, Nutrient.id == FoodNutrient.nutrient_id)
        .join(Food, Food.id == FoodNutrient.food_id)
        .where(Food.release_id == release_id, Nutrient.nutrient_nbr.in_(PROXIMATE_NBRS))
    )
    best: dict[int, dict[str, tuple[int, float]]] = {}
    for food_id, nbr, amount in rows:
        name, rank = PROXIMATE_NBRS[nbr.strip()]
        have = best.setdefault(food_id, {})
        if amount is not None and amount >= 0 and (name not in have or rank < have[name][0]):
            have[name] = (rank, float(amount))
    out = {}
    for food_id, have in best.items():
        v = {k: a for k, (_, a) in have.items()}
        if all(k in v for k in ("water_g", "protein_g", "fat_g", "carbohydrate_g")):
            out[food_id] = Proximates(
                v["water_g"],
                v["protein_g"],
                v["fat_g"],
                v["carbohydrate_g"],
                v.get("fibre_g", 0.0),
                v.get("ash_g"),
                v.get("alcohol_g", 0.0),
            )
    return out


def _release_foods(conn: Connection, release_id: int):
    foods = conn.execute(
        select(Food.id, Food.description, Food.food_group_code, Food.food_group).where(Food.release_id == release_id)
    ).all()
    portions: dict[int, list[Portion]] = {}
    rows = conn.execute(
        select(
            FoodPortion.food_id,
            FoodPortion.seq_num,
            FoodPortion.amount,
            FoodPortion.portion_description,
            FoodPortion.modifier,
            FoodPortion.gram_weight,
            MeasureUnit.name,
        )
        .join(Food, Food.id == FoodPortion.food_id)
        .join(MeasureUnit, MeasureUnit.id == FoodPortion.measure_unit_id)
        .where(Food.release_id == release_id)
    )
    for food_id, seq, amount, description, modifier, grams, unit_name in rows:
        text, amt = portion_text(amount, unit_name, description, modifier)
        portions.setdefault(food_id, []).append(Portion(seq or 0, amt, text, grams))
    return foods, portions


def derive_densities(
    conn: Connection,
    release_id: int,
    fao: FaoDensities | None,
    kinds: tuple[str, ...] = ("envelope", "solid", "liquid"),
) -> dict[str, dict[int, DensityEstimate]]:
    """{kind: {food.id: DensityEstimate}} for every food of the release (density.py, density_kinds.py)."""
    foods, portions = _release_foods(conn, release_id)
    envelope = assign_densities(
        (
            FoodForDensity(f.id, f.description, f.food_group_code, f.food_group, tuple(portions.get(f.id, ())))
            for f in foods
        ),
        fao,
    )
    out: dict[str, dict[int, DensityEstimate]] = {"envelope": envelope} if "envelope" in kinds else {}
    if {"solid", "liquid"} & set(kinds):
        prox = release_proximates(conn, release_id)
        by_food = assign_kind_densities(
            (
                FoodForKinds(f.id, f.description, f.food_group, tuple(portions.get(f.id, ())), prox.get(f.id))
                for f in foods
            ),
            fao,
            envelope,
        )
        for kind in ("solid", "liquid"):
            if kind in kinds:
                out[kind] = {k: v[kind] for k, v in by_food.items()}
    return out


def store_densities(conn: Connection, release_id: int, fao: FaoDensities | None) -> dict[str, dict[str, int]]:
    """Derive and store every density kind for every food of the release; {kind: {method: count}}."""
    return store_estimates(conn, derive_densities(conn, release_id, fao))


def store_estimates(conn: Connection, estimates: dict[str, dict[int, DensityEstimate]]) -> dict[str, dict[str, int]]:
    counts: dict[str, dict[str, int]] = {}
    bulk_insert(
        conn,
        FoodDensity.__table__,
        ("food_id", "kind", "density_g_per_ml", "density_sd_g_per_ml", "method", "source"),
        (
            (k, kind, e.density_g_per_ml, e.density_sd_g_per_ml, e.method, e.source)
            for kind, by_food in estimates.items()
            for k, e in by_food.items()
        ),
    )
    for kind, by_food in estimates.items():
        c = counts.setdefault(kind, {})
        for e in by_food.values():
            c[e.method] = c.get(e.method, 0) + 1
    return counts


def backfill_density_kinds(conn: Connection, fao: FaoDensities | None) -> dict[str, dict[str, int]]:
    """Derive the solid and liquid densities of releases loaded before revision 0005 added them
    (their foods have an envelope row only); {kind: {method: count}} of what was added."""
    missing = select(FoodDensity.food_id).where(FoodDensity.kind == "solid")
    releases = conn.execute(select(Food.release_id).where(Food.id.not_in(missing)).distinct()).scalars().all()
    added: dict[str, dict[str, int]] = {}
    for release_id in releases:
        counts = store_estimates(conn, derive_densities(conn, release_id, fao, ("solid", "liquid")))
        for kind, c in counts.items():
            for method, n in c.items():
                added.setdefault(kind, {})[method] = added.get(kind, {}).get(method, 0) + n
        log.info("derived solid and liquid densities of release %s", release_id)
    return added


def portion_text(
    amount: float | None, unit_name: str | None, description: str | None, modifier: str | None
) -> tuple[str, float | None]:
    """The measure text and count of an FDC-style portion, as density.parse_volume_measure reads it.

    SR Legacy / SR28: unit 9999 "undetermined", text in modifier ("cup, chopped"), amount.
    Foundation: a real unit (1000 = cup) with amount, qualifier in portion_description.
    FNDDS: unit 9999, text with its count in portion_description ("1 cup"); modifier is a code.
    """
    unit = (unit_name or "").strip().lower()
    if unit and unit not in ("undetermined", "unknown"):
        qualifier = description or modifier or ""
        return (f"{unit}, {qualifier}" if qualifier else unit), amount
    if modifier and not modifier.strip().isdigit():
        return modifier, amount
    return description or "", None  # FNDDS: the count is inside the text
