"""Credentials never travel inside a URI: refuse them, show URIs without them, scrub free text.

- :func:`check_uri` raises :class:`CredentialError` (a ``ValueError``) for a URI with user info
  (``user:password@``) or a credential query key (``access_key``, ``secret_key``,
  ``session_token``, ``password``, ``token``, ...). The message names the environment variables
  to use instead and never repeats the URI.
- :func:`display_uri` is a URI for people: scheme, host, port and path; no user info, no query.
- :func:`redact` / :func:`redact_record` scrub text bound for the ledger, MLflow tags or the
  terminal: URI user info, credential query values and the values of the credential environment
  variables (:data:`SECRET_ENV`) become ``***``.
"""

from __future__ import annotations

import os
import re
from typing import Any
from urllib.parse import parse_qsl, urlsplit

MASK = "***"
#: Environment variables whose values are secrets (their values are scrubbed from text).
SECRET_ENV: tuple[str, ...] = (
    "AWS_SECRET_ACCESS_KEY", "AWS_SESSION_TOKEN", "MLFLOW_TRACKING_PASSWORD", "MLFLOW_TRACKING_TOKEN",
    "MLFLOW_AUTH_ADMIN_PASSWORD", "MLFLOW_FLASK_SERVER_SECRET_KEY", "RAY_AUTH_TOKEN", "PGPASSWORD",
    "GOOGLE_OAUTH_ACCESS_TOKEN",
)  # fmt: skip
_MIN_SECRET_LEN = 8    # shorter environment values are too common as plain words to scrub
_CREDENTIAL_WORDS = ("access_key", "secret", "password", "passwd", "token", "credential")
_SCHEME = r"[A-Za-z][A-Za-z0-9+.-]*://"
_USERINFO_RE = re.compile(rf"(?P<scheme>{_SCHEME})[^\s/?#@'\"]*@")
_QUERY_SECRET_RE = re.compile(
    r"(?P<key>\b[\w.-]*(?:" + "|".join(_CREDENTIAL_WORDS) + r")[\w.-]*)=(?P<value>[^&\s'\"#]+)", re.IGNORECASE
)
_HINTS = {
    "http": "MLFLOW_TRACKING_USERNAME and MLFLOW_TRACKING_PASSWORD (or MLFLOW_TRACKING_TOKEN)",
    "sql": "the database client's own settings (e.g. PGPASSWORD or ~/.pgpass)",
    "store": "AWS_ACCESS_KEY_ID, AWS_SECRET_ACCESS_KEY and AWS_SESSION_TOKEN (or an instance role / "
             "~/.aws profile; GOOGLE_APPLICATION_CREDENTIALS for GCS)",
}


class CredentialError(ValueError):
    """A URI that carries credentials (the message never repeats the URI)."""


def is_uri(text: str) -> bool:
    return re.match(_SCHEME, text) is not None


def _is_credential_key(name: str) -> bool:
    name = name.lower()
    return any(word in name for word in _CREDENTIAL_WORDS)


def _hint(scheme: str) -> str:
    if scheme in ("http", "https", "databricks"):
        return _HINTS["http"]
    if scheme.startswith(("postgres", "mysql", "mssql", "sqlite")):
        return _HINTS["sql"]
    return _HINTS["store"]


def check_uri(uri: str, what: str) -> str:
    """``uri`` unchanged, or :class:`CredentialError` when it carries credentials.

    ``what`` names the option in the message (``"--root"``, ``"--tracking-uri"``). Plain paths
    (no ``scheme://``) pass.
    """
    if not is_uri(uri):
        return uri
    parts = urlsplit(uri)
    found = []
    if "@" in parts.netloc:
        found.append("user info (user:password@)")
    keys = sorted({k for k, _ in parse_qsl(parts.query, keep_blank_values=True) if _is_credential_key(k)})
    if keys:
        found.append("query keys " + ", ".join(keys))
    if found:
        raise CredentialError(
            f"{what}: credentials inside the URI are refused ({'; '.join(found)}): they would be printed, "
            f"logged and stored. Remove them and pass them through the environment instead: "
            f"{_hint(parts.scheme.lower())}"
        )
    return uri


def display_uri(uri: str) -> str:
    """``uri`` without user info, query or fragment (a plain path is returned as it is)."""
    if not is_uri(uri):
        return uri
    parts = urlsplit(uri)
    host = parts.netloc.rpartition("@")[2]
    return f"{parts.scheme}://{host}{parts.path}"   # (urlunsplit would drop sqlite:////'s empty host)


def redact(text: str) -> str:
    """``text`` with URI user info, credential query values and secret environment values masked."""
    text = _USERINFO_RE.sub(lambda m: f"{m['scheme']}{MASK}@", str(text))
    text = _QUERY_SECRET_RE.sub(lambda m: f"{m['key']}={MASK}", text)
    for name in SECRET_ENV:
        value = os.environ.get(name, "")
        if len(value) >= _MIN_SECRET_LEN:
            text = text.replace(value, MASK)
    return text


def redact_record(value: Any) -> Any:
    """:func:`redact` applied to every string inside nested dicts / lists / tuples."""
    if isinstance(value, str):
        return redact(value)
    if isinstance(value, dict):
        return {k: redact_record(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return type(value)(redact_record(v) for v in value)
    return value
