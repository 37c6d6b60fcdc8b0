"""Issue #40, finding 13 (first item): the input fingerprint sees an edit to any file of the input.

The fingerprint decides whether an input's decode can be reused. It used to stop hashing after a
fixed number of files, so an edit to a later file went unseen and a stale decode was reused. With
the limit made small (monkeypatched), an edit past it must still change the fingerprint: past the
limit the fingerprint is never reused (decoded again, said once in a warning).
"""
from __future__ import annotations

import logging
import os

from depthsync_flows import settings as S


def _folder(tmp_path, n: int = 6):
    d = tmp_path / "frames"
    (d / "rgb").mkdir(parents=True)
    for i in range(n):
        (d / "rgb" / f"{i:03d}.png").write_bytes(b"x" * (10 + i))
    return d


def _edit_last(d) -> None:
    last = sorted((d / "rgb").iterdir())[-1]
    last.write_bytes(b"edited, and longer than before")
    st = os.stat(last)
    os.utime(last, ns=(st.st_atime_ns, st.st_mtime_ns + 5_000_000_000))


def test_an_edit_past_the_limit_changes_the_fingerprint(tmp_path):
    d = _folder(tmp_path)
    before = S.fingerprint(str(d), max_entries=3)
    _edit_last(d)
    assert S.fingerprint(str(d), max_entries=3) != before


def test_under_the_limit_the_fingerprint_is_stable_and_sees_edits(tmp_path):
    d = _folder(tmp_path)
    a, b = S.fingerprint(str(d)), S.fingerprint(str(d))
    assert a == b
    _edit_last(d)
    assert S.fingerprint(str(d)) != a


def test_past_the_module_limit_it_is_said_once_and_never_reused(tmp_path, monkeypatch, caplog):
    monkeypatch.setattr(S, "FINGERPRINT_MAX_FILES", 4)
    d = _folder(tmp_path)
    with caplog.at_level(logging.WARNING, logger="depthsync.inputs"):
        a = S.fingerprint(str(d))
        b = S.fingerprint(str(d))
    assert a != b  # nothing to compare an unseen file against: never equal, so the decode is redone
    lines = [r.getMessage() for r in caplog.records if "fingerprint" in r.getMessage()]
    assert len(lines) == 1 and str(d) in lines[0] and "4" in lines[0], lines
    monkeypatch.setattr(S, "FINGERPRINT_MAX_FILES", 100)
    assert S.fingerprint(str(d)) == S.fingerprint(str(d))
