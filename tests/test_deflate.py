"""Storage chunks deflated by squealjax.io.deflate read back through HDF5's own
filter pipeline (the independent reference: h5py decodes them with HDF5's
shuffle and deflate filters), and match what HDF5 itself stores; so do the
unfiltered chunks it hands over as they are."""

from __future__ import annotations

import zlib

import h5py
import numpy as np
import pytest

from squealjax.io import deflate
from squealjax.sweep.run import run_sweep
from squealjax.sweep.spec import parse_spec

DTYPES = ["f8", "i1", "i4", "c16"]
#: Every encoder installed here (isal is a dependency where it has wheels, so
#: CI tests both; zlib is always there and is what other platforms use).
ENCODERS = list(deflate.AVAILABLE_ENCODERS)


def _values(dtype, shape, seed=0):
    rng = np.random.default_rng(seed)
    x = rng.normal(size=shape) * 1e3
    x.flat[::7] = np.nan if np.dtype(dtype).kind in "fc" else 0  # runs and specials, as in a map
    if np.dtype(dtype).kind == "c":
        return (x + 1j * rng.normal(size=shape)).astype(dtype)
    return np.nan_to_num(x).astype(dtype) if np.dtype(dtype).kind in "iu" else x.astype(dtype)


def _dataset(f, name, dtype, shape, chunks, **filters):
    fill = np.array(np.nan if np.dtype(dtype).kind in "fc" else -1).astype(dtype)
    kw = {"compression": "gzip", "compression_opts": 1, "shuffle": True} if not filters else filters
    return f.create_dataset(name, shape=shape, dtype=dtype, chunks=chunks, fillvalue=fill, **kw)


@pytest.mark.parametrize("encoder", ENCODERS)
@pytest.mark.parametrize("dtype", DTYPES)
def test_direct_chunks_read_back_through_hdf5(tmp_path, dtype, encoder, monkeypatch):
    # 37 x 23 (x 3 trailing) in 8 x 5 (x 3) chunks: edge chunks on both axes
    monkeypatch.setattr(deflate, "ENCODER", encoder)
    shape, chunks = (37, 23, 3), (8, 5, 3)
    with h5py.File(tmp_path / "a.h5", "w") as f:
        ds = _dataset(f, "x", dtype, shape, chunks)
        assert deflate.direct_deflate(ds)
        values = _values(dtype, (29, 23, 3))  # rows 8..36: to the edge; columns: all
        encoded = deflate.encoded_chunks(ds, (8, 0, 0), values)
        assert encoded is not None and len(encoded) == 4 * 5
        for offset, data in encoded:
            ds.id.write_direct_chunk(offset, data)
    with h5py.File(tmp_path / "a.h5", "r") as f:
        back = f["x"][...]
    np.testing.assert_array_equal(back[8:], values)  # NaN == NaN here
    fill = np.array(np.nan if np.dtype(dtype).kind in "fc" else -1).astype(dtype)
    np.testing.assert_array_equal(back[:8], np.full((8, 23, 3), fill, dtype=dtype))  # never written: the fill value


@pytest.mark.parametrize("dtype", DTYPES)
def test_the_shuffled_bytes_are_the_ones_hdf5_stores(tmp_path, dtype):
    # HDF5 writes an interior and an edge chunk itself; inflating its stored
    # bytes gives exactly this module's shuffle of the same (padded) block
    shape, chunks = (20, 13), (8, 5)
    values = _values(dtype, shape, seed=1)
    with h5py.File(tmp_path / "b.h5", "w") as f:
        ds = _dataset(f, "x", dtype, shape, chunks)
        ds[...] = values
        ours = dict(deflate.encoded_chunks(ds, (0, 0), values))
        for offset in [(0, 0), (16, 10)]:
            mask, stored = ds.id.read_direct_chunk(offset)
            assert mask == 0
            assert zlib.decompress(stored) == zlib.decompress(ours[offset])
        block = values[0:8, 0:5]
        assert zlib.decompress(ds.id.read_direct_chunk((0, 0))[1]) == deflate.shuffled(block)


@pytest.mark.parametrize("dtype", DTYPES)
def test_unfiltered_chunks_are_their_values_bytes_and_read_back_through_hdf5(tmp_path, dtype):
    shape, chunks = (37, 23), (8, 5)
    values = _values(dtype, (29, 23), seed=7)
    with h5py.File(tmp_path / "r.h5", "w") as f:
        fill = np.array(np.nan if np.dtype(dtype).kind in "fc" else -1).astype(dtype)
        ds = f.create_dataset("x", shape=shape, dtype=dtype, chunks=chunks, fillvalue=fill)
        storage = deflate.Storage.of(ds)
        assert not storage.deflate
        encoded = deflate.encoded_chunks(storage, (8, 0), values)
        assert len(encoded) == 4 * 5
        for offset, data in encoded:
            ds.id.write_direct_chunk(offset, data)
        # HDF5's own bytes for an edge chunk it writes itself: the same
        ds[...] = fill
        ds[8:] = values
        assert ds.id.read_direct_chunk((32, 20))[1] == dict(encoded)[(32, 20)]
    with h5py.File(tmp_path / "r.h5", "r") as f:
        np.testing.assert_array_equal(f["x"][8:], values)
        np.testing.assert_array_equal(f["x"][:8], np.full((8, 23), fill, dtype=dtype))


def test_regions_of_partial_chunks_are_left_to_hdf5(tmp_path):
    with h5py.File(tmp_path / "c.h5", "w") as f:
        ds = _dataset(f, "x", "f8", (20, 13), (8, 5))
        assert deflate.encoded_chunks(ds, (4, 0), np.zeros((8, 13))) is None  # starts inside a chunk
        assert deflate.encoded_chunks(ds, (0, 0), np.zeros((8, 7))) is None  # ends inside one, not at the edge
        assert deflate.encoded_chunks(ds, (0, 0), np.zeros((8,))) is None  # wrong rank
        assert deflate.encoded_chunks(ds, (16, 10), np.zeros((4, 3))) is not None  # the edge chunk, whole


@pytest.mark.parametrize("filters", [
    {"compression": "lzf", "shuffle": True},
    {"compression": "gzip"},  # no shuffle
    {"compression": "gzip", "shuffle": True, "fletcher32": True},
    {"chunks": True},  # chunked, no filter
])
def test_other_pipelines_are_left_to_hdf5(tmp_path, filters):
    with h5py.File(tmp_path / "d.h5", "w") as f:
        kw = dict(filters)
        chunks = kw.pop("chunks", (8, 5))
        ds = f.create_dataset("x", shape=(20, 13), dtype="f8", chunks=chunks, **kw)
        assert not deflate.direct_deflate(ds)
        # only the unfiltered one has its chunks written as they are
        assert deflate.direct_raw(ds) == (not kw)
        assert (deflate.Storage.direct(ds) is None) == bool(kw)
        contiguous = f.create_dataset("y", shape=(4,), dtype="f8")
        assert not deflate.direct_deflate(contiguous) and not deflate.direct_raw(contiguous)
        assert deflate.Storage.direct(contiguous) is None
        with pytest.raises(ValueError, match="written by HDF5"):
            deflate.Storage.of(contiguous)


SPEC = """
title = "deflate"
model = "vonwagner"
outputs = ["critical", "eigenvalues"]
chunk_size = 60

[axes]
mu = { start = 0.2, stop = 0.8, num = 11 }
N0 = { start = 1000.0, stop = 4000.0, num = 13 }

[critical]
over = "Omega"
lo = 1e-2
hi = 1e4
"""


def test_a_sweep_encodes_every_chunk_itself_and_gzip_stores_what_none_stores(tmp_path, monkeypatch):
    calls = []
    encode = deflate.encoded_chunks

    def counted(ds, start, values):
        out = encode(ds, start, values)
        calls.append(out is not None)
        return out

    monkeypatch.setattr(deflate, "encoded_chunks", counted)
    run_sweep(parse_spec(SPEC), tmp_path / "gzip.h5")
    gzip_calls = len(calls)
    run_sweep(parse_spec('compression = "none"\n' + SPEC), tmp_path / "none.h5")
    # every dataset of every chunk, in both (the chunks are aligned)
    assert gzip_calls and len(calls) == 2 * gzip_calls and all(calls)
    with h5py.File(tmp_path / "gzip.h5", "r") as g, h5py.File(tmp_path / "none.h5", "r") as n:
        names = [k for k in n if isinstance(n[k], h5py.Dataset) and n[k].ndim >= 2]
        assert {"critical", "status", "eigenvalues_re"} <= set(names)
        for name in names:
            assert g[name].compression == "gzip" and g[name].shuffle
            np.testing.assert_array_equal(g[name][...], n[name][...])


def test_a_sweep_stores_the_same_values_with_either_encoder(tmp_path, monkeypatch):
    files = {}
    for encoder in ENCODERS:
        monkeypatch.setattr(deflate, "ENCODER", encoder)
        files[encoder] = tmp_path / f"{encoder}.h5"
        run_sweep(parse_spec(SPEC), files[encoder])
    run_sweep(parse_spec('compression = "none"\n' + SPEC), tmp_path / "none.h5")
    with h5py.File(tmp_path / "none.h5", "r") as n:
        names = [k for k in n if isinstance(n[k], h5py.Dataset) and n[k].ndim >= 2]
        assert {"critical", "status", "eigenvalues_re"} <= set(names)
        for encoder, path in files.items():
            with h5py.File(path, "r") as g:
                for name in names:
                    np.testing.assert_array_equal(g[name][...], n[name][...], err_msg=f"{encoder}: {name}")
    if len(files) == 2:  # and each encoder did write its own chunks
        with h5py.File(files["isal"], "r") as a, h5py.File(files["zlib"], "r") as b:
            offset = a["critical"].id.get_chunk_info(0).chunk_offset
            assert a["critical"].id.read_direct_chunk(offset)[1] != b["critical"].id.read_direct_chunk(offset)[1]


def test_chunks_encoded_ahead_on_another_thread_are_stored_as_the_writer_stores_them(tmp_path):
    # a sweep's last group: every other chunk encoded on a second thread while
    # the writer writes the one before; the file must not differ by a byte
    from concurrent.futures import ThreadPoolExecutor

    from squealjax.io.hdf5 import ResultWriter
    from squealjax.sweep import grid
    from squealjax.sweep.run import compute_chunk, layout_for, options_for

    spec = parse_spec(SPEC)
    opts = options_for(spec)
    chunks = grid.chunk_layout(spec.shape, spec.chunk_size)
    parts = [(c.index, compute_chunk(spec, opts, grid.chunk_points(spec, c), c.shape)) for c in chunks]
    assert len(parts) >= 3
    with ResultWriter.create(tmp_path / "plain.h5", layout_for(spec)) as plain:
        for index, arrays in parts:
            plain.write(index, arrays)
        plain.finish()
    with ResultWriter.create(tmp_path / "ahead.h5", layout_for(spec)) as ahead:
        assert ahead.encode(*parts[1]) == {}  # no dataset met yet: all left to write
        ahead.write(*parts[0])
        with ThreadPoolExecutor(max_workers=1) as pool:
            encoded = [pool.submit(ahead.encode, *part) for part in parts[1:]]
            for part, future in zip(parts[1:], encoded):
                enc = future.result()
                assert set(enc) == set(part[1])  # every dataset of the chunk
                ahead.write(*part, enc)
        ahead.finish()
    with h5py.File(tmp_path / "plain.h5", "r") as p, h5py.File(tmp_path / "ahead.h5", "r") as a:
        names = [k for k in p if isinstance(p[k], h5py.Dataset) and p[k].chunks and p[k].ndim >= 2]
        assert {"critical", "status", "eigenvalues_re"} <= set(names)
        for name in names:
            ds, da = p[name], a[name]
            for i in range(ds.id.get_num_chunks()):
                info = ds.id.get_chunk_info(i)
                assert da.id.read_direct_chunk(info.chunk_offset) == ds.id.read_direct_chunk(info.chunk_offset)
            np.testing.assert_array_equal(da[...], ds[...])


def test_random_planes_are_stored_and_runs_are_deflated():
    rng = np.random.default_rng(3)
    n = 1 << 16
    assert deflate.incompressible(rng.integers(0, 256, n, dtype=np.uint8))
    # a flat histogram, but every byte repeated 4 times (a smooth map's middle byte): runs to deflate
    assert not deflate.incompressible(np.repeat(rng.permutation(256).astype(np.uint8), 4)[np.arange(n) % 1024])
    # no repeats, but 4 values (2 bits of entropy): Huffman codes halve it
    assert not deflate.incompressible(((np.arange(n) % 4) * 37).astype(np.uint8))
    assert not deflate.incompressible(rng.integers(0, 256, deflate.MIN_TESTED_PLANE - 1, dtype=np.uint8))


@pytest.mark.parametrize("dtype", DTYPES)
def test_deflated_chunks_inflate_to_the_shuffled_block_and_are_no_larger_than_one_stream(dtype):
    # 64 x 256 values: planes of 16384 bytes, the low ones random, the high ones runs
    block = _values(dtype, (64, 256), seed=4)
    rng = np.random.default_rng(5)
    block[rng.random(64) < 0.3] = block.flat[0]  # some rows of one value: runs in every plane
    data = deflate.deflated(block, "zlib")
    assert zlib.decompress(data) == deflate.shuffled(block)  # zlib's own inflate, header and checksum
    one = zlib.compressobj(deflate.ZLIB_LEVEL, zlib.DEFLATED, zlib.MAX_WBITS, 8, deflate.ZLIB_STRATEGY)
    single = one.compress(deflate.shuffled(block)) + one.flush()
    assert len(data) <= 1.01 * len(single) + 16 * np.dtype(dtype).itemsize


def test_planes_longer_than_a_stored_block_are_split_across_blocks():
    # a stored deflate block holds at most 65535 bytes: planes of 2 * 65535 + 2
    # random bytes take three blocks each, and inflate back whole
    n = 2 * deflate.STORED_BLOCK + 2
    block = np.random.default_rng(8).normal(size=n)
    planes = np.frombuffer(deflate.shuffled(block), dtype=np.uint8).reshape(8, -1)
    assert sum(map(deflate.incompressible, planes)) >= 4
    data = deflate.deflated(block, "zlib")
    assert zlib.decompress(data) == deflate.shuffled(block)
    # each stored plane: its bytes plus 5 header bytes per block, three blocks
    assert len(data) >= sum(n + 15 for p in planes if deflate.incompressible(p))


@pytest.mark.skipif("isal" not in ENCODERS, reason="the isal package is not installed")
@pytest.mark.parametrize("dtype", DTYPES)
def test_isal_chunks_inflate_to_the_shuffled_block_and_decode_like_zlibs(dtype):
    # the same bytes as the zlib path decode to, by zlib's inflate (header and
    # checksum checked): any deflate stream inflates alike
    block = _values(dtype, (64, 256), seed=9)
    data = deflate.deflated(block, "isal")
    assert zlib.decompress(data) == deflate.shuffled(block) == zlib.decompress(deflate.deflated(block, "zlib"))
    assert len(data) <= len(deflate.shuffled(block)) + 1024  # stored blocks at worst


def test_unknown_or_missing_encoders_are_refused():
    block = np.zeros(16)
    with pytest.raises(ValueError, match="unknown deflate encoder 'lz4'"):
        deflate.deflated(block, "lz4")
    if "isal" not in ENCODERS:
        with pytest.raises(ValueError, match="pip install isal"):
            deflate.deflated(block, "isal")


def test_stored_planes_read_back_through_hdf5(tmp_path):
    # chunks of 8192 float64 values: planes long enough to be tested, random low bytes stored
    shape, chunks = (64, 1024), (8, 1024)
    values = np.random.default_rng(6).normal(size=shape) * 1e3
    values[8:16] = np.nan  # a chunk of one value
    planes = np.frombuffer(deflate.shuffled(values[:8]), dtype=np.uint8).reshape(8, -1)
    assert sum(map(deflate.incompressible, planes)) >= 4  # the stored path is taken
    with h5py.File(tmp_path / "s.h5", "w") as f:
        ds = _dataset(f, "x", "f8", shape, chunks)
        for offset, data in deflate.encoded_chunks(ds, (0, 0), values):
            ds.id.write_direct_chunk(offset, data)
    with h5py.File(tmp_path / "s.h5", "r") as f:
        np.testing.assert_array_equal(f["x"][...], values)
