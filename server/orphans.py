"""Blobs that no row references: a process killed between writing a blob and committing the
row that names it (an upload, a result's artefacts, a bowl) leaves one. They are deleted at
start-up and periodically, once older than a grace period, which outlasts any write-then-commit
window (BlobStore.put refreshes the time of a blob it finds already stored, so a blob being
reused is never old).
"""

from __future__ import annotations

import logging
import os
import time
from pathlib import Path

from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker

from server.blobs import BlobStore
from server.db.models import Bowl, CaptureBlob, ResultArtefact

log = logging.getLogger(__name__)


def referenced(session: Session) -> set[str]:
    """The SHA-256 of every blob a row names."""
    shas = set(session.scalars(select(CaptureBlob.sha256)))
    shas |= set(session.scalars(select(ResultArtefact.sha256)))
    for request in session.scalars(select(Bowl.request)):
        shas |= {p["sha256"] for p in (request or {}).get("parts", {}).values() if "sha256" in p}
    return shas


def stored(blobs: BlobStore) -> list[Path]:
    """Every blob file in the store (not the temporary files of writes in progress)."""
    return [p for p in blobs.root.glob("??/??/*") if p.is_file() and not p.name.startswith(".tmp-")]


def orphans(session_factory: sessionmaker[Session], blobs: BlobStore, grace_s: float) -> list[Path]:
    """Blob files no row names, last written more than grace_s ago."""
    cutoff = time.time() - grace_s
    candidates = [p for p in stored(blobs) if p.stat().st_mtime < cutoff]
    if not candidates:
        return []
    with session_factory() as session:
        keep = referenced(session)
    return [p for p in candidates if p.name not in keep]


def sweep_orphans(session_factory: sessionmaker[Session], blobs: BlobStore, grace_s: float) -> int:
    """Delete the orphans; returns how many."""
    gone = 0
    cutoff = time.time() - grace_s
    for path in orphans(session_factory, blobs, grace_s):
        try:
            if path.stat().st_mtime >= cutoff:  # put() again meanwhile: about to be referenced
                continue
            os.unlink(path)
            gone += 1
        except FileNotFoundError:
            continue
    if gone:
        log.warning("deleted %d orphan blobs (written, then their row was never committed)", gone)
    return gone
