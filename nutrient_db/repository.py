"""FoodRepository: the server's one door to the nutrient tables (docs/ARCHITECTURE.md).

    resolve(label, ndb_number, fdc_id) -> FoodRecord | None   fdc_id, else ndb_number, else label map
    search(q, limit) -> list[dict]                            full-text ranked (search.py)
    get(food_id) -> dict                                      nutrients per 100 g, portions, density
    version() -> str                                          the loaded release(s)
    labels() / label(name) / set_label(name, ndb, fdc)        the label map

When several releases hold the same food (SR28 and an FDC download), the one loaded last
wins. A label without a row in food_label falls back to core.food_classes.DEFAULT_FOODS.

resolve() and version() answer from a cache while the tables they read are unchanged: an
import (by this process or another) adds a release row (a new id from the database, and a new
loaded_at), and a label change raises its row's revision in the database, so one small query per
call tells whether the cache still holds, whatever the writers' clocks say.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from contextlib import AbstractContextManager

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from core.errors import InvalidInput, NotFound
from core.food_classes import DEFAULT_FOODS, FOOD_CLASSES
from core.foods import FoodRecord
from nutrient_db.density_kinds import physical_form
from nutrient_db.labels import check_label, normalise_ndb
from nutrient_db.loading import CORE_NAMES
from nutrient_db.models import (
    Food,
    FoodDensity,
    FoodLabel,
    FoodNutrient,
    FoodPortion,
    MeasureUnit,
    Nutrient,
    NutrientRelease,
    utcnow,
)
from nutrient_db.search import search_food_ids

log = logging.getLogger(__name__)

MAX_SEARCH_LIMIT = 100
# resolve()'s cache is keyed by what captures name (any fdc_id, any label): a bound keeps it
# from growing without end between imports.
MAX_CACHED_LOOKUPS = 4096
SessionFactory = Callable[[], AbstractContextManager[Session]]


# What changes whenever a release is loaded or replaced, or a label is set. Labels are never
# deleted, so the sum of their revisions only grows.
_GENERATION = select(
    select(func.count(NutrientRelease.id)).scalar_subquery(),
    select(func.max(NutrientRelease.id)).scalar_subquery(),
    select(func.max(NutrientRelease.loaded_at)).scalar_subquery(),
    select(func.count()).select_from(FoodLabel).scalar_subquery(),
    select(func.coalesce(func.sum(FoodLabel.revision), 0)).scalar_subquery(),
)


class FoodRepository:
    def __init__(self, session_factory: SessionFactory) -> None:
        self._session_factory = session_factory
        self._lock = threading.Lock()
        self._generation: tuple | None = None
        self._version: str | None = None
        self._resolved: dict[tuple, FoodRecord | None] = {}

    # ---- lookups used by the pipeline -------------------------------------------------

    def _current(self, s: Session) -> tuple:
        """The tables' generation; empties the cache when it moved. Read before the rows it
        covers, so a row read after an import is never kept under the generation before it."""
        generation = tuple(s.execute(_GENERATION).one())
        with self._lock:
            if generation != self._generation:
                self._generation, self._version, self._resolved = generation, None, {}
        return generation

    def _keep(self, generation: tuple, key: tuple, record: FoodRecord | None) -> None:
        with self._lock:
            if generation == self._generation and len(self._resolved) < MAX_CACHED_LOOKUPS:
                self._resolved[key] = record

    def resolve(self, label: str | None, ndb_number: str | None = None, fdc_id: int | None = None) -> FoodRecord | None:
        """The food for an item: by fdc_id, else ndb_number, else the label map; None if none."""
        key = (label, ndb_number, fdc_id)
        with self._session_factory() as s:
            generation = self._current(s)
            with self._lock:
                if key in self._resolved:
                    return self._resolved[key]
            record = self._resolve(s, label, ndb_number, fdc_id)
        self._keep(generation, key, record)
        return record

    def _resolve(self, s: Session, label: str | None, ndb_number: str | None, fdc_id: int | None) -> FoodRecord | None:
        food = None
        if fdc_id is not None:
            food = self._newest(s, Food.fdc_id == int(fdc_id))
        if food is None and ndb_number:
            try:
                food = self._newest(s, Food.ndb_number == normalise_ndb(ndb_number))
            except ValueError:
                log.warning("ignoring malformed ndb_number %r", ndb_number)
        if food is None and label:
            target = self._label_target(s, label)
            if target is not None:
                ndb, fdc = target
                if fdc is not None:
                    food = self._newest(s, Food.fdc_id == fdc)
                if food is None and ndb is not None:
                    food = self._newest(s, Food.ndb_number == ndb)
        if food is None:
            return None
        return self._record(s, food)

    def resolve_text(self, text: str) -> FoodRecord | None:
        """The food a participant's free text names: the best match of the food search (as
        GET /v1/foods ranks them), or None when nothing matches."""
        text = text.strip()[:200]
        if not text:
            return None
        with self._session_factory() as s:
            ids = search_food_ids(s.connection(), text, 1)
            if not ids:
                return None
            return self._record(s, s.get(Food, ids[0]))

    def version(self) -> str:
        with self._session_factory() as s:
            generation = self._current(s)
            with self._lock:
                if self._version is not None:
                    return self._version
            versions = s.execute(select(NutrientRelease.version).order_by(NutrientRelease.id)).scalars().all()
        version = "; ".join(versions) if versions else "no nutrient release loaded"
        with self._lock:
            if generation == self._generation:
                self._version = version
        return version

    # ---- researcher-facing reads ------------------------------------------------------

    def search(self, q: str, limit: int = 20) -> list[dict]:
        if not 1 <= limit <= MAX_SEARCH_LIMIT:
            raise InvalidInput(f"limit must be between 1 and {MAX_SEARCH_LIMIT}, got {limit}")
        if len(q) > 200:
            raise InvalidInput(f"the search text is {len(q)} characters; use at most 200")
        with self._session_factory() as s:
            ids = search_food_ids(s.connection(), q, limit)
            if not ids:
                return []
            foods = {f.id: f for f in s.execute(select(Food).where(Food.id.in_(ids))).scalars()}
            cores = self._cores(s, ids)
            densities: dict[int, dict[str, FoodDensity]] = {}
            for d in s.execute(select(FoodDensity).where(FoodDensity.food_id.in_(ids))).scalars():
                densities.setdefault(d.food_id, {})[d.kind] = d
            return [self._summary(foods[i], cores.get(i, {}), densities.get(i, {})) for i in ids]

    def get(self, food_id: int) -> dict:
        with self._session_factory() as s:
            food = s.get(Food, food_id)
            if food is None:
                raise NotFound(f"no food with id {food_id}; find ids with GET /v1/foods?q=...")
            out = self._summary(food, self._cores(s, [food_id]).get(food_id, {}), self._densities(s, food_id))
            out["release"] = food.release.version
            out["nutrients"] = [
                {"nutrient_nbr": n.nutrient_nbr, "name": n.name, "unit_name": n.unit_name, "amount_per_100g": amount}
                for n, amount in s.execute(
                    select(Nutrient, FoodNutrient.amount)
                    .join(FoodNutrient, FoodNutrient.nutrient_id == Nutrient.id)
                    .where(FoodNutrient.food_id == food_id)
                    .order_by(Nutrient.rank, Nutrient.id)
                )
            ]
            out["portions"] = [
                {
                    "seq_num": p.seq_num,
                    "amount": p.amount,
                    "measure_unit": unit,
                    "portion_description": p.portion_description,
                    "modifier": p.modifier,
                    "gram_weight": p.gram_weight,
                    "volume_ml": p.volume_ml,
                }
                for p, unit in s.execute(
                    select(FoodPortion, MeasureUnit.name)
                    .join(MeasureUnit, MeasureUnit.id == FoodPortion.measure_unit_id)
                    .where(FoodPortion.food_id == food_id)
                    .order_by(FoodPortion.seq_num, FoodPortion.id)
                )
            ]
            return out

    # ---- the label map ----------------------------------------------------------------

    def labels(self) -> list[dict]:
        with self._session_factory() as s:
            rows = {r.label: r for r in s.execute(select(FoodLabel)).scalars()}
            names = list(FOOD_CLASSES) + sorted(set(rows) - set(FOOD_CLASSES))
            return [self._label_out(s, name, rows.get(name)) for name in names]

    def label(self, name: str) -> dict:
        with self._session_factory() as s:
            row = s.get(FoodLabel, name)
            if row is None and name not in DEFAULT_FOODS:
                raise NotFound(
                    f"label {name!r} is not mapped; set it with PUT /v1/labels/{name} or `foodvol labels set {name} NDB`"
                )
            return self._label_out(s, name, row)

    def set_label(self, name: str, ndb_number: str | None = None, fdc_id: int | None = None) -> dict:
        """Map a label to a food that exists in a loaded release (ndb_number and/or fdc_id)."""
        try:
            check_label(name)
            ndb = normalise_ndb(ndb_number) if ndb_number is not None else None
        except ValueError as exc:
            raise InvalidInput(str(exc)) from None
        if ndb is None and fdc_id is None:
            raise InvalidInput("give ndb_number or fdc_id of the food this label means")
        with self._session_factory() as s:
            if fdc_id is not None and self._newest(s, Food.fdc_id == fdc_id) is None:
                raise InvalidInput(f"no loaded food has fdc_id {fdc_id}; import the FDC release that holds it first")
            if ndb is not None and self._newest(s, Food.ndb_number == ndb) is None:
                raise InvalidInput(
                    f"no loaded food has NDB number {ndb}; search with GET /v1/foods?q=... for the right one"
                )
            row = s.get(FoodLabel, name)
            if row is None:
                row = FoodLabel(label=name, revision=1)
                s.add(row)
            else:
                # in the database, so two hosts changing one label at once raise it twice
                row.revision = FoodLabel.revision + 1
            row.ndb_number, row.fdc_id, row.is_default, row.updated_at = ndb, fdc_id, False, utcnow()
            s.commit()
            return self._label_out(s, name, row)

    # ---- internals --------------------------------------------------------------------

    @staticmethod
    def _newest(s: Session, condition) -> Food | None:
        return s.execute(select(Food).where(condition).order_by(Food.release_id.desc()).limit(1)).scalar_one_or_none()

    @staticmethod
    def _label_target(s: Session, label: str) -> tuple[str | None, int | None] | None:
        row = s.get(FoodLabel, label)
        if row is not None:
            return row.ndb_number, row.fdc_id
        if label in DEFAULT_FOODS:
            return DEFAULT_FOODS[label], None
        return None

    def _label_out(self, s: Session, name: str, row: FoodLabel | None) -> dict:
        ndb, fdc = (row.ndb_number, row.fdc_id) if row is not None else (DEFAULT_FOODS.get(name), None)
        food = None
        if fdc is not None:
            food = self._newest(s, Food.fdc_id == fdc)
        if food is None and ndb is not None:
            food = self._newest(s, Food.ndb_number == ndb)
        return {
            "label": name,
            "ndb_number": ndb,
            "fdc_id": fdc,
            "is_default": row is None or row.is_default,
            "is_segmenter_class": name in FOOD_CLASSES,
            "food_id": food.id if food else None,
            "food_description": food.description if food else None,
        }

    @staticmethod
    def _cores(s: Session, food_ids: list[int]) -> dict[int, dict[str, float]]:
        """{food_id: {core nutrient: amount per 100 g}}, the lowest core_priority winning."""
        best: dict[int, dict[str, tuple[int, float]]] = {}
        rows = s.execute(
            select(FoodNutrient.food_id, Nutrient.core, Nutrient.core_priority, FoodNutrient.amount)
            .join(Nutrient, Nutrient.id == FoodNutrient.nutrient_id)
            .where(FoodNutrient.food_id.in_(food_ids), Nutrient.core.is_not(None))
        )
        for food_id, core, priority, amount in rows:
            have = best.setdefault(food_id, {})
            if core not in have or priority < have[core][0]:
                have[core] = (priority, amount)
        return {k: {c: v[1] for c, v in d.items()} for k, d in best.items()}

    @staticmethod
    def _densities(s: Session, food_id: int) -> dict[str, FoodDensity]:
        return {d.kind: d for d in s.execute(select(FoodDensity).where(FoodDensity.food_id == food_id)).scalars()}

    @staticmethod
    def _summary(food: Food, cores: dict[str, float], densities: dict[str, FoodDensity]) -> dict:
        out = {
            "id": food.id,
            "fdc_id": food.fdc_id,
            "ndb_number": food.ndb_number,
            "data_type": food.data_type,
            "description": food.description,
            "food_group": food.food_group,
        }
        for name in CORE_NAMES:
            out[f"{name}_per_100g"] = cores.get(name)

        def one(d: FoodDensity) -> dict:
            return {
                "density_g_per_ml": d.density_g_per_ml,
                "density_sd_g_per_ml": d.density_sd_g_per_ml,
                "method": d.method,
                "density_source": d.source,
            }

        envelope = densities.get("envelope")
        out["density"] = None if envelope is None else one(envelope)  # the bulk density, as API.md names it
        out["densities"] = {kind: one(d) for kind, d in sorted(densities.items())}
        out["physical_form"] = physical_form(food.description, food.food_group)
        return out

    def _record(self, s: Session, food: Food) -> FoodRecord | None:
        cores = self._cores(s, [food.id]).get(food.id, {})
        missing = [c for c in ("energy_kcal", "protein_g", "fat_g", "carbohydrate_g") if c not in cores]
        if missing:
            log.warning("food %s (%s) has no %s; not used for nutrients", food.id, food.description, ", ".join(missing))
            return None
        densities = self._densities(s, food.id)
        envelope = densities.get("envelope")
        if envelope is None:
            log.warning("food %s (%s) has no density row; re-import its release", food.id, food.description)
            return None
        solid, liquid = densities.get("solid"), densities.get("liquid")
        return FoodRecord(
            ndb_number=food.ndb_number,
            fdc_id=food.fdc_id,
            description=food.description,
            energy_kcal_per_100g=cores["energy_kcal"],
            protein_g_per_100g=cores["protein_g"],
            fat_g_per_100g=cores["fat_g"],
            carbohydrate_g_per_100g=cores["carbohydrate_g"],
            density_g_per_ml=envelope.density_g_per_ml,
            density_sd_g_per_ml=envelope.density_sd_g_per_ml,
            density_source=envelope.source,
            solid_density_g_per_ml=solid.density_g_per_ml if solid else None,
            solid_density_sd_g_per_ml=solid.density_sd_g_per_ml if solid else None,
            solid_density_source=solid.source if solid else None,
            liquid_density_g_per_ml=liquid.density_g_per_ml if liquid else None,
            liquid_density_sd_g_per_ml=liquid.density_sd_g_per_ml if liquid else None,
            liquid_density_source=liquid.source if liquid else None,
            physical_form=physical_form(food.description, food.food_group),
        )
