"""Engine and session factory, and migration on start.

SQLite (the embedded default) runs in WAL mode with synchronous=FULL, so a committed
capture survives a power cut; PostgreSQL is used as given by its URL.

A session opened with info={DEFER_SYNC: True} commits without waiting for the disk
(SQLite synchronous=NORMAL, PostgreSQL synchronous_commit=off): the commit survives the death of
the process, not a power cut, until the next commit that does wait, which makes every earlier
one durable with it (both write one log in order). Use it only where such a commit follows
before anyone is told of the first; every other session waits for the disk.
"""

from __future__ import annotations

import logging
from pathlib import Path

from sqlalchemy import Engine, create_engine, event
from sqlalchemy.orm import Session, sessionmaker

log = logging.getLogger(__name__)

MIGRATIONS_DIR = Path(__file__).resolve().parent.parent / "migrations"


DEFER_SYNC = "defer_sync"
# Set on a pooled SQLite connection's record while its synchronous setting is lowered.
_SYNC_LOWERED = "synchronous_lowered"


def _sqlite_pragmas(dbapi_connection, connection_record) -> None:
    cursor = dbapi_connection.cursor()
    cursor.execute("PRAGMA journal_mode=WAL")
    cursor.execute("PRAGMA synchronous=FULL")
    cursor.execute("PRAGMA foreign_keys=ON")
    cursor.execute("PRAGMA busy_timeout=30000")
    cursor.close()


def _restore_full_sync(dbapi_connection, connection_record, connection_proxy) -> None:
    """On checkout, before any transaction: a connection a deferred session lowered waits for
    the disk again."""
    if connection_record.info.get(_SYNC_LOWERED):
        cursor = dbapi_connection.cursor()
        cursor.execute("PRAGMA synchronous=FULL")
        cursor.close()
        del connection_record.info[_SYNC_LOWERED]


def _defer_sync(session: Session, transaction, connection) -> None:
    """At the start of a DEFER_SYNC session's transaction (SQLite: before its first write opens
    one, as PRAGMA synchronous cannot change inside a transaction)."""
    if not session.info.get(DEFER_SYNC):
        return
    if connection.dialect.name == "sqlite":
        connection.connection.info[_SYNC_LOWERED] = True
        connection.exec_driver_sql("PRAGMA synchronous=NORMAL")
    elif connection.dialect.name == "postgresql":
        connection.exec_driver_sql("SET LOCAL synchronous_commit = off")


def _discard_after_failed_commit(context) -> None:
    """A COMMIT that fails (a deferred constraint, a full disk) can leave the driver's
    connection inside its transaction (pysqlite does), and the pool would hand that transaction
    to the next session, with SQLite's write lock. The connection is discarded instead. Errors
    outside a statement (commit, rollback) are the ones without one."""
    if context.statement is None and context.connection is not None:
        context.is_disconnect = True
        context.invalidate_pool_on_disconnect = False


def make_engine(url: str) -> Engine:
    """Create the engine for a SQLAlchemy URL (sqlite:///path or postgresql+psycopg://...)."""
    if url.startswith("sqlite"):
        path = url.split("///", 1)[-1]
        if path and path != ":memory:":
            Path(path).parent.mkdir(parents=True, exist_ok=True)
        engine = create_engine(url, connect_args={"check_same_thread": False, "timeout": 30})
        event.listen(engine, "connect", _sqlite_pragmas)
        event.listen(engine, "checkout", _restore_full_sync)
    else:
        if url.startswith("postgresql://"):
            url = "postgresql+psycopg://" + url[len("postgresql://") :]
        engine = create_engine(url, pool_pre_ping=True, pool_size=10, max_overflow=20)
    event.listen(engine, "handle_error", _discard_after_failed_commit)
    return engine


def make_session_factory(engine: Engine) -> sessionmaker[Session]:
    factory = sessionmaker(engine, expire_on_commit=False)
    event.listen(factory, "after_begin", _defer_sync)
    return factory


def alembic_config(engine: Engine):
    """An Alembic Config pointing at server/migrations, bound to this engine."""
    from alembic.config import Config

    config = Config()
    config.set_main_option("script_location", str(MIGRATIONS_DIR))
    config.set_main_option("sqlalchemy.url", engine.url.render_as_string(hide_password=False).replace("%", "%%"))
    config.attributes["engine"] = engine
    return config


def migrate(engine: Engine) -> None:
    """Bring the database schema to the newest revision (run on every start)."""
    from alembic import command

    command.upgrade(alembic_config(engine), "head")
