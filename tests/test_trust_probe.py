"""The S3 conditional-write probe (``depthsync_storage.lease.conditional_writes``) against moto's
loopback server: it tests every condition the leases use (``If-None-Match`` on put, ``If-Match`` on put
and on delete), and a transient error is tried again and never remembered as "leases off"."""
from __future__ import annotations

import uuid

import pytest
from depthsync_storage import DepthStore, StoreError
from depthsync_storage import lease as _lease


@pytest.fixture
def bucket(s3_endpoint, monkeypatch):
    import s3fs

    s3fs.S3FileSystem.clear_instance_cache()  # no client cached by an earlier test answers for this endpoint
    for k, v in s3_endpoint.items():
        monkeypatch.setenv(k, v)
    monkeypatch.setenv(_lease.LEASE_ENV, "2")
    monkeypatch.delenv(_lease.ENABLE_ENV, raising=False)
    monkeypatch.setattr(_lease, "_PROBED", {})
    monkeypatch.setattr(_lease, "_PROBE_DELAYS", (0.0, 0.0, 0.0), raising=False)
    name = f"depthsync-{uuid.uuid4().hex[:8]}"
    s3fs.S3FileSystem(skip_instance_cache=True).mkdir(name)
    return name


def _service_error(code: str, status: int, op: str = "PutObject") -> Exception:
    """What s3fs raises for an S3 error answer ``code`` / ``status``."""
    from botocore.exceptions import ClientError
    from s3fs.errors import translate_boto_error

    err = ClientError({"Error": {"Code": code, "Message": "try later"}, "ResponseMetadata": {"HTTPStatusCode": status}},
                      op)
    return translate_boto_error(err)


def _patch(monkeypatch, wrap):
    import s3fs

    real = s3fs.S3FileSystem.call_s3

    def call_s3(self, method, *args, **kwargs):
        return wrap(lambda: real(self, method, *args, **kwargs), method, kwargs)

    monkeypatch.setattr(s3fs.S3FileSystem, "call_s3", call_s3)


@pytest.mark.parametrize("error", [lambda: _service_error("ServiceUnavailable", 503),
                                   lambda: _service_error("SlowDown", 503),
                                   lambda: ConnectionResetError(104, "Connection reset by peer"),
                                   lambda: TimeoutError("read timed out")],
                         ids=["503", "slowdown", "reset", "timeout"])
def test_a_transient_error_in_the_probe_does_not_turn_leases_off(bucket, monkeypatch, error):
    fails = {"left": 2}

    def flaky(go, method, kwargs):
        if "IfNoneMatch" in kwargs and fails["left"]:
            fails["left"] -= 1
            raise error()
        return go()

    _patch(monkeypatch, flaky)
    url = f"s3://{bucket}/s.zarr"
    assert _lease.conditional_writes(url) is True
    assert fails["left"] == 0 and _lease._PROBED == {bucket: True}
    assert isinstance(DepthStore.open(url).video_lock("clip"), _lease.ObjectLease)


def test_a_persisting_transient_error_is_raised_and_not_remembered(bucket, monkeypatch):
    down = {"on": True}

    def outage(go, method, kwargs):
        if down["on"] and "IfNoneMatch" in kwargs:
            raise _service_error("ServiceUnavailable", 503)
        return go()

    _patch(monkeypatch, outage)
    url = f"s3://{bucket}/s.zarr"
    with pytest.raises(OSError, match="no definite answer .*ServiceUnavailable.* after 4 tries"):
        _lease.conditional_writes(url)
    assert _lease._PROBED == {}
    with pytest.raises(StoreError, match="cannot write its lease objects"):
        DepthStore.open(url).video_lock("clip")
    down["on"] = False  # the service is back: the next open probes afresh and gets its leases
    assert isinstance(DepthStore.open(url).video_lock("clip"), _lease.ObjectLease)
    assert _lease._PROBED == {bucket: True}


@pytest.mark.parametrize("method, header", [("put_object", "IfNoneMatch"), ("put_object", "IfMatch"),
                                            ("delete_object", "IfMatch")])
def test_a_service_that_ignores_one_condition_is_found_out(bucket, monkeypatch, capfd, method, header):
    def ignores(go, called, kwargs):
        if called == method:
            kwargs.pop(header, None)
        return go()

    _patch(monkeypatch, ignores)
    url = f"s3://{bucket}/s.zarr"
    assert _lease.conditional_writes(url) is False
    assert _lease._PROBED == {bucket: False}
    assert DepthStore.open(url).video_lock("clip") is None
    assert "ignores conditional writes" in capfd.readouterr().err


def test_a_service_that_refuses_the_header_is_a_definite_no(bucket, monkeypatch):
    def not_implemented(go, method, kwargs):
        if method == "delete_object" and "IfMatch" in kwargs:
            raise _service_error("NotImplemented", 501, "DeleteObject")
        return go()

    _patch(monkeypatch, not_implemented)
    assert _lease.conditional_writes(f"s3://{bucket}/s.zarr") is False
    assert _lease._PROBED == {bucket: False}


def test_the_probe_leaves_no_object_behind(bucket):
    import s3fs

    assert _lease.conditional_writes(f"s3://{bucket}/s.zarr") is True
    fs = s3fs.S3FileSystem(skip_instance_cache=True)
    assert [p for p in fs.find(bucket) if ".probe-" in p] == []
