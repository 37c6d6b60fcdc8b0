"""The logger a task writes to: Prefect's run logger inside a run, the ``depthsync.flows`` logger
outside one (a task called as ``task.fn(...)``).
"""
from __future__ import annotations

import logging
import sys

_fallback_log = logging.getLogger("depthsync.flows")


def log() -> logging.Logger | logging.LoggerAdapter:
    """Prefect's run logger inside a run, the ``depthsync.flows`` logger outside (``task.fn()``; also in a
    process that has not imported Prefect, which cannot be inside a run, so answering from the store
    never imports it)."""
    if "prefect" not in sys.modules:
        return _fallback_log
    from prefect.exceptions import MissingContextError
    from prefect.logging import get_run_logger

    try:
        return get_run_logger()
    except MissingContextError:
        return _fallback_log
