"""Issue #40, finding 1: a training checkpoint is data, never code.

Each test plants a ``.pt`` whose pickle would run a shell command (touching a marker file) where
``depthsync train --resume``, ``--init-from``, ``train-normals --resume`` or the checkpoint export
read one, and checks that the file is refused with one line (exit status 2 from the commands) and
that the marker never appears. A checkpoint of an older kind that needs full pickle (a numpy scalar
in its history) is refused the same way; the checkpoints the trainers write load without pickle.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from depthsync_tasks import training as tr
from depthsync_tasks.models.small_depth import SmallModelConfig

torch.set_num_threads(1)

TINY_MODEL = SmallModelConfig(
    height=32, width=48, enc_channels=(8, 8, 16, 16, 16), enc_blocks=(1, 1, 1, 1, 1),
    dec_channels=(8, 8, 16, 16, 16), heads=2, emb_dim=16,
).to_dict()
TINY_ARGS = ["--steps", "2", "--no-autocast", "--val-every", "0",
             "--set", f"model={json.dumps(TINY_MODEL)}", "--set", "height=32", "--set", "width=48",
             "--set", "frames_per_batch=4", "--set", "clip_lengths=[2]", "--set", "val_synthetic=0",
             "--set", "use_real=false",
             "--set", "synthetic=" + json.dumps({"initial": 1, "every": 100, "frames": 4, "height": 40, "width": 60})]


class _Payload:
    """Unpickling this runs ``touch MARKER``."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def _plant(path: Path, marker: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"config": _Payload(marker), "ema": _Payload(marker), "net": {}, "step": 1}, path)
    return path


def _refusal_lines(text: str, path: Path) -> list[str]:
    return [ln for ln in text.splitlines() if str(path) in ln and "refused" in ln]


def test_train_resume_refuses_a_pickle_payload(tmp_path, capsys):
    from depthsync_flows.cli.train import main

    marker = tmp_path / "marker"
    ck = _plant(tmp_path / "run" / "last.pt", marker)
    assert main(["--out", str(tmp_path / "run"), "--resume"]) == 2
    out = capsys.readouterr()
    assert not marker.exists()
    assert len(_refusal_lines(out.out + out.err, ck)) == 1, out
    assert "Traceback" not in out.out + out.err


def test_train_init_from_refuses_a_pickle_payload(tmp_path, capsys):
    from depthsync_flows.cli.train import main

    marker = tmp_path / "marker"
    ck = _plant(tmp_path / "elsewhere" / "last.pt", marker)
    assert main(["--out", str(tmp_path / "run"), "--init-from", str(ck), *TINY_ARGS]) == 2
    out = capsys.readouterr()
    assert not marker.exists()
    assert len(_refusal_lines(out.out + out.err, ck)) == 1, out
    assert not (tmp_path / "run" / "last.pt").exists()  # no training ran on top of the refused file


def test_train_normals_resume_refuses_a_pickle_payload(tmp_path, capsys):
    from depthsync_flows.cli.train_normals import main

    marker = tmp_path / "marker"
    ck = _plant(tmp_path / "run" / "last.pt", marker)
    assert main(["--out", str(tmp_path / "run"), "--resume"]) == 2
    out = capsys.readouterr()
    assert not marker.exists()
    assert len(_refusal_lines(out.out + out.err, ck)) == 1, out


def test_the_loaders_and_the_export_refuse_a_pickle_payload(tmp_path):
    from depthsync_tasks.training.checkpoint_export import export_checkpoint
    from depthsync_tasks.training.normals import NormalTrainConfig, NormalTrainer

    marker = tmp_path / "marker"
    ck = _plant(tmp_path / "last.pt", marker)
    cfg = tr.TrainConfig(out_dir=str(tmp_path / "o"), model=TINY_MODEL, height=32, width=48)
    with pytest.raises(ValueError, match="refused"):
        tr.load_checkpoint(tr.build_state(cfg), ck)
    with pytest.raises(ValueError, match="refused"):
        tr.init_weights(tr.build_state(cfg), ck)
    with pytest.raises(ValueError, match="refused"):
        export_checkpoint(ck, tmp_path / "w")
    ncfg = NormalTrainConfig(out_dir=str(tmp_path / "n"), use_real=False, synthetic_scenes=1, synthetic_frames=1,
                             synthetic_size=(40, 40), val_synthetic=0)
    with pytest.raises(ValueError, match="refused"):
        NormalTrainer(ncfg, log=lambda m: None).load(ck)
    assert not marker.exists()
    assert not (tmp_path / "w.safetensors").exists()


def test_an_old_checkpoint_that_needs_pickle_is_refused_with_what_to_do(tmp_path):
    """No payload, but a numpy scalar in the history needs full pickle: refused, saying what to do."""
    ck = tmp_path / "last.pt"
    torch.save({"history": [{"step": 1, "score": np.float64(0.5)}], "config": {}}, ck)
    with pytest.raises(ValueError) as err:
        tr.common.load_checkpoint_file(ck)
    msg = str(err.value)
    assert "\n" not in msg and str(ck) in msg and "new run" in msg


def test_written_checkpoints_load_without_pickle_and_resume(tmp_path, capsys):
    """What the trainer writes is plain data (numpy scalars in the history become floats), and the
    command line still resumes from it."""
    from depthsync_flows.cli.train import main

    out = tmp_path / "run"
    assert main(["--out", str(out), *TINY_ARGS]) == 0
    ck = torch.load(out / "last.pt", map_location="cpu", weights_only=True)
    assert ck["step"] == 2
    assert main(["--out", str(out), "--resume", "--steps", "3"]) == 0
    assert torch.load(out / "last.pt", map_location="cpu", weights_only=True)["step"] == 3
    st = tr.build_state(tr.TrainConfig.from_dict(ck["config"]))
    st.history = [{"step": 1, "score": np.float64(0.25)}]
    tr.save_checkpoint(st, tr.TrainConfig.from_dict(ck["config"]), tmp_path / "np.pt")
    back = torch.load(tmp_path / "np.pt", map_location="cpu", weights_only=True)
    assert back["history"] == [{"step": 1, "score": 0.25}] and type(back["history"][0]["score"]) is float


def test_depthsync_train_resume_payload_exits_2_with_one_line(tmp_path):
    """The installed command, end to end: exit status 2, one line, no traceback, no marker."""
    marker = tmp_path / "marker"
    ck = _plant(tmp_path / "run" / "last.pt", marker)
    r = subprocess.run([sys.executable, "-m", "depthsync_flows.cli", "train", "--out", str(tmp_path / "run"),
                        "--resume"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 2, r
    assert not marker.exists()
    text = r.stdout + r.stderr
    assert len(_refusal_lines(text, ck)) == 1 and "Traceback" not in text, text
