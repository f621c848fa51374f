"""The nutrient revisions (0001 creates the tables and the search index, 0005 gives food_density a
row per kind of measured volume, 0011 gives food_label its revision) build exactly the tables of
nutrient_db/models.py."""

from __future__ import annotations

import importlib.util

from alembic.autogenerate import compare_metadata
from alembic.migration import MigrationContext
from alembic.operations import Operations
from sqlalchemy import MetaData, create_engine, inspect, text

from nutrient_db.schema import NUTRIENT_TABLES
from nutrient_db.search import search_food_ids
from server.db.session import MIGRATIONS_DIR

from .conftest import drop_schema, pg_engine_in_new_schema


def _revision(filename: str):
    spec = importlib.util.spec_from_file_location(filename, MIGRATIONS_DIR / "versions" / filename)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _run(engine, step) -> None:
    with engine.begin() as conn:
        with Operations.context(MigrationContext.configure(conn)):
            step()


def _diff_from_models(engine) -> list:
    metadata = MetaData()
    for table in NUTRIENT_TABLES:
        table.to_metadata(metadata)

    # The search index lives outside the model: FTS5 tables (SQLite), the generated
    # search_vector column and its GIN index (PostgreSQL).
    def in_model(name, type_, parent):
        return not (
            (type_ == "table" and name.startswith("food_search")) or name in ("search_vector", "ix_food_search_vector")
        )

    with engine.connect() as conn:
        ctx = MigrationContext.configure(conn, opts={"compare_type": True, "include_name": in_model})
        return compare_metadata(ctx, metadata)


def _check(engine) -> None:
    first, kinds = _revision("0001_nutrients.py"), _revision("0005_density_kinds.py")
    label_revision = _revision("0011_label_revision.py")
    assert first.revision == "0001" and first.down_revision is None
    assert kinds.revision == "0005" and kinds.down_revision in ("0003", "0004")
    _run(engine, first.upgrade)
    with engine.connect() as conn:
        assert search_food_ids(conn, "rice", 5) == []  # the full-text index exists (and is empty)
    # a release loaded before 0005: one bulk density per food
    with engine.begin() as conn:
        conn.execute(
            text(
                "INSERT INTO nutrient_release (id, name, version, source, food_count, nutrient_value_count, "
                "portion_count, loaded_at) VALUES (1, 'r', 'r', 'sr28', 1, 0, 0, CURRENT_TIMESTAMP)"
            )
        )
        conn.execute(text("INSERT INTO food (id, release_id, data_type, description) VALUES (1, 1, 'sr28', 'Rice')"))
        conn.execute(
            text(
                "INSERT INTO food_density (food_id, density_g_per_ml, density_sd_g_per_ml, method, source) "
                "VALUES (1, 0.668, 0.0668, 'household_measure', 'USDA household weight: 1 cup = 158 g')"
            )
        )
    _run(engine, kinds.upgrade)
    _run(engine, label_revision.upgrade)
    assert _diff_from_models(engine) == []
    with engine.begin() as conn:
        rows = conn.execute(text("SELECT food_id, kind, density_g_per_ml, source FROM food_density")).all()
        assert rows == [(1, "envelope", 0.668, "USDA household weight: 1 cup = 158 g")]  # kept, as the bulk kind
        conn.execute(
            text(
                "INSERT INTO food_density (food_id, kind, density_g_per_ml, density_sd_g_per_ml, method, source) "
                "VALUES (1, 'solid', 1.12, 0.04, 'composition', 'Choi-Okos')"
            )
        )
        # the rebuilt table leaves the search index working (PostgreSQL's column indexes the new row;
        # SQLite's FTS table is filled by the importers, so it stays empty here)
        assert search_food_ids(conn, "rice", 5) == ([1] if engine.dialect.name == "postgresql" else [])
    _run(engine, kinds.downgrade)
    with engine.connect() as conn:
        assert conn.execute(text("SELECT food_id, density_g_per_ml FROM food_density")).all() == [(1, 0.668)]
    assert "kind" not in {c["name"] for c in inspect(engine).get_columns("food_density")}
    _run(engine, first.downgrade)
    assert not set(inspect(engine).get_table_names()) & {t.name for t in NUTRIENT_TABLES}


def test_nutrient_revisions_on_sqlite(tmp_path):
    _check(create_engine(f"sqlite:///{tmp_path / 'm.sqlite3'}"))


def test_nutrient_revisions_on_postgresql():
    engine, admin, schema = pg_engine_in_new_schema()
    try:
        _check(engine)
    finally:
        drop_schema(engine, admin, schema)
