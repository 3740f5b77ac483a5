"""Signed, short-lived links to a fit's plots, for the HTML report.

A browser showing ``report.html`` fetches its ``<img>`` sources itself and cannot add the
``X-API-Key`` header, so on a server with an API key every image would be a 401. When such a
server serves the HTML report it appends ``?exp=<unix time>&sig=<hex>`` to each plot link;
:func:`app.dependencies.require_api_key` accepts a GET of exactly that plot path with a valid,
unexpired signature instead of the header. The signature is an HMAC-SHA256 keyed by the API key
over the path and the expiry, so it names one plot of one fit, cannot be stretched in time, and
every link dies when the key changes. Plots are linked rather than embedded so the page stays
small and a plot is fetched only when the page is shown.
"""

from __future__ import annotations

import hashlib
import hmac
import re
import time
from urllib.parse import quote

__all__ = ["LINK_TTL_S", "sign_report_links", "valid_plot_signature"]

LINK_TTL_S = 3600
"""How long a report's image links stay valid: long enough to read a report, short enough that a
link copied out of it stops working soon."""

_PLOT_PATH = re.compile(r"^/fits/[^/]+/plots/[^/]+$")
_IMG_SRC = re.compile(r'(<img\b[^>]*\bsrc=")plots/([A-Za-z0-9_.-]+)(")')


def _signature(key: str, path: str, expires: int) -> str:
    return hmac.new(key.encode(), f"{path}\n{expires}".encode(), hashlib.sha256).hexdigest()


def sign_report_links(html: str, fit_id: str, key: str, *, now: float | None = None) -> str:
    """``html`` with every ``<img src="plots/NAME">`` given a signature for ``/fits/{fit_id}/plots/NAME``."""
    expires = int(time.time() if now is None else now) + LINK_TTL_S

    def signed(m: re.Match[str]) -> str:
        path = f"/fits/{fit_id}/plots/{m.group(2)}"
        sig = _signature(key, path, expires)
        return f"{m.group(1)}plots/{quote(m.group(2))}?exp={expires}&amp;sig={sig}{m.group(3)}"

    return _IMG_SRC.sub(signed, html)


def valid_plot_signature(key: str, path: str, exp: str | None, sig: str | None,
                         *, now: float | None = None) -> bool:
    """Whether ``exp``/``sig`` sign the plot ``path`` with ``key`` and have not expired."""
    if not exp or not sig or not _PLOT_PATH.match(path) or not exp.isdigit():
        return False
    if int(exp) < (time.time() if now is None else now):
        return False
    return hmac.compare_digest(sig.encode(), _signature(key, path, int(exp)).encode())
