"""/v1/results' keyset pages read a page, not the table, for every filter on PostgreSQL: 60,000
stored items (generate_series, as bench.scale fills them), ANALYZE, then EXPLAIN ANALYZE of the
query server.results.fetch_page runs, for a first page and for a page deep in the keyset."""

from __future__ import annotations

from collections.abc import Iterator
from datetime import timedelta

import pytest

from bench.scale import T0, device_filters, fill_results, make_filters, page_cases
from server.db.session import make_engine, make_session_factory, migrate
from server.results import page_statement
from tests.pg import pg_schema_url

N = 60_000
# Rows one page may read from result_items, whatever the table holds: 50 rows a page, and for a
# filter the planner serves from the (sort_at, id) index, the rows of other studies between them.
MAX_ROWS_READ = 2_000


@pytest.fixture(scope="module")
def filled():
    with pg_schema_url("fv_index") as url:
        engine = make_engine(url)
        migrate(engine)
        with engine.begin() as conn:
            fill_results(conn, N)
        yield make_session_factory(engine)
        engine.dispose()


def _nodes(plan: dict) -> Iterator[dict]:
    yield plan
    for child in plan.get("Plans", ()):
        yield from _nodes(child)


def _analyze(session, stmt) -> dict:
    compiled = stmt.compile(dialect=session.bind.dialect)
    sql = "EXPLAIN (ANALYZE, FORMAT JSON) " + str(compiled)
    return session.connection().exec_driver_sql(sql, compiled.params).scalar()[0]["Plan"]


@pytest.mark.parametrize("case", [c[0] for c in page_cases(N)])
def test_every_filter_pages_through_an_index(filled, case):
    name, principal, kw = next(c for c in page_cases(N) if c[0] == case)
    filters = device_filters(principal, kw) if "device_id" in kw else make_filters(principal, kw)
    deep = (T0 + timedelta(minutes=N // 2), N // 2)
    with filled() as session:
        for after in (None, deep):
            plan = _analyze(session, page_statement(filters, 50, after))
            nodes = list(_nodes(plan))
            # Rows come in keyset order out of an index: nothing sorts what the filter matched.
            assert not [n for n in nodes if "Sort" in n["Node Type"]], plan
            items = [n for n in nodes if n.get("Relation Name") == "result_items"]
            assert len(items) == 1, plan
            scan = items[0]
            assert scan["Node Type"] in ("Index Scan", "Index Only Scan"), (name, scan)
            assert scan["Index Name"].startswith("ix_result_items_"), (name, scan)
            read = scan["Actual Rows"] * scan["Actual Loops"] + scan.get("Rows Removed by Filter", 0)
            assert read <= MAX_ROWS_READ, (name, after, read, scan["Index Name"])
            assert plan["Actual Rows"] == 51, (name, after)  # a full page and one to say more follow
