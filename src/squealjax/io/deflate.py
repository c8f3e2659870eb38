"""Whole storage chunks of a shuffle + deflate dataset, encoded here instead of by HDF5
(and of an unfiltered one, handed over as they are).

HDF5's deflate filter calls zlib's ``compress2`` at the dataset's level, whose
default strategy searches hash chains for repeated strings. A stability map's
float64 values, byte-shuffled, are two or three planes of exponent and leading
mantissa bytes (long runs) and five or six nearly random planes, where that
search finds almost nothing: measured on the benchmark's 10^6-point critical
map (8 MB), level 1 takes ~100 ms of CPU for 4.43 MB, while zlib's
run-length strategy (``Z_RLE``: matches at distance 1 only, no search) takes
~49 ms for 5.01 MB. In a sweep that time comes out of the kernels, which keep
both cores busy.

Any deflate stream inflates the same way, whatever strategy made it, so a chunk
encoded here (shuffle, then ``Z_RLE`` deflate in the zlib format that HDF5's
filter writes) and stored with ``write_direct_chunk`` reads back through
HDF5's own filter pipeline in every tool (h5py, h5dump, netCDF-C, MATLAB):
the file format does not change. zlib also releases the GIL while it deflates,
which HDF5's filter, under h5py's global lock, does not allow others to use.

Each byte plane is its own run of deflate blocks, so each gets what suits
it: a plane of nearly random bytes (a map's trailing mantissa bytes) is
copied into stored blocks, which zlib's run-length pass would emit as well,
after ~6 us a kilobyte of looking for runs that are not there; every other
plane is run-length deflated, by a compressor of its own (no match reaches
into another plane). Measured on the benchmark's 10^6-point critical map,
its ``critical`` dataset's 16 storage chunks, shuffled beforehand: 37-39 ms
of deflate as one run-length stream a chunk, 16-18 ms so; 5.00 MB either way
(and 37-58 against 13-19 ms for the whole of :func:`encoded_chunks`, with
the cheaper plane test of :func:`incompressible`).

Where the ``isal`` package is installed (a dependency of squealjax on the
platforms it has wheels for), a chunk is instead shuffled and deflated in one
call of Intel's ISA-L (``isal_zlib.compress`` at level 1, GIL released), whose
deflate finds the runs without zlib's search and is fast on random bytes too.
On the same map's three datasets (16 storage chunks each, quiet machine,
best of 20): ``critical`` (float64, 8 MB) 13.3-14.1 ms of CPU against
13.9-14.5 ms for the zlib path above, ``changes`` (int32, 4 MB, long runs)
1.7 against 12.5-13.1 ms, ``status`` (int8, 1 MB) 0.17 against 2.9 ms; 4.56
MB in all against 5.01 MB (:data:`ENCODER` says which is used). A sweep of
that map (2 cores) then costs what an uncompressed one does (best of 8,
alternating fresh processes: 94.4-94.8 ms against 92.6-94.3 ms uncompressed
and 97-118 ms with the zlib path). Both are standard zlib
streams; a file does not tell which encoder wrote it.

Only whole storage chunks are written this way (a hyperslab that starts on a
chunk boundary on every axis and ends on one or at the dataset's edge); a
chunk that extends past the edge is padded with the fill value, as HDF5 itself
stores edge chunks. :func:`encoded_chunks` returns ``None`` for any other
region or pipeline, and the caller then writes through h5py.
"""

from __future__ import annotations

import itertools
import struct
import zlib
from dataclasses import dataclass

import h5py
import numpy as np

try:  # Intel ISA-L's deflate (see the module's docstring); zlib where it is not installed
    from isal import isal_zlib as _isal_zlib
except ImportError:  # pragma: no cover - the platforms without isal wheels
    _isal_zlib = None

__all__ = ["AVAILABLE_ENCODERS", "ENCODER", "ENCODERS", "ISAL_LEVEL", "ZLIB_LEVEL", "ZLIB_STRATEGY", "Storage", "deflated",
           "deflated_zlib", "direct_deflate", "direct_raw", "encoded_chunks", "incompressible", "shuffled"]

#: The deflate encoders :func:`deflated` knows, and the ones installed here.
ENCODERS = ("isal", "zlib")
AVAILABLE_ENCODERS = ("isal", "zlib") if _isal_zlib is not None else ("zlib",)
#: The encoder :func:`deflated` uses by default: ISA-L where the ``isal``
#: package is installed (half the CPU time of the zlib path on a critical map's
#: three datasets, ~9% smaller), else zlib.
ENCODER = AVAILABLE_ENCODERS[0]
#: ISA-L's level (0-3): 1 and 2 measured alike on a critical map (8.8 / 9.2 ms
#: for 8 MB, 4.55 / 4.51 MB), 3 slower (15 ms), 0 larger (5.5 MB).
ISAL_LEVEL = 1

#: zlib's level and strategy for the chunks encoded here (the level hardly
#: matters with ``Z_RLE``; 1 as the sweep file's ``gzip`` filter is declared).
ZLIB_LEVEL = 1
ZLIB_STRATEGY = zlib.Z_RLE
#: The zlib format's two header bytes for level 1 (RFC 1950: deflate, a
#: 32 KB window, "fastest" level, header check bits; no preset dictionary).
ZLIB_HEADER = b"\x78\x01"
#: An empty final block (fixed Huffman codes, end-of-block only): what zlib
#: emits on finishing a stream that has nothing pending.
FINAL_BLOCK = zlib.compressobj(ZLIB_LEVEL, zlib.DEFLATED, -zlib.MAX_WBITS).flush()
#: The largest stored block (RFC 1951: a 16-bit length).
STORED_BLOCK = 0xFFFF
#: A plane shorter than this is always run-length deflated (testing it would
#: cost about what deflating it does).
MIN_TESTED_PLANE = 4096
#: A byte plane is stored when fewer than this fraction of its bytes repeat
#: the one before (run-length deflate matches nothing else) and its byte
#: entropy is at least :data:`STORED_ENTROPY` bits (Huffman codes could save
#: at most 8 minus it): deflating it would save ~2% at most.
STORED_REPEATS = 0.01
STORED_ENTROPY = 7.9
#: The entropy is estimated from about this many of a plane's bytes.
ENTROPY_SAMPLE = 4096


#: The filters of the sweep file's ``gzip``, in HDF5's order.
DEFLATE_PIPELINE = [h5py.h5z.FILTER_SHUFFLE, h5py.h5z.FILTER_DEFLATE]


def _filters(ds: h5py.Dataset) -> list[int] | None:
    """The filter pipeline of a chunked dataset of plain values (None otherwise)."""
    if ds.chunks is None or ds.dtype.hasobject:
        return None
    plist = ds.id.get_create_plist()
    return [plist.get_filter(i)[0] for i in range(plist.get_nfilters())]


def direct_deflate(ds: h5py.Dataset) -> bool:
    """Whether ``ds``'s filter pipeline is exactly shuffle then deflate (the
    sweep file's ``gzip``), so that :func:`encoded_chunks` encodes its chunks."""
    return _filters(ds) == DEFLATE_PIPELINE


def direct_raw(ds: h5py.Dataset) -> bool:
    """Whether ``ds`` is chunked without any filter (the sweep file's
    ``none``): its chunks are then their values' bytes, which
    :func:`encoded_chunks` hands over as they are (h5py's own write of a
    region costs ~0.2 ms of selection under its lock, a write of the chunk
    ~20 us)."""
    return _filters(ds) == []


def shuffled(block: np.ndarray) -> bytes:
    """HDF5's shuffle filter: byte ``j`` of every element, for ``j`` in order
    (a no-op for one-byte elements)."""
    flat = np.ascontiguousarray(block)
    return flat.view(np.uint8).reshape(-1, flat.dtype.itemsize).T.tobytes()


def incompressible(plane: np.ndarray) -> bool:
    """Whether run-length deflate could save at most ~2% of the 1-D uint8
    array ``plane`` (see :data:`STORED_REPEATS`): it then is stored.

    The entropy is that of an evenly spaced sample of :data:`ENTROPY_SAMPLE`
    to twice as many bytes (counting all of a 64 KB plane costs ~90 us, more
    than the test saves): an estimate from fewer bytes is biased low (by
    ~0.05 bits for 4096 uniform ones), so it only ever errs towards deflating."""
    n = plane.size
    if n < MIN_TESTED_PLANE or np.count_nonzero(plane[1:] == plane[:-1]) >= STORED_REPEATS * n:
        return False
    sample = plane[:: max(1, n // ENTROPY_SAMPLE)]
    counts = np.bincount(sample, minlength=256)
    p = counts[counts > 0] * (1.0 / sample.size)
    return float(-(p * np.log2(p)).sum()) >= STORED_ENTROPY


def deflated(block: np.ndarray, encoder: str | None = None) -> bytes:
    """``block`` shuffled (:func:`shuffled`) and deflated in the zlib format,
    what HDF5's shuffle then deflate filters store, by ``encoder`` (one of
    :data:`AVAILABLE_ENCODERS`; default :data:`ENCODER`)."""
    encoder = ENCODER if encoder is None else encoder
    if encoder == "isal":
        if _isal_zlib is None:
            raise ValueError("deflate encoder 'isal' needs the isal package (pip install isal); "
                             f"available here: {', '.join(AVAILABLE_ENCODERS)}")
        return _isal_zlib.compress(shuffled(block), ISAL_LEVEL)
    if encoder != "zlib":
        raise ValueError(f"unknown deflate encoder {encoder!r}; valid: {', '.join(ENCODERS)}")
    return deflated_zlib(block)


def deflated_zlib(block: np.ndarray) -> bytes:
    """:func:`deflated` by zlib: each byte plane stored
    where it is :func:`incompressible`, else run-length deflated by a
    compressor of its own and ended by a sync flush (byte aligned, not
    final), so that the planes' blocks follow one another in one stream."""
    data = shuffled(block)
    itemsize = np.dtype(block.dtype).itemsize
    planes = np.frombuffer(data, dtype=np.uint8).reshape(itemsize, -1)
    size = planes.shape[1]
    out = [ZLIB_HEADER]
    for j, plane in enumerate(planes):
        if incompressible(plane):
            raw = memoryview(data)[j * size : (j + 1) * size]  # joined below, not copied twice
            for i in range(0, size, STORED_BLOCK):
                piece = raw[i : i + STORED_BLOCK]
                # BFINAL 0 and BTYPE 00 in the first byte (already byte
                # aligned after the previous plane's flush), then LEN, NLEN
                out += [b"\x00" + struct.pack("<HH", len(piece), len(piece) ^ 0xFFFF), piece]
        else:
            deflate = zlib.compressobj(ZLIB_LEVEL, zlib.DEFLATED, -zlib.MAX_WBITS, 8, ZLIB_STRATEGY)
            out += [deflate.compress(plane), deflate.flush(zlib.Z_SYNC_FLUSH)]
    out += [FINAL_BLOCK, struct.pack(">I", zlib.adler32(data))]
    return b"".join(out)


@dataclass(frozen=True)
class Storage:
    """What :func:`encoded_chunks` needs of a dataset (reading each from
    h5py costs ~15 us under its lock: a writer keeps this per dataset);
    ``deflate``: its chunks are shuffled and deflated (:func:`direct_deflate`),
    else stored as they are (:func:`direct_raw`)."""

    shape: tuple[int, ...]
    chunks: tuple[int, ...]
    dtype: np.dtype
    fill: object
    deflate: bool = True

    @classmethod
    def direct(cls, ds: h5py.Dataset) -> Storage | None:
        """``ds``'s storage where its chunks are encoded here (it is
        :func:`direct_deflate` or :func:`direct_raw`), else None."""
        filters = _filters(ds)
        if filters not in (DEFLATE_PIPELINE, []):
            return None
        return cls(tuple(ds.shape), tuple(ds.chunks), ds.dtype, ds.fillvalue, filters == DEFLATE_PIPELINE)

    @classmethod
    def of(cls, ds: h5py.Dataset) -> Storage:
        """:meth:`direct`, for a dataset that must be one of those."""
        storage = cls.direct(ds)
        if storage is None:
            raise ValueError(f"{ds.name}: chunks of its filter pipeline are written by HDF5, not encoded here")
        return storage


def encoded_chunks(ds: h5py.Dataset | Storage, start: tuple[int, ...], values: np.ndarray):
    """The storage chunks of ``ds`` that the hyperslab at ``start`` of
    ``values``' shape covers, encoded: ``[(chunk offset, bytes)]``, or ``None``
    where the hyperslab does not cover whole chunks (then write it through
    h5py). ``values`` is cast to the dataset's dtype; ``ds`` (or the dataset
    it describes) must satisfy :func:`direct_deflate` or :func:`direct_raw`."""
    storage = ds if isinstance(ds, Storage) else Storage.of(ds)
    shape, chunks, dtype = storage.shape, storage.chunks, storage.dtype
    values = np.asarray(values, dtype=dtype)
    if values.ndim != len(shape):
        return None
    stop = tuple(a + n for a, n in zip(start, values.shape))
    for a, b, n, c in zip(start, stop, shape, chunks):
        if not (0 <= a < b <= n) or a % c or (b % c and b != n):
            return None
    out = []
    for offset in itertools.product(*(range(a, b, c) for a, b, c in zip(start, stop, chunks))):
        block = values[tuple(slice(o - a, min(o + c, b) - a) for o, a, b, c in zip(offset, start, stop, chunks))]
        if block.shape != chunks:  # past the dataset's edge: pad as HDF5 does
            padded = np.full(chunks, storage.fill, dtype=dtype)
            padded[tuple(slice(0, n) for n in block.shape)] = block
            block = padded
        out.append((offset, deflated(block) if storage.deflate else block.tobytes()))
    return out
