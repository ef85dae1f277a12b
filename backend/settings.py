"""Process settings: the environment variables of CONTRACT section 4, built once at the edge."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field, field_validator, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict


class Settings(BaseSettings):
    """Everything a dlolab process is configured with; build it once and pass it down."""

    model_config = SettingsConfigDict(env_prefix="DLOLAB_", env_file=None, extra="ignore")

    data_dir: Path = Path("./var")
    database_url: str | None = Field(default=None, validation_alias="DATABASE_URL")
    broker_url: str | None = None
    admin_token: str | None = None
    host: str = "127.0.0.1"
    api_port: int = 8000
    viewer_port: int = 8080
    # the 3D view binds loopback unless told otherwise (DLOLAB_HOST does not move it: put a
    # proxy in front, or set this, docs/VIEWER.md); every visitor signs in either way
    viewer_host: str = "127.0.0.1"
    # the view's address as a browser reaches it (a ticket's url; behind a proxy its public
    # https:// address); default http://127.0.0.1:{viewer_port}
    viewer_url: str | None = None
    # the web app's address as the view links to it (a clicked image's "open in the web app");
    # default http://127.0.0.1:{api_port}
    viewer_app_url: str | None = None
    max_upload_bytes: int = 50 * 1024 * 1024
    # a request body that is not multipart (JSON): much smaller than an upload (docs/LIMITS.md)
    max_json_bytes: int = Field(default=5 * 1024 * 1024, gt=0)
    max_image_pixels: int = 40_000_000
    queue_name: str = "dlolab"
    # SQLite: how long a write waits for another writer's lock before it fails (503)
    db_busy_timeout_s: float = Field(default=30.0, gt=0, le=600)
    job_heartbeat_s: float = Field(default=2.0, gt=0)
    # well above db_busy_timeout_s + a heartbeat (checked below): a beat that waited out a
    # busy database is still in time, so a live worker is not reaped
    job_stale_s: float = Field(default=90.0, gt=0)
    job_max_attempts: int = Field(default=3, ge=1)
    reaper_interval_s: float = Field(default=5.0, gt=0)
    # accept the test-only job kinds (`sleep`) on POST /projects/{pid}/jobs
    test_job_kinds: bool = False
    # requests a user may make per minute to the CPU-heavy routes, together (a token bucket of
    # this size per user, refilled continuously; over it: 429 with Retry-After; 0: no limit)
    rate_cpu_per_min: int = Field(default=60, ge=0, le=1_000_000)
    # failed sign-ins (POST /auth/login) a minute per user name and per client address (token
    # buckets; a successful sign-in does not count; over it: 429 with Retry-After; 0: no limit)
    rate_login_name_per_min: int = Field(default=10, ge=0, le=1_000_000)
    rate_login_address_per_min: int = Field(default=30, ge=0, le=1_000_000)
    torch_threads: int = 1
    # threads one label job works on images with (0: one per CPU core, at most 4)
    job_threads: int = Field(default=0, ge=0, le=64)
    # what those run in: worker processes (each its own GIL; started once per process and kept)
    # or threads of the job's process
    job_pool: Literal["processes", "threads"] = "processes"
    # a label job over at least twice this many images (per stage) splits them into chunk jobs
    # of this many that any worker on the queue takes (0: never split; docs/JOBS.md)
    label_chunk_images: int = Field(default=20, ge=0, le=100_000)
    # the corrector encoder's precision (workers.hardware.corrector_precision)
    corrector_dtype: Literal["auto", "float32", "bfloat16", "int8"] = "auto"
    # the planning network's precision for calls without a gradient (NeuralModel)
    dynamics_dtype: Literal["auto", "float32", "bfloat16", "int8"] = "auto"

    @field_validator("data_dir")
    @classmethod
    def _absolute(cls, value: Path) -> Path:
        return value.expanduser().resolve()

    @model_validator(mode="after")
    def _stale_outlasts_a_busy_beat(self) -> Settings:
        """A heartbeat may wait up to the busy timeout for SQLite's write lock and is sent
        every job_heartbeat_s: job_stale_s must exceed both together (with a heartbeat more
        to spare), or a live worker that waited for the lock would be reaped."""
        least = self.db_busy_timeout_s + 2 * self.job_heartbeat_s
        if self.job_stale_s <= least:
            raise ValueError(
                f"job_stale_s ({self.job_stale_s:g} s) must be more than db_busy_timeout_s "
                f"+ 2 * job_heartbeat_s ({least:g} s)"
            )
        return self

    @property
    def resolved_database_url(self) -> str:
        """The SQLAlchemy URL: DATABASE_URL, or a SQLite file in the data dir."""
        if self.database_url:
            url = self.database_url
            if url.startswith("postgres://"):
                url = "postgresql://" + url[len("postgres://") :]
            return url
        return f"sqlite:///{self.data_dir / 'dlolab.db'}"

    @property
    def public_viewer_url(self) -> str:
        """The 3D view's base URL as a browser reaches it, without a trailing slash."""
        return (self.viewer_url or f"http://127.0.0.1:{self.viewer_port}").rstrip("/")

    @property
    def public_app_url(self) -> str:
        """The web app's base URL as the 3D view links to it, without a trailing slash."""
        return (self.viewer_app_url or f"http://127.0.0.1:{self.api_port}").rstrip("/")

    @property
    def images_dir(self) -> Path:
        """Where uploaded image bytes live (content-addressed)."""
        return self.data_dir / "images"

    @property
    def queue_path(self) -> Path:
        """The embedded huey SQLite queue file."""
        return self.data_dir / "queue.db"

    def ensure_dirs(self) -> None:
        """Create the data directories."""
        self.data_dir.mkdir(parents=True, exist_ok=True)
        self.images_dir.mkdir(parents=True, exist_ok=True)
