"""``DEPTHSYNC_THREADS`` applied to torch when torch is imported, not before: a command that answers from
the store never imports torch (about 1.5 s), and one that computes sets the threads before its first op."""
from __future__ import annotations

import importlib.abc
import importlib.util
import sys
import threading
from typing import Any


class _AfterImport(importlib.abc.MetaPathFinder):
    """Finds ``torch`` with the other finders and runs ``then(torch)`` once its module has executed."""

    def __init__(self, then):
        self.then = then
        self._busy = threading.local()

    def find_spec(self, fullname: str, path: Any = None, target: Any = None):
        if fullname != "torch" or getattr(self._busy, "on", False):
            return None
        self._busy.on = True
        try:
            spec = importlib.util.find_spec(fullname)
        finally:
            self._busy.on = False
        if spec is None or spec.loader is None or not hasattr(spec.loader, "exec_module"):
            return spec
        loader, then, finder = spec.loader, self.then, self

        class _Loader(importlib.abc.Loader):
            def create_module(self, spec):
                return loader.create_module(spec)

            def exec_module(self, module):
                loader.exec_module(module)
                if finder in sys.meta_path:
                    sys.meta_path.remove(finder)
                then(module)

        spec.loader = _Loader()
        return spec


def when_imported(then) -> None:
    """``then(torch)`` now if torch is imported, else right after it is."""
    if "torch" in sys.modules:
        then(sys.modules["torch"])
        return
    if not any(isinstance(f, _AfterImport) for f in sys.meta_path):
        sys.meta_path.insert(0, _AfterImport(then))
