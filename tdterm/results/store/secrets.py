"""Database URLs as they may be printed: never with their password.

A password can sit in a URL's user info (``postgresql://user:SECRET@host/db``) or in its
query (``?password=SECRET``); a URL that SQLAlchemy cannot parse (a bad port) still carries
it. Every message tdterm prints about a database goes through :func:`redact`, which removes
the secrets of every URL it was given (in plain and percent-encoded form). The way to keep a
password off the command line and out of shell history is libpq's own: ``PGPASSWORD`` or a
``~/.pgpass`` file, with a URL that names no password.
"""

from __future__ import annotations

import re
from urllib.parse import parse_qsl, quote, unquote

__all__ = ["MASK", "redact", "secrets_of", "strip_password"]

MASK = "***"
_SECRET_KEYS = {"password", "passwd", "pwd", "sslpassword", "sslkey_password"}
_URL = re.compile(r"^(?P<scheme>[A-Za-z][\w+.\-]*)://(?P<netloc>[^/?#]*)(?P<rest>.*)$", re.S)
_known: set[str] = set()  # the secrets of every URL seen in this process


def secrets_of(url: str) -> set[str]:
    """The password(s) a database URL carries, parseable or not."""
    found: set[str] = set()
    m = _URL.match(url or "")
    if not m:
        return found
    userinfo, at, _host = m.group("netloc").rpartition("@")
    if at and ":" in userinfo:
        found.add(userinfo.partition(":")[2])
    query = m.group("rest").partition("?")[2]
    for key, value in parse_qsl(query, keep_blank_values=True):
        if key.lower() in _SECRET_KEYS:
            found.add(value)
    expanded = set()
    for secret in found:
        expanded |= {secret, unquote(secret), quote(secret, safe=""), quote(unquote(secret), safe="")}
    return {s for s in expanded if s}


def redact(text: str, *urls: str) -> str:
    """``text`` with the secrets of ``urls`` -- and of every URL redacted before in this
    process -- replaced by ``***``."""
    for url in urls:
        _known.update(secrets_of(url))
    # Longest first, so that a secret containing another is masked whole.
    for secret in sorted(_known, key=len, reverse=True):
        text = text.replace(secret, MASK)
    return text


def strip_password(url: str) -> str:
    """The URL without its password (user info and query), for a hint that must still run:
    the password then comes from ``PGPASSWORD`` or ``~/.pgpass``."""
    m = _URL.match(url or "")
    if not m:
        return url
    userinfo, at, host = m.group("netloc").rpartition("@")
    netloc = f"{userinfo.partition(':')[0]}@{host}" if at else host
    rest = m.group("rest")
    path, q, query = rest.partition("?")
    if q:
        kept = [(k, v) for k, v in parse_qsl(query, keep_blank_values=True) if k.lower() not in _SECRET_KEYS]
        rest = path + ("?" + "&".join(f"{k}={v}" for k, v in kept) if kept else "")
    return f"{m.group('scheme')}://{netloc}{rest}"
