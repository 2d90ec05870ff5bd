"""The key rule and the loopback rule, shared by the service (:mod:`ugm.service`) and the operator page
(:mod:`ugm.ui`): one definition, so the two cannot drift apart.

Key rule (:func:`key_problem`, :func:`validate_keys`):

- a key is at least :data:`MIN_KEY_LEN` (16) characters, with no surrounding spaces;
- it is not on the shipped denylist (``ugm/key_denylist.txt``: every key that appears or appeared as an example
  in this repository's README, docs, examples and tests, plus common passwords; compared case-insensitively),
  because a published key is no secret;
- error messages never quote a key (they name its position in the list) and say how to make a strong one
  (``ugm serve --generate-key``, :func:`generate_key`);
- keys are compared in constant time against every configured key (:func:`match_key`);
- keys are never logged: :func:`redact` blanks ``key=``, ``api_key=`` and ``token=`` values in log lines (a
  client may put its key in a WebSocket query string, which uvicorn logs with the path).

Loopback rule (:func:`is_loopback`): 127.0.0.0/8, ``::1`` and ``localhost``; a host name counts when every
address it resolves to is loopback (``resolve=False`` for names taken from a request, which must never be
looked up: a DNS-rebinding name resolves to 127.0.0.1 on purpose).
"""

from __future__ import annotations

import hmac
import ipaddress
import re
import secrets
import socket
from collections.abc import Sequence
from functools import lru_cache
from importlib import resources

from geometry.errors import UgmError

__all__ = [
    "MIN_KEY_LEN",
    "HOW_TO_MAKE_A_KEY",
    "SecurityError",
    "denylist",
    "key_problem",
    "validate_keys",
    "match_key",
    "generate_key",
    "is_loopback",
    "redact",
]

#: Shortest key accepted. 16 characters of a generated key (base64url) are 96 bits; a shorter key is guessable.
MIN_KEY_LEN = 16
HOW_TO_MAKE_A_KEY = "make a strong one with `ugm serve --generate-key`"


class SecurityError(UgmError):
    """A key or a bind address breaks the rule (the message says which entry and why, never the key)."""


@lru_cache(maxsize=1)
def denylist() -> frozenset[str]:
    """The shipped denylist (lower case), read once from ``ugm/key_denylist.txt`` (``#`` starts a comment)."""
    text = resources.files("ugm").joinpath("key_denylist.txt").read_text(encoding="utf-8")
    out = set()
    for line in text.splitlines():
        s = line.strip()
        if s and not s.startswith("#"):
            out.add(s.lower())
    return frozenset(out)


def key_problem(key: object) -> str | None:
    """Why ``key`` is not acceptable (without quoting it), or None when it is."""
    if not isinstance(key, str) or not key:
        return "is empty or not a string"
    if key != key.strip():
        return "has surrounding spaces"
    if key.lower() in denylist():
        return "is a published example or a common password (on ugm/key_denylist.txt)"
    if len(key) < MIN_KEY_LEN:
        return f"is shorter than {MIN_KEY_LEN} characters ({len(key)})"
    return None


def validate_keys(keys: Sequence[str], *, source: str = "service.api_keys", required: bool = True) -> tuple[str, ...]:
    """The configured keys, checked by the key rule; ``required``: at least one. Raises :class:`SecurityError`
    naming the entry (``service.api_keys entry 2``) and how to make a strong key."""
    keys = tuple(keys)
    if required and not keys:
        raise SecurityError(
            f"no API key configured: set service.api_keys in the config file or the UGM_API_KEY environment "
            f"variable ({HOW_TO_MAKE_A_KEY})"
        )
    for i, k in enumerate(keys, 1):
        why = key_problem(k)
        if why is not None:
            raise SecurityError(f"{source} entry {i} {why}; {HOW_TO_MAKE_A_KEY}")
    return keys


def match_key(given: str | bytes | None, keys: Sequence[str | bytes]) -> int | None:
    """Index of the configured key equal to ``given``, or None. Every key is compared (no early exit), each in
    constant time, so timing says neither whether nor which key matched."""
    if given is None:
        return None
    g = given.encode() if isinstance(given, str) else bytes(given)
    hit = None
    for i, k in enumerate(keys):
        if hmac.compare_digest(g, k.encode() if isinstance(k, str) else k):
            hit = i
    return hit


def generate_key() -> str:
    """A strong key: 32 random bytes, base64url (43 characters)."""
    return secrets.token_urlsafe(32)


def is_loopback(host: str, *, resolve: bool = True) -> bool:
    """True for 127.0.0.0/8, ``::1`` (also bracketed) and ``localhost``; with ``resolve``, also for a name whose
    every address is loopback."""
    h = host.strip()
    if h.startswith("[") and h.endswith("]"):
        h = h[1:-1]
    if h.lower() in ("localhost", "localhost."):
        return True
    try:
        return ipaddress.ip_address(h).is_loopback
    except ValueError:
        pass
    if not resolve or not h:
        return False
    try:
        infos = socket.getaddrinfo(h, None)
    except (OSError, UnicodeError):
        return False
    return bool(infos) and all(ipaddress.ip_address(a[4][0]).is_loopback for a in infos)


_SECRET_QUERY = re.compile(r"""(?i)(?<![A-Za-z0-9])((?:api[_-]?)?key|token|access_token)=([^&\s"'#\\]+)""")


def redact(text: str) -> str:
    """``text`` with the values of ``key=``, ``api_key=``, ``api-key=`` and ``token=`` parameters replaced by
    ``***`` (for log lines that quote a URL)."""
    if "=" not in text:
        return text
    return _SECRET_QUERY.sub(r"\1=***", text)
