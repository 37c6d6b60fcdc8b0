"""What the store's modules share: the store's errors (every message names the store and the
array), URL normalisation, JSON-safe attributes, timestamps and writer tokens.
"""
from __future__ import annotations

import datetime as _dt
import functools
import json
import math
import os
import socket
import uuid
from typing import Any, Callable

import numpy as np


class StoreError(ValueError):
    """The store cannot be opened or does not hold what was asked for; the message names both
    (credentials in a store URL masked: ``redact.redact_text``)."""

    def __init__(self, *args):
        from depthsync_storage.redact import redact_text

        super().__init__(*(redact_text(a) for a in args))



class VideoInUse(StoreError):
    """Another process holds the video's lock (the message: "video X is in use by process N since T")."""


class LeaseLost(StoreError):
    """This process's lease on the video is gone or may be (not renewed for half a lease, or another
    holder's now): it stops writing, and sets no completion record."""



def oserror_text(exc: OSError) -> str:
    parts = [f"[Errno {exc.errno}] {exc.strerror}" if exc.errno is not None and exc.strerror else str(exc)]
    if exc.filename is not None:
        parts.append(repr(os.fspath(exc.filename)) if not isinstance(exc.filename, int) else str(exc.filename))
    return ": ".join(parts)



def store_errors(what: str) -> Callable:
    """Turn an ``OSError`` inside a ``VideoGroup`` method into a ``StoreError`` naming the store,
    the video and the array (``what`` is formatted with the method's ``path`` argument)."""

    def wrap(fn: Callable) -> Callable:
        @functools.wraps(fn)
        def inner(self: Any, path: str, *args: Any, **kwargs: Any) -> Any:
            try:
                return fn(self, path, *args, **kwargs)
            except OSError as exc:
                raise self.error(f"cannot {what} {path!r}: {oserror_text(exc)}") from exc

        return inner

    return wrap



def normalise_url(url: str | os.PathLike[str]) -> str:
    """A local path made absolute (so Dask workers find it), or an fsspec URL unchanged."""
    text = os.fspath(url)
    if "://" in text and not text.startswith("file://"):
        return text
    if text.startswith("file://"):
        text = text[len("file://") :]
    return os.path.abspath(os.path.expanduser(text))



def is_local(url: str) -> bool:
    return "://" not in url



def json_safe(obj: Any) -> Any:
    """Attributes as plain JSON: numpy scalars to numbers, tuples to lists, NaN/inf to None."""
    if isinstance(obj, dict):
        return {str(k): json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return json_safe(obj.tolist())
    if isinstance(obj, (np.generic,)):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, (str, int, float, bool)) or obj is None:
        return obj
    if hasattr(obj, "item") and callable(obj.item):  # torch scalars
        return json_safe(obj.item())
    return str(obj)



def utc_now() -> str:
    # milliseconds: "the latest finished result" (export, prune) must tell apart two results of one run
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="milliseconds")



def writer_token() -> str:
    """Who writes a node: host, pid and a fresh id (a record vouches only for its own writer's arrays)."""
    return f"{socket.gethostname()}:{os.getpid()}:{uuid.uuid4().hex[:12]}"



def dumps(obj: Any) -> str:
    """Canonical JSON text of an attribute value (for ``config_json``)."""
    return json.dumps(json_safe(obj), sort_keys=True)
