"""The researchers' view of results: one row per item of every done capture a caller may see,
newest first, keyset-paginated with an opaque token, and the same rows as a streamed CSV.

A row is the item (server.pipeline.result.ItemResult) with the capture it belongs to and the
result version around it; its columns, in every export, come from those definitions.
"""

from __future__ import annotations

import base64
import csv
import hashlib
import io
import json
import re
from collections.abc import Iterator
from datetime import datetime

from sqlalchemy import select, tuple_
from sqlalchemy.orm import Session, sessionmaker

from core.errors import InvalidInput
from server.auth import Principal, read_study
from server.db.models import Capture, Result, ResultItem, utc
from server.pipeline.result import ITEM_COLUMNS
from server.schemas import ROW_CAPTURE_FIELDS, ROW_RESULT_FIELDS

CSV_COLUMNS: tuple[str, ...] = (*ROW_CAPTURE_FIELDS, *ITEM_COLUMNS, *ROW_RESULT_FIELDS)


class Filters:
    """The query filters, narrowed to what the caller may see."""

    def __init__(
        self,
        principal: Principal,
        study_id: str | None,
        participant_id: str | None,
        since: datetime | None,
        until: datetime | None,
    ) -> None:
        study_id = read_study(principal, study_id)
        # a device reads its own (study, device) pair, never the device id alone
        self.device_id = principal.device_id if principal.role == "device" else None
        self.study_id, self.participant_id = study_id, participant_id
        self.since, self.until = utc(since), utc(until)
        if self.since and self.until and self.since > self.until:
            raise InvalidInput("since is after until: swap them", code="invalid_query")

    def fingerprint(self) -> str:
        key = json.dumps([self.device_id, self.study_id, self.participant_id, str(self.since), str(self.until)])
        return hashlib.sha256(key.encode()).hexdigest()[:16]

    def statement(self):
        stmt = (
            select(ResultItem, Capture, Result)
            # The item's result is its capture's current one. One equality says both (a result
            # belongs to one capture): the planner then estimates the join's rows right and pages
            # through the filter's index instead of sorting everything the filter matches.
            .join(Capture, Capture.current_result_id == ResultItem.result_id)
            .join(Result, Result.id == ResultItem.result_id)
            .where(Capture.status == "done")
        )
        if self.device_id is not None:
            stmt = stmt.where(ResultItem.device_id == self.device_id)
        if self.study_id is not None:
            stmt = stmt.where(ResultItem.study_id == self.study_id)
        if self.participant_id is not None:
            stmt = stmt.where(ResultItem.participant_id == self.participant_id)
        if self.since is not None:
            stmt = stmt.where(ResultItem.sort_at >= self.since)
        if self.until is not None:
            stmt = stmt.where(ResultItem.sort_at < self.until)
        return stmt.order_by(ResultItem.sort_at.desc(), ResultItem.id.desc())


def encode_token(filters: Filters, sort_at: datetime, item_pk: int) -> str:
    raw = json.dumps({"f": filters.fingerprint(), "s": utc(sort_at).isoformat(), "i": item_pk}).encode()
    return base64.urlsafe_b64encode(raw).decode().rstrip("=")


def decode_token(filters: Filters, token: str) -> tuple[datetime, int]:
    bad = InvalidInput(
        "page_token is not a token this server issued for these filters: pass next_page_token "
        "from the previous page unchanged, with the same filters",
        code="invalid_page_token",
    )
    try:
        doc = json.loads(base64.urlsafe_b64decode(token + "=" * (-len(token) % 4)))
        sort_at, item_pk = utc(datetime.fromisoformat(doc["s"])), int(doc["i"])
    except (ValueError, KeyError, TypeError, json.JSONDecodeError):
        raise bad from None
    if doc.get("f") != filters.fingerprint():
        raise bad
    return sort_at, item_pk


def page_statement(filters: Filters, page_size: int, after: tuple[datetime, int] | None):
    """The query of one page: page_size + 1 rows after the keyset position."""
    stmt = filters.statement()
    if after is not None:
        # A row comparison, which an index on (..., sort_at, id) starts its scan at; the
        # equivalent OR of two conditions would be read from the newest row on and filtered.
        stmt = stmt.where(tuple_(ResultItem.sort_at, ResultItem.id) < tuple_(after[0], after[1]))
    return stmt.limit(page_size + 1)


def fetch_page(session: Session, filters: Filters, page_size: int, after: tuple[datetime, int] | None):
    """Up to page_size rows after the keyset position, and whether more follow."""
    rows = session.execute(page_statement(filters, page_size, after)).all()
    return rows[:page_size], len(rows) > page_size


def row_out(item: ResultItem, capture: Capture, result: Result) -> dict:
    return {
        **item.body,
        "capture": capture.id,
        "capture_id": capture.capture_id,
        "device_id": capture.device_id,
        "participant_id": capture.participant_id,
        "study_id": capture.study_id,
        "captured_at": utc(capture.captured_at),
        "meal_id": capture.meal_id,
        "meal_phase": capture.meal_phase,
        "result_version": result.version,
        "pipeline_version": result.pipeline_version,
        "model_version": result.model_version,
        "nutrient_db_version": result.nutrient_db_version,
    }


# OWASP's CSV injection rule: a cell a spreadsheet could read as a formula starts with one of
# these, possibly after blanks (which spreadsheets skip) or as a full-width variant (which
# some normalise); ; and | separate formulas or commands in some importers.
_FORMULA_START = frozenset("=+-@\t\r\n;|\uff1d\uff0b\uff0d\uff20")
_NUMBER = re.compile(r"[+-]?(\d+(\.\d*)?|\.\d+)([eE][+-]?\d+)?")


def csv_cell(value) -> str:
    if value is None:
        return ""
    if isinstance(value, datetime):
        return value.isoformat()
    text = str(value)
    # Spreadsheet formula injection: a client-supplied text must not run as a formula. A plain
    # number (an id such as -17) cannot, and stays as it is.
    if isinstance(value, str) and not _NUMBER.fullmatch(text):
        head = text.lstrip(" \u00a0\u3000\ufeff\u2000\u2001\u2002\u2003\u2009\u200b")
        if text[:1] in _FORMULA_START or head[:1] in _FORMULA_START:
            return "'" + text
    return text


def stream_csv(session_factory: sessionmaker[Session], filters: Filters, chunk: int = 500) -> Iterator[str]:
    """Header row, then every row, fetched `chunk` at a time (constant memory)."""
    buf = io.StringIO()
    writer = csv.writer(buf)
    writer.writerow(CSV_COLUMNS)
    yield buf.getvalue()
    after = None
    while True:
        with session_factory() as session:
            rows, more = fetch_page(session, filters, chunk, after)
            buf.seek(0)
            buf.truncate()
            for r in rows:
                row = row_out(*r)
                writer.writerow([csv_cell(row.get(c)) for c in CSV_COLUMNS])
            if rows:
                after = (rows[-1][0].sort_at, rows[-1][0].id)
        yield buf.getvalue()
        if not more:
            return
