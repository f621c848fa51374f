"""The orphan sweep: blobs that no capture part or result artefact references.

A capture's blobs are written before its rows (server/ingest.py), so a crash or a failed
commit between the two leaves blobs nobody references: never a row without its blobs, at worst
bytes without a row. This sweep removes them. A blob younger than the grace period may belong
to an upload still in flight and is left; every put refreshes a blob's time, so an upload that
reuses an old orphan protects it too. Before deleting, each candidate's time and references are
read again, which leaves a window of one delete call for an upload that starts exactly then.
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import UTC, datetime, timedelta

from sqlalchemy import select, union
from sqlalchemy.orm import Session, sessionmaker

from server.blobs import BlobStore
from server.db.models import Bowl, CaptureBlob, ResultArtefact


@dataclass(frozen=True)
class SweepReport:
    scanned: int
    referenced: int
    young: int
    deleted: int


def _referenced(session: Session, shas: list[str] | None = None) -> set[str]:
    parts, artefacts = select(CaptureBlob.sha256), select(ResultArtefact.sha256)
    if shas is not None:
        parts, artefacts = parts.where(CaptureBlob.sha256.in_(shas)), artefacts.where(ResultArtefact.sha256.in_(shas))
    found = set(session.scalars(union(parts, artefacts)))
    # a bowl registration keeps its uploaded parts (photo, depth) in its request
    for request in session.scalars(select(Bowl.request)):
        found |= {p["sha256"] for p in (request or {}).get("parts", {}).values() if "sha256" in p}
    return found if shas is None else found & set(shas)


def sweep_orphans(
    session_factory: sessionmaker[Session], store: BlobStore, grace_s: float, *, dry_run: bool = False
) -> SweepReport:
    cutoff = datetime.now(UTC) - timedelta(seconds=grace_s)
    with session_factory() as session:
        referenced = _referenced(session)
    scanned = young = 0
    candidates = []
    for sha, modified in store.iter_blobs():
        scanned += 1
        if sha in referenced:
            continue
        if modified >= cutoff:
            young += 1
            continue
        candidates.append(sha)
    deleted = 0
    for start in range(0, len(candidates), 500):
        batch = candidates[start : start + 500]
        with session_factory() as session:
            now_referenced = _referenced(session, batch)
        for sha in batch:
            modified = store.modified_at(sha)
            if sha in now_referenced or modified is None or modified >= cutoff:
                continue
            if not dry_run:
                store.delete(sha)
            deleted += 1
    return SweepReport(scanned=scanned, referenced=len(referenced), young=young, deleted=deleted)
