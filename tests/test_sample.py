"""Scatter: reproducible sampling, its statistics, and the probability of instability."""

from __future__ import annotations

import h5py
import numpy as np
import pytest

import squealjax as sj
from squealjax.errors import SpecError
from squealjax.io.hdf5 import load
from squealjax.scatter import propensity
from squealjax.sweep import grid
from squealjax.sweep.run import run_sweep
from squealjax.sweep.spec import parse_spec

SPEC = """
model = "vonwagner"
outputs = ["critical"]
chunk_size = {chunk}
[critical]
over = "Omega"
lo = 1e-2
hi = 1e4
[sample]
n = {n}
seed = {seed}
operating = 30.0
[sample.distributions]
mu = {{ dist = "normal", mean = 0.6, std = 0.03 }}
k = {{ dist = "lognormal", mean = 6e6, std = 6e5 }}
N0 = {{ dist = "uniform", low = 2700.0, high = 3300.0 }}
"""


def spec(n=2000, seed=3, chunk=512):
    return parse_spec(SPEC.format(n=n, seed=seed, chunk=chunk))


def draws(s):
    return s.sample.draw(np.arange(s.sample.n))


def test_sampled_moments_match_the_distributions():
    x = draws(spec(n=200_000))
    n = 200_000
    # standard errors: std/sqrt(n) for the mean, ~std/sqrt(2n) for the std; 5 sigma bounds
    for name, mean, std in (("mu", 0.6, 0.03), ("k", 6e6, 6e5), ("N0", 3000.0, 600 / np.sqrt(12))):
        assert abs(x[name].mean() - mean) < 5 * std / np.sqrt(n), name
        assert abs(x[name].std() - std) < 5 * std / np.sqrt(n / 2) * 1.5, name
    assert x["N0"].min() >= 2700 and x["N0"].max() <= 3300
    assert x["k"].min() > 0
    # lognormal: log k is normal with sigma^2 = log(1 + cv^2)
    assert abs(np.log(x["k"]).std() - np.sqrt(np.log1p(0.01))) < 1e-3


def test_samples_do_not_depend_on_chunking_and_same_seed_same_file(tmp_path):
    a = run_sweep(spec(n=600, chunk=256), tmp_path / "a.h5")
    b = run_sweep(spec(n=600, chunk=200), tmp_path / "b.h5")
    c = run_sweep(spec(n=600, chunk=256), tmp_path / "c.h5")
    ra, rb, rc = load(a), load(b), load(c)
    for name in ("mu", "k", "N0"):
        np.testing.assert_array_equal(ra.samples[name], rb.samples[name])
    np.testing.assert_array_equal(ra.maps["critical"], rb.maps["critical"])
    with h5py.File(a, "r") as fa, h5py.File(c, "r") as fc:  # same seed, same spec: the same datasets
        for name in ("critical", "status", "unstable_at_operating", "samples/mu", "samples/k", "samples/N0"):
            np.testing.assert_array_equal(fa[name][...], fc[name][...])
    other = draws(spec(seed=4))
    assert not np.array_equal(other["mu"], ra.samples["mu"])


def test_probability_equals_brute_force_and_converges(tmp_path):
    s = spec(n=2000, chunk=2048)
    r = load(run_sweep(s, tmp_path / "p.h5"))
    p = propensity(r)
    x = draws(s)
    brute = ~sj.is_stable("vonwagner", Omega=30.0, **x)
    assert float(p.p_unstable) == brute.mean()
    assert p.ci_low < p.p_unstable < p.ci_high
    np.testing.assert_array_equal(r.maps["critical"], sj.critical("vonwagner", "Omega", 1e-2, 1e4, **x))
    # convergence: running estimates settle within their shrinking intervals
    running = np.cumsum(brute) / np.arange(1, brute.size + 1)
    half_width = 1.96 * np.sqrt(running * (1 - running) / np.arange(1, brute.size + 1))
    final = running[-1]
    for m in (250, 500, 1000, 2000):
        assert abs(running[m - 1] - final) <= half_width[m - 1] + 1e-12
    small = propensity(load(run_sweep(spec(n=200, chunk=2048), tmp_path / "s.h5")))
    assert (small.ci_high - small.ci_low) > (p.ci_high - p.ci_low)


def test_sample_over_an_axis_gives_a_probability_curve(tmp_path):
    text = SPEC.format(n=300, seed=1, chunk=4096).replace(
        'k = { dist = "lognormal", mean = 6e6, std = 6e5 }\n', ""
    ).replace("[critical]", '[axes]\nk = { start = 2e6, stop = 2e7, num = 6, scale = "log" }\n[critical]')
    r = load(run_sweep(parse_spec(text), tmp_path / "curve.h5"))
    assert list(r.axes) == ["k", "sample"] and r.maps["critical"].shape == (6, 300)
    p = propensity(r)
    assert p.p_unstable.shape == (6,)
    assert p.p_unstable[0] < p.p_unstable[-1]  # softer pads squeal less (Fig. 10)
    # common random numbers: every k sees the same sampled mu
    assert np.all(r.samples["mu"] == r.samples["mu"][0])


@pytest.mark.parametrize(
    "change, key",
    [
        (('std = 0.03', 'std = 0.0'), "sample.distributions.mu.std"),
        (('std = 0.03', 'std = -1.0'), "sample.distributions.mu.std"),
        (('low = 2700.0, high = 3300.0', 'low = 3300.0, high = 2700.0'), "sample.distributions.N0"),
        (('dist = "normal"', 'dist = "gauss"'), "sample.distributions.mu.dist"),
        (('mean = 0.6, std = 0.03', 'mean = 0.6'), "sample.distributions.mu.std"),
        (('mean = 6e6, std = 6e5', 'mean = -6e6, std = 6e5'), "sample.distributions.k.mean"),
        (('n = 2000', 'n = 0'), "sample.n"),
        (('mu = {', 'Omega = {'), "sample.distributions.Omega"),
        (('mu = {', 'bogus = {'), "sample.distributions.bogus"),
    ],
)
def test_bad_sample_tables_name_the_key(change, key):
    text = SPEC.format(n=2000, seed=3, chunk=512).replace(*change)
    with pytest.raises(SpecError, match=key.replace(".", r"\.")):
        parse_spec(text)


def test_samples_outside_physical_range_fail_before_running(tmp_path):
    s = parse_spec(SPEC.format(n=2000, seed=3, chunk=512).replace("std = 0.03", "std = 0.3"))
    with pytest.raises(SpecError, match=r"sample\.distributions\.mu: sample \d+ is mu = -"):
        run_sweep(s, tmp_path / "x.h5")
    assert not (tmp_path / "x.h5").exists()
    with pytest.raises(SpecError, match="sample"):
        grid.check_grid(s)


def test_more_samples_than_an_axis_may_hold_are_refused():
    with pytest.raises(SpecError, match=r"sample\.n: is 1000000000; at most 100000000 samples"):
        spec(n=1_000_000_000)
