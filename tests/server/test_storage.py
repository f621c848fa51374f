"""Blob store, metadata stripping, migrations and SQLite durability settings."""

from __future__ import annotations

import io

import numpy as np
import pytest
import sqlalchemy as sa
from alembic import command
from PIL import Image, PngImagePlugin

from core.errors import BlobCorrupt
from server.blobs import LocalBlobStore, sha256_hex, strip_metadata
from server.db.session import DEFER_SYNC, alembic_config, make_engine, make_session_factory, migrate
from tests.server.conftest import database_url

CAPTURE_TABLES = {"api_tokens", "captures", "capture_blobs", "results", "result_items", "bowls"}


def test_blob_round_trip_and_verification(tmp_path):
    store = LocalBlobStore(tmp_path)
    sha = store.put(b"hello depth")
    assert sha == sha256_hex(b"hello depth") and store.get(sha) == b"hello depth"
    assert store.put(b"hello depth") == sha  # idempotent
    store.path(sha).write_bytes(b"hello dept!")
    with pytest.raises(BlobCorrupt, match="corrupt"):
        store.get(sha)
    store.path(sha).unlink()
    with pytest.raises(BlobCorrupt, match="missing"):
        store.get(sha)


def test_put_many_stores_each_blob_and_keeps_the_order(tmp_path):
    store = LocalBlobStore(tmp_path)
    datas = [b"rgb" * 1000, b"depth" * 500, b"rgb" * 1000, b"confidence"]
    shas = store.put_many(datas)
    assert shas == [sha256_hex(d) for d in datas]
    assert [store.get(sha) for sha in shas] == datas
    assert not list(tmp_path.rglob(".tmp-*"))  # every write renamed into place
    assert store.put_many([]) == []


def test_put_fsyncs_the_blob_and_every_directory_entry_it_made(tmp_path, monkeypatch):
    import os

    synced = []
    real_fsync = os.fsync

    def fsync(fd):
        synced.append(os.readlink(f"/proc/self/fd/{fd}"))
        real_fsync(fd)

    monkeypatch.setattr(os, "fsync", fsync)
    store = LocalBlobStore(tmp_path)
    sha = store.put(b"a new blob")
    leaf = store.path(sha).parent
    # the file's data, its name in its directory, and the two new directories' names
    assert synced[1:] == [str(leaf), str(leaf.parent), str(tmp_path)]
    synced.clear()
    store.put(b"a new blob")  # already stored: nothing written, its name synced again (it may be another put's)
    assert synced == [str(leaf)]
    synced.clear()
    # a blob whose top directory exists already: only the new leaf's name is synced there
    data = next(
        b"%d" % i
        for i in range(10_000)
        if sha256_hex(b"%d" % i)[:2] == sha[:2] and sha256_hex(b"%d" % i)[2:4] != sha[2:4]
    )
    new_leaf = store.path(sha256_hex(data)).parent
    store.put(data)
    assert synced[1:] == [str(new_leaf), str(new_leaf.parent)]


def test_png_text_and_exif_chunks_are_removed():
    rgb = np.random.default_rng(0).integers(0, 255, (20, 30, 3)).astype(np.uint8)
    info = PngImagePlugin.PngInfo()
    info.add_text("Location", "51.5N 0.1W")
    exif = Image.Exif()
    exif[0x010F] = "PhoneMaker"
    buf = io.BytesIO()
    Image.fromarray(rgb).save(buf, format="PNG", pnginfo=info, exif=exif)
    data = buf.getvalue()
    assert b"51.5N" in data and b"eXIf" in data
    clean = strip_metadata(data)
    assert b"51.5N" not in clean and b"eXIf" not in clean and b"PhoneMaker" not in clean
    assert np.array_equal(np.asarray(Image.open(io.BytesIO(clean))), rgb)


def test_non_images_are_stored_unchanged():
    raw = np.arange(100, dtype="<u2").tobytes()
    assert strip_metadata(raw) == raw


@pytest.mark.parametrize("backend", ["sqlite", "postgresql"])
def test_migrations_up_down_up(backend, tmp_path):
    with database_url(backend, tmp_path) as url:
        engine = make_engine(url)
        migrate(engine)
        migrate(engine)  # a second start is a no-op
        assert CAPTURE_TABLES <= set(sa.inspect(engine).get_table_names())
        command.downgrade(alembic_config(engine), "0001")
        assert not CAPTURE_TABLES & set(sa.inspect(engine).get_table_names())
        migrate(engine)
        assert CAPTURE_TABLES <= set(sa.inspect(engine).get_table_names())
        engine.dispose()


def test_sqlite_is_wal_with_full_sync(tmp_path):
    engine = make_engine(f"sqlite:///{tmp_path / 'x.sqlite3'}")
    with engine.connect() as conn:
        assert conn.exec_driver_sql("PRAGMA journal_mode").scalar() == "wal"
        assert conn.exec_driver_sql("PRAGMA synchronous").scalar() == 2  # 2 = FULL
        assert conn.exec_driver_sql("PRAGMA foreign_keys").scalar() == 1
    engine.dispose()


def waits_for_disk(conn) -> bool:
    """Whether a commit on this connection, now, waits until the disk has it."""
    if conn.dialect.name == "sqlite":
        return conn.exec_driver_sql("PRAGMA synchronous").scalar() == 2  # 2 = FULL
    return conn.exec_driver_sql("SHOW synchronous_commit").scalar() == "on"


@pytest.mark.parametrize("backend", ["sqlite", "postgresql"])
def test_only_a_deferred_session_commits_without_waiting_for_the_disk(backend, tmp_path):
    with database_url(backend, tmp_path) as url:
        engine = make_engine(url)
        factory = make_session_factory(engine)
        with factory() as s:
            s.execute(sa.text("CREATE TABLE t (n INTEGER)"))
            s.commit()
        for _ in range(2):  # the pooled connection the deferred session lowered is reused
            with factory(info={DEFER_SYNC: True}) as s:
                s.execute(sa.text("INSERT INTO t VALUES (1)"))
                assert not waits_for_disk(s.connection())
                s.commit()
            with factory() as s:
                s.execute(sa.text("INSERT INTO t VALUES (2)"))
                assert waits_for_disk(s.connection())
                s.commit()
            with factory(info={DEFER_SYNC: True}) as s:
                assert not waits_for_disk(s.connection())
            with engine.connect() as conn:  # outside any session, too
                assert waits_for_disk(conn)
        engine.dispose()


@pytest.mark.parametrize("backend", ["sqlite", "postgresql"])
def test_a_failed_commit_does_not_hand_its_transaction_to_the_next_session(backend, tmp_path):
    with database_url(backend, tmp_path) as url:
        engine = make_engine(url)
        factory = make_session_factory(engine)
        with factory() as s:
            s.execute(sa.text("CREATE TABLE parent (id INTEGER PRIMARY KEY)"))
            s.execute(
                sa.text(
                    "CREATE TABLE child (id INTEGER PRIMARY KEY, "
                    "parent_id INTEGER REFERENCES parent (id) DEFERRABLE INITIALLY DEFERRED)"
                )
            )
            s.execute(sa.text("CREATE TABLE other (id INTEGER PRIMARY KEY)"))
            s.commit()
        with factory() as s:
            s.execute(sa.text("INSERT INTO other VALUES (1)"))
            s.execute(sa.text("INSERT INTO child VALUES (1, 99)"))  # fails only at COMMIT
            with pytest.raises(sa.exc.IntegrityError):
                s.commit()
        with factory() as s:  # the pool's next connection sees nothing of it, and can write
            assert s.execute(sa.text("SELECT count(*) FROM other")).scalar() == 0
            s.execute(sa.text("INSERT INTO other VALUES (2)"))
            s.commit()
        with engine.connect() as conn:
            assert conn.exec_driver_sql("SELECT id FROM other").scalars().all() == [2]
        engine.dispose()
