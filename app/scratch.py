"""Temporary files in the shared data directory: names that say who wrote them, and the rule
for when one is abandoned.

Several servers may share one data directory (docs/replicas.md), so a server's clean-up must
never remove what a neighbour is still writing. Every temporary name carries a :func:`tag`,
``<pid>.<start time>@<host>``; :func:`abandoned` holds a file abandoned only when it is older
than a stated age, or when its tag names this host and no process with that pid and start time
exists here any more (the start time tells a reused pid from its writer).
"""

from __future__ import annotations

import os
import re
import socket
import time
from functools import lru_cache
from pathlib import Path

__all__ = ["abandoned", "tag"]

_TAG = re.compile(r"(\d+)\.(\d+)@([A-Za-z0-9._]+)")


def _host() -> str:
    # '-' is a separator in temporary names; hostnames often contain it.
    return re.sub(r"[^A-Za-z0-9.]", "_", socket.gethostname()) or "localhost"


def _start_time(pid: int) -> int | None:
    """The process's start time in clock ticks since boot; ``None`` if no such process (0
    where /proc is missing and only the pid can be checked)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except FileNotFoundError:
        return None
    except OSError:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return None
        except PermissionError:
            return 0
        return 0
    fields = stat.rsplit(")", 1)[-1].split()
    if fields[0] in ("Z", "X"):
        return None
    return int(fields[19])


@lru_cache(maxsize=1)
def _own_tag(pid: int) -> str:
    return f"{pid}.{_start_time(pid) or 0}@{_host()}"


def tag() -> str:
    """This process's tag: ``<pid>.<start time>@<host>``."""
    return _own_tag(os.getpid())


def _writer_gone(name: str) -> bool:
    match = _TAG.search(name)
    if match is None or match.group(3) != _host():
        return False  # another host's, or an old name: only its age can tell
    pid, started = int(match.group(1)), int(match.group(2))
    now = _start_time(pid)
    return now is None or (now != 0 and started != 0 and now != started)


def abandoned(path: Path, max_age_s: float, *, now: float | None = None) -> bool:
    """Whether the temporary file or directory ``path`` is provably abandoned (see the module
    docstring); a path already gone is not."""
    try:
        age = (time.time() if now is None else now) - path.lstat().st_mtime
    except FileNotFoundError:
        return False
    return age > max_age_s or _writer_gone(path.name)
