"""The captures list: a caller's captures, newest first, filtered by participant, day (in the
study's time zone) and status, a page at a time.

    CaptureFilters(participant_id, day, status, study_id)
    list_captures(session, principal, filters, zone, page, page_size) -> Page
    participants(session, principal, study_id) -> list[str]

Scoping is the API's (server.meals.scope_where): a researcher sees its study only. status
"attention" keeps the captures that server.ui.attention flags (failed ones, and done ones whose
result needs a look); it is judged on each capture's result, so the list reads the captures in
chunks until the page is full.
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import date, datetime, time, timedelta
from zoneinfo import ZoneInfo

from sqlalchemy import select
from sqlalchemy.orm import Session

from core.errors import InvalidInput
from server.auth import Principal
from server.db.models import Capture
from server.meals import scope_where
from server.ui.attention import needs_attention
from server.views import capture_out

STATUSES = ("queued", "processing", "done", "failed")
ATTENTION = "attention"
_CHUNK = 200


@dataclass(frozen=True)
class CaptureFilters:
    participant_id: str | None = None
    day: date | None = None
    status: str | None = None
    study_id: str | None = None

    def __post_init__(self) -> None:
        if self.status is not None and self.status not in (*STATUSES, ATTENTION):
            raise InvalidInput(f"status must be one of {', '.join((*STATUSES, ATTENTION))}, got {self.status!r}")


@dataclass(frozen=True)
class Page:
    captures: list[dict]
    page: int
    more: bool


def _conditions(principal: Principal, filters: CaptureFilters, zone: ZoneInfo) -> list:
    conds = scope_where(principal, filters.study_id)
    if filters.participant_id:
        conds.append(Capture.participant_id == filters.participant_id)
    if filters.day is not None:
        start = datetime.combine(filters.day, time(0), tzinfo=zone)
        end = datetime.combine(filters.day + timedelta(days=1), time(0), tzinfo=zone)
        conds += [Capture.sort_at >= start, Capture.sort_at < end]
    if filters.status == ATTENTION:
        conds.append(Capture.status.in_(("done", "failed")))
    elif filters.status is not None:
        conds.append(Capture.status == filters.status)
    return conds


def list_captures(
    session: Session, principal: Principal, filters: CaptureFilters, zone: ZoneInfo, page: int = 1, page_size: int = 50
) -> Page:
    """Page `page` (1-based) of the matching captures as capture_out dicts, newest first."""
    stmt = (
        select(Capture)
        .where(*_conditions(principal, filters, zone))
        .order_by(Capture.sort_at.desc(), Capture.id.desc())
    )
    skip = (page - 1) * page_size
    if filters.status != ATTENTION:
        rows = session.scalars(stmt.offset(skip).limit(page_size + 1)).all()
        return Page([capture_out(c) for c in rows[:page_size]], page, len(rows) > page_size)
    matched: list[dict] = []
    offset = 0
    while len(matched) < skip + page_size + 1:
        rows = session.scalars(stmt.offset(offset).limit(_CHUNK)).all()
        matched += [out for out in map(capture_out, rows) if needs_attention(out)]
        if len(rows) < _CHUNK:
            break
        offset += _CHUNK
    return Page(matched[skip : skip + page_size], page, len(matched) > skip + page_size)


def participants(session: Session, principal: Principal, study_id: str | None) -> list[str]:
    """The participant ids among the captures the caller may see (for the filter's choices)."""
    stmt = (
        select(Capture.participant_id)
        .where(*scope_where(principal, study_id), Capture.participant_id.is_not(None))
        .distinct()
        .order_by(Capture.participant_id)
        .limit(1000)
    )
    return list(session.scalars(stmt))
