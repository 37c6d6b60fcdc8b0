"""depthsync_tasks is pure computation: importing it (every submodule) never imports prefect,
zarr, pluggy or diffusers."""
import subprocess
import sys

CODE = r"""
import importlib, pkgutil, sys
import depthsync_tasks
for m in pkgutil.walk_packages(depthsync_tasks.__path__, "depthsync_tasks."):
    importlib.import_module(m.name)
bad = sorted({n.split(".")[0] for n in sys.modules} & {"prefect", "zarr", "pluggy", "diffusers"})
print(",".join(bad))
"""


def test_depthsync_tasks_imports_no_orchestration_or_storage():
    out = subprocess.run([sys.executable, "-c", CODE], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "", f"depthsync_tasks imported {out.stdout.strip()}"
