"""The checksum pass's direct read of a local array's chunk files (``depthsync_storage.chunk_files``):
the same values zarr returns, or None where it does not apply."""
import numpy as np
import pytest
import zarr
from zarr.codecs import BloscCodec, ZstdCodec

from depthsync_storage import chunk_files
from depthsync_storage.video import COMPRESSORS


def _array(tmp_path, data, chunks, fill=0, compressors=COMPRESSORS, name="a"):
    arr = zarr.create_array(str(tmp_path / name), shape=data.shape, chunks=chunks, dtype=data.dtype,
                            fill_value=fill, compressors=compressors)
    arr[...] = data
    return zarr.open_array(str(tmp_path / name), mode="r")


@pytest.mark.parametrize("dtype", ["uint8", "float32", "float64", "int16", "bool"])
@pytest.mark.parametrize("shape,chunks", [((8, 96, 128), (1, 96, 128)), ((7, 10, 9), (3, 4, 5)), ((5,), (2,)),
                                          ((3, 3), (3, 3))])
def test_same_values_as_zarr(tmp_path, dtype, shape, chunks):
    rng = np.random.default_rng(0)
    data = (rng.normal(size=shape) * 50).astype(dtype)
    arr = _array(tmp_path, data, chunks)
    p = chunk_files.plan(arr)
    assert p is not None  # this project's arrays are read from their files
    rows = -(-shape[0] // chunks[0])
    np.testing.assert_array_equal(chunk_files.read_rows(p, 0, rows), arr[:])
    np.testing.assert_array_equal(chunk_files.read_rows(p, 0, 10 ** 7), arr[:])  # rows past the end: clipped
    if rows > 1:
        a, b = chunks[0], min(2 * chunks[0], shape[0])
        np.testing.assert_array_equal(chunk_files.read_rows(p, 1, 1), arr[a:b])


def test_missing_chunk_is_the_fill_value(tmp_path):
    data = np.zeros((4, 6), np.float32)
    data[2:] = 1.5
    arr = _array(tmp_path, data, (2, 6), fill=0.0)
    p = chunk_files.plan(arr)
    assert not (tmp_path / "a" / "c" / "0" / "0").exists()  # zarr writes no file for a chunk equal to the fill
    np.testing.assert_array_equal(chunk_files.read_rows(p, 0, 2), data)
    arr7 = _array(tmp_path, np.full((4, 6), 7, np.int32), (2, 6), fill=7, name="b")
    np.testing.assert_array_equal(chunk_files.read_rows(chunk_files.plan(arr7), 0, 2), np.full((4, 6), 7))


def test_damaged_or_truncated_chunk_raises(tmp_path):
    arr = _array(tmp_path, np.arange(24, dtype=np.float32).reshape(4, 6), (2, 6))
    p = chunk_files.plan(arr)
    f = tmp_path / "a" / "c" / "1" / "0"
    raw = f.read_bytes()
    f.write_bytes(raw[: len(raw) // 2])
    with pytest.raises(Exception):
        chunk_files.read_rows(p, 0, 2)
    f.write_bytes(b"\x00" * len(raw))
    with pytest.raises(Exception):
        chunk_files.read_rows(p, 1, 1)


def test_other_layouts_are_left_to_zarr(tmp_path):
    data = np.arange(12, dtype=np.float32).reshape(3, 4)
    assert chunk_files.plan(_array(tmp_path, data, (1, 4), compressors=(BloscCodec(),), name="blosc")) is None
    assert chunk_files.plan(_array(tmp_path, data, (1, 4), compressors=(ZstdCodec(level=1),), name="z1")) is not None
    mem = zarr.create_array(zarr.storage.MemoryStore(), shape=(3, 4), chunks=(1, 4), dtype="float32",
                            compressors=COMPRESSORS)
    assert chunk_files.plan(mem) is None
    assert chunk_files.plan(_array(tmp_path, np.array(1.0), (), name="scalar")) is None


def test_verify_names_a_damaged_chunk_through_the_files(tmp_path, monkeypatch):
    """The pass reads through the files (no zarr read of the array) and still names the damaged chunk."""
    from depthsync_storage import DepthStore

    store = DepthStore.open(str(tmp_path / "s.zarr"))
    video = store.video(store.claim_video("v", "v.mp4", kind="video"))
    video.write_array("values", np.arange(48, dtype=np.float32).reshape(4, 3, 4), cache_key="k")
    assert video.verify("values") == []
    calls = []
    real = chunk_files.read_rows
    monkeypatch.setattr(chunk_files, "read_rows", lambda *a: calls.append(a) or real(*a))
    chunk = next(p for p in (tmp_path / "s.zarr").rglob("c/2/0/0"))
    chunk.write_bytes(b"not zstd")
    fresh = DepthStore.open(str(tmp_path / "s.zarr")).video(video.video_id)
    problems = fresh.verify("values")
    assert calls and problems and "chunk 2" in problems[0] and "unreadable" in problems[0]
