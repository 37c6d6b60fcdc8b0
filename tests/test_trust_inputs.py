"""Issue #40, finding 10: an input folder cannot make a run read outside it or carry values that
turn into NaN poses, degenerate cameras or a nonsense frame rate.

Each case is a small folder (TUM RGB-D or the generic format) with one hostile or bad entry. The
reader refuses it with an ``InputError`` naming the file (and the line where there is one), and
``depthsync run`` stops before any flow with exit status 2 and that one line; the flow itself is
replaced by a function that fails the test, so a case that slipped through cannot start a run.
"""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from depthsync_tasks.inputs import InputError, open_input


def _tum(folder: Path, n: int = 4) -> Path:
    (folder / "rgb").mkdir(parents=True)
    (folder / "depth").mkdir()
    rgb, dep, gt = [], [], []
    for i in range(n):
        cv2.imwrite(str(folder / "rgb" / f"{i}.png"), np.full((48, 64, 3), 40 * i, np.uint8))
        cv2.imwrite(str(folder / "depth" / f"{i}.png"), np.full((48, 64), 5000, np.uint16))
        rgb.append(f"{i * 0.1:.1f} rgb/{i}.png")
        dep.append(f"{i * 0.1:.1f} depth/{i}.png")
        gt.append(f"{i * 0.1:.1f} 0 0 {i * 0.01} 0 0 0 1")
    (folder / "rgb.txt").write_text("# colour\n" + "\n".join(rgb) + "\n")
    (folder / "depth.txt").write_text("# depth\n" + "\n".join(dep) + "\n")
    (folder / "groundtruth.txt").write_text("# ground truth\n" + "\n".join(gt) + "\n")
    return folder


def _generic(folder: Path, n: int = 4) -> Path:
    (folder / "rgb").mkdir(parents=True)
    for i in range(n):
        cv2.imwrite(str(folder / "rgb" / f"{i:04d}.png"), np.full((48, 64, 3), 30 * i, np.uint8))
    return folder


def _replace_line(path: Path, n: int, text: str) -> None:
    lines = path.read_text().splitlines()
    lines[n - 1] = text
    path.write_text("\n".join(lines) + "\n")


def _outside(tmp_path: Path) -> Path:
    """A readable frame outside the input folder (what a hostile list points at)."""
    secret = tmp_path / "outside" / "secret.png"
    secret.parent.mkdir(exist_ok=True)
    cv2.imwrite(str(secret), np.full((48, 64, 3), 200, np.uint8))
    return secret


def _case(name: str, tmp_path: Path) -> tuple[Path, list[str]]:
    """The folder of case ``name`` and the texts its one line must hold."""
    d = tmp_path / name
    if name == "tum-absolute-rgb":
        _tum(d)
        _replace_line(d / "rgb.txt", 3, f"0.1 {_outside(tmp_path)}")
        return d, [f"{d / 'rgb.txt'}:3", "absolute"]
    if name == "tum-dotdot-rgb":
        _tum(d)
        _outside(tmp_path)
        _replace_line(d / "rgb.txt", 2, "0.0 ../outside/secret.png")
        return d, [f"{d / 'rgb.txt'}:2", ".."]
    if name == "tum-dotdot-depth":
        _tum(d)
        _outside(tmp_path)
        cv2.imwrite(str(tmp_path / "outside" / "d.png"), np.full((48, 64), 5000, np.uint16))
        _replace_line(d / "depth.txt", 4, "0.2 depth/../../outside/d.png")
        return d, [f"{d / 'depth.txt'}:4", ".."]
    if name == "tum-zero-quaternion":
        _tum(d)
        _replace_line(d / "groundtruth.txt", 3, "0.1 0 0 0.01 0 0 0 0")
        return d, [f"{d / 'groundtruth.txt'}:3", "quaternion"]
    if name.startswith("intrinsics-"):
        _generic(d)
        text = {"intrinsics-zero-fx": "0 60 32 24", "intrinsics-negative-fy": "60 -60 32 24",
                "intrinsics-matrix-zero": "0 0 32\n0 60 24\n0 0 1"}[name]
        (d / "intrinsics.txt").write_text(text + "\n")
        return d, [str(d / "intrinsics.txt"), "focal"]
    if name.startswith("fps-"):
        _generic(d)
        value = {"fps-text": '"fast"', "fps-zero": "0", "fps-negative": "-5", "fps-nan": "NaN",
                 "fps-bool": "true", "fps-inf": "Infinity"}[name]
        (d / "meta.json").write_text('{"fps": ' + value + "}")
        return d, [str(d / "meta.json"), "fps"]
    raise AssertionError(name)


CASES = ["tum-absolute-rgb", "tum-dotdot-rgb", "tum-dotdot-depth", "tum-zero-quaternion", "intrinsics-zero-fx",
         "intrinsics-negative-fy", "intrinsics-matrix-zero", "fps-text", "fps-zero", "fps-negative", "fps-nan",
         "fps-bool", "fps-inf"]


@pytest.mark.parametrize("name", CASES)
def test_the_reader_refuses_with_one_line(name, tmp_path):
    folder, expected = _case(name, tmp_path)
    with pytest.raises(InputError) as err:
        open_input(folder)
    msg = str(err.value)
    assert "\n" not in msg, msg
    for text in expected:
        assert text in msg, msg


@pytest.mark.parametrize("name", CASES)
def test_depthsync_run_stops_with_exit_2_and_one_line(name, tmp_path, capsys, monkeypatch):
    from depthsync_flows import cli
    from depthsync_flows.cli import run as run_cmd

    def no_flow(*a, **k):
        raise AssertionError(f"{name}: the input check let it through and a run started")

    monkeypatch.setattr(run_cmd, "run_one", no_flow)
    folder, expected = _case(name, tmp_path)
    rc = cli.main(["run", str(folder), "--store", str(tmp_path / "store.zarr")])
    out = capsys.readouterr()
    errors = [ln for ln in out.err.splitlines() if ln.startswith("depthsync: error: ")]
    assert rc == 2 and len(errors) == 1, out.err[-3000:]
    assert "Traceback" not in out.err
    for text in expected:
        assert text in errors[0], errors[0]


def test_good_folders_still_read(tmp_path):
    """Relative names inside the folder, unit and non-unit quaternions, positive focal lengths and a
    numeric fps are all read as before."""
    t = _tum(tmp_path / "tum")
    _replace_line(t / "groundtruth.txt", 3, "0.1 0 0 0.01 0 0 0 2")  # not unit: normalised, as before
    vi = open_input(t)
    assert vi.frames.shape == (4, 48, 64, 3) and np.isfinite(vi.gt_poses).all()
    g = _generic(tmp_path / "gen")
    (g / "intrinsics.txt").write_text("60 60 32 24\n")
    (g / "meta.json").write_text(json.dumps({"fps": 12.5}))
    vi = open_input(g, stride=2)
    assert vi.fps == pytest.approx(6.25) and vi.intrinsics[0, 0] == 60
