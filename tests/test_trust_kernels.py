"""Issue #40, finding 11: the compiled geometry kernels are loaded only from a file this process can
trust, never from one planted in the cache.

A planted shared library whose constructor creates a marker file takes the place of the cached
kernels (same name); loading the kernels must not run it: the file is refused with one warning
and the kernels are rebuilt (or compiled in a private folder when the cache folder itself is
open to others), and they still compute what the torch implementation computes.
"""
from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import pytest

from depthsync_tasks.method.losses import _kernels

pytestmark = pytest.mark.skipif(_kernels._compiler() is None, reason="no C compiler")


_CHILD = r"""
import json, warnings
import torch
from depthsync_tasks.method.losses import _kernels
with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    lib = _kernels._load()
total = None
if lib is not None:
    T, H, W = 2, 5, 6
    g = torch.Generator().manual_seed(0)
    depth = 1.0 + torch.rand(T, H, W, generator=g, dtype=torch.float64)
    ys, xs = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64),
                            indexing="ij")
    rays = torch.stack([(xs - 3) / 5, (ys - 2) / 5, torch.ones_like(xs)])
    unit = torch.nn.functional.normalize(torch.randn(T, 3, H, W, generator=g, dtype=torch.float64), dim=1)
    valid = torch.ones(T, H, W, dtype=torch.float64)
    total = _kernels.normal(depth, rays, unit, valid, 5.0, 5.0, T * H * W, 1e-12, False)[0]
print(json.dumps({"loaded": lib is not None, "total": total,
                  "warnings": [str(w.message) for w in caught if issubclass(w.category, RuntimeWarning)]}))
"""


def _load(cache: Path) -> tuple[bool, float | None, list[str]]:
    """A new process loads the kernels with ``cache`` as the kernel cache (as a new run would: a
    library already mapped in this process would be reused by name, never re-read)."""
    import json
    import sys

    env = {**os.environ, "DEPTHSYNC_KERNEL_CACHE": str(cache)}
    env.pop("DEPTHSYNC_NO_C_KERNELS", None)
    r = subprocess.run([sys.executable, "-c", _CHILD], env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    out = json.loads(r.stdout.strip().splitlines()[-1])
    return out["loaded"], out["total"], out["warnings"]


def _payload(tmp_path: Path, marker: Path) -> Path:
    """A shared library that creates ``marker`` as soon as it is loaded."""
    src = tmp_path / "payload.c"
    src.write_text('#include <fcntl.h>\n#include <unistd.h>\n'
                   '__attribute__((constructor)) static void run(void) {\n'
                   f'    int fd = open("{marker}", O_CREAT | O_WRONLY, 0644); if (fd >= 0) close(fd);\n'
                   '}\n')
    out = tmp_path / "payload.so"
    subprocess.run([_kernels._compiler(), "-shared", "-fPIC", str(src), "-o", str(out)], check=True, timeout=120)
    return out


def _cached(cache: Path) -> Path:
    (so,) = sorted(cache.glob("geometry_kernels_*.so"))
    return so


def _plant_over_the_cache(tmp_path: Path, mode: int = 0o600) -> tuple[Path, Path, Path]:
    cache = tmp_path / "cache"
    loaded, _, _ = _load(cache)  # a genuine build first: the name the loader will look for
    assert loaded
    target = _cached(cache)
    marker = tmp_path / "marker"
    planted = target.with_name("planted.tmp")  # a new file put in place (the loaded one stays mapped)
    shutil.copyfile(_payload(tmp_path, marker), planted)
    os.chmod(planted, mode)
    os.replace(planted, target)
    return cache, target, marker


def test_a_planted_library_is_refused_and_rebuilt(tmp_path):
    cache, target, marker = _plant_over_the_cache(tmp_path)
    loaded, _, warned = _load(cache)
    assert not marker.exists(), "the planted library ran"
    assert loaded
    assert len(warned) == 1 and str(target) in warned[0], warned
    loaded, _, warned = _load(cache)  # the rebuilt file is trusted: no warning, no rebuild
    assert loaded and warned == []
    assert not marker.exists()


def test_a_planted_library_with_a_forged_hash_in_an_open_folder_is_refused(tmp_path):
    """Even with a sidecar hash that matches it, a library in a folder others can write is not loaded."""
    import hashlib

    cache, target, marker = _plant_over_the_cache(tmp_path)
    for side in cache.glob("*.sha256"):
        side.write_text(hashlib.sha256(target.read_bytes()).hexdigest() + "\n")
    os.chmod(cache, 0o777)
    loaded, _, warned = _load(cache)
    assert not marker.exists(), "the planted library ran"
    assert loaded
    assert len(warned) == 1 and str(cache) in warned[0], warned
    assert target.read_bytes() == (tmp_path / "payload.so").read_bytes()  # an open folder is not written to


def test_a_library_others_can_write_is_refused(tmp_path):
    import hashlib

    cache, target, marker = _plant_over_the_cache(tmp_path, mode=0o666)
    for side in cache.glob("*.sha256"):
        side.write_text(hashlib.sha256(target.read_bytes()).hexdigest() + "\n")
    loaded, _, warned = _load(cache)
    assert not marker.exists(), "the planted library ran"
    assert loaded and len(warned) == 1, warned


def test_a_symlinked_library_is_refused(tmp_path):
    cache = tmp_path / "cache"
    assert _load(cache)[0]
    target = _cached(cache)
    marker = tmp_path / "marker"
    target.unlink()
    target.symlink_to(_payload(tmp_path, marker))
    loaded, _, warned = _load(cache)
    assert not marker.exists(), "the planted library ran"
    assert loaded and len(warned) == 1, warned


def test_the_cache_folder_and_files_are_private(tmp_path):
    cache = tmp_path / "new" / "cache"
    loaded, _, warned = _load(cache)
    assert loaded and warned == []
    assert os.stat(cache).st_mode & 0o077 == 0
    assert os.stat(_cached(cache)).st_mode & 0o022 == 0


def test_rebuilt_kernels_compute_what_the_genuine_build_computes(tmp_path):
    _, expected, _ = _load(tmp_path / "genuine")
    cache, _, marker = _plant_over_the_cache(tmp_path)
    loaded, total, _ = _load(cache)
    assert loaded and expected is not None and total == expected
    assert not marker.exists()
