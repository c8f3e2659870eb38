"""Design optimisation (squealjax.optimize): optima against dense sweeps along the
constraint (Figs. 11 and 12), constraint accuracy, the no-crossing plateau, the
file format and every bad input."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

import squealjax as sj
from squealjax.errors import ResultFileError, SpecError, SquealjaxError
from squealjax.optimize import (
    jax_evaluate,
    latin_hypercube,
    load_problem,
    main_text,
    parse_problem,
    solve,
    write_path,
)
from squealjax.sweep.expr import Expression

pytest.importorskip("scipy")

SWEEPS = Path(__file__).resolve().parent.parent / "sweeps"
LO, HI = 1e-2, 1e4
TORQUE = 2 * 0.6 * 0.13 * 3000  # N m, the nominal braking torque of Fig. 11

FIG11 = """\
model = "vonwagner"
goal = "{goal}"
starts = 6
[design]
mu = {{ lower = {mu_lo}, upper = 1.0, start = 0.6 }}
N0 = {{ lower = 500.0, upper = 20000.0 }}
[constraints]
torque = {{ expr = "2*mu*r*N0", equals = "nominal" }}
[critical]
over = "Omega"
lo = 1e-2
hi = 1e4
"""

FIG12 = """\
model = "vonwagner"
goal = "{goal}"
starts = 6
[design]
r = {{ lower = 0.05, upper = 0.3 }}
N0 = {{ lower = 1000.0, upper = 10000.0 }}
[constraints]
rN0 = {{ expr = "r*N0", equals = 390.0 }}
[critical]
over = "Omega"
lo = 1e-2
hi = 1e4
"""


def _sweep(values) -> np.ndarray:
    """Critical values along a constraint, with 'stable up to hi' counted as hi."""
    res = sj.critical_result("vonwagner", "Omega", LO, HI, **values)
    c = np.where(res.status == sj.Status.STABLE, HI, res.value)
    return np.where(res.status == sj.Status.UNSTABLE_AT_LO, LO, c)


def _check_constraint(result, expected: float, fn) -> None:
    assert abs(fn(result.optimum) - expected) <= 1e-10 * expected
    for r in result.residuals.values():
        assert abs(r) <= 1e-10


@pytest.fixture(scope="module")
def fig11_sweep():
    mu = np.linspace(0.3, 1.0, 400)
    return mu, _sweep({"mu": mu, "N0": TORQUE / (2 * mu * 0.13)})


@pytest.fixture(scope="module")
def fig12_sweep():
    r = np.linspace(0.05, 0.3, 400)
    return r, _sweep({"r": r, "N0": 390.0 / r})


@pytest.mark.parametrize("goal", ["maximize", "minimize"])
def test_fig11_optimum_beats_the_dense_sweep(goal, fig11_sweep):
    mu, crit = fig11_sweep
    res = solve(parse_problem(FIG11.format(goal=goal, mu_lo=0.3), "fig11.toml"))
    assert res.success, res.message
    _check_constraint(res, TORQUE, lambda p: 2 * p["mu"] * 0.13 * p["N0"])
    assert res.status == sj.Status.CROSSING
    if goal == "maximize":
        assert res.objective >= crit.max() * (1 - 1e-9)
        assert res.active_bounds == {"mu": "lower"}  # less friction, more preload: quieter (Fig. 11)
        assert res.optimum["mu"] == pytest.approx(0.3, rel=1e-12)
    else:
        assert res.objective <= crit.min() * (1 + 1e-9)
        assert res.active_bounds == {"mu": "upper"}
    assert res.improvement > 0
    # the reported critical value is the one the analysis API gives at the optimum
    assert res.critical == pytest.approx(float(sj.critical("vonwagner", "Omega", LO, HI, **res.optimum)), rel=1e-11)
    assert res.objective_start == pytest.approx(float(sj.critical("vonwagner", "Omega", LO, HI)), rel=1e-11)


@pytest.mark.parametrize("goal", ["minimize", "maximize"])
def test_fig12_optimum_beats_the_dense_sweep(goal, fig12_sweep):
    r, crit = fig12_sweep
    res = solve(parse_problem(FIG12.format(goal=goal), "fig12.toml"))
    assert res.success, res.message
    _check_constraint(res, 390.0, lambda p: p["r"] * p["N0"])
    if goal == "minimize":  # the unfavourable combination: an interior minimum
        assert res.objective <= crit.min() * (1 + 1e-12)
        assert res.active_bounds == {}
        i = int(np.argmin(crit))
        assert abs(res.optimum["r"] - r[i]) <= 2 * (r[1] - r[0])
    else:  # several starts: r = 0.05 is a local maximum, r = 0.3 the global one
        assert res.objective >= crit.max() * (1 - 1e-9)
        assert res.active_bounds == {"r": "upper"}
        assert {round(s.optimum["r"], 6) for s in res.starts if s.feasible} >= {0.3}
    assert len(res.starts) == 6
    assert res.path[0].point == res.start and res.path[-1].point == res.optimum


def test_no_crossing_counts_as_hi():
    """Below mu ~ 0.25 the disk is stable up to hi: the optimiser ends on that
    plateau, reporting critical = hi and status STABLE (the documented behaviour)."""
    res = solve(parse_problem(FIG11.format(goal="maximize", mu_lo=0.1), "fig11.toml"))
    assert res.status == sj.Status.STABLE
    assert res.critical == HI and res.objective == HI
    assert "stable up to hi" in res.message
    _check_constraint(res, TORQUE, lambda p: 2 * p["mu"] * 0.13 * p["N0"])
    # and it is a genuinely stable design
    assert np.isnan(sj.critical("vonwagner", "Omega", LO, HI, **res.optimum))


def test_trust_constr_and_margin():
    text = FIG11.format(goal="maximize", mu_lo=0.3).replace(
        "starts = 6", 'starts = 2\nmethod = "trust-constr"\nobjective = "margin"\noperating = 30.0'
    )
    res = solve(parse_problem(text, "fig11.toml"))
    assert res.success, res.message
    assert res.optimum["mu"] == pytest.approx(0.3, rel=1e-12)  # snapped onto the active bound
    assert res.objective == pytest.approx(res.critical - 30.0, rel=1e-14)
    _check_constraint(res, TORQUE, lambda p: 2 * p["mu"] * 0.13 * p["N0"])


def test_shipped_examples_parse_and_the_path_file(tmp_path):
    p11 = load_problem(SWEEPS / "optimize_fig11.toml")
    p12 = load_problem(SWEEPS / "optimize_fig12.toml")
    assert p11.constraints[0].value == pytest.approx(TORQUE, rel=1e-15)
    assert p12.goal == "minimize" and p12.constraints[0].value == 390.0
    res = solve(p12)
    text = main_text(res)
    assert "optimum:" in text and "radius_preload" in text and "improvement" in text
    json.dumps(res.to_dict(), allow_nan=False)
    out = write_path(res, tmp_path / "path.h5")
    with h5py.File(out, "r") as f:
        assert np.array_equal(f["path/r"][...], [it.point["r"] for it in res.path])
        assert f["path/objective"][-1] == res.objective
        assert f["path/critical"].shape == (len(res.path),)
        assert f.attrs["problem"] == p12.text
        assert json.loads(f.attrs["optimum"]) == res.optimum
        assert bool(f.attrs["success"]) is res.success
    with pytest.raises(ResultFileError, match="already exists.*--force"):
        write_path(res, out)
    write_path(res, out, force=True)


def test_jax_evaluator_matches_numpy_and_differentiates():
    import jax

    names = ["a", "b"]
    expr = Expression.parse("sqrt(a)*exp(-b) + max(a, b, 0.5)**2 / hypot(a, b) - log10(abs(-a)) + pi*atan(b)", names)
    env = {"a": 1.7, "b": 0.4}
    assert float(jax_evaluate(expr, env)) == pytest.approx(float(expr.evaluate(env)), rel=1e-14)
    grad = jax.grad(lambda a: jax_evaluate(expr, {"a": a, "b": 0.4}))(1.7)
    h = 1e-6
    fd = (float(expr.evaluate({"a": 1.7 + h, "b": 0.4})) - float(expr.evaluate({"a": 1.7 - h, "b": 0.4}))) / (2 * h)
    assert float(grad) == pytest.approx(fd, rel=1e-7)


def test_latin_hypercube_is_deterministic_and_stratified():
    a = latin_hypercube(7, 3, 0)
    assert np.array_equal(a, latin_hypercube(7, 3, 0))
    assert not np.array_equal(a, latin_hypercube(7, 3, 1))
    assert sorted(np.floor(a[:, 1] * 7).astype(int)) == list(range(7))


# -- errors ------------------------------------------------------------------

GOOD = FIG11.format(goal="maximize", mu_lo=0.3)


@pytest.mark.parametrize(
    "old, new, match",
    [
        ("N0 = {", "foo = {", r"<t>: design\.foo: 'foo' is not a parameter of model 'vonwagner'"),
        ("start = 0.6", "start = 1.5", r"design\.mu\.start: start = 1\.5 is outside the bounds \[0\.3, 1\.0\]"),
        ("lower = 0.3", "lower = 1.0", r"design\.mu\.lower: must be less than upper, got lower = 1\.0 >= upper = 1\.0"),
        ("lower = 500.0", "lower = 5000.0", r"design\.N0\.start: missing, and the model default N0 = 3000\.0 N is outside"),
        ('goal = "maximize"', 'goal = "maximize"\nobjective = "margin"', r"<t>: operating: missing; objective = \"margin\""),
        ('goal = "maximize"', 'goal = "maximise"', r"goal: unknown goal 'maximise'"),
        ('goal = "maximize"', 'goal = "maximize"\ncolour = 1', r"<t>: colour: unknown key 'colour'"),
        ("upper = 1.0,", "upper = 1.0, step = 0.1,", r"design\.mu\.step: unknown key 'step'"),
        ('equals = "nominal"', 'equals = "nominal", tol = 1', r"constraints\.torque\.tol: unknown key"),
        ("2*mu*r*N0", "2*mu*r*N0*Omega", r"constraints\.torque\.expr: .* uses 'Omega', which is searched over"),
        ("2*mu*r*N0", "2*r*k", r"constraints\.torque\.expr: '2\*r\*k' uses no design parameter"),
        ("2*mu*r*N0", "mu.real*N0", r"constraints\.torque\.expr: .*attribute access.*is not allowed"),
        ("mu = {", "Omega = {", r"design\.Omega: 'Omega' is searched over"),
        ("starts = 6", "starts = 0", r"starts: must be an integer >= 1"),
        ("lower = 0.3", "lower = -0.3", r"design\.mu\.lower: .*outside its physical range"),
        ('over = "Omega"', 'over = "speed"', r"critical\.over: 'speed' is not a parameter"),
    ],
)
def test_bad_inputs_name_the_key(old, new, match):
    assert old in GOOD
    with pytest.raises(SpecError, match=match):
        parse_problem(GOOD.replace(old, new, 1), "<t>")


def test_params_and_design_clash():
    with pytest.raises(SpecError, match=r"design\.mu: 'mu' is given both in \[params\] and in \[design\]"):
        parse_problem(GOOD.replace("[design]", "[params]\nmu = 0.5\n[design]"), "<t>")


def test_constraint_that_cannot_be_met_within_the_bounds():
    text = GOOD.replace("upper = 20000.0", "upper = 1000.0, start = 800.0")
    problem = parse_problem(text.replace('equals = "nominal"', "equals = 468.0"), "fig11.toml")
    with pytest.raises(SpecError, match=r"fig11\.toml: constraints\.torque: constraint 'torque' cannot be met "
                                        r"within the bounds of mu in \[0\.3, 1\], N0 in \[500, 1000\]"):
        solve(problem)


def test_constraints_that_cannot_be_met_together():
    text = GOOD.replace('equals = "nominal" }', 'equals = "nominal" }\nother = { expr = "mu*N0", equals = 1000.0 }')
    problem = parse_problem(text.replace("starts = 6", "starts = 2"), "fig11.toml")
    with pytest.raises(SpecError, match=r"constraints 'torque' and 'other' cannot be met together within the bounds"):
        solve(problem)


def test_missing_file_and_missing_scipy(monkeypatch, tmp_path):
    with pytest.raises(SpecError, match="does not exist"):
        load_problem(tmp_path / "nope.toml")
    problem = parse_problem(GOOD, "<t>")
    monkeypatch.setitem(sys.modules, "scipy", None)
    monkeypatch.setitem(sys.modules, "scipy.optimize", None)
    with pytest.raises(SquealjaxError, match=r"pip install 'squealjax\[optimize\]'"):
        solve(problem)


def test_problem_is_frozen():
    problem = parse_problem(GOOD, "<t>")
    with pytest.raises(AttributeError):
        problem.goal = "minimize"  # type: ignore[misc]
    assert math.isclose(problem.nominal["N0"], 3000.0)
