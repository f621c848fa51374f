"""The blob store on an S3-compatible bucket (AWS S3, MinIO): the same content-addressed names
as the local store, under a prefix: <prefix>ab/<sha256>.

Every upload carries the blob's SHA-256 (x-amz-checksum-sha256) and MD5 (Content-MD5): the
store checks them before it accepts the object, so bytes altered in transit are refused, and
an S3 PUT is atomic, so no reader ever sees a partial object. Every read asks for the stored
checksum back (ChecksumMode) and hashes the bytes again against the name.
"""

from __future__ import annotations

import base64
import hashlib
from collections.abc import Iterator
from datetime import UTC, datetime

import boto3
from botocore.config import Config
from botocore.exceptions import BotoCoreError, ClientError

from core.errors import BlobCorrupt, StorageError
from server.blobs import BlobStore, check_digest, sha256_hex, verified

_MISSING = {"NoSuchKey", "404", "NotFound"}


class S3BlobStore(BlobStore):
    def __init__(
        self,
        bucket: str,
        *,
        prefix: str = "blobs/",
        endpoint_url: str | None = None,
        region: str = "us-east-1",
        access_key_id: str | None = None,
        secret_access_key: str | None = None,
        create_bucket: bool = False,
    ) -> None:
        self.bucket, self.prefix = bucket, prefix
        self.client = boto3.client(
            "s3",
            endpoint_url=endpoint_url,
            region_name=region,
            aws_access_key_id=access_key_id,
            aws_secret_access_key=secret_access_key,
            config=Config(
                retries={"max_attempts": 5, "mode": "standard"},
                # MinIO and older stores want path-style addressing; AWS accepts it too.
                s3={"addressing_style": "path"},
                # The checksums are ours (below); the SDK adds none of its own.
                request_checksum_calculation="when_required",
                response_checksum_validation="when_supported",
            ),
        )
        if create_bucket:
            self._ensure_bucket()

    def _ensure_bucket(self) -> None:
        try:
            self.client.head_bucket(Bucket=self.bucket)
        except ClientError:
            self.client.create_bucket(Bucket=self.bucket)

    def key(self, sha256: str) -> str:
        check_digest(sha256)
        return f"{self.prefix}{sha256[:2]}/{sha256}"

    def _where(self) -> str:
        return f"bucket {self.bucket!r}"

    def put(self, data: bytes) -> str:
        digest = sha256_hex(data)
        # Always written, even when present: identical bytes, and a fresh LastModified that
        # keeps the orphan sweep's grace over this upload.
        try:
            self.client.put_object(
                Bucket=self.bucket,
                Key=self.key(digest),
                Body=data,
                ContentMD5=base64.b64encode(hashlib.md5(data).digest()).decode(),
                ChecksumAlgorithm="SHA256",
                ChecksumSHA256=base64.b64encode(bytes.fromhex(digest)).decode(),
            )
        except (ClientError, BotoCoreError) as exc:
            raise StorageError(f"could not store blob {digest} in {self._where()}: {exc}") from exc
        return digest

    def get(self, sha256: str) -> bytes:
        try:
            response = self.client.get_object(Bucket=self.bucket, Key=self.key(sha256), ChecksumMode="ENABLED")
            data = response["Body"].read()
        except ClientError as exc:
            if exc.response.get("Error", {}).get("Code") in _MISSING:
                raise BlobCorrupt(f"blob {sha256} is missing from {self._where()}: restore it from a backup") from None
            raise StorageError(f"could not read blob {sha256} from {self._where()}: {exc}") from exc
        except BotoCoreError as exc:  # includes the SDK's own checksum mismatch
            raise BlobCorrupt(f"blob {sha256} could not be read intact from {self._where()}: {exc}") from exc
        stored = response.get("ChecksumSHA256")
        if stored is not None and base64.b64decode(stored).hex() != sha256:
            raise BlobCorrupt(f"blob {sha256} in {self._where()} carries another checksum ({stored}): restore it")
        return verified(sha256, data, self._where())

    def modified_at(self, sha256: str) -> datetime | None:
        try:
            head = self.client.head_object(Bucket=self.bucket, Key=self.key(sha256))
        except ClientError as exc:
            if exc.response.get("Error", {}).get("Code") in _MISSING:
                return None
            raise StorageError(f"could not look up blob {sha256} in {self._where()}: {exc}") from exc
        return head["LastModified"].astimezone(UTC)

    def iter_blobs(self) -> Iterator[tuple[str, datetime]]:
        for page in self.client.get_paginator("list_objects_v2").paginate(Bucket=self.bucket, Prefix=self.prefix):
            for obj in page.get("Contents", ()):
                name = obj["Key"].rsplit("/", 1)[-1]
                if len(name) == 64:
                    yield name, obj["LastModified"].astimezone(UTC)

    def delete(self, sha256: str) -> None:
        self.client.delete_object(Bucket=self.bucket, Key=self.key(sha256))
