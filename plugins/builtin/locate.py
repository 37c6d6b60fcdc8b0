"""Finding the weights of the library-backed adapters (Marigold, ChronoDepth, Depth Anything V2,
Marigold normals, CoTracker3): a local folder the user names, else the standard Hugging Face hub
cache, never a download unless ``local_files_only=False`` is passed. When nothing is found,
:class:`WeightsNotFoundError` names every path tried and how to get the weights, on one line.
"""
from __future__ import annotations

import hashlib
import os
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Iterable



class WeightsNotFoundError(FileNotFoundError):
    """Weights are not where they were looked for. One line: every path tried, how to get them.

    A ``FileNotFoundError`` whose ``filename`` is the first path tried: the command line reports
    it as one line with exit status 2 (a file the user's options or the hub cache should hold is
    missing), whether the component is built before the flow or its version is computed."""

    def __init__(self, message: str, filename: str | None = None):
        super().__init__(message)
        self.filename = filename or "weights"

    def __str__(self) -> str:  # the message alone (OSError would print "[Errno None] None: filename")
        return str(self.args[0])


def library_version(dist: str) -> str:
    """``"<dist> <version>"`` of an installed distribution, or ``"<dist> (not installed)"``."""
    try:
        return f"{dist} {version(dist)}"
    except PackageNotFoundError:
        return f"{dist} (not installed)"


def hub_cache_dir(repo: str) -> str:
    from huggingface_hub import constants

    return os.path.join(constants.HF_HUB_CACHE, "models--" + repo.replace("/", "--"))


def _has(root: Path, required: Iterable[str]) -> list[str]:
    return [r for r in required if not (root / r).exists()]


def find_weights(
    what: str,
    path: str | os.PathLike | None,
    repo: str,
    required: list[str],
    option: str,
    local_files_only: bool = True,
    tried: list[str] | None = None,
) -> Path | None:
    """The folder holding every file of ``required`` (paths relative to it): ``path`` when given,
    else the hub snapshot of ``repo``. Appends what was tried to ``tried``; ``None`` if not found."""
    tried = [] if tried is None else tried
    if path is not None:
        root = Path(path).expanduser()
        missing = _has(root, required) if root.is_dir() else None
        tried.append(f"{root} ({option}; " + ("no such folder)" if missing is None else f"missing {', '.join(missing)})"
                                                if missing else "ok)"))
        return root if missing == [] else None
    from huggingface_hub import snapshot_download

    cache = hub_cache_dir(repo)
    try:
        root = Path(snapshot_download(repo, local_files_only=local_files_only))
    except Exception:  # noqa: BLE001 - any failure means "not available"; reported with every path tried
        tried.append(f"hub cache {cache} (no snapshot of {repo})")
        return None
    missing = _has(root, required)
    tried.append(f"hub cache {root}" + (f" (missing {', '.join(missing)})" if missing else " (ok)"))
    return None if missing else root


def not_found(what: str, tried: list[str], how: str) -> WeightsNotFoundError:
    first = tried[0].split(" (")[0].removeprefix("hub cache ") if tried else None
    return WeightsNotFoundError(f"{what} weights not found; tried: {'; '.join(tried)}; {how}", first)


def folder_digest(root: Path, names: Iterable[str] = ("*.json", "*.txt")) -> str:
    """A short digest of a weights folder that changes with its content: the configuration files'
    bytes and every weight file's name and size (hashing multi-GB weights each run would be slow)."""
    h = hashlib.sha256()
    root = Path(root)
    for p in sorted(q for q in root.rglob("*") if q.is_file()):
        rel = p.relative_to(root).as_posix()
        if any(p.match(n) for n in names) and p.stat().st_size < 1 << 20:
            h.update(rel.encode() + b"\0" + p.read_bytes())
        else:
            h.update(rel.encode() + b"\0" + str(p.stat().st_size).encode())
    return h.hexdigest()[:12]
