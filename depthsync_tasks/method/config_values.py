"""What value a configuration key accepts.

:func:`coerce` converts a given value (often text from ``--set``, or JSON for lists and mappings)
to the type of the field's current value; :func:`check_value` holds it against the key's declared
:class:`Range` or choices. The ranges and choices themselves are declared beside each field, in
``method.config``; this module knows nothing of the schema.
"""
from __future__ import annotations

import json
import math
from typing import Any, NamedTuple

__all__ = ["STEP_INDEX", "ConfigValueError", "Range", "check_value", "coerce"]


class ConfigValueError(TypeError, ValueError):
    """A configuration value of the right type outside its declared range; the message names the
    key, the range and the value (the same one line as a value of the wrong type)."""


class Range(NamedTuple):
    """A closed or half-open interval of numbers (for lists, tuples and mappings: of each element
    or value); ``high = inf`` with ``high_open`` means unbounded above, ``inf`` itself refused."""

    low: float
    high: float
    low_open: bool = False
    high_open: bool = False

    def text(self) -> str:
        lo_s = f"{self.low:g}" if isinstance(self.low, float) else str(self.low)
        hi_s = f"{self.high:g}" if isinstance(self.high, float) else str(self.high)
        if self.high == float("inf"):
            return f"{'>' if self.low_open else '>='} {lo_s}"
        return f"in {'(' if self.low_open else '['}{lo_s}, {hi_s}{')' if self.high_open else ']'}"

    def holds(self, v: Any) -> bool:
        if not isinstance(v, (int, float)) or (isinstance(v, float) and math.isnan(v)):
            return False
        if isinstance(v, float) and v == float("inf") == self.high:
            return False
        above = v > self.low if self.low_open else v >= self.low
        below = v < self.high if self.high_open else v <= self.high
        return above and below


#: guidance step indices (negative: from the end), as list elements and as the keys of ``lr``
STEP_INDEX = Range(-1000, 999)


def coerce(key: str, current: Any, value: Any) -> Any:
    """``value`` converted to the type of ``current`` (the field's value now), else ``TypeError``
    naming the key, the type and the value. Booleans read 1/0, true/false, yes/no, on/off."""
    try:
        if isinstance(current, bool):
            if isinstance(value, str):
                low = value.strip().lower()
                if low in ("1", "true", "yes", "on"):
                    return True
                if low in ("0", "false", "no", "off"):
                    return False
                raise ValueError(value)
            return bool(value)
        if isinstance(current, int):
            if isinstance(value, float) and not value.is_integer():
                raise ValueError(value)
            return int(value)
        if isinstance(current, float):
            return float(value)
        if isinstance(current, tuple):
            if isinstance(value, str):
                value = json.loads(value)
            return tuple(type(c)(v) for c, v in zip(current, value, strict=True))
        if isinstance(current, list):
            if isinstance(value, str):
                value = json.loads(value)
            return [int(v) for v in value]
        if isinstance(current, dict):
            if isinstance(value, str):
                value = json.loads(value)
            return {str(k): float(v) for k, v in dict(value).items()}
        if isinstance(current, str):
            return str(value)
    except (ValueError, TypeError, json.JSONDecodeError) as exc:
        raise TypeError(
            f"configuration key {key!r} expects {type(current).__name__} like {current!r}, got {value!r}"
        ) from exc
    return value


def check_value(key: str, value: Any, within: Range | None = None, choices: tuple[str, ...] | None = None) -> Any:
    """``value`` if it is one of ``choices`` (when given) and lies ``within`` its range (when given;
    booleans are not checked), else :class:`ConfigValueError`. A mapping's keys must be step indices."""
    if choices is not None:
        if value not in choices:
            raise ConfigValueError(f"configuration key {key!r} expects one of {', '.join(choices)}, got {value!r}")
        return value
    if within is None or isinstance(value, bool):
        return value
    if isinstance(value, dict):
        items = list(value.values())
    else:
        items = list(value) if isinstance(value, (list, tuple)) else [value]
    for v in items:
        if not within.holds(v):
            what = "values" if isinstance(value, (dict, list, tuple)) else "a value"
            raise ConfigValueError(f"configuration key {key!r} expects {what} {within.text()}, got {value!r}")
    if isinstance(value, dict):
        for k in value:
            try:
                step = int(k)
            except ValueError:
                step = None
            if step is None or not STEP_INDEX.holds(step):
                raise ConfigValueError(
                    f"configuration key {key!r} expects step indices as keys (e.g. \"-1\"), got {k!r}")
    return value
