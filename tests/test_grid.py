"""Chunking the grid into hyperslabs, and the parameter values of each chunk."""

import math

import numpy as np
import pytest

from squealjax.errors import SpecError
from squealjax.sweep.expr import Expression
from squealjax.sweep.grid import (
    check_chunk_values,
    check_grid,
    chunk_at,
    chunk_capacity,
    chunk_layout,
    chunk_points,
    count_chunks,
    derived_names,
    evaluate_on_grid,
    iter_chunks,
    pad_points,
)
from squealjax.sweep.spec import parse_spec

CASES = [
    ((1,), 1),
    ((7,), 3),  # 1-D, last chunk shorter
    ((7,), 100),  # larger than the grid
    ((5, 4), 4),  # exactly one row per chunk
    ((5, 4), 9),  # two rows per chunk, remainder
    ((5, 4), 3),  # smaller than the last axis
    ((5, 4), 1),
    ((3, 4, 5), 7),  # smaller than the last axis
    ((3, 4, 5), 20),
    ((3, 4, 5), 45),  # split on axis 1, runs of 2 rows
    ((3, 4, 5), 61),  # split on axis 0
    ((3, 4, 5), 10_000),
    ((2, 1, 3, 1), 2),
    ((2, 3, 2, 5), 13),
]


@pytest.mark.parametrize(("shape", "chunk_size"), CASES)
def test_chunks_cover_every_point_exactly_once_in_c_order(shape, chunk_size):
    chunks = chunk_layout(shape, chunk_size)
    assert count_chunks(shape, chunk_size) == len(chunks)
    assert list(iter_chunks(shape, chunk_size)) == chunks
    hits = np.zeros(shape, dtype=int)
    flat = np.arange(math.prod(shape)).reshape(shape)
    offset = 0
    for i, c in enumerate(chunks):
        assert c.index == i
        assert chunk_at(shape, chunk_size, i) == c
        assert len(c.slices) == len(shape)
        assert all(s.step is None and 0 <= s.start < s.stop <= n for s, n in zip(c.slices, shape, strict=True))
        assert c.shape == tuple(s.stop - s.start for s in c.slices)
        assert c.size == math.prod(c.shape) <= chunk_size
        assert c.size <= chunk_capacity(shape, chunk_size) <= chunk_size
        hits[c.slices] += 1
        # each chunk is the contiguous flat range [offset, offset + size), chunks in order
        assert c.offset == offset
        np.testing.assert_array_equal(flat[c.slices].ravel(), np.arange(offset, offset + c.size))
        offset += c.size
    assert offset == math.prod(shape)
    assert (hits == 1).all()
    assert max(c.size for c in chunks) == chunk_capacity(shape, chunk_size)


def test_layout_follows_the_rule():
    # split axis is the outermost whose inner block fits: here axis 1 (inner block 5 <= 12 < 20)
    chunks = chunk_layout((3, 4, 5), 12)
    assert chunks[0].slices == (slice(0, 1), slice(0, 2), slice(0, 5))
    assert chunks[1].slices == (slice(0, 1), slice(2, 4), slice(0, 5))
    assert chunks[2].slices == (slice(1, 2), slice(0, 2), slice(0, 5))
    assert len(chunks) == 6
    # chunk_size below the last axis: runs along the last axis
    chunks = chunk_layout((2, 5), 2)
    assert [c.slices[1] for c in chunks[:3]] == [slice(0, 2), slice(2, 4), slice(4, 5)]
    assert chunks[3].slices == (slice(1, 2), slice(0, 2))
    # larger than the grid: one chunk
    (only,) = chunk_layout((3, 4, 5), 10**6)
    assert only.slices == (slice(0, 3), slice(0, 4), slice(0, 5)) and only.size == 60


def test_count_is_cheap_for_huge_grids():
    shape = (10_000, 10_000, 3)  # 3e8 points
    n = count_chunks(shape, 65536)
    assert n == 5000  # inner block 30 000 points fits: runs of 2 on axis 0
    last = chunk_at(shape, 65536, n - 1)
    assert last.offset + last.size == math.prod(shape)
    with pytest.raises(IndexError):
        chunk_at(shape, 65536, n)


@pytest.mark.parametrize(("shape", "chunk_size"), [((0, 3), 4), ((3,), 0), ((3,), 2.5), ((-1,), 3), ((3,), True)])
def test_bad_layout_arguments(shape, chunk_size):
    with pytest.raises(SpecError, match=r"must be (positive integers|a positive integer)"):
        count_chunks(shape, chunk_size)


SPEC = """\
model = "vonwagner"
chunk_size = 7
[params]
d = 8.0
[axes]
mu = { start = 0.1, stop = 1.0, num = 4 }
k  = { start = 1e5, stop = 2e7, num = 3, scale = "log" }
r  = { values = [0.10, 0.12, 0.13] }
[derived]
k_t = "1e6 * N0 / 100"
N0 = "1800 / mu"
[plot]
contours = "2*mu*r*N0"
"""


def test_chunk_points_match_meshgrid_and_derived_values():
    spec = parse_spec(SPEC)
    assert derived_names(spec) == ("N0", "k_t")
    grids = np.meshgrid(*(a.values for a in spec.axes), indexing="ij")
    seen = 0
    for chunk in iter_chunks(spec.shape, spec.chunk_size):
        pts = chunk_points(spec, chunk)
        assert list(pts) == ["mu", "k", "r", "N0", "k_t"]
        for name, g in zip(spec.axis_names, grids, strict=True):
            assert pts[name].dtype == np.float64 and pts[name].shape == (chunk.size,)
            np.testing.assert_array_equal(pts[name], g[chunk.slices].ravel())
        np.testing.assert_allclose(pts["N0"], 1800 / pts["mu"], rtol=1e-15)
        np.testing.assert_allclose(pts["k_t"], 1e6 * (1800 / pts["mu"]) / 100, rtol=1e-15)
        check_chunk_values(spec, pts)
        seen += chunk.size
    assert seen == spec.size
    check_grid(spec)


def test_derived_use_params_defaults_and_dependent_defaults():
    spec = parse_spec(
        'model = "vonwagner"\n[params]\nh = 0.03\n[axes]\nTheta = { values = [0.1, 0.2] }\n'
        '[derived]\nd = "h * 100 + r"\nk = "1e6 * Phi"\n'
    )
    pts = chunk_points(spec, chunk_at(spec.shape, spec.chunk_size, 0))
    np.testing.assert_allclose(pts["d"], [3.0 + 0.13, 3.0 + 0.13])  # param h, default r
    np.testing.assert_allclose(pts["k"], [2e5, 4e5])  # Phi follows Theta (2*Theta), not its default


def test_constant_derived_is_broadcast_to_the_chunk():
    spec = parse_spec('model = "vonwagner"\n[axes]\nmu = { start = 0.1, stop = 0.2, num = 3 }\n[derived]\nd = "2 + 3"\n')
    pts = chunk_points(spec, chunk_at(spec.shape, 100, 0))
    np.testing.assert_array_equal(pts["d"], [5.0, 5.0, 5.0])
    assert pts["d"].flags.c_contiguous


@pytest.mark.parametrize(
    ("formula", "match"),
    [
        ("1800 / (mu - 0.55)", r"derived\.N0 = '1800 / \(mu - 0\.55\)' gives N0 = -4000 N, which is outside its "
                               r"physical range \[0, inf[\])], at the grid point mu = 0\.1, k = 100000, r = 0\.1"),
        ("1800 / (mu - 0.1)", r"derived\.N0 = .* gives N0 = inf N, which is not finite, at the grid point mu = 0\.1,"),
        ("sqrt(0.3 - mu)", r"gives N0 = nan N, which is not finite, at the grid point mu = 0\.4, k = 100000"),
    ],
)
def test_check_chunk_values_names_the_parameter_point_and_bound(formula, match):
    spec = parse_spec(SPEC.replace('"1800 / mu"', f'"{formula}"'), source="bad.toml")
    with pytest.raises(SpecError, match=match) as info:
        check_grid(spec)
    assert str(info.value).startswith("bad.toml: ")


def test_evaluate_on_grid_for_plot_contours():
    spec = parse_spec(SPEC)
    mu, k, r = np.meshgrid(*(a.values for a in spec.axes), indexing="ij")
    torque = evaluate_on_grid(spec, spec.plot.contours)
    assert torque.shape == spec.shape
    np.testing.assert_allclose(torque, 2 * mu * r * (1800 / mu), rtol=1e-15)
    part = evaluate_on_grid(spec, Expression.parse("mu * k", ("mu", "k")), (slice(1, 3), slice(0, 1), slice(None)))
    np.testing.assert_allclose(part, (mu * k)[1:3, 0:1, :], rtol=1e-15)


def test_pad_points_repeats_the_last_point():
    padded = pad_points({"mu": np.array([1.0, 2.0]), "k": np.array([3.0, 4.0])}, 4)
    np.testing.assert_array_equal(padded["mu"], [1.0, 2.0, 2.0, 2.0])
    np.testing.assert_array_equal(padded["k"], [3.0, 4.0, 4.0, 4.0])
    with pytest.raises(ValueError, match="smaller size"):
        pad_points({"mu": np.ones(5)}, 4)
