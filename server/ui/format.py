"""How /ui/ writes numbers and times: always with their unit, times in the study's zone.

quantity(value, unit, sd=None, digits=0) -> "212 ± 16 mL" (an en dash when unknown)
local_time(dt, zone) -> "2026-12-05 13:00 CET"
"""

from __future__ import annotations

from datetime import datetime
from zoneinfo import ZoneInfo

MISSING = "–"


def number(value, digits: int = 0) -> str:
    if value is None:
        return MISSING
    return f"{float(value):,.{digits}f}"


def quantity(value, unit: str, sd=None, digits: int = 0) -> str:
    """A figure with its unit and, when known, its standard uncertainty."""
    if value is None:
        return MISSING
    text = number(value, digits)
    if sd is not None:
        text += f" ± {number(sd, digits)}"
    return f"{text}\u00a0{unit}"


def local_time(dt: datetime | str | None, zone: ZoneInfo) -> str:
    if dt is None:
        return MISSING
    if isinstance(dt, str):
        dt = datetime.fromisoformat(dt)
    local = dt.astimezone(zone)
    return f"{local:%Y-%m-%d %H:%M} {local.tzname()}"


def iso(dt: datetime | str | None) -> str:
    if dt is None:
        return ""
    return dt if isinstance(dt, str) else dt.isoformat()
