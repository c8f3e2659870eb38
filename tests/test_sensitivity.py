"""Sensitivities d critical / d p (implicit function theorem + autodiff)
against central finite differences of the critical kernel."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

import squealjax as sj
from squealjax.cli import app
from squealjax.derivatives import sensitivity

# (model, over, lo, hi, parameters varied at random (relative scatter 20 %), wrt)
CASES = [
    ("vonwagner", "Omega", 1e-2, 1e4, ("k", "mu", "N0", "r", "d"), ("k", "mu", "N0", "r", "d", "Theta", "h")),
    ("hoffmann", "mu", 0.0, 2.0, ("k1", "k2", "k3"), ("k1", "k2", "k3", "alpha1", "alpha2", "m")),
    ("shin", "alpha", 0.0, 1.0, ("m1", "k1", "N"), ("m1", "m2", "c1", "c2", "k1", "k2", "N")),
    ("popp", "mu", 0.0, 2.0, ("c3", "s"), ("c1", "c3", "s", "h", "d1", "J")),
    ("popp-preload", "mu", 0.0, 2.0, ("c3", "N0"), ("c1", "c3", "s", "h", "N0")),
]


def _finite_difference(model, over, lo, hi, point, p, rel=1e-3):
    """Richardson-extrapolated central difference: truncation O(h^4) ~ 1e-12."""

    def central(h):
        up = float(sj.critical(model, over, lo, hi, **{**point, p: point[p] + h}))
        down = float(sj.critical(model, over, lo, hi, **{**point, p: point[p] - h}))
        return (up - down) / (2 * h)

    h = rel * abs(point[p])
    return (4 * central(h / 2) - central(h)) / 3


@pytest.mark.parametrize("model, over, lo, hi, varied, wrt", CASES, ids=[c[0] for c in CASES])
def test_sensitivities_match_finite_differences(model, over, lo, hi, varied, wrt):
    rng = np.random.default_rng(7)
    defaults = sj.model(model).defaults
    checked = 0
    for _ in range(3):
        point = {p: defaults[p] * rng.uniform(0.8, 1.2) for p in varied}
        if model == "vonwagner":
            point["Phi"] = 2 * 0.16  # Theta is differentiated: hold Phi fixed (the FD does too)
        res = sensitivity(model, over, lo, hi, wrt=list(wrt), **point)
        if res.status != sj.Status.CROSSING:
            continue
        full = {**{p: defaults[p] for p in wrt}, **point}
        for p in wrt:
            fd = _finite_difference(model, over, lo, hi, full, p)
            got = float(res.derivatives[p])
            # 1e-5 relative, plus the finite difference's own noise: each critical
            # value is exact to ~1e-11 relative (bisection rtol 1e-12, eigenvalue
            # rounding), which the quotient amplifies to ~1e-11 c / h = 1e-8 c / |p|.
            # It matters only for weak dependences (|dc/dp| |p| / c < 1e-3), e.g.
            # Hoffmann's mass, on which mu_crit does not depend at all.
            noise = 1e-8 * float(res.critical) / abs(full[p])
            assert abs(got - fd) <= 1e-5 * abs(fd) + noise, (p, got, fd)
        checked += 1
    assert checked >= 2


def test_no_crossing_gives_nan_and_status():
    res = sensitivity("vonwagner", "Omega", 1e-2, 1e4, wrt=["k"], k=np.array([1e5, 6e6]))
    assert res.status[0] == sj.Status.STABLE and np.isnan(res.derivatives["k"][0])
    assert res.status[1] == sj.Status.CROSSING and np.isfinite(res.derivatives["k"][1])


@pytest.mark.parametrize(
    "wrt, message",
    [(["Omega"], "cannot contain 'Omega'"), (["nope"], "no parameter 'nope'"), ([], "wrt is empty"), (["k", "k"], "twice")],
)
def test_bad_wrt(wrt, message):
    with pytest.raises(sj.ParameterError, match=message):
        sensitivity("vonwagner", "Omega", 1e-2, 1e4, wrt=wrt)


def test_cli_sensitivity_json():
    res = CliRunner().invoke(app, ["sensitivity", "vonwagner", "--over", "Omega", "--lo", "0.01", "--hi", "1e4",
                                   "--wrt", "k", "--wrt", "mu", "--json"])
    assert res.exit_code == 0, res.output
    data = json.loads(res.output)
    direct = sensitivity("vonwagner", "Omega", 1e-2, 1e4, wrt=["k", "mu"])
    assert data["derivatives"]["k"] == float(direct.derivatives["k"])
    assert data["derivatives"]["mu"] < 0  # Fig. 11: more friction, earlier squeal
