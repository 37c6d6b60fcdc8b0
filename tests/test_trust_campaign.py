"""The kill campaign in small (``benchmarks/kill_campaign.py``, issue 40's Must show): one trial of the real
``depthsync run`` killed with SIGKILL at a random moment and resumed, its store verified after the kill and
its result bit-identical to an uninterrupted run's. The full campaigns and their figures:
docs/operations.md, "Kill and stall campaigns"."""
from __future__ import annotations

import json

import pytest


@pytest.mark.slow
def test_one_kill_trial_resumes_bit_identical_and_claims_nothing_missing(tmp_path):
    from benchmarks import kill_campaign

    out = tmp_path / "campaign.json"
    rc = kill_campaign.main(["--parts", "kill", "--trials", "1", "--kills", "1", "--seed", "7",
                             "--work", str(tmp_path / "work"), "--out", str(out)])
    result = json.loads(out.read_text())
    summary = result["parts"]["kill"]
    assert rc == 0, result
    assert summary["trials"] == 1 and summary["errors"] == 0, result
    assert summary["stores_claiming_missing_data"] == 0 and summary["bit_identical"] == 1, result
    assert summary["commands_with_tracebacks"] == 0, result
    (trial,) = result["trials"]["kill"]
    assert trial["resume_rc"] == 0 and trial["digest_equal"] is True
    assert all(e["verify"]["failed"] == 0 for e in trial["events"] if e["killed"])
