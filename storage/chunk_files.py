"""Read the chunks of a local array straight from their files, for the checksum pass.

The pass (``VideoGroup.verify``) reads every chunk of a finished node once. Through zarr each read
of a small array costs about 2 ms of zarr's own machinery (its event-loop thread, the codec pipeline
built per call), several times the cost of reading and decompressing the files; a finished video's
answer from the store is mostly that pass. :func:`read_rows` does the same read for the arrays this
project writes in a local folder (zarr v3 metadata, the default chunk-key encoding, the ``bytes`` codec
then at most ``zstd``, a regular chunk grid, a numeric dtype) and returns None for anything else, so
the caller reads through zarr as before. The values are the ones zarr returns: a chunk file that does
not exist is the fill value (zarr writes no file for a chunk equal to it), a file that does not
decompress to the chunk's size raises.
"""
from __future__ import annotations

import os
import sys
from typing import Any

import numpy as np

try:  # zarr's own classes, only to recognise the codecs; nothing here calls zarr to read
    from zarr.codecs import BytesCodec, ZstdCodec
    from zarr.core.chunk_grids import RegularChunkGrid
    from zarr.core.chunk_key_encodings import DefaultChunkKeyEncoding
    from zarr.storage import LocalStore
except ImportError:  # another zarr: always read through it
    BytesCodec = ZstdCodec = RegularChunkGrid = DefaultChunkKeyEncoding = LocalStore = None  # type: ignore


class _Plan:
    """What reading one array's chunk files needs, worked out once per array."""

    __slots__ = ("folder", "separator", "dtype", "chunks", "shape", "fill", "zstd")

    def __init__(self, folder: str, separator: str, dtype: np.dtype, chunks: tuple[int, ...],
                 shape: tuple[int, ...], fill: Any, zstd: Any):
        self.folder, self.separator, self.dtype, self.chunks = folder, separator, dtype, chunks
        self.shape, self.fill, self.zstd = shape, fill, zstd


def plan(arr: Any) -> _Plan | None:
    """How to read ``arr``'s chunk files directly, or None when this module does not read it (not a
    local zarr v3 array of the layout above)."""
    if LocalStore is None:
        return None
    try:
        meta = arr.metadata
        store = arr.store_path.store
        if getattr(meta, "zarr_format", None) != 3 or not isinstance(store, LocalStore):
            return None
        if getattr(meta, "storage_transformers", ()) or not isinstance(meta.chunk_grid, RegularChunkGrid):
            return None
        enc = meta.chunk_key_encoding
        if not isinstance(enc, DefaultChunkKeyEncoding):
            return None
        codecs = tuple(meta.codecs)
        if not codecs or not isinstance(codecs[0], BytesCodec) or len(codecs) > 2:
            return None
        zstd = None
        if len(codecs) == 2:
            if not isinstance(codecs[1], ZstdCodec):
                return None
            from numcodecs import Zstd

            zstd = Zstd(level=codecs[1].level, checksum=codecs[1].checksum)
        dtype = np.dtype(arr.dtype)
        if dtype.kind not in "biuf" or dtype.hasobject:
            return None
        endian = getattr(codecs[0].endian, "value", codecs[0].endian)
        if dtype.itemsize > 1 and endian not in (None, sys.byteorder):
            return None  # stored in the other byte order: zarr swaps it, this module does not
        shape, chunks = tuple(int(n) for n in arr.shape), tuple(int(c) for c in meta.chunk_grid.chunk_shape)
        if len(shape) != len(chunks) or not shape:
            return None
        folder = os.path.join(str(store.root), *[p for p in str(arr.store_path.path).split("/") if p])
        return _Plan(folder, enc.separator, dtype, chunks, shape, meta.fill_value, zstd)
    except Exception:  # metadata of a form this module does not know: zarr reads it
        return None


def _chunk(p: _Plan, index: tuple[int, ...]) -> np.ndarray:
    """One chunk's values at its full chunk shape (the fill value when its file does not exist)."""
    name = os.path.join(p.folder, "c" + "".join(p.separator + str(i) for i in index)) if p.separator == "/" \
        else os.path.join(p.folder, "c" + p.separator + p.separator.join(str(i) for i in index))
    try:
        with open(name, "rb") as fh:
            raw = fh.read()
    except FileNotFoundError:
        return np.full(p.chunks, p.fill, dtype=p.dtype)
    data = p.zstd.decode(raw) if p.zstd is not None else raw
    want = int(np.prod(p.chunks)) * p.dtype.itemsize
    if len(data) != want:
        raise ValueError(f"chunk file {name} decodes to {len(data)} bytes, expected {want}")
    return np.frombuffer(data, dtype=p.dtype).reshape(p.chunks)


def read_rows(p: _Plan, first: int, rows: int) -> np.ndarray:
    """The values of ``rows`` rows of chunks (along axis 0) from row ``first`` on, as ``arr[a:b]`` gives
    them; raises on a chunk file that cannot be decoded (the caller then reads each chunk alone)."""
    import itertools

    c0 = p.chunks[0]
    a, b = first * c0, min((first + rows) * c0, p.shape[0])
    out = np.empty((b - a, *p.shape[1:]), dtype=p.dtype)
    grid = [range(first, min(first + rows, -(-p.shape[0] // c0)))]
    grid += [range(-(-n // c)) for n, c in zip(p.shape[1:], p.chunks[1:])]
    for index in itertools.product(*grid):
        lo = [i * c for i, c in zip(index, p.chunks)]
        hi = [min(s + c, n) for s, c, n in zip(lo, p.chunks, p.shape)]
        values = _chunk(p, index)
        out[(slice(lo[0] - a, hi[0] - a), *(slice(s, e) for s, e in zip(lo[1:], hi[1:])))] = \
            values[tuple(slice(0, e - s) for s, e in zip(lo, hi))]
    return out
