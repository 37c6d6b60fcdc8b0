"""Credentials in a store URL or in plugin options never reach what a run echoes: error lines, notes,
JSON, summaries, lock records, the provenance beside every result (issue 40, finding 12). Each echo
point is driven with a URL or options holding a known secret, and its output searched for it."""
from __future__ import annotations

import json
import sys

import pytest

from depthsync_storage.redact import MASK, redact_options, redact_text, redact_url

SECRET = "S3cr3tV4lue"
URLS = [f"s3://AKIAKEY:{SECRET}@bucket/store.zarr", f"https://user:{SECRET}@host/store.zarr",
        f"memory://user:{SECRET}@bucket/store.zarr", f"https://host/store.zarr?X-Amz-Security-Token={SECRET}&a=1"]


@pytest.mark.parametrize("url", URLS)
def test_a_url_loses_its_credentials_and_keeps_where_it_points(url):
    got = redact_url(url)
    assert SECRET not in got and MASK in got
    assert got.split("://")[0] == url.split("://")[0] and "store.zarr" in got


def test_paths_and_plain_text_are_unchanged():
    for text in ["/data/store.zarr", "s3://bucket/store.zarr", "at 12:30 mail a@b", "http://[::1]:8080/x?a=1"]:
        assert redact_text(text) == text
    assert redact_url(None) is None


def test_options_named_like_credentials_are_masked_at_any_depth():
    opts = {"api_token": SECRET, "password": SECRET, "aws-access-key": SECRET, "key": SECRET,
            "keyframes": 4, "nested": {"secret": SECRET, "endpoint": f"https://u:{SECRET}@h/x"},
            "list": [{"auth": SECRET}]}
    got = redact_options(opts)
    assert SECRET not in json.dumps(got)
    assert got["keyframes"] == 4 and got["nested"]["endpoint"] == f"https://{MASK}@h/x"
    assert opts["api_token"] == SECRET  # the options a run uses are not touched


def test_a_scheme_dropped_by_a_client_message_is_masked_too():
    text = f'Invalid bucket name "AKIAKEY:{SECRET}@bucket": Bucket name must match'
    assert SECRET not in redact_text(text)


@pytest.mark.parametrize("url", URLS[:3])
def test_the_cli_error_line_names_the_store_without_its_secret(url, capsys):
    import s3fs

    from depthsync_flows import cli

    try:
        rc = cli.main(["status", url])
    finally:  # the clients made here, without any endpoint, must not be reused by later S3 tests
        s3fs.S3FileSystem.clear_instance_cache()
    err = capsys.readouterr().err
    assert rc == 2 and "depthsync: error: " in err
    assert SECRET not in err, err


def test_error_classes_mask_what_they_are_given():
    from depthsync_flows.cli.common import UsageError
    from depthsync_flows.export_request import ExportError
    from depthsync_storage import StoreError

    for cls in (StoreError, ExportError, UsageError):
        assert SECRET not in str(cls(f"store {URLS[0]!r}: no such video"))


def test_notes_log_lines_and_json_are_masked(capsys):
    from depthsync_flows.cli.common import note, print_json, stderr_log

    note(f"store {URLS[1]}")
    stderr_log(f"writing {URLS[0]}")
    print_json({"store": URLS[2], "n": 1})
    out = capsys.readouterr()
    assert SECRET not in out.err + out.out
    assert json.loads(out.out)["n"] == 1


def test_a_lock_record_does_not_carry_the_command_line_secret(monkeypatch):
    from depthsync_storage.lock import holder_record

    monkeypatch.setattr(sys, "argv", ["depthsync", "run", "clip.mp4", "--store", URLS[0]])
    rec = holder_record()
    assert SECRET not in json.dumps(rec) and "--store" in rec["command"]


def test_provenance_masks_plugin_options_and_the_cache_key_still_sees_them(tmp_path, monkeypatch):
    from conftest import small_settings

    from depthsync_flows.tasks import store as T

    class Spec:
        def identity(self):
            return {"kind": "model", "name": "toy", "version": "1", "options": {"api_token": SECRET, "steps": 2}}

        def package(self):
            return "toy 1"

    s = small_settings(tmp_path / "s.zarr")
    monkeypatch.setattr(type(s), "spec", lambda self, kind: Spec())
    rec = T.provenance("decode", s, ("model",), None)
    assert SECRET not in json.dumps(rec)
    assert rec["plugins"]["model"]["options"] == {"api_token": MASK, "steps": 2}
    assert Spec().identity()["options"]["api_token"] == SECRET  # what keys hash is unchanged


def test_prune_and_export_answers_name_the_store_without_its_secret():
    from depthsync_flows.export import export
    from depthsync_flows.export_request import ExportError
    from depthsync_flows.prune import prune

    from depthsync_storage import DepthStore

    url = f"memory://user:{SECRET}@bucket/redaction.zarr"
    DepthStore.open(url)  # created, empty
    out = prune(url)
    assert SECRET not in json.dumps(out, default=str) and out["store"] == f"memory://{MASK}@bucket/redaction.zarr"
    with pytest.raises(ExportError) as exc:
        export(url, ["npz"], "/nonexistent-out")
    assert SECRET not in str(exc.value) and "redaction.zarr" in str(exc.value)
