"""Writing a file or a folder under a temporary name beside it and renaming it into place, so that
an interrupted export never leaves a half-written file under a final name.
"""
from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path


class atomic_file:
    """``with atomic_file(path) as tmp: write(tmp)``: ``tmp`` is a hidden name in the same folder
    with the same suffix; renamed onto ``path`` on success, removed on error."""

    def __init__(self, path: str | os.PathLike[str]):
        self.path = Path(path)

    def __enter__(self) -> Path:
        fd, tmp = tempfile.mkstemp(prefix=f".{self.path.stem}.", suffix=f".tmp{self.path.suffix}", dir=self.path.parent)
        os.close(fd)
        self.tmp = Path(tmp)
        return self.tmp

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            os.replace(self.tmp, self.path)
        else:
            self.tmp.unlink(missing_ok=True)


class atomic_folder:
    """``with atomic_folder(path) as tmp: fill(tmp)``: a hidden temporary folder beside ``path``,
    swapped in for ``path`` on success (an older ``path`` is removed after the swap), removed on error."""

    def __init__(self, path: str | os.PathLike[str]):
        self.path = Path(path)

    def __enter__(self) -> Path:
        self.tmp = Path(tempfile.mkdtemp(prefix=f".{self.path.name}.", suffix=".tmp", dir=self.path.parent))
        return self.tmp

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None:
            shutil.rmtree(self.tmp, ignore_errors=True)
            return
        old = None
        if self.path.exists():
            old = self.path.parent / f".{self.path.name}.old-{os.getpid()}"
            os.replace(self.path, old)
        os.replace(self.tmp, self.path)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
