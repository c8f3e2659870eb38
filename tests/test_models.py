"""The five built-in models: registry, parameters, defaults, and their M, D, K
against matrices built by hand from MODELS.md (tests/references.py)."""

import math

import jax.numpy as jnp
import numpy as np
import pytest

import references as R
import squealjax as sj

MODELS = list(R.PARAMETER_NAMES)


def test_registry_holds_the_five_models():
    names = {m.name for m in sj.models()}
    assert set(MODELS) <= names
    for name in MODELS:
        mdl = sj.model(name)
        assert mdl.name == name and mdl.ndof == 2
        assert sj.model(mdl) is mdl


@pytest.mark.parametrize("name", MODELS)
def test_parameter_names(name):
    assert sj.model(name).parameter_names == R.PARAMETER_NAMES[name]
    defaults = sj.model(name).defaults
    assert list(defaults) == list(R.PARAMETER_NAMES[name])
    assert all(isinstance(v, float) and math.isfinite(v) for v in defaults.values())
    for p in sj.model(name).parameters:
        assert p.unit and p.description


def test_vonwagner_defaults_are_the_papers():
    assert sj.model("vonwagner").defaults == pytest.approx(R.PAPER_DEFAULTS, rel=1e-15)
    assert sj.model("vonwagner").parameter("Phi").default_rule == "2*Theta"


@pytest.mark.parametrize("name", MODELS)
def test_matrices_match_hand_built(name):
    """Model.build (the only thing kernels see) vs plain numpy, on random points;
    identical formulas evaluated in float64, so equal to a few ulp."""
    rng = np.random.default_rng(1 + MODELS.index(name))
    params = R.random_params(name, rng, 300)
    M, D, K = (np.asarray(X) for X in sj.model(name).build({k: jnp.asarray(v) for k, v in params.items()}))
    Mr, Dr, Kr = R.matrices(name, params)
    for got, want in ((M, Mr), (D, Dr), (K, Kr)):
        assert got.shape == want.shape == (300, 2, 2)
        assert got.dtype == np.float64
        scale = np.max(np.abs(want), axis=(-2, -1), keepdims=True)
        assert np.all(np.abs(got - want) <= 1e-14 * scale)


@pytest.mark.parametrize("name", MODELS)
def test_defaults_match_hand_built(name):
    """At the defaults (nothing given) the eigenvalues are those of the hand-built matrices."""
    defaults = sj.model(name).defaults
    ref = R.eigvals_scipy(R.state_matrix(*R.matrices(name, {}, defaults)))
    lam = sj.eigenvalues(name)
    assert R.match_distance(lam, ref) <= 1e-12 * np.abs(ref).max()


def test_phi_follows_theta_unless_given():
    theta = np.array([0.1, 0.2, 0.3])
    follow = sj.eigenvalues("vonwagner", Theta=theta)
    explicit = sj.eigenvalues("vonwagner", Theta=theta, Phi=2 * theta)
    np.testing.assert_allclose(follow, explicit, rtol=1e-14)
    fixed = sj.eigenvalues("vonwagner", Theta=theta, Phi=np.full_like(theta, 0.32))  # explicit's program
    assert not np.allclose(fixed[[0, 2]], follow[[0, 2]], rtol=1e-6)
    # and in a critical search over Theta
    crit_follow = sj.critical("vonwagner", "Theta", 0.1, 0.3, Omega=40.0)
    crit_explicit = sj.critical("vonwagner", "Theta", 0.1, 0.3, Omega=40.0, Phi=0.32)
    ref_f, _, _ = R.critical(
        lambda x: R.state_matrix(*R.matrices("vonwagner", {"Theta": x, "Phi": 2 * x, "Omega": 40.0}, R.PAPER_DEFAULTS)),
        0.1, 0.3, 1, scan_points=400,
    )
    ref_e, _, _ = R.critical(
        lambda x: R.state_matrix(*R.matrices("vonwagner", {"Theta": x, "Phi": 0.32, "Omega": 40.0}, R.PAPER_DEFAULTS)),
        0.1, 0.3, 1, scan_points=400,
    )
    np.testing.assert_allclose(crit_follow, ref_f[0], rtol=1e-9, equal_nan=True)
    np.testing.assert_allclose(crit_explicit, ref_e[0], rtol=1e-9, equal_nan=True)


def test_popp_preload_as_printed_does_not_reduce_to_popp():
    """MODELS.md: eq. (5) with N0 = 0 differs from eq. (4) in the sign of mu*h*s
    (K22 differs by 2 c3 mu h s); both are implemented as printed."""
    p = {k: jnp.asarray(v) for k, v in sj.model("popp").defaults.items()}
    _, _, K4 = sj.model("popp").build(p)
    _, _, K5 = sj.model("popp-preload").build({**p, "N0": jnp.asarray(0.0)})
    d = sj.model("popp").defaults
    np.testing.assert_allclose(np.asarray(K5 - K4), [[0, 0], [0, 2 * d["c3"] * d["mu"] * d["h"] * d["s"]]], atol=1e-12)
    assert "sign" in sj.model("popp-preload").notes


def test_hoffmann_is_undamped():
    rng = np.random.default_rng(5)
    p = R.random_params("hoffmann", rng, 50)
    _, D, _ = sj.model("hoffmann").build({k: jnp.asarray(v) for k, v in p.items()})
    assert np.all(np.asarray(D) == 0)


# ---------------------------------------------------------------------------
# API argument names never collide with model parameter names
# ---------------------------------------------------------------------------
def _range_for(model, name):
    """A small valid search range around the default of parameter ``name``."""
    p = model.parameter(name)
    d = p.default
    lo, hi = sorted((0.9 * d, 1.1 * d)) if d != 0 else (0.0, 1.0)
    lo = max(lo, p.lower) if not p.lower_open else max(lo, p.lower + 1e-12)
    hi = min(hi, p.upper) if not p.upper_open else min(hi, p.upper - 1e-12)
    return lo, hi


@pytest.mark.parametrize("name", MODELS)
def test_every_parameter_works_as_a_keyword(name):
    """Every parameter of every model is accepted as a keyword by eigenvalues,
    is_stable and critical (over another parameter), and its default value gives
    the reference result at the defaults. (All keywords in one call: each call
    with a different set of given names would compile anew.)"""
    mdl = sj.model(name)
    defaults = mdl.defaults
    names = mdl.parameter_names
    A = R.state_matrix(*R.matrices(name, defaults))
    ref = R.eigvals_scipy(A)
    assert R.match_distance(sj.eigenvalues(name, **defaults), ref) <= 1e-12 * np.abs(ref).max()
    assert bool(sj.is_stable(name, **defaults)) == (not R.unstable(A))
    # critical over two different parameters, so every name is given as a keyword once
    for over in ("mu" if "mu" in names else "N", names[0]):
        rest = {k: v for k, v in defaults.items() if k != over}
        lo, hi = _range_for(mdl, over)
        res = sj.critical_result(name, over, lo, hi, **rest)
        value, status, _ = R.model_critical(name, over, lo, hi, {}, defaults)
        assert res.status == status[0]
        np.testing.assert_allclose(res.value, value[0], rtol=1e-9, equal_nan=True)


def test_structural_zeros_stay_out_of_the_fast_kernels_arithmetic_and_change_no_answer():
    # von Wagner's M is diag(Theta, Theta): Model.entries gives its off-diagonal
    # entries as the Python number 0, which the elementwise kernels leave out.
    # The same model with those zeros as arrays (0 * Theta) must classify as
    # it does, bit for bit, and find the same critical speeds.
    import dataclasses

    from squealjax.models._base import matrix, unregister
    from squealjax.models.vonwagner import _matrices

    vw = sj.model("vonwagner")
    M, _, _ = vw.entries(vw.resolve({})[0])
    assert M[1] == 0.0 and M[2] == 0.0 and not hasattr(M[1], "shape")
    assert hasattr(M[0], "shape")

    def dense(p):
        _, D, K = _matrices(p)
        z = jnp.asarray(p["Theta"], jnp.float64) * 0.0  # an array (a runtime value in a kernel)
        return matrix([[p["Theta"], z], [z, p["Theta"]]]), D, K

    twin = sj.register(dataclasses.replace(vw, name="vonwagner-dense-zeros", matrices=dense), replace=True)
    try:
        _compare_twins(vw, twin)
    finally:
        unregister(twin.name)


def _compare_twins(vw, twin):
    M2, _, _ = twin.entries(twin.resolve({})[0])
    assert hasattr(M2[1], "shape")
    rng = np.random.default_rng(11)
    pts = {"k": rng.uniform(2e6, 1e7, 4096), "N0": rng.uniform(500, 6000, 4096), "mu": rng.uniform(0.1, 0.9, 4096),
           "r": rng.uniform(0.08, 0.16, 4096), "Omega": rng.uniform(1.0, 100.0, 4096)}
    np.testing.assert_array_equal(sj.is_stable(vw.name, **pts), sj.is_stable(twin.name, **pts))
    crit = {k: v for k, v in pts.items() if k != "Omega"}
    a = sj.critical_result(vw.name, "Omega", 1e-2, 1e4, **crit)
    b = sj.critical_result(twin.name, "Omega", 1e-2, 1e4, **crit)
    np.testing.assert_array_equal(a.status, b.status)
    # 1e-10, the search's rtol: the same search, but a multiply-add XLA
    # contracts differently without the zero terms moves a coefficient by an
    # ulp, and the H3 scan's estimate of the crossing with it (H3's Laurent
    # coefficients are small differences of large terms: up to 3.5e-11
    # measured), so the bracket closed around it moves too
    np.testing.assert_allclose(a.value, b.value, rtol=1e-10)


def _bound_probes(lower: float, upper: float) -> np.ndarray:
    """Values at and around a parameter's bounds, and the non-finite ones."""
    big = np.finfo(np.float64).max
    probes = [np.nan, -np.nan, np.inf, -np.inf, 0.0, -0.0, 1.0, -1.0, 5e-324, -5e-324, 1e300, -1e300, big, -big]
    for bound in (lower, upper):
        if math.isfinite(bound):
            probes += [bound, np.nextafter(bound, np.inf), np.nextafter(bound, -np.inf)]
    return np.array(probes, dtype=np.float64)


def _direct(p, values):
    return np.isfinite(values) & p.contains(values)


@pytest.mark.parametrize("name", MODELS + ["bounds"])
def test_in_bounds_in_two_comparisons_equals_isfinite_and_contains(name):
    # the kernels' parameter checks (Model.in_bounds, Parameter.finite_and_contains:
    # two integer comparisons of an order-preserving key of the bits) answer as
    # numpy's isfinite and the bounds' own comparisons (Model.check_value) do,
    # for every built-in parameter and every kind of bound (open, closed,
    # infinite, at zero), eagerly and compiled: XLA's flushing of subnormals
    # to zero, under which a compiled 5e-324 > 0 is False, must not change them
    import jax

    from squealjax.models._base import Parameter

    if name == "bounds":
        params = [Parameter("x", "-", 1.0, "probe", lower, upper, lower_open=lo_open, upper_open=up_open)
                  for lower in (-math.inf, -2.0, 0.0, 1e-3) for upper in (2.0, math.inf)
                  for lo_open in (False, True) for up_open in (False, True)]
        params += [Parameter("y", "-", -1.0, "probe", -3.0, 0.0, upper_open=up_open) for up_open in (False, True)]
    else:
        params = list(sj.model(name).parameters)
    with jax.enable_x64(True):
        for p in params:
            values = _bound_probes(p.lower, p.upper)
            want = _direct(p, values)
            assert want.any() and not want.all()
            np.testing.assert_array_equal(np.asarray(p.finite_and_contains(values)), want, err_msg=p.name)
            traced = jax.jit(p.finite_and_contains)(jnp.asarray(values))
            np.testing.assert_array_equal(np.asarray(traced), want, err_msg=p.name)
        if name != "bounds":
            # every parameter at its default but one, which takes each of its probes in turn
            mdl = sj.model(name)
            rows = [(p.name, v) for p in mdl.parameters for v in _bound_probes(p.lower, p.upper)]
            point = {p.name: np.array([v if k == p.name else p.default for k, v in rows]) for p in mdl.parameters}
            want = np.all([_direct(mdl.parameter(k), v) for k, v in point.items()], axis=0)
            got = jax.jit(mdl.in_bounds)({k: jnp.asarray(v) for k, v in point.items()})
            assert want.any() and not want.all()
            np.testing.assert_array_equal(np.asarray(got), want)
