"""Meals: what a participant ate, from one `before` capture (what was served) and any number
of `after` captures (what was left), grouped by the captures' `meal_id`.

    meal_captures(session, principal, meal_id, study_id) -> list[Capture]   in the caller's scope
    build_meal(captures, time_zone) -> dict      the meal of GET /v1/meals/{meal_id}
    MealItem                                     one consumed item: the intake row's fields

Rules (docs/INTAKE.md says them for researchers):
- A meal holds one before capture; a capture with a meal_id and no meal_phase counts as the
  before. A second helping is a new meal (its own meal_id). Each after capture shows a part of
  what was left; leftovers add up over them.
- Items are matched between the phases by food and position (server/pipeline/meal_match.py);
  a served food that no after capture shows was eaten whole. Without any after capture,
  everything served counts as eaten (with a warning).
- consumed = served - left per item, in mL and in g; the nutrients are the served food's per
  gram times the grams eaten. A leftover larger than what was served gives 0 and a warning,
  never a negative intake. sds: the captures' errors are independent, so an item's sds add in
  quadrature; in a meal's totals the part of each capture's depth-scale error shared by its
  items adds linearly within that capture (server.pipeline.result.totals_of).
- Blocking problems answer 422 (MealError): no before capture, two before captures, captures
  of different studies or participants, a capture that failed; 409 while one is still being
  measured.
"""

from __future__ import annotations

import math
import typing
from collections import defaultdict
from dataclasses import asdict, dataclass, field, fields
from zoneinfo import ZoneInfo, ZoneInfoNotFoundError

import numpy as np
from sqlalchemy import select
from sqlalchemy.orm import Session

from core.errors import Conflict, InvalidInput, NotFound
from server.auth import Principal, read_study
from server.db.models import Capture, utc
from server.pipeline.meal_match import IMAGE, METRIC, MatchParams, match_items


class MealError(InvalidInput):
    """A meal whose intake cannot be known from its captures (422)."""

    code = "invalid_meal"


def column(description: str, unit: str | None = None, *, export: bool = True, default=None):
    """A field of an intake table: its description and unit travel into the schema, the
    Parquet column metadata and docs/COLUMNS.md (as server.pipeline.result's fields do)."""
    meta = {"description": description, "unit": unit, "export": export}
    if isinstance(default, (list, tuple)):
        return field(default=(), metadata=meta)
    return field(default=default, metadata=meta)


@dataclass
class MealItem:
    """One served item of a meal and how much of it was eaten."""

    label: str | None = column("the served item's label (segmenter class or the client's)")
    food_description: str | None = column("the nutrient table's description of the served food")
    ndb_number: str | None = column("USDA SR28 NDB number of the served food")
    fdc_id: int | None = column("FoodData Central id of the served food")
    served_ml: float | None = column("volume served (the before capture's item)", "mL")
    served_ml_sd: float | None = column("standard uncertainty of served_ml", "mL")
    left_ml: float | None = column("volume left (its items in the after captures; 0 when eaten whole)", "mL")
    left_ml_sd: float | None = column("standard uncertainty of left_ml", "mL")
    consumed_ml: float | None = column("volume eaten: served_ml - left_ml, never below 0", "mL")
    consumed_ml_sd: float | None = column("standard uncertainty of consumed_ml (served and left in quadrature)", "mL")
    consumed_fraction: float | None = column("consumed_ml / served_ml")
    served_g: float | None = column("mass served", "g")
    left_g: float | None = column("mass left, priced as the served food", "g")
    consumed_g: float | None = column("mass eaten: served_g - left_g, never below 0", "g")
    consumed_g_sd: float | None = column("standard uncertainty of consumed_g", "g")
    energy_kcal: float | None = column("energy eaten (the served food's per gram x consumed_g)", "kcal")
    energy_kcal_sd: float | None = column("standard uncertainty of energy_kcal", "kcal")
    protein_g: float | None = column("protein eaten", "g")
    fat_g: float | None = column("total fat eaten", "g")
    carbohydrate_g: float | None = column("carbohydrate (by difference) eaten", "g")
    match: str | None = column(
        "matched (found in an after capture), eaten_whole (in none of them) or no_after (the meal has no after "
        "capture: all of it counts as eaten)"
    )
    match_distance_mm: float | None = column(
        "distance between the served and the left item after registering the two captures (plane mm; image pixels "
        "for captures without depth)"
    )
    before_item_id: str | None = column("item_id of the served item in the before capture")
    after_item_ids: str | None = column("item_id of the left item in each after capture, space-separated")
    value_source: str = column(
        "estimated, or corrected when a correction changed the served or a left item", default="estimated"
    )
    corrected_by: str | None = column("role:token_id of the corrections behind the values, space-separated")
    warnings: tuple[str, ...] = column("what limits this item's figures", export=False, default=())

    def to_dict(self) -> dict:
        out = asdict(self)
        out["warnings"] = list(self.warnings)
        return out


MEAL_ITEM_FIELDS = fields(MealItem)
MEAL_ITEM_TYPES = typing.get_type_hints(MealItem)
TOTAL_FIELDS = (
    "served_ml",
    "left_ml",
    "consumed_ml",
    "consumed_ml_sd",
    "served_g",
    "consumed_g",
    "consumed_g_sd",
    "energy_kcal",
    "energy_kcal_sd",
    "protein_g",
    "fat_g",
    "carbohydrate_g",
)


def zone(name: str) -> ZoneInfo:
    try:
        return ZoneInfo(name)
    except (ZoneInfoNotFoundError, ValueError):
        raise InvalidInput(
            f"unknown time zone {name!r}: give an IANA name such as Europe/Berlin or UTC", code="invalid_time_zone"
        ) from None


# ----------------------------------------------------------------------------- which captures


def scope_where(principal: Principal, study_id: str | None):
    """SQL conditions for the captures the caller may see (as /v1/results), and the study."""
    conds = []
    study_id = read_study(principal, study_id)
    if principal.role == "device":  # its own (study, device) pair, never the device id alone
        conds.append(Capture.device_id == principal.device_id)
    if study_id is not None:
        conds.append(Capture.study_id == study_id)
    return conds


def meal_captures(session: Session, principal: Principal, meal_id: str, study_id: str | None = None) -> list[Capture]:
    """The captures of a meal that the caller may see (a device: its own; a researcher: its
    study's), oldest first. NotFound when there are none."""
    rows = session.scalars(
        select(Capture)
        .where(Capture.meal_id == meal_id, *scope_where(principal, study_id))
        .order_by(Capture.sort_at, Capture.id)
    ).all()
    if not rows:
        raise NotFound(
            f"no capture of meal {meal_id!r} that this token may read: a meal is the captures whose metadata carry "
            "this meal_id"
        )
    return list(rows)


# ----------------------------------------------------------------------------- the arithmetic


def _items(capture: Capture) -> list[dict]:
    result = capture.current_result
    body = (result.corrected_body or result.body) if result is not None else None
    return [i for i in (body or {}).get("items", []) if i.get("is_food", True)]


def _scale_sd(capture: Capture) -> float:
    result = capture.current_result
    body = (result.corrected_body or result.body) if result is not None else None
    return float((body or {}).get("scale_relative_sd") or 0.0)


def food_key(item: dict) -> str:
    if item.get("fdc_id") is not None:
        return f"fdc:{item['fdc_id']}"
    if item.get("ndb_number"):
        return f"ndb:{item['ndb_number']}"
    return f"label:{item.get('label')}"


def _positions(before: list[dict], after: list[dict]) -> tuple[np.ndarray, np.ndarray, str, MatchParams, bool]:
    """Positions to register: on the support plane when every item has one, else box centres
    in the image, else none (matched by food alone)."""
    both = before + after
    if all(i.get("plane_x_mm") is not None and i.get("plane_y_mm") is not None for i in both):

        def xy(items):
            return np.array([[i["plane_x_mm"], i["plane_y_mm"]] for i in items], dtype=np.float64).reshape(-1, 2)

        return xy(before), xy(after), "plane", METRIC, False
    if all(len(i.get("box") or ()) == 4 for i in both):

        def centre(items):
            return np.array(
                [[(i["box"][0] + i["box"][2]) / 2, (i["box"][1] + i["box"][3]) / 2] for i in items], dtype=np.float64
            ).reshape(-1, 2)

        return centre(before), centre(after), "image", IMAGE, True
    return np.zeros((len(before), 2)), np.zeros((len(after), 2)), "food_only", METRIC, False


@dataclass
class _Term:
    """One capture's contribution to a consumed total: sign x value +- sd, of which 3 x the
    capture's depth-scale relative sd x value is shared by that capture's items when scaled."""

    capture: str
    sign: float
    value: float
    sd: float
    scaled: bool


def _total_sd(terms: list[_Term], scale_sd: dict[str, float]) -> float:
    own, shared = 0.0, defaultdict(float)
    for t in terms:
        common = 3.0 * scale_sd.get(t.capture, 0.0) * abs(t.value) if t.scaled else 0.0
        own += max(t.sd * t.sd - common * common, 0.0)
        shared[t.capture] += t.sign * common
    return math.sqrt(own + sum(s * s for s in shared.values()))


def _scaled(item: dict, mass: bool) -> bool:
    if item.get("volume_source", "estimated") != "estimated":
        return False
    return not mass or item.get("mass_source", "estimated") != "corrected"


def _sum(values):
    values = [v for v in values if v is not None]
    return float(sum(values)) if values else None


def _phases(captures: list[Capture]) -> tuple[Capture, list[Capture]]:
    befores = [c for c in captures if c.meal_phase in (None, "before")]
    afters = [c for c in captures if c.meal_phase == "after"]
    meal_id = captures[0].meal_id
    if not befores:
        raise MealError(
            f"meal {meal_id!r} has no before capture (only after captures): post the photo of what was served with "
            'metadata meal_phase "before" and this meal_id',
            code="meal_without_before",
        )
    if len(befores) > 1:
        raise MealError(
            f"meal {meal_id!r} has {len(befores)} before captures ({', '.join(c.id for c in befores)}): a meal has "
            "one; a second helping is a new meal with its own meal_id",
            code="meal_has_two_before",
        )
    studies = {c.study_id for c in captures}
    if len(studies) > 1:
        raise MealError(
            f"the captures of meal {meal_id!r} belong to {len(studies)} different studies: a meal's captures must "
            "share one study (check metadata.study_id of its captures)",
            code="meal_spans_studies",
        )
    participants = {c.participant_id for c in captures if c.participant_id is not None}
    if len(participants) > 1:
        raise MealError(
            f"the captures of meal {meal_id!r} name {len(participants)} different participants: meal ids must be "
            "unique per meal (use a UUID)",
            code="meal_spans_participants",
        )
    for c in captures:
        if c.status in ("queued", "processing"):
            raise Conflict(f"capture {c.id} of meal {meal_id!r} is still being measured ({c.status}): retry shortly")
        if c.status == "failed" or c.current_result is None:
            raise MealError(
                f"capture {c.id} ({c.meal_phase or 'before'}) of meal {meal_id!r} failed ({c.error_code}): without "
                "it the intake is unknown; reprocess it (POST /v1/captures/{id}/reprocess) or retake it",
                code="meal_capture_failed",
            )
    return befores[0], afters


def _corrected_by(items: list[dict]) -> str | None:
    who = sorted({i["corrected_by"] for i in items if i.get("corrected_by")})
    return " ".join(who) if who else None


def build_meal(captures: list[Capture], time_zone: str = "UTC") -> dict:
    """The meal of GET /v1/meals/{meal_id} from its captures (the current, corrected results).
    Raises MealError / Conflict for the blocking problems of the module docstring."""
    before, afters = _phases(captures)
    tz = zone(time_zone)
    served = _items(before)
    scale_sd = {c.id: _scale_sd(c) for c in captures}
    warnings: list[str] = []
    lefts: list[list[tuple[Capture, dict, float]]] = [[] for _ in served]
    registrations = []
    for after in afters:
        left_items = _items(after)
        pb, pa, method, params, similarity = _positions(served, left_items)
        m = match_items(pb, [food_key(i) for i in served], pa, [food_key(i) for i in left_items], params, similarity)
        for i, j, distance in m.pairs:
            lefts[i].append((after, left_items[j], distance))
        for j in m.unmatched_after:
            a = left_items[j]
            warnings.append(
                f"after capture {after.id}: item {a.get('item_id')} ({a.get('label')}) matches nothing served and is "
                "not counted; if it was served, add it to the before capture (a correction of kind add_item)"
            )
        registrations.append(
            {
                "capture": after.id,
                "method": method,
                "rotation_deg": round(math.degrees(m.rotation_rad), 2) if m.rotation_rad is not None else None,
                "shift": [round(m.shift[0], 2), round(m.shift[1], 2)],
                "scale": round(m.scale, 4),
                "rms": round(m.rms, 2) if m.rms is not None else None,
                "matched": len(m.pairs),
            }
        )
    if not afters:
        warnings.append("the meal has no after capture: everything served counts as eaten")

    items, terms = [], defaultdict(list)
    for b, matched in zip(served, lefts):
        item = _consumed(b, matched, bool(afters), before.id, terms)
        items.append(item)
        warnings += [f"{item.label}: {w}" for w in item.warnings]
    totals = {name: _sum(getattr(i, name) for i in items) for name in TOTAL_FIELDS if not name.endswith("_sd")}
    for name in ("consumed_ml", "consumed_g", "energy_kcal"):
        totals[f"{name}_sd"] = _total_sd(terms[name], scale_sd) if terms[name] else None
    served_at = utc(before.sort_at)
    meal_id = before.meal_id
    return {
        "meal_id": meal_id,
        "study_id": before.study_id,
        "participant_id": next((c.participant_id for c in captures if c.participant_id), None),
        "served_at": served_at,
        "date": served_at.astimezone(tz).date().isoformat(),
        "time_zone": time_zone,
        "before": before.id,
        "after": [c.id for c in afters],
        "items": [i.to_dict() for i in items],
        "totals": totals,
        "registration": registrations,
        "warnings": warnings,
    }


def _consumed(b: dict, matched: list[tuple[Capture, dict, float]], has_after: bool, before_pk: str, terms) -> MealItem:
    """One served item: served - left in mL and g, and the nutrients of what was eaten."""
    warnings: list[str] = []
    lefts = [a for _, a, _ in matched]
    served_ml, served_sd = b.get("volume_ml"), b.get("volume_ml_sd") or 0.0
    left_ml = _sum(a.get("volume_ml") for a in lefts) if lefts else 0.0
    if lefts and any(a.get("volume_ml") is None for a in lefts):
        left_ml = None
        warnings.append("a leftover of it has no volume: its consumed volume is unknown")
    left_ml_sd = math.sqrt(sum((a.get("volume_ml_sd") or 0.0) ** 2 for a in lefts))
    consumed_ml = consumed_ml_sd = fraction = None
    if served_ml is not None and left_ml is not None:
        raw = served_ml - left_ml
        consumed_ml_sd = math.hypot(served_sd, left_ml_sd)
        if raw < 0:
            warnings.append(
                f"left {left_ml:.1f} mL is more than the {served_ml:.1f} mL served ({-raw / max(consumed_ml_sd, 1e-9):.1f} "
                "sd): counted as 0 eaten; check the two captures' items, or correct a volume"
            )
        consumed_ml = max(raw, 0.0)
        fraction = consumed_ml / served_ml if served_ml > 0 else None
        terms["consumed_ml"].append(_Term(before_pk, 1.0, served_ml, served_sd, _scaled(b, False)))
        for cap, a, _ in matched:
            terms["consumed_ml"].append(
                _Term(cap.id, -1.0, a["volume_ml"], a.get("volume_ml_sd") or 0.0, _scaled(a, False))
            )
    elif served_ml is None:
        warnings.append("the served item has no volume")

    # Mass: the leftover priced as the served food (a leftover named differently is the same
    # food, partly eaten), unless it was weighed.
    served_g, served_g_sd = b.get("mass_g"), b.get("mass_g_sd") or 0.0
    rho = b.get("density_g_per_ml")
    left_g, left_g_var, left_terms = 0.0, 0.0, []
    for cap, a, _ in matched:
        if a.get("mass_source") == "corrected" or food_key(a) == food_key(b):
            g, sd = a.get("mass_g"), a.get("mass_g_sd") or 0.0
        else:
            warnings.append(
                f"its leftover in capture {cap.id} is named {a.get('food_description') or a.get('label')!r}: priced as "
                "the served food"
            )
            g = a["volume_ml"] * rho if a.get("volume_ml") is not None and rho else None
            sd = (a.get("volume_ml_sd") or 0.0) * rho if rho else 0.0
        if g is None:
            left_g = None
            break
        left_g += g
        left_g_var += sd * sd
        left_terms.append(_Term(cap.id, -1.0, g, sd, _scaled(a, True)))
    consumed_g = consumed_g_sd = None
    per_g: dict[str, float | None] = dict.fromkeys(("energy_kcal", "protein_g", "fat_g", "carbohydrate_g"))
    if served_g is not None and left_g is not None:
        consumed_g = max(served_g - left_g, 0.0)
        consumed_g_sd = math.hypot(served_g_sd, math.sqrt(left_g_var))
        if served_g > 0:
            for name in per_g:
                per_g[name] = b[name] / served_g if b.get(name) is not None else None
        mass_terms = [_Term(before_pk, 1.0, served_g, served_g_sd, _scaled(b, True)), *left_terms]
        terms["consumed_g"] += mass_terms
        if per_g["energy_kcal"] is not None:
            k = per_g["energy_kcal"]
            terms["energy_kcal"] += [_Term(t.capture, t.sign, t.value * k, t.sd * k, t.scaled) for t in mass_terms]
    elif served_g is None:
        warnings.append("the served item has no mass (no nutrient row or no volume): no nutrients")

    def eaten(name):
        return consumed_g * per_g[name] if consumed_g is not None and per_g[name] is not None else None

    corrected = [b, *lefts]
    source = "corrected" if any(i.get("value_source", "estimated") != "estimated" for i in corrected) else "estimated"
    return MealItem(
        label=b.get("label"),
        food_description=b.get("food_description"),
        ndb_number=b.get("ndb_number"),
        fdc_id=b.get("fdc_id"),
        served_ml=served_ml,
        served_ml_sd=b.get("volume_ml_sd"),
        left_ml=left_ml,
        left_ml_sd=left_ml_sd,
        consumed_ml=consumed_ml,
        consumed_ml_sd=consumed_ml_sd,
        consumed_fraction=fraction,
        served_g=served_g,
        left_g=left_g,
        consumed_g=consumed_g,
        consumed_g_sd=consumed_g_sd,
        energy_kcal=eaten("energy_kcal"),
        energy_kcal_sd=consumed_g_sd * per_g["energy_kcal"] if eaten("energy_kcal") is not None else None,
        protein_g=eaten("protein_g"),
        fat_g=eaten("fat_g"),
        carbohydrate_g=eaten("carbohydrate_g"),
        match="matched" if matched else ("eaten_whole" if has_after else "no_after"),
        match_distance_mm=round(max(d for _, _, d in matched), 2) if matched else None,
        before_item_id=b.get("item_id"),
        after_item_ids=" ".join(a.get("item_id") or "" for a in lefts) or None,
        value_source=source,
        corrected_by=_corrected_by(corrected),
        warnings=tuple(warnings),
    )
