"""The job queue's tables (procrastinate's schema, PostgreSQL only) and the indexes that keep
/v1/results and its exports one index range scan per page, whatever the filters.

Each results filter (study, participant, device, since/until) is an equality on one column
plus the (sort_at, id) order of the keyset pages: an index on (column, sort_at, id) serves it
read backwards, newest first. The captures index on the current result serves the join of an
item to its capture.

procrastinate's schema is created in the first schema of the search_path (its functions name
their tables unqualified, so a worker connecting with the same search_path finds them). A
procrastinate upgrade that changes the schema ships SQL migrations of its own: apply them in
a new revision (procrastinate.schema.SchemaManager.get_migrations_path()).

Revision ID: 0009
Revises: 0008
"""

from __future__ import annotations

from alembic import op

revision = "0009"
down_revision = "0008"
branch_labels = None
depends_on = None

# (captures (status, received_at), the worker poll's, comes with 0008)
INDEXES = {
    "ix_result_items_study_sort": ("result_items", ["study_id", "sort_at", "id"]),
    "ix_result_items_participant_sort": ("result_items", ["participant_id", "sort_at", "id"]),
    "ix_result_items_device_sort": ("result_items", ["device_id", "sort_at", "id"]),
    # /v1/results joins an item to its capture by the capture's current result
    "ix_captures_current_result": ("captures", ["current_result_id"]),
}

_DROP_PROCRASTINATE = """
DROP TABLE IF EXISTS procrastinate_periodic_defers, procrastinate_events, procrastinate_jobs,
    procrastinate_workers CASCADE;
DO $$
DECLARE f record;
BEGIN
    FOR f IN SELECT p.oid::regprocedure AS sig FROM pg_proc p
             WHERE p.proname LIKE 'procrastinate%' AND p.pronamespace = current_schema()::regnamespace
    LOOP
        EXECUTE 'DROP FUNCTION ' || f.sig || ' CASCADE';
    END LOOP;
END $$;
DROP TYPE IF EXISTS procrastinate_job_to_defer_v1, procrastinate_job_event_type, procrastinate_job_status CASCADE;
"""


def upgrade() -> None:
    for name, (table, columns) in INDEXES.items():
        op.create_index(name, table, columns)
    bind = op.get_bind()
    if bind.dialect.name == "postgresql":
        from procrastinate.schema import SchemaManager

        # The raw cursor: the schema is many statements with % and : in them, sent as they are,
        # inside the migration's transaction.
        with bind.connection.dbapi_connection.cursor() as cursor:
            cursor.execute(SchemaManager.get_schema())


def downgrade() -> None:
    bind = op.get_bind()
    if bind.dialect.name == "postgresql":
        with bind.connection.dbapi_connection.cursor() as cursor:
            cursor.execute(_DROP_PROCRASTINATE)
    for name, (table, _) in INDEXES.items():
        op.drop_index(name, table_name=table)
