"""The S3 blob store against a real S3-compatible server: moto's server mode, started here on a
loopback port. Checksums go out with every upload and are checked on every read; the whole API
runs on it too."""

from __future__ import annotations

import base64
import hashlib
import socket
import subprocess
import sys
import time
import uuid
from collections.abc import Iterator

import boto3
import httpx
import pytest
from fastapi.testclient import TestClient

from core.errors import BlobCorrupt
from server.app import create_app
from server.auth import create_token
from server.blob_gc import sweep_orphans
from server.s3blobs import S3BlobStore
from server.settings import Settings
from tests.server.synthetic import make_box_capture

CREDS = {"access_key_id": "test", "secret_access_key": "test"}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def s3_url() -> Iterator[str]:
    port = _free_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "moto.server", "-H", "127.0.0.1", "-p", str(port)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 60
        while True:
            try:
                httpx.get(url, timeout=1)
                break
            except httpx.TransportError:
                if proc.poll() is not None or time.monotonic() > deadline:
                    raise RuntimeError("moto's server did not start") from None
                time.sleep(0.1)
        yield url
    finally:
        proc.terminate()
        proc.wait(timeout=10)


@pytest.fixture
def store(s3_url) -> S3BlobStore:
    return S3BlobStore(f"b-{uuid.uuid4().hex[:10]}", endpoint_url=s3_url, create_bucket=True, **CREDS)


def _raw_client(s3_url):
    return boto3.client(
        "s3",
        endpoint_url=s3_url,
        region_name="us-east-1",
        aws_access_key_id="test",
        aws_secret_access_key="test",
    )


def test_round_trip_sends_sha256_and_md5_with_every_upload(store):
    sent = []
    store.client.meta.events.register("before-send.s3.PutObject", lambda request, **_: sent.append(request.headers))
    data = b"depth bytes " * 100
    sha = store.put(data)
    assert sha == hashlib.sha256(data).hexdigest() and store.get(sha) == data
    headers = {k.lower(): v.decode() if isinstance(v, bytes) else v for k, v in sent[-1].items()}
    assert headers["x-amz-checksum-sha256"] == base64.b64encode(hashlib.sha256(data).digest()).decode()
    assert headers["content-md5"] == base64.b64encode(hashlib.md5(data).digest()).decode()
    # The store keeps the checksum and hands it back on a read that asks for it.
    head = store.client.get_object(Bucket=store.bucket, Key=store.key(sha), ChecksumMode="ENABLED")
    assert head["ChecksumSHA256"] == headers["x-amz-checksum-sha256"]
    assert store.put(data) == sha  # idempotent: the same name, the same bytes
    assert dict(store.iter_blobs()).keys() == {sha}


def test_bytes_altered_in_the_bucket_are_refused_on_read(store, s3_url):
    sha = store.put(b"the real rgb image")
    raw = _raw_client(s3_url)
    # Bit rot (or anyone writing to the bucket): other bytes under the blob's name.
    raw.put_object(Bucket=store.bucket, Key=store.key(sha), Body=b"the real rgb imagE")
    with pytest.raises(BlobCorrupt, match="corrupt"):
        store.get(sha)
    # Other bytes stored with their own valid checksum still fail: the name is the SHA-256.
    raw.put_object(Bucket=store.bucket, Key=store.key(sha), Body=b"x", ChecksumAlgorithm="SHA256")
    with pytest.raises(BlobCorrupt):
        store.get(sha)
    raw.delete_object(Bucket=store.bucket, Key=store.key(sha))
    with pytest.raises(BlobCorrupt, match="missing"):
        store.get(sha)


def test_a_stored_checksum_that_does_not_match_the_bytes_is_refused(store, s3_url):
    data = b"masks png"
    sha = store.put(data)
    wrong = base64.b64encode(hashlib.sha256(b"other").digest()).decode()
    _raw_client(s3_url).put_object(
        Bucket=store.bucket, Key=store.key(sha), Body=data, ChecksumAlgorithm="SHA256", ChecksumSHA256=wrong
    )
    with pytest.raises(BlobCorrupt):
        store.get(sha)


def test_the_api_runs_on_the_bucket_and_the_sweep_takes_only_orphans(s3_url, tmp_path):
    bucket = f"api-{uuid.uuid4().hex[:10]}"
    S3BlobStore(bucket, endpoint_url=s3_url, create_bucket=True, **CREDS)
    settings = Settings(
        data_dir=tmp_path,
        model_path=tmp_path / "none.onnx",
        blob_backend="s3",
        s3_bucket=bucket,
        s3_endpoint_url=s3_url,
        s3_access_key_id="test",
        s3_secret_access_key="test",
    )
    app = create_app(settings)
    with TestClient(app) as client:
        store = app.state.blobs
        assert isinstance(store, S3BlobStore)
        with app.state.session_factory() as session:
            headers = {"Authorization": f"Bearer {create_token(session, 'admin')}"}
        r = client.post("/v1/captures", files=make_box_capture(1, device_id="d1").multipart(), headers=headers)
        assert r.status_code == 201 and r.json()["status"] == "done", r.text
        cid = r.json()["id"]
        assert client.get(f"/v1/captures/{cid}/overlay.png", headers=headers).status_code == 200
        assert not (tmp_path / "blobs").exists() or not any((tmp_path / "blobs").rglob("*")), "nothing on local disk"
        orphan = store.put(b"an upload that never committed")
        report = sweep_orphans(app.state.session_factory, store, grace_s=3600)
        assert report.deleted == 0 and report.young == 1  # too young to judge
        report = sweep_orphans(app.state.session_factory, store, grace_s=0)
        assert report.deleted == 1 and store.modified_at(orphan) is None
        assert client.get(f"/v1/captures/{cid}/depth.png", headers=headers).status_code == 200
    app.state.engine.dispose()
