"""Cache keys: a canonical JSON form of plain values and its hash.

``jsonable`` turns dataclasses, tuples, tensors, arrays and numpy scalars into plain Python (for
configurations, cache keys and ``WindowResult.info``); ``stable_hash`` hashes that form, so equal
settings give equal keys on every machine and in every run.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
from typing import Any

__all__ = ["jsonable", "stable_hash"]


def stable_hash(obj: Any, n: int = 16) -> str:
    """sha256 of a canonical JSON encoding, truncated to ``n`` hex characters."""
    text = json.dumps(jsonable(obj), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:n]


def jsonable(obj: Any) -> Any:
    """Plain Python for JSON: dataclasses, tuples, tensors, arrays and numpy scalars become dicts,
    lists and numbers."""
    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return jsonable(dataclasses.asdict(obj))
    if hasattr(obj, "tolist") and callable(obj.tolist):  # tensors, numpy arrays and scalars
        return obj.tolist()
    return obj
