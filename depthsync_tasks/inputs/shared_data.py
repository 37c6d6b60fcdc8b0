"""Where the shared data folder is: the training sets, the validation fragments and the evaluation
sequences live in ``shared/data`` beside the checkout (``../shared/data``), not in the repository."""
from __future__ import annotations

from pathlib import Path

#: the checkout this package runs from (an editable install: ``depthsync_tasks/`` sits in it)
CHECKOUT = Path(__file__).resolve().parents[2]


def data_root_candidates() -> list[Path]:
    """The folders searched, in order: ``shared/data`` beside the checkout, inside it, and beside the
    working directory."""
    return [CHECKOUT.parent / "shared" / "data", CHECKOUT / "shared" / "data", Path.cwd().parent / "shared" / "data"]


def find_data_root(explicit: str | Path | None = None) -> Path | None:
    """``explicit`` when given (whether or not it exists: the caller reports a wrong one), else the
    first existing candidate of :func:`data_root_candidates`, else None."""
    if explicit:
        return Path(explicit)
    return next((c for c in data_root_candidates() if c.exists()), None)
