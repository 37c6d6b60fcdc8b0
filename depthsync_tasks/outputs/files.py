"""Writing a file or a folder under a temporary name beside it and renaming it into place, so that
an interrupted export never leaves a half-written file under a final name.

The temporary names come from ``tempfile`` (private: files 0600, folders 0700); before the rename
they get the modes the process's umask gives a file or folder created the ordinary way (``0666`` /
``0777`` less the umask), so that other users, a render farm or a web server read what is exported
as they read any other file there.
"""
from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path


def current_umask() -> int:
    """The process's umask (Linux: read from ``/proc/self/status``, which leaves it untouched; elsewhere
    set and restored at once)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def ordinary_mode(path: str | os.PathLike[str], folder: bool = False) -> None:
    """Give ``path`` the mode an ordinary ``open`` (``0666``) or ``mkdir`` (``0777``) gives under the umask."""
    os.chmod(path, (0o777 if folder else 0o666) & ~current_umask())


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
            ordinary_mode(self.tmp)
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
        ordinary_mode(self.tmp, folder=True)
        old = None
        if self.path.exists():
            old = self.path.parent / f".{self.path.name}.old-{os.getpid()}"
            os.replace(self.path, old)
        os.replace(self.tmp, self.path)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
