"""A user-defined 3-DOF model, registered without touching any kernel, goes
through the whole engine: eigenvalues vs numpy, critical friction vs the slow
reference, broadcasting; plus a model whose parameter names are the API's own
argument names (model, over, lo, hi)."""

import numpy as np
import pytest

import references as R
import squealjax as sj

CHAIN = "test-chain3"
CLASH = "test-clash"
NPOINTS = 200


def _chain_matrices(p):
    """Three masses in a chain (ground-k1-m1-k2-m2-k3-m3-kc-ground), dampers c to
    ground, and a friction (follower-force) coupling: the friction force on mass 2
    is mu times the contact force kc*x3, so K[1, 2] = -k3 - mu*kc (non-symmetric)."""
    m1, m2, m3 = p["m1"], p["m2"], p["m3"]
    k1, k2, k3, kc, c, mu = p["k1"], p["k2"], p["k3"], p["kc"], p["c"], p["mu"]
    M = sj.matrix([[m1, 0, 0], [0, m2, 0], [0, 0, m3]])
    D = sj.matrix([[c, 0, 0], [0, c, 0], [0, 0, c]])
    K = sj.matrix([[k1 + k2, -k2, 0], [-k2, k2 + k3, -k3 - mu * kc], [0, -k3, k3 + kc]])
    return M, D, K


def _chain_reference(m1, m2, m3, k1, k2, k3, kc, c, mu):
    """The same model by hand in numpy."""
    z = np.zeros(np.broadcast_shapes(*(np.shape(a) for a in (m1, m2, m3, k1, k2, k3, kc, c, mu))))
    M = R._stack([[m1 + z, z, z], [z, m2 + z, z], [z, z, m3 + z]])
    D = R._stack([[c + z, z, z], [z, c + z, z], [z, z, c + z]])
    K = R._stack([[k1 + k2 + z, -k2 + z, z], [-k2 + z, k2 + k3 + z, -k3 - mu * kc], [z, -k3 + z, k3 + kc + z]])
    return M, D, K


CHAIN_PARAMETERS = (
    sj.Parameter("m1", "kg", 1.0, "mass 1", 0.0, lower_open=True),
    sj.Parameter("m2", "kg", 1.0, "mass 2", 0.0, lower_open=True),
    sj.Parameter("m3", "kg", 1.0, "mass 3", 0.0, lower_open=True),
    sj.Parameter("k1", "N/m", 1e4, "ground spring", 0.0),
    sj.Parameter("k2", "N/m", 1e4, "spring 1-2", 0.0),
    sj.Parameter("k3", "N/m", 1e4, "spring 2-3", 0.0),
    sj.Parameter("kc", "N/m", 2e4, "contact stiffness", 0.0),
    sj.Parameter("c", "N s/m", 0.5, "damping of each mass", 0.0),
    sj.Parameter("mu", "-", 0.3, "friction coefficient", 0.0),
)


def _random_chain(rng, n, exclude=()):
    ranges = dict(
        m1=(0.5, 2), m2=(0.5, 2), m3=(0.5, 2), k1=(0.5e4, 2e4), k2=(0.5e4, 2e4), k3=(0.5e4, 2e4),
        kc=(1e4, 3e4), c=(0.0, 2.0), mu=(0.0, 3.0),
    )
    return {k: rng.uniform(a, b, n) for k, (a, b) in ranges.items() if k not in exclude}


@pytest.fixture(scope="module")
def chain():
    mdl = sj.register(
        sj.Model(
            name=CHAIN,
            title="three masses in a chain with friction coupling (test)",
            reference="tests/test_user_model.py",
            ndof=3,
            parameters=CHAIN_PARAMETERS,
            matrices=_chain_matrices,
        )
    )
    try:
        yield mdl
    finally:
        sj.unregister(CHAIN)


@pytest.fixture(scope="module")
def clash():
    """One DOF whose parameter names are the API's own argument names:
    M = [[model]], D = [[over - lo]], K = [[hi]]: unstable for lo > over."""
    mdl = sj.register(
        sj.Model(
            name=CLASH,
            title="1-DOF oscillator with clashing parameter names (test)",
            reference="tests/test_user_model.py",
            ndof=1,
            parameters=(
                sj.Parameter("model", "kg", 1.0, "mass", 0.0, lower_open=True),
                sj.Parameter("over", "N s/m", 2.0, "damping", 0.0),
                sj.Parameter("lo", "N s/m", 0.0, "negative damping", 0.0),
                sj.Parameter("hi", "N/m", 100.0, "stiffness", 0.0),
            ),
            matrices=lambda p: (
                sj.matrix([[p["model"]]]),
                sj.matrix([[p["over"] - p["lo"]]]),
                sj.matrix([[p["hi"]]]),
            ),
        )
    )
    try:
        yield mdl
    finally:
        sj.unregister(CLASH)


def test_registered_by_name(chain):
    assert sj.model(CHAIN) is chain
    assert CHAIN in {m.name for m in sj.models()}
    assert chain.defaults["kc"] == 2e4
    with pytest.raises(sj.ParameterError, match=f"a model named '{CHAIN}' is already registered; pass replace=True"):
        sj.register(chain)
    assert sj.register(chain, replace=True) is chain
    with pytest.raises(sj.ParameterError, match=f"model '{CHAIN}' has no parameter 'k4'; valid names: m1, m2, m3, k1"):
        sj.eigenvalues(CHAIN, k4=1.0)


def test_eigenvalues_match_numpy(chain):
    rng = np.random.default_rng(1)
    p = _random_chain(rng, NPOINTS)
    lam = sj.eigenvalues(CHAIN, **p)
    assert lam.shape == (NPOINTS, 6) and lam.dtype == np.complex128
    assert np.all(np.diff(lam.real, axis=-1) <= 0)
    ref = R.eigvals_scipy(R.state_matrix(*_chain_reference(**p)))
    scale = np.abs(ref).max(-1)
    # same argument as tests/test_eigenvalues.py: backward error ~eps ||B||, kappa < 1e5
    assert np.all(R.match_distance(lam, ref) <= 1e-10 * scale)
    # by the model object as well as by name, and via least_stable / is_stable
    np.testing.assert_array_equal(sj.eigenvalues(chain, **p), lam)
    ls = sj.least_stable(CHAIN, **p)
    np.testing.assert_array_less(np.abs(ls.growth_rate - ref.real.max(-1)), 1e-10 * scale)
    A = R.state_matrix(*_chain_reference(**p))
    np.testing.assert_array_equal(sj.is_stable(CHAIN, **p), ~R.unstable(A))
    assert 0.1 < sj.is_stable(CHAIN, **p).mean() < 0.9


def test_critical_friction_matches_slow_reference(chain):
    rng = np.random.default_rng(2)
    n = NPOINTS // 2
    p = _random_chain(rng, n, exclude=("mu",))
    lo, hi = 0.0, 2.5
    res = sj.critical_result(CHAIN, "mu", lo, hi, **p)

    def state(x):
        return R.state_matrix(*_chain_reference(**{k: np.broadcast_to(v, x.shape) for k, v in p.items()}, mu=x))

    value, status, _ = R.critical(state, lo, hi, n)
    np.testing.assert_array_equal(res.status, status)
    assert 0 < np.mean(status == sj.Status.CROSSING) < 1 and np.any(status == sj.Status.STABLE)
    ok = status == sj.Status.CROSSING
    np.testing.assert_allclose(res.value[ok], value[ok], rtol=1e-9)  # as in tests/test_critical.py
    assert np.all(np.isnan(res.value[~ok]))


def test_user_model_broadcasting(chain):
    mu = np.array([[0.5], [1.5], [2.5]])
    c = np.array([[0.0, 0.5, 1.0, 2.0]])
    lam = sj.eigenvalues(CHAIN, mu=mu, c=c)
    assert lam.shape == (3, 4, 6)
    crit = sj.critical(CHAIN, "kc", 1e3, 1e5, mu=mu, c=c)
    assert crit.shape == (3, 4)
    for i in range(3):
        for j in range(4):
            one = sj.eigenvalues(CHAIN, mu=float(mu[i, 0]), c=float(c[0, j]))
            np.testing.assert_allclose(lam[i, j], one, rtol=0, atol=8 * R.EPS * np.abs(one).max())


def test_unregister_removes_it():
    mdl = sj.register(
        sj.Model(name="test-temporary", title="t", reference="t", ndof=3, parameters=CHAIN_PARAMETERS,
                 matrices=_chain_matrices)
    )
    assert sj.model("test-temporary") is mdl
    sj.unregister("test-temporary")
    with pytest.raises(sj.UnknownModelError, match="unknown model 'test-temporary'"):
        sj.model("test-temporary")
    sj.unregister("test-temporary")  # removing twice is harmless


def test_parameter_names_equal_to_api_arguments(clash):
    """The API's own arguments are positional-only, so a model may have parameters
    called model, over, lo and hi and still take all of them as keywords."""
    lam = sj.eigenvalues(CLASH, model=1.0, over=2.0, lo=0.5, hi=100.0)
    np.testing.assert_allclose(np.sort_complex(lam), np.sort_complex(np.roots([1.0, 1.5, 100.0])), rtol=1e-13)
    assert sj.is_stable(CLASH, model=1.0, over=2.0, lo=0.5, hi=100.0)
    assert not sj.is_stable(CLASH, model=1.0, over=2.0, lo=2.5, hi=100.0)
    # search over the parameter called "lo" while giving the one called "over"
    crit = sj.critical(CLASH, "lo", 0.0, 10.0, model=1.0, over=2.0, hi=100.0)
    np.testing.assert_allclose(crit, 2.0, rtol=1e-9)  # unstable as soon as lo > over
    res = sj.critical_result(CLASH, "over", 0.0, 5.0, model=2.0, lo=1.0, hi=50.0)
    assert res.status == sj.Status.UNSTABLE_AT_LO and res.value == 0.0
    with pytest.raises(sj.ParameterError, match=r"^'lo' is searched over \(over='lo'\)"):
        sj.critical(CLASH, "lo", 0.0, 10.0, lo=1.0)
