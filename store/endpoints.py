"""Is anything listening where `--address` / `--tracking-uri` point? A TCP connect, before a run starts.

`ray.init(address=...)` against a port where no cluster listens retries for many minutes (and a
first Ctrl-C cannot interrupt it), and MLflow's HTTP client retries a dead server for about four;
a connect with a few seconds' timeout answers the common mistake (a wrong host or port, a server
not started) at once. Only the TCP endpoint is checked: whether it is Ray or MLflow that answers
there is found out by the run itself, as before.
"""

from __future__ import annotations

import socket
from urllib.parse import urlsplit

TIMEOUT_S = 5.0


def ray_endpoint(address: str) -> tuple[str, int] | None:
    """(host, port) of a Ray address given as ``host:port`` or ``ray://host:port``; None for ``auto``,
    ``local`` and anything without an explicit port (Ray resolves those itself)."""
    text = address.strip()
    if text in ("auto", "local") or not text:
        return None
    parts = urlsplit(text if "://" in text else f"ray://{text}")
    try:
        port = parts.port
    except ValueError:
        return None
    return (parts.hostname, port) if parts.hostname and port else None


def http_endpoint(uri: str) -> tuple[str, int] | None:
    """(host, port) of an ``http(s)://`` tracking URI (default ports 80 / 443); None for other schemes."""
    parts = urlsplit(uri)
    if parts.scheme not in ("http", "https") or not parts.hostname:
        return None
    try:
        port = parts.port
    except ValueError:
        return None
    return parts.hostname, port or (443 if parts.scheme == "https" else 80)


def tracking_server_down(tracking_uri: str) -> str | None:
    """Why no MLflow server answers at an http(s) tracking URI (see `unreachable`), or None (it answers, or
    the URI names no server: a sqlite or file store)."""
    return unreachable(http_endpoint(tracking_uri))


def unreachable(endpoint: tuple[str, int] | None, timeout: float = TIMEOUT_S) -> str | None:
    """Why nothing answers at ``endpoint`` (e.g. "connection refused"), or None when a TCP connect succeeds
    (or there is nothing to check)."""
    if endpoint is None:
        return None
    try:
        with socket.create_connection(endpoint, timeout=timeout):
            return None
    except TimeoutError:
        return f"no answer within {timeout:g} s"
    except OSError as exc:
        return (exc.strerror or str(exc)).lower()
