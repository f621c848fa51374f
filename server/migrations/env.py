"""Alembic environment: one history for capture and nutrient tables.

Run by server.db.session.migrate() on every start (the engine is passed in
config.attributes["engine"]), or by hand with `alembic upgrade head` from the repository
root (alembic.ini), which uses FOODVOL_DATABASE_URL / FOODVOL_DATA_DIR like the server.
"""

from __future__ import annotations

from alembic import context

import nutrient_db.models  # noqa: F401  (registers the nutrient tables on Base.metadata)
import server.db.models  # noqa: F401  (registers the capture tables on Base.metadata)
from core.db import Base

config = context.config
target_metadata = Base.metadata


def _engine():
    engine = config.attributes.get("engine")
    if engine is not None:
        return engine
    from server.db.session import make_engine
    from server.settings import Settings

    return make_engine(Settings().resolved_database_url())


def run_migrations_offline() -> None:
    from server.settings import Settings

    context.configure(
        url=Settings().resolved_database_url(),
        target_metadata=target_metadata,
        literal_binds=True,
        render_as_batch=True,
    )
    with context.begin_transaction():
        context.run_migrations()


def run_migrations_online() -> None:
    engine = _engine()
    with engine.connect() as connection:
        sqlite = connection.dialect.name == "sqlite"
        if sqlite:
            # A batch rebuild drops and recreates a table; with foreign keys on, SQLite's DROP
            # would cascade into the rows that reference it. The pragma only takes effect
            # outside a transaction, so it is set before the migrations' one begins.
            connection.exec_driver_sql("PRAGMA foreign_keys=OFF")
            connection.commit()
        context.configure(connection=connection, target_metadata=target_metadata, render_as_batch=sqlite)
        with context.begin_transaction():
            context.run_migrations()
        connection.commit()
        if sqlite:
            broken = connection.exec_driver_sql("PRAGMA foreign_key_check").fetchall()
            connection.exec_driver_sql("PRAGMA foreign_keys=ON")
            connection.commit()
            if broken:
                raise RuntimeError(f"the migration left rows whose foreign keys point nowhere: {broken[:5]}")


if context.is_offline_mode():
    run_migrations_offline()
else:
    run_migrations_online()
