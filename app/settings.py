"""Service settings from ``HITCHFIT_*`` environment variables, with embedded defaults.

With nothing configured, ``hitchfit serve`` keeps everything under ``./hitchfit-data``: a SQLite
database (WAL) and the content-addressed store of uploaded bytes and fit reports. Point
``HITCHFIT_DATABASE_URL`` at ``postgresql+psycopg://...`` when one server process on one disk is
no longer enough.
"""

from __future__ import annotations

import json
import os
from functools import lru_cache
from pathlib import Path
from typing import Annotated, Literal

from pydantic import Field, SecretStr, ValidationInfo, field_validator, model_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

__all__ = ["Settings", "get_settings"]


def _default_workers() -> int:
    # One fit per core: PSO over sufficient statistics is CPU-bound numpy, and more processes
    # than cores only share the same cycles.
    return max(1, min(4, os.cpu_count() or 1))


class Settings(BaseSettings):
    """Everything the service can be configured with (environment variable ``HITCHFIT_<NAME>``)."""

    model_config = SettingsConfigDict(env_prefix="HITCHFIT_", extra="ignore", frozen=True)

    data_dir: Path = Field(
        Path("hitchfit-data"),
        description="Directory of the embedded database, uploaded bytes and fit reports.",
    )
    database_url: str | None = Field(
        None,
        description="SQLAlchemy URL; default SQLite `<data_dir>/hitchfit.db`. PostgreSQL: "
        "`postgresql+psycopg://user:password@host:5432/dbname`.",
    )
    api_key: SecretStr | None = Field(
        None,
        description="When set, every route but /health and the docs needs header `X-API-Key`.",
    )
    max_upload_mb: float = Field(
        100.0, gt=0, description="Largest upload request (all files of one run together), MB."
    )
    max_unzipped_mb: float = Field(
        512.0, gt=0, description="Largest total uncompressed size of an uploaded `.zip` of "
        "runs, MB (MiB); its compressed size counts against HITCHFIT_MAX_UPLOAD_MB.")
    workers: int = Field(
        default_factory=_default_workers, ge=1, le=64,
        description="Worker processes that run fits (fits beyond this wait queued).",
    )
    max_fit_work: float = Field(
        5e9, gt=0,
        description="Cap on particles x iterations x restarts x samples of one fit (the number of "
        "sample evaluations its swarms may do).",
    )
    max_runs_per_fit: int = Field(200, ge=1, description="Most runs one fit (or analysis) may name.")
    max_particles: int = Field(1000, ge=1, description="Largest swarm one fit may ask for.")
    max_iterations: int = Field(10000, ge=1, description="Most PSO iterations per restart.")
    max_restarts: int = Field(20, ge=1, description="Most PSO restarts per swarm.")
    fit_time_budget_s: float | None = Field(
        None, gt=0, description="Wall-time budget of a whole fit job: every load case, restart, compared model and cross-validation fold (unset: iterations only)."
    )
    progress_interval_s: float = Field(
        0.25, gt=0, description="Fit progress is written to (and the cancel flag read from) the "
        "database at most this often, in seconds."
    )
    lease_s: float = Field(
        30.0, gt=0, le=3600,
        description="How long a server's claim on a running fit lasts without a heartbeat, in "
        "seconds: a fit whose server died is taken up by another server (or this one, restarted "
        "on PostgreSQL) this long after its last heartbeat.",
    )
    heartbeat_s: float = Field(
        5.0, gt=0,
        description="How often a server renews the leases of its running fits and looks for "
        "expired ones, in seconds (less than `HITCHFIT_LEASE_S`).",
    )
    max_attempts: int = Field(
        3, ge=1, le=100,
        description="How many times a fit is started before, its server having been lost each "
        "time, it is failed instead of queued again.",
    )
    abandoned_after_s: float = Field(
        3600.0, gt=0,
        description="Temporary files and unreferenced blobs in the data directory older than "
        "this (seconds) are removed as abandoned, whoever wrote them.",
    )
    store_url: str | None = Field(
        None,
        description="Where uploaded bytes, fit reports and plots are kept: a directory (default "
        "the data directory; with a Dask cluster one every machine mounts) or an "
        "S3-compatible bucket, `s3://bucket/prefix` (the `[s3]` extra; credentials from the "
        "standard AWS environment variables). docs/cluster.md.")
    store_endpoint_url: str | None = Field(
        None,
        description="The server of an `s3://` store when it is not AWS (MinIO, Ceph, ...), e.g. "
        "`http://minio:9000`.")
    dask_scheduler: str | None = Field(
        None,
        description="Address of a Dask scheduler (`tcp://host:8786`, `tls://...`) to run fits on, "
        "one load case per task (docs/cluster.md); unset: the local worker processes.",
    )
    dask_max_fits: int | None = Field(
        None, ge=1, le=100_000,
        description="Fits one server keeps on the Dask cluster at once (each spread over its "
        "load cases); default the cluster's worker threads.")
    dask_tls_ca: Path | None = Field(
        None, description="CA certificate (PEM) of TLS to the Dask scheduler; with "
        "`HITCHFIT_DASK_TLS_CERT` and `HITCHFIT_DASK_TLS_KEY`.")
    dask_tls_cert: Path | None = Field(
        None, description="This server's client certificate (PEM) for TLS to the Dask scheduler.")
    dask_tls_key: Path | None = Field(
        None, description="The private key (PEM) of `HITCHFIT_DASK_TLS_CERT`.")
    warm_workers: bool = Field(
        True, description="Start the worker processes at start-up (else at the first fit)."
    )
    cors_origins: Annotated[list[str], NoDecode] = Field(
        default_factory=list,
        description="Origins allowed by CORS, comma-separated (empty: CORS off).",
    )
    # uvicorn reads headers as long as a client likes: these bound what slow or idle clients can
    # hold; an exposed server belongs behind a reverse proxy with a header timeout
    # (docs/serving.md).
    limit_concurrency: int = Field(
        200, ge=1, le=100_000,
        description="Most connections (and requests) `hitchfit serve` serves at once; beyond "
        "it uvicorn answers 503 at once instead of queueing.")
    backlog: int = Field(
        128, ge=1, le=65535,
        description="Connections the operating system queues before `hitchfit serve` accepts "
        "them.")
    timeout_keep_alive_s: int = Field(
        5, ge=1, le=3600,
        description="An idle keep-alive connection is closed after this many seconds.")
    max_header_kb: int = Field(
        16, ge=1, le=1024,
        description="Largest request head (request line and headers) `hitchfit serve` reads, "
        "KiB; a longer one is refused with 400.")
    log_level: Literal["critical", "error", "warning", "info", "debug", "trace"] = Field(
        "info", description="uvicorn log level for `hitchfit serve`.")

    @field_validator("heartbeat_s")
    @classmethod
    def _heartbeat_within_lease(cls, value: float, info: ValidationInfo) -> float:
        lease = info.data.get("lease_s")
        if lease is not None and value >= lease:
            raise ValueError(f"must be less than HITCHFIT_LEASE_S ({lease:g}), or leases "
                             "expire between heartbeats")
        return value

    @field_validator("store_url", "store_endpoint_url")
    @classmethod
    def _blank_is_unset(cls, value: str | None) -> str | None:
        return value.strip() or None if value is not None else None

    @field_validator("dask_scheduler")
    @classmethod
    def _scheduler_address(cls, value: str | None) -> str | None:
        if value is None or not value.strip():
            return None
        value = value.strip()
        scheme, sep, rest = value.partition("://")
        if not sep or scheme not in ("tcp", "tls", "inproc", "ucx", "ws", "wss") or not rest:
            raise ValueError("expected a Dask scheduler address such as tcp://10.0.0.5:8786 or "
                             "tls://scheduler:8786")
        return value

    @model_validator(mode="after")
    def _tls_files_together(self) -> Settings:
        given = [self.dask_tls_ca, self.dask_tls_cert, self.dask_tls_key]
        if any(given) and not all(given):
            missing = [n for n, v in zip(("dask_tls_ca", "dask_tls_cert", "dask_tls_key"), given,
                                         strict=True) if not v]
            raise ValueError("TLS to the Dask scheduler needs HITCHFIT_DASK_TLS_CA, _CERT and "
                             f"_KEY together; missing {', '.join('HITCHFIT_' + m.upper() for m in missing)}")
        return self

    @field_validator("cors_origins", mode="before")
    @classmethod
    def _split_origins(cls, value: object) -> object:
        if isinstance(value, str):
            text = value.strip()
            if text.startswith("["):
                return json.loads(text)
            return [part.strip() for part in text.split(",") if part.strip()]
        return value

    @property
    def resolved_database_url(self) -> str:
        """The database URL, defaulting to the SQLite file inside :attr:`data_dir`."""
        if self.database_url:
            return self.database_url
        return f"sqlite:///{(self.data_dir / 'hitchfit.db').resolve()}"

    @property
    def max_upload_bytes(self) -> int:
        return int(self.max_upload_mb * 1024 * 1024)

    @property
    def max_unzipped_bytes(self) -> int:
        return int(self.max_unzipped_mb * 1024 * 1024)

    @property
    def resolved_store_url(self) -> str:
        """The store: :attr:`store_url` (a path made absolute: workers elsewhere open it too),
        defaulting to the data directory."""
        if self.store_url and "://" in self.store_url and not self.store_url.startswith("file://"):
            return self.store_url
        return str(Path(self.store_url.removeprefix("file://")).resolve()) if self.store_url \
            else str(self.data_dir.resolve())

    @property
    def blob_dir(self) -> Path:
        return self.data_dir / "blobs"

    @property
    def fits_dir(self) -> Path:
        return self.data_dir / "fits"

    @property
    def analyses_dir(self) -> Path:
        return self.data_dir / "analyses"


@lru_cache(maxsize=1)
def get_settings() -> Settings:
    """The process's settings, read from the environment once (tests call ``cache_clear()`` or
    override the dependency)."""
    return Settings()
