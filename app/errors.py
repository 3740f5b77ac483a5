"""What goes wrong below the web layer, as the stores and the worker say it.

The stores (:mod:`app.run_store`, :mod:`app.fit_store`) and the request translation
(:mod:`app.fit_request`) raise these; they know nothing of HTTP. :mod:`app.problems` alone maps
each to a problem (status, type, title), so the same error reads the same wherever it arises.
Every error carries the message for the caller (what to change) and ``details``: the members
that name what is at fault (``run_id``, ``file``, ``cap``, ...).
"""

from __future__ import annotations

from typing import Any

__all__ = [
    "AppError",
    "Conflict",
    "IdempotencyKeyReused",
    "NotFound",
    "OverCap",
    "RunBytesLost",
    "StartupRefused",
    "StorageFull",
    "StoredBytesDamaged",
    "StoreUnavailable",
    "UnknownChannel",
    "UnknownRuns",
    "UploadRejected",
]


class AppError(Exception):
    """Base of the service's own errors: ``str(exc)`` says what to change."""

    def __init__(self, message: str, **details: Any):
        super().__init__(message)
        self.message = message
        self.details = details


class NotFound(AppError):
    """No such run, fit or file."""


class Conflict(AppError):
    """The request collides with the resource's current state (a fit running, a run deleted)."""


class RunBytesLost(AppError):
    """A stored run's bytes are missing from or damaged in the data directory."""


class StoredBytesDamaged(AppError):
    """A fit's file in the store no longer hashes to the sha256 recorded when it was written:
    refused, never served."""


class StartupRefused(AppError):
    """The server cannot start as configured (another server holds its SQLite database)."""


class StoreUnavailable(AppError):
    """The database refused a write the request needs (unreachable, full, read-only): nothing
    was recorded, and retrying later may work."""


class StorageFull(AppError):
    """A write refused by the disk (full, over quota, read-only): nothing was stored, and the
    storage, not the request, must change (``directory``, ``free_bytes``)."""


class UploadRejected(AppError):
    """An upload that is not one run (no file, too many, two of one name)."""


class UnknownChannel(AppError):
    """A channel asked for that the run does not have."""


class UnknownRuns(AppError):
    """Run ids that name no stored run."""


class OverCap(AppError):
    """A request over one of the server's caps (``cap``, ``limit``, ``requested``)."""


class IdempotencyKeyReused(AppError):
    """An ``Idempotency-Key`` sent again with another request."""
