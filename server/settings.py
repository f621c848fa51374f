"""Settings: the only reader of the environment (FOODVOL_* variables).

    FOODVOL_DATA_DIR       where the embedded default keeps its SQLite file and blobs (./var)
    FOODVOL_DATABASE_URL   SQLAlchemy URL; unset = SQLite in the data dir
    FOODVOL_MODEL_PATH     the ONNX segmenter (models/foodseg.onnx)
    FOODVOL_STUDY_TIMEZONE the time zone of the days in /v1/intake and of the times in /ui/ (UTC)
    FOODVOL_UI_SECRET      the key that signs /ui/ session cookies; unset = a random key kept in
                           the data dir (ui-secret.key), made on first use
    FOODVOL_JOB_QUEUE      true: captures are processed by `foodvol worker` processes through the
                           PostgreSQL job queue (server/queue.py); needs a PostgreSQL URL
    FOODVOL_BLOB_BACKEND   local (the data dir) or s3 (FOODVOL_S3_BUCKET, FOODVOL_S3_ENDPOINT_URL, ...)

Limits and thresholds below can be set the same way, e.g. FOODVOL_MAX_BODY_BYTES.
docs/hardening.md says how the limits, leases and timeouts were chosen.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from core.metadata import ITEMS_CEILING
from server.pipeline.decode import Limits
from server.pipeline.segment import DEFAULT_MIN_AREA_PX
from server.pipeline.working import DEFAULT_WORKING_PIXELS


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="FOODVOL_", extra="ignore")

    data_dir: Path = Path("./var")
    database_url: str | None = None
    model_path: Path = Path("models/foodseg.onnx")

    # Limits on what one request may carry. A 12 MP JPEG is ~5 MB; 64 MiB leaves room for a
    # stereo pair and masks while keeping a hostile upload from filling memory.
    max_body_bytes: int = Field(default=64 * 1024 * 1024, gt=0)
    # Checked from the image header before any pixel is decoded (decompression bombs).
    max_image_pixels: int = Field(default=Limits.max_image_pixels, gt=0)
    max_depth_pixels: int = Field(default=Limits.max_depth_pixels, gt=0)
    max_items: int = Field(default=Limits.max_items, gt=0, le=ITEMS_CEILING)
    max_page_size: int = Field(default=1000, gt=0)
    # The rgb is measured downscaled to at most this many pixels (the upload is stored whole).
    working_pixels: int = Field(default=DEFAULT_WORKING_PIXELS, ge=64 * 64)
    # What one pipeline run of the worst accepted capture adds to the process's memory, as a
    # bound (tests/server/test_memory.py keeps it true; docs/hardening.md has the figure);
    # pipeline runs at once = the memory budget / this, unless max_runs says otherwise.
    run_memory_mb: int = Field(default=512, gt=0)
    memory_budget_fraction: float = Field(default=0.5, gt=0, le=1.0)
    max_runs: int | None = Field(default=None, gt=0)

    # Leases of processing runs, and how often expired ones are reclaimed.
    lease_s: float = Field(default=60.0, gt=0)
    reclaim_interval_s: float = Field(default=15.0, gt=0)

    # Failed authentication from one client address: this many within the window -> 429.
    auth_max_failures: int = Field(default=20, gt=0)
    auth_window_s: float = Field(default=60.0, gt=0)
    # A client must send its request headers within header_timeout_s, and its body within
    # body_timeout_s, with no pause longer than body_idle_timeout_s (a slow client cannot
    # hold a connection or a worker slot).
    header_timeout_s: float = Field(default=10.0, gt=0)
    body_timeout_s: float = Field(default=120.0, gt=0)
    body_idle_timeout_s: float = Field(default=20.0, gt=0)

    # Segmenter post-processing.
    # None: the model's own (its ONNX metadata `score_threshold`), else 0.5.
    score_threshold: float | None = Field(default=None, ge=0.0, le=1.0)
    mask_threshold: float = Field(default=0.5, ge=0.0, le=1.0)
    min_area_px: int = Field(default=DEFAULT_MIN_AREA_PX, ge=0)
    # GrabCut iterations that re-cut each food mask's edges on the rgb image (0 = off: masks as
    # the model gives them; the refinement relies on food and plate differing in colour).
    refine_iterations: int = Field(default=1, ge=0, le=10)

    # Embedded default: process each capture before answering (201). False = leave it queued
    # for a worker (202).
    process_inline: bool = True

    # The time zone whose calendar days /v1/intake counts meals in (an IANA name; a request's
    # tz parameter overrides it): a study's participants usually share one.
    study_timezone: str = "UTC"

    # The researchers' web page (/ui/): the key its session cookies are signed with (servers
    # behind one load balancer need the same), and how long a sign-in lasts.
    ui_secret: str | None = Field(default=None, min_length=32)
    ui_session_hours: float = Field(default=8.0, gt=0, le=24 * 30)

    # The PostgreSQL job queue (docs/SCALE.md). On: POST /v1/captures and reprocess answer 202
    # and defer a job in the capture's own transaction; workers run it (`foodvol worker`).
    job_queue: bool = False
    # Tries of one capture, counting runs a dead worker left, before it ends `failed`.
    job_max_attempts: int = Field(default=5, ge=1, le=100)
    # Back-off before try k+1: retry_base_s * 2**(k-1), at most retry_max_s.
    job_retry_base_s: float = Field(default=2.0, ge=0.0)
    job_retry_max_s: float = Field(default=300.0, ge=0.0)
    # Workers beat every heartbeat_s; one silent for stalled_s is dead and its jobs are retried.
    worker_heartbeat_s: float = Field(default=5.0, gt=0.0)
    worker_stalled_s: float = Field(default=30.0, gt=0.0)
    # How often each worker looks for the jobs of dead workers.
    worker_recovery_s: float = Field(default=10.0, gt=0.0)

    # Blob storage: the local content-addressed store in data_dir, or an S3-compatible bucket.
    blob_backend: Literal["local", "s3"] = "local"
    s3_bucket: str | None = None
    s3_prefix: str = "blobs/"
    # None: AWS itself; MinIO or another S3-compatible store: its URL.
    s3_endpoint_url: str | None = None
    s3_region: str = "us-east-1"
    # None: boto3's own credential chain (instance role, ~/.aws).
    s3_access_key_id: str | None = None
    s3_secret_access_key: str | None = None
    # An unreferenced blob younger than this may belong to an upload still in flight: the
    # orphan sweep (`foodvol blobs gc`) leaves it.
    blob_gc_grace_s: float = Field(default=3600.0, ge=0.0)
    # How often each server or worker process sweeps orphan blobs itself (`foodvol blobs gc`
    # sweeps at once).
    blob_gc_interval_s: float = Field(default=3600.0, gt=0.0)

    # Tests and bench.scale only: replace the pipeline with one that decodes nothing further and
    # measures nothing (no items, a warning), to count queue and storage costs alone. Never set
    # in a deployment: every result would be empty.
    test_stand_in_pipeline: bool = False

    @model_validator(mode="after")
    def _consistent(self) -> Settings:
        if self.job_queue and not (self.database_url or "").startswith("postgresql"):
            raise ValueError("FOODVOL_JOB_QUEUE=true needs FOODVOL_DATABASE_URL to be a PostgreSQL URL")
        if self.blob_backend == "s3" and not self.s3_bucket:
            raise ValueError("FOODVOL_BLOB_BACKEND=s3 needs FOODVOL_S3_BUCKET")
        return self

    @property
    def limits(self) -> Limits:
        return Limits(
            max_image_pixels=self.max_image_pixels,
            max_depth_pixels=self.max_depth_pixels,
            max_items=self.max_items,
            working_pixels=self.working_pixels,
        )

    def pipeline_runs(self) -> int:
        """How many pipeline runs this process allows at once."""
        from server.capacity import runs_that_fit

        if self.max_runs is not None:
            return self.max_runs
        return runs_that_fit(self.run_memory_mb * 1024 * 1024, self.memory_budget_fraction)

    @property
    def blob_dir(self) -> Path:
        return self.data_dir / "blobs"

    def resolved_database_url(self) -> str:
        """The configured URL, or the embedded SQLite file inside data_dir."""
        if self.database_url:
            return self.database_url
        return f"sqlite:///{(self.data_dir / 'foodvol.sqlite3').resolve()}"
