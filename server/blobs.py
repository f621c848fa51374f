"""Content-addressed blob stores: bytes are named by their SHA-256, behind one interface.

    BlobStore       the interface: put(bytes) -> sha256, get(sha256) -> verified bytes, and
                    listing/deleting for the orphan sweep (server/blob_gc.py)
    LocalBlobStore  the default: <root>/ab/cd/<sha256>; writes go to a temporary file, are
                    fsynced and renamed into place (its directory fsynced too), so a blob is
                    whole or absent, and on disk once put returns
    S3BlobStore     an S3-compatible bucket (server/s3blobs.py)

`put_many` writes several blobs side by side: each is still fsynced before it counts, but the
file system commits concurrent fsyncs together, so a capture's parts cost about one.

Writing the same bytes twice is harmless (concurrent identical uploads share one blob) and
refreshes the blob's time, so the sweep never takes a blob an upload in flight relies on.
Reads verify the hash, so silent corruption is an error, never a wrong measurement.

JPEG and PNG metadata (EXIF with its GPS position, XMP, comments, text chunks) is removed
before storing: a photo of a meal must not carry where it was taken.
"""

from __future__ import annotations

import functools
import hashlib
import os
import struct
import tempfile
from abc import ABC, abstractmethod
from collections.abc import Iterator, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from datetime import UTC, datetime
from pathlib import Path

from core.errors import BlobCorrupt, DecodeError

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
# PNG ancillary chunks that carry free text or EXIF; everything else is image data or colour.
_PNG_DROP = {b"eXIf", b"tEXt", b"zTXt", b"iTXt", b"tIME"}
# JPEG APPn segments kept: APP0 (JFIF), APP2 (ICC colour profile), APP14 (Adobe colour
# transform, needed to decode CMYK/YCCK correctly). APP1 (EXIF, XMP) and the rest go.
_JPEG_KEEP_APP = {0xE0, 0xE2, 0xEE}


def sha256_hex(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def check_digest(sha256: str) -> str:
    if len(sha256) != 64 or any(c not in "0123456789abcdef" for c in sha256):
        raise ValueError(f"not a SHA-256 hex digest: {sha256!r}")
    return sha256


@functools.cache
def _writers() -> ThreadPoolExecutor:
    # Threads that wait on the disk or the network, not on the cores.
    return ThreadPoolExecutor(max_workers=8, thread_name_prefix="blob-put")


class BlobStore(ABC):
    """Where capture parts and result artefacts live, named by their SHA-256."""

    @abstractmethod
    def put(self, data: bytes) -> str:
        """Store bytes whole (never a partial blob visible); return their SHA-256 (hex)."""

    def put_many(self, datas: Sequence[bytes]) -> list[str]:
        """`put` of each, side by side; the digests in order. Returns once every blob is stored.
        If one write fails it raises; the others may still complete, and a blob no row names is
        an orphan that the sweep (server/blob_gc.py) removes, as after any failed upload."""
        if len(datas) < 2:
            return [self.put(data) for data in datas]
        return [f.result() for f in self.start_puts(datas)]

    def start_puts(self, datas: Sequence[bytes]) -> list[Future[str]]:
        """`put` of each on the writer threads, returning at once: each future's result is the
        blob's digest once it is stored (put_many, for a caller with work to do meanwhile)."""
        return [_writers().submit(self.put, data) for data in datas]

    @abstractmethod
    def get(self, sha256: str) -> bytes:
        """The bytes stored under sha256, verified; BlobCorrupt if missing or altered."""

    @abstractmethod
    def modified_at(self, sha256: str) -> datetime | None:
        """When the blob was last written (None: absent)."""

    @abstractmethod
    def iter_blobs(self) -> Iterator[tuple[str, datetime]]:
        """Every stored blob: (sha256, last written)."""

    @abstractmethod
    def delete(self, sha256: str) -> None:
        """Remove a blob (the orphan sweep only)."""


def verified(sha256: str, data: bytes, where: str) -> bytes:
    actual = sha256_hex(data)
    if actual != sha256:
        raise BlobCorrupt(
            f"blob {sha256} in {where} is corrupt (its content hashes to {actual}): restore it from a backup"
        )
    return data


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


class LocalBlobStore(BlobStore):
    def __init__(self, root: Path) -> None:
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)

    def path(self, sha256: str) -> Path:
        check_digest(sha256)
        return self.root / sha256[:2] / sha256[2:4] / sha256

    def put(self, data: bytes) -> str:
        digest = sha256_hex(data)
        target = self.path(digest)
        if target.exists() and target.stat().st_size == len(data):
            os.utime(target)  # in use again: not an orphan for the sweep (server/blob_gc.py)
            _fsync_dir(target.parent)  # the put that wrote it may not have synced its name yet
            return digest
        new_dirs = [d for d in (target.parent.parent, target.parent) if not d.is_dir()]
        target.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=".tmp-")
        try:
            with os.fdopen(fd, "wb") as f:
                f.write(data)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, target)
        except BaseException:
            if os.path.exists(tmp):
                os.unlink(tmp)
            raise
        # A rename (and a new directory) is on disk only once its directory is: without this a
        # power cut could lose a blob whose row has committed.
        for d in [target.parent] + [n.parent for n in reversed(new_dirs)]:
            _fsync_dir(d)
        return digest

    def get(self, sha256: str) -> bytes:
        try:
            data = self.path(sha256).read_bytes()
        except FileNotFoundError:
            raise BlobCorrupt(
                f"blob {sha256} is missing from the blob store at {self.root}: restore the data directory from a backup"
            ) from None
        return verified(sha256, data, f"the blob store at {self.root}")

    def modified_at(self, sha256: str) -> datetime | None:
        try:
            return datetime.fromtimestamp(self.path(sha256).stat().st_mtime, UTC)
        except FileNotFoundError:
            return None

    def iter_blobs(self) -> Iterator[tuple[str, datetime]]:
        for path in self.root.glob("??/??/*"):
            if path.name.startswith(".tmp-") or len(path.name) != 64:
                continue
            try:
                yield path.name, datetime.fromtimestamp(path.stat().st_mtime, UTC)
            except FileNotFoundError:
                continue

    def delete(self, sha256: str) -> None:
        self.path(sha256).unlink(missing_ok=True)


def strip_metadata(data: bytes) -> bytes:
    """Return JPEG or PNG bytes without EXIF/GPS/XMP/text metadata; other bytes unchanged.

    Lossless: the compressed image data is copied as is.
    """
    if data[:3] == b"\xff\xd8\xff":
        return _strip_jpeg(data)
    if data[:8] == _PNG_SIGNATURE:
        return _strip_png(data)
    return data


def _strip_jpeg(data: bytes) -> bytes:
    out = bytearray(b"\xff\xd8")
    i = 2
    n = len(data)
    while i < n:
        if data[i] != 0xFF:
            raise DecodeError("the JPEG is malformed (expected a marker): re-encode it")
        marker = data[i + 1] if i + 1 < n else None
        if marker is None:
            raise DecodeError("the JPEG is truncated: re-send the complete file")
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker == 0xD9 or 0xD0 <= marker <= 0xD7 or marker == 0x01:
            out += data[i : i + 2]
            i += 2
            continue
        if i + 4 > n:
            raise DecodeError("the JPEG is truncated: re-send the complete file")
        (length,) = struct.unpack(">H", data[i + 2 : i + 4])
        end = i + 2 + length
        if length < 2 or end > n:
            raise DecodeError("the JPEG has a segment running past its end: re-send the complete file")
        if marker == 0xDA:  # start of scan: the rest is entropy-coded data
            out += data[i:]
            return bytes(out)
        is_app = 0xE0 <= marker <= 0xEF
        if (is_app and marker not in _JPEG_KEEP_APP) or marker == 0xFE:  # APPn or COM
            i = end
            continue
        out += data[i:end]
        i = end
    return bytes(out)


def _strip_png(data: bytes) -> bytes:
    out = bytearray(_PNG_SIGNATURE)
    i = 8
    n = len(data)
    while i + 12 <= n:
        (length,) = struct.unpack(">I", data[i : i + 4])
        ctype = data[i + 4 : i + 8]
        end = i + 12 + length
        if end > n:
            raise DecodeError("the PNG is truncated: re-send the complete file")
        if ctype not in _PNG_DROP:
            out += data[i:end]
        i = end
        if ctype == b"IEND":
            return bytes(out)
    raise DecodeError("the PNG has no IEND chunk (truncated): re-send the complete file")
