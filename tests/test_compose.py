"""docker-compose.yml, checked without a Docker engine (none on CI): it parses; every service has
an image or a build, a command, a health check; start order waits on health and completion;
named volumes; every FOODVOL_* name it sets is one the settings read; api and worker are one
image; the Dockerfile it builds exists and installs the project."""

from __future__ import annotations

from pathlib import Path

import yaml

from server.settings import Settings

ROOT = Path(__file__).resolve().parents[1]
OURS = ("migrate", "api", "worker")


def _compose() -> dict:
    return yaml.safe_load((ROOT / "docker-compose.yml").read_text())


def test_every_service_has_an_image_a_command_and_a_health_check():
    services = _compose()["services"]
    assert {"postgres", "minio", "migrate", "api", "worker"} <= set(services)
    for name, service in services.items():
        assert "image" in service or "build" in service, name
        assert "command" in service or "entrypoint" in service or name == "postgres", name
        assert service.get("healthcheck", {}).get("test"), name


def test_start_order_waits_for_health_and_for_the_migration():
    services = _compose()["services"]
    assert services["migrate"]["depends_on"]["postgres"]["condition"] == "service_healthy"
    for name in ("api", "worker"):
        depends = services[name]["depends_on"]
        assert depends["migrate"]["condition"] == "service_completed_successfully", name
        assert depends["minio"]["condition"] == "service_healthy", name
    assert services["migrate"]["command"] == ["foodvol", "migrate"]
    assert services["migrate"].get("restart") == "no"


def test_named_volumes_hold_the_database_and_the_blobs():
    doc = _compose()
    named = set(doc["volumes"])
    for name in ("postgres", "minio"):
        sources = {v.split(":", 1)[0] for v in doc["services"][name]["volumes"]}
        assert sources and sources <= named, name


def test_api_and_worker_are_one_image_the_api_has_several_processes_the_worker_scales():
    services = _compose()["services"]
    images = {services[n]["image"] for n in OURS}
    assert len(images) == 1
    assert all(services[n].get("build") in (None, ".") for n in OURS)
    command = services["api"]["command"]
    assert command[:2] == ["foodvol", "serve"] and int(command[command.index("--workers") + 1]) > 1
    assert services["worker"]["command"][:2] == ["foodvol", "worker"]
    # --scale worker=N needs no fixed name or host port
    assert "container_name" not in services["worker"] and "ports" not in services["worker"]
    dockerfile = (ROOT / "Dockerfile").read_text()
    assert "pip install ." in dockerfile and "FROM python:3.11" in dockerfile


def test_every_environment_name_is_one_the_settings_read():
    read = {f"FOODVOL_{name.upper()}" for name in Settings.model_fields}
    services = _compose()["services"]
    for name in OURS:
        env = services[name]["environment"]
        assert env["FOODVOL_JOB_QUEUE"] == "true" and env["FOODVOL_BLOB_BACKEND"] == "s3"
        unknown = set(env) - read
        assert not unknown, f"{name} sets {sorted(unknown)}, which no setting reads"
        # and the values are ones the settings accept
        Settings(**{k[len("FOODVOL_") :].lower(): v for k, v in env.items()})
    # The S3 credentials the stack gives foodvol are MinIO's root user.
    minio = services["minio"]["environment"]
    env = services["api"]["environment"]
    assert env["FOODVOL_S3_ACCESS_KEY_ID"] == minio["MINIO_ROOT_USER"]
    assert env["FOODVOL_S3_SECRET_ACCESS_KEY"] == minio["MINIO_ROOT_PASSWORD"]
