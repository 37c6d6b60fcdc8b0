"""Credentials out of everything a run echoes: logs, error lines, summaries, store attributes,
export metadata and lock records. A store URL may carry them in its user info
(``s3://KEY:SECRET@bucket/store.zarr``, ``https://user:pass@host/...``) or in its query
(``?token=...``), and plugin options under keys named like ``token``, ``secret``, ``password`` or
``key``. The values a run uses are never changed: only the text and records it shows.

Here in storage, the package flows, the tasks and plugins all import.
"""
from __future__ import annotations

import re
from typing import Any

#: what a redacted credential reads as
MASK = "***"

#: option and query-parameter names that hold a credential, any case: containing token, secret,
#: passw(ord), pwd, credential or signature, or with ``key`` / ``auth`` as a word of the name
#: (``key``, ``api_key``, ``aws-access-key``, ``auth``; not ``keyframes``)
SECRET_NAME = re.compile(r"token|secret|passw|pwd|credential|signature|apikey|accesskey"
                         r"|(?:^|[_\-.])(?:key|auth)(?:$|[_\-.])", re.I)

# scheme://userinfo@ : the user info is everything up to the first "@" before the host's path
_USERINFO = re.compile(r"(?P<scheme>\b[A-Za-z][A-Za-z0-9+.\-]*://)(?P<info>[^/\s@'\"]+)@")
# the same user info where a message quotes a URL without its scheme (a client's "bucket" name)
_BARE_USERINFO = re.compile(r"(?<![\w/:@])(?P<info>[^\s/'\"@:]+:[^\s/'\"@]+)@(?=[\w\[])")
# ?name=value or &name=value with a credential's name
_QUERY = re.compile(r"(?P<lead>[?&;](?P<name>[^=&#\s'\"]+)=)(?P<value>[^&#\s'\"]*)")


def redact_text(text: str) -> str:
    """``text`` with the user info of every URL in it (``user:pass@`` also where the scheme was
    dropped) and every query value under a credential's name replaced by :data:`MASK`."""
    if not isinstance(text, str):
        return text
    out = _USERINFO.sub(lambda m: f"{m['scheme']}{MASK}@", text)
    out = _BARE_USERINFO.sub(f"{MASK}@", out)
    return _QUERY.sub(lambda m: f"{m['lead']}{MASK}" if SECRET_NAME.search(m["name"]) and m["value"] else m[0],
                      out)


def redact_url(url: Any) -> Any:
    """A store URL as it may be shown: its user info and credential query values masked (a path
    or anything not a string unchanged)."""
    return redact_text(url) if isinstance(url, str) else url


def redact_options(options: Any) -> Any:
    """Plugin options (or any JSON-like value) as they may be shown: the value of every key named
    like a credential masked, at any depth, and URLs in strings redacted (:func:`redact_text`)."""
    if isinstance(options, dict):
        return {k: (MASK if isinstance(k, str) and SECRET_NAME.search(k) and v not in (None, "")
                    else redact_options(v)) for k, v in options.items()}
    if isinstance(options, (list, tuple)):
        return type(options)(redact_options(v) for v in options)
    return redact_text(options) if isinstance(options, str) else options
