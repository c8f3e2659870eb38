"""Laurent structure of the models and the critical kernel's Laurent scan.

* :class:`squealjax.models.laurent.Laurent` arithmetic against numbers, and
  the operations that leave Laurent polynomials raise;
* ``Model.laurent_entries`` rebuilt at random values equals ``Model.entries``
  to a few ulps for every model and parameter it accepts, and is None where a
  builder goes beyond Laurent arithmetic;
* the scan's Laurent classifier never contradicts the general one (the
  model rebuilt at every scan value), on random and near-boundary points;
* the critical kernel gives the same answers through the general scan (a
  copy of von Wagner's model that hides its structure) as through the
  Laurent scan, and both match the LAPACK search.

Tolerances: rebuilt entries are the builder's arithmetic in another order,
so they differ by a few roundings of the entry's terms: 1e-14 of the sum of
the absolute values of the terms. The two scans are both rigorous up to
their rounding bands, so any contradiction is a bug (tolerance zero).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import references as R
import squealjax as sj
from squealjax.kernels import batching, critical_hurwitz, quartic_laurent
from squealjax.models import model, unregister
from squealjax.models.laurent import Laurent, NotLaurent

MODELS = ["vonwagner", "shin", "hoffmann", "popp", "popp-preload"]
EPS = float(np.finfo(np.float64).eps)


def _value(p: Laurent, x: float) -> float:
    return sum(c * x**k for k, c in p.terms.items())


def test_laurent_arithmetic_matches_numbers():
    x = Laurent.variable()
    p = (3.0 * x + 2.0) * (x - 1.0 / x) / 4.0 - x**2 + 5.0 / (2.0 * x) ** 2 - (-x) + (+x)
    assert p.powers == (-2, -1, 0, 1, 2)
    for v in (0.3, 1.7, 25.0):
        expect = (3 * v + 2) * (v - 1 / v) / 4 - v**2 + 5 / (2 * v) ** 2 + 2 * v
        assert _value(p, v) == pytest.approx(expect, rel=1e-14)
    assert (x * 0).terms == {}  # a structural zero (a Python 0 of magnitude 0) is dropped
    assert (x - x).terms == {1: 0.0} and (x - x).mags == {1: 2.0}  # a cancelled one keeps its magnitude
    assert (x**-2).terms == {-2: 1.0} and (x**2.0).terms == {2: 1.0}
    # magnitudes bound what a coefficient was computed from; depth counts operations
    c = 1e9 * x - (1e9 - 1.0) * x
    assert c.terms == {1: 1.0} and c.mags == {1: 2e9 - 1.0} and c.depth >= 1
    assert (x * x).depth >= 1 and ((x * x) / (2.0 * x)).mags == {1: 0.5}
    # arrays (numpy and JAX) as coefficients, on either side
    q = np.array([1.0, 2.0]) * x + jnp.array([3.0, 4.0])
    np.testing.assert_array_equal(q.terms[1], [1.0, 2.0])
    np.testing.assert_array_equal(q.terms[0], [3.0, 4.0])


@pytest.mark.parametrize("bad", [
    lambda x: 1.0 / (1.0 + x),
    lambda x: x ** 0.5,
    lambda x: (1.0 + x) ** -1,
    lambda x: float(x),
    lambda x: bool(x),
    lambda x: x == 0.0,
    lambda x: x != 1.0,
    lambda x: jnp.where(x == 0, 1.0, 2.0),
])
def test_what_leaves_laurent_polynomials_raises(bad):
    with pytest.raises(TypeError):
        bad(Laurent.variable())
    assert issubclass(NotLaurent, TypeError)


def test_jax_functions_of_the_variable_raise():
    with pytest.raises(TypeError):
        jnp.sqrt(Laurent.variable())


@pytest.mark.parametrize("name", MODELS)
def test_laurent_entries_rebuild_the_model(name):
    mdl = model(name)
    rng = np.random.default_rng(11)
    p = R.random_params(name, rng, 32)
    accepted = 0
    for over in mdl.parameter_names:
        if over in mdl.dependent_defaults and over not in p:
            continue
        values, _ = mdl.resolve({k: v for k, v in p.items() if k != over}, exclude=(over,))
        full = {k: jnp.asarray(v) for k, v in values.items()}
        laurent = mdl.laurent_entries(full, over)
        if laurent is None:
            continue
        accepted += 1
        x = jnp.asarray(p[over]) if over in p else jnp.full(32, mdl.parameter(over).default)
        direct = mdl.entries({**full, over: x})
        lq = quartic_laurent.LaurentQuartic(laurent)
        rebuilt = lq.entries_at(x)
        for E, F, L in zip(direct, rebuilt, laurent):
            for e, f, poly in zip(E, F, L):
                # both within depth * eps of the exact entry, relative to its magnitude,
                # plus the rebuild's evaluation (powers and the sum over them)
                scale = sum(np.asarray(m) * np.abs(np.asarray(x)) ** k for k, m in poly.mags.items())
                allowed = (2 * poly.depth + 2 * max((abs(k) for k in poly.terms), default=0) + len(poly.terms)) * EPS
                np.testing.assert_array_less(np.abs(np.asarray(e) - np.asarray(f)), allowed * scale + 1e-300)
    if name == "hoffmann":  # its builder calls jnp.zeros_like(M): only stacked matrices do
        assert accepted == 0
    else:
        assert accepted >= 3  # the other seed models are Laurent in most of their parameters


def test_vonwagner_is_laurent_in_omega_and_structural_zeros_are_dropped():
    mdl = model("vonwagner")
    values, _ = mdl.resolve({}, exclude=("Omega",))
    (M, D, K) = mdl.laurent_entries(values, "Omega")
    assert [e.powers for e in M] == [(0,), (), (), (0,)]
    assert [e.powers for e in D] == [(-1, 0), (1,), (0, 1), (0,)]
    assert all(e.powers == (0,) for e in K)
    lq = quartic_laurent.LaurentQuartic((M, D, K))
    assert lq.powers == (-1, 0, 1, 2)
    # a2's Omega^2 term is Phi^2 (D12 D21 = -Phi^2 Omega^2, subtracted), its bound the same
    value, bound = lq.coefficients[2][2]
    assert float(value) == pytest.approx(0.32**2, rel=1e-15) and float(bound) == pytest.approx(0.32**2, rel=1e-15)
    # a1's Omega^1 term: -D12 K21 - K12 D21 = Phi (|K21| + K12): no cancellation, bound = value
    value, bound = lq.coefficients[3][1]
    assert float(value) > 0 and float(bound) == pytest.approx(float(value), rel=1e-15)
    assert lq.depth == 4  # D11: (2 r) Omega, a division, two additions


def _vonwagner_hidden(name):
    """von Wagner's model with Omega passed through exp(log(.)): the same
    matrices to rounding, but not Laurent as far as the kernel can tell."""
    base = model("vonwagner")

    def build(p):
        return base.matrices({**p, "Omega": jnp.exp(jnp.log(p["Omega"]))})

    return sj.Model(name=name, title="von Wagner, structure hidden", reference="test", ndof=2,
                    parameters=base.parameters, matrices=build, dependent_defaults=base.dependent_defaults)


def test_builders_beyond_laurent_arithmetic_give_none():
    hidden = _vonwagner_hidden("laurent-hidden-1")
    values, _ = hidden.resolve({}, exclude=("Omega",))
    assert hidden.laurent_entries(values, "Omega") is None
    assert model("vonwagner").laurent_entries(values, "Omega") is not None

    def stacked(p):  # builds its matrices without matrix(): not read as Laurent
        M = jnp.eye(2) * p["m"]
        return M, 0.1 * M, M * p["k"]

    own = sj.Model(name="laurent-stacked", title="t", reference="test", ndof=2,
                   parameters=(sj.Parameter("m", "kg", 1.0, "mass", 0.0, lower_open=True),
                               sj.Parameter("k", "N/m", 100.0, "stiffness", 0.0)),
                   matrices=stacked)
    assert own.laurent_entries({"m": 1.0}, "k") is None


def _eager_vmap(fn):
    """``vmap(fn)``, run op by op instead of compiled. The scan tests below
    unroll every scan value in Python, each the whole classifier: as one
    program that is what XLA compiles slowest (~80 s for 128 values on a
    2-core machine, a few seconds run eagerly). The classifiers' logic is the
    same either way; the compiled kernel (fused, the kernel's loops) is
    checked against the LAPACK search in test_critical_hurwitz.py and by
    the kernel tests at the end of this file."""
    return jax.vmap(fn)


def _both_scans(mdl, over, scan, p):
    def per(q):
        q = {**q}
        cl = critical_hurwitz._laurent_classifier(mdl, over, q, scan)
        assert cl is not None
        out = []
        for i in range(len(scan)):
            out += list(critical_hurwitz._classify(mdl, over, q, jnp.float64(scan[i])))
            out += list(cl(i))
        return jnp.stack(out).reshape(len(scan), 4)

    values, _ = mdl.resolve(p, exclude=(over,))
    batched = {k: jnp.asarray(np.broadcast_to(v, np.broadcast_shapes(*(u.shape for u in values.values()))))
               for k, v in values.items()}
    return np.asarray(_eager_vmap(per)(batched))


@pytest.mark.parametrize("name, over, lo, hi", [
    ("vonwagner", "Omega", 1e-2, 1e4), ("vonwagner", "k", 1e5, 1e8), ("vonwagner", "r", 0.05, 0.3),
    ("shin", "N", 0.0, 5000.0), ("popp-preload", "mu", 0.0, 2.0), ("popp", "mu", 0.0, 2.0),
])
def test_laurent_scan_never_contradicts_the_general_scan(name, over, lo, hi):
    mdl = model(name)
    rng = np.random.default_rng(12)
    p = R.random_params(name, rng, 512, exclude=(over,))
    scan = tuple(float(x) for x in sj.Search(scan_points=24).scan(lo, hi))
    flags = _both_scans(mdl, over, scan, p)
    s0, u0, s1, u1 = (flags[..., i] for i in range(4))
    assert not ((s0 & u1) | (u0 & s1)).any()
    decided = s1 | u1
    assert decided.mean() > 0.99
    assert u1.any() and s1.any()


@pytest.mark.parametrize("name, over, lo, hi, points, group", [
    ("vonwagner", "Omega", 1e-2, 1e4, 128, 16), ("vonwagner", "Omega", 1e-2, 1e4, 24, 2),
    ("vonwagner", "k", 1e5, 1e8, 40, 16), ("shin", "N", 0.0, 5000.0, 40, 4),
])
def test_a_shared_bound_decides_a_subset_of_the_per_value_scan(name, over, lo, hi, points, group, monkeypatch):
    # one rounding bound per group of values (each power's largest |x|^k over
    # the group) bounds every value's abs-sums from above, by at most
    # BOUND_LOOSENESS per term: where the grouped scan decides, it decides as
    # the per-value bound does, and it leaves open almost nothing more
    mdl = model(name)
    p = R.random_params(name, np.random.default_rng(15), 1024, exclude=(over,))
    scan = tuple(float(x) for x in sj.Search(scan_points=points).scan(lo, hi))
    decide, seen = critical_hurwitz.quartic._hurwitz_decided_by_sums, []

    def recording(c, sums, rounding):
        seen.append(jnp.stack(sums))
        return decide(c, sums, rounding)

    monkeypatch.setattr(critical_hurwitz.quartic, "_hurwitz_decided_by_sums", recording)

    def per(q):
        seen.clear()
        cl = critical_hurwitz._laurent_classifier(mdl, over, {**q}, scan)
        assert cl.size == group
        single = [cl(i) for i in range(len(scan))]
        grouped = [d for g in range(0, len(scan), cl.size)
                   for d in cl.group(g // cl.size, min(cl.size, len(scan) - g))]
        flags = jnp.array([[*single[i], *grouped[i]] for i in range(len(scan))])
        return flags, jnp.stack(seen[: len(scan)]), jnp.stack(seen[len(scan) :])

    values, _ = mdl.resolve(p, exclude=(over,))
    shape = np.broadcast_shapes(*(np.shape(v) for v in values.values()))
    batched = {k: jnp.asarray(np.broadcast_to(v, shape)) for k, v in values.items()}
    flags, sums, grouped_sums = (np.asarray(x) for x in _eager_vmap(per)(batched))
    assert (grouped_sums >= sums).all()
    assert (grouped_sums <= critical_hurwitz.BOUND_LOOSENESS * (1 + 1e-12) * sums).all()
    s1, u1, sg, ug = (flags[..., i] for i in range(4))
    assert not ((sg & ~s1) | (ug & ~u1)).any()  # grouped decisions are per-value decisions
    decided, decided_grouped = (s1 | u1).mean(), (sg | ug).mean()
    assert decided_grouped > 0.99 * decided and sg.any() and ug.any()


@pytest.mark.parametrize("points", [17, 129])
def test_grouped_scan_with_a_short_last_group_answers_as_one_bound_per_value(points, monkeypatch):
    # 17 and 129 values leave a last group shorter than the others (sizes 2
    # and 16): the kernel's results are those of the per-value scan (one
    # value a group) wherever neither flags the point
    mdl = model("vonwagner")
    p = R.random_params("vonwagner", np.random.default_rng(16), 512, exclude=("Omega",))
    values, _ = mdl.resolve(p, exclude=("Omega",))
    shape = np.broadcast_shapes(*(np.shape(v) for v in values.values()))
    batched = {k: jnp.asarray(np.broadcast_to(v, shape)) for k, v in values.items()}
    scan = tuple(float(x) for x in sj.Search(scan_points=points).scan(1e-2, 1e4))

    def run():  # a fresh jit: traced with the module's BOUND_GROUP_MAX of now
        kernel = jax.jit(jax.vmap(lambda q: critical_hurwitz.critical_point_hurwitz(
            mdl, "Omega", scan, True, 1e-12, q)))
        return [np.asarray(x) for x in kernel(batched)]

    group = critical_hurwitz._laurent_classifier(mdl, "Omega", {k: v[0] for k, v in batched.items()}, scan).size
    assert points % group != 0
    grouped = run()
    monkeypatch.setattr(critical_hurwitz, "BOUND_GROUP_MAX", 1)
    single = run()
    # the scan's answers where neither sends the point to the reference (a
    # coarse scan leaves many slow ITP brackets, flagged for the second pass)
    scanned = (grouped[3] != critical_hurwitz.FALLBACK_REFERENCE) & (single[3] != critical_hurwitz.FALLBACK_REFERENCE)
    assert scanned.mean() > 0.95
    for a, b in zip(grouped[1:3], single[1:3]):
        np.testing.assert_array_equal(a[scanned], b[scanned])
    trusted = (grouped[3] == 0) & (single[3] == 0)
    assert trusted.sum() > 100
    np.testing.assert_array_equal(grouped[0][trusted], single[0][trusted])
    assert (grouped[1] == sj.Status.CROSSING).any() and (grouped[1] == sj.Status.STABLE).any()


def test_bound_groups_follow_the_scan():
    def group(points, lo, hi, powers):
        x = np.asarray(sj.Search(scan_points=points).scan(lo, hi))
        return critical_hurwitz.bound_group({k: np.abs(v) for k, v in quartic_laurent.powers_table(powers, x).items()})

    assert group(128, 1e-2, 1e4, (-1, 0, 1, 2)) == 16  # factor 5.1 a group: 26x for x^2
    assert group(32, 1e-2, 1e4, (-1, 0, 1, 2)) == 4
    assert group(128, 1e-2, 1e4, (0,)) == critical_hurwitz.BOUND_GROUP_MAX  # nothing to loosen
    assert group(3, 1e-2, 1e4, (-1, 0, 1, 2)) == 1  # a factor 100 a step: every value its own bound
    assert group(128, 0.0, 2.0, (0, 1, 2)) == 4  # 0 counts as the first non-zero value


def test_laurent_scan_next_to_the_vonwagner_boundary():
    # scan values within 1e-4 .. 1e-8 relative of each point's crossing: no
    # contradiction anywhere; 1e-4 away always decided, 1e-6 mostly (87% of
    # 48 measured with an earlier, looser bound: the Laurent scan's band is
    # ~3x the general one's, as it allows for more roundings, see
    # quartic_laurent.LaurentQuartic.rounding; a random scan value lands this
    # close to a crossing about once in 10^6)
    rng = np.random.default_rng(13)
    p = R.random_params("vonwagner", rng, 256, exclude=("Omega",))
    res = sj.critical_result("vonwagner", "Omega", 1e-2, 1e4, **p)
    mdl = model("vonwagner")
    factors = [1 - 1e-4, 1 - 1e-6, 1 - 1e-8, 1 + 1e-8, 1 + 1e-6, 1 + 1e-4]
    decided_at_1e6 = []
    for i in np.flatnonzero(res.status == sj.Status.CROSSING)[:12]:  # one compilation each
        scan = tuple(float(res.value[i] * f) for f in factors)
        flags = _both_scans(mdl, "Omega", scan, {k: v[i : i + 1] for k, v in p.items()})[0]
        s0, u0, s1, u1 = (flags[:, j] for j in range(4))
        assert not ((s0 & u1) | (u0 & s1)).any()
        assert s1[0] and u1[-1]
        decided_at_1e6 += [s1[1], u1[4]]
    assert len(decided_at_1e6) == 24 and np.mean(decided_at_1e6) > 0.75


def test_general_scan_gives_the_laurent_scans_answers():
    hidden = sj.register(_vonwagner_hidden("laurent-hidden-2"))
    try:
        rng = np.random.default_rng(14)
        p = R.random_params("vonwagner", rng, 512, exclude=("Omega",))
        search = sj.Search()
        scan = tuple(float(x) for x in search.scan(1e-2, 1e4))
        out = {}
        for mdl in (model("vonwagner"), hidden):
            values, shape = mdl.resolve(p, exclude=("Omega",))
            static = (mdl, "Omega", scan, True, search.rtol)
            out[mdl.name] = batching.evaluate(critical_hurwitz.critical_point_hurwitz, static, values, shape, 512)
        (v1, st1, ch1, fb1), (v2, st2, ch2, fb2) = out["vonwagner"], out[hidden.name]
        np.testing.assert_array_equal(st1, st2)
        np.testing.assert_array_equal(ch1, ch2)
        keep = (fb1 == 0) & (fb2 == 0) & (st1 == sj.Status.CROSSING)
        assert keep.sum() > 100
        np.testing.assert_allclose(v1[keep], v2[keep], rtol=1e-9)
        ref = sj.Options(method="eigenvalues").critical_result(hidden, "Omega", 1e-2, 1e4, **p)
        fast = sj.critical_result(hidden, "Omega", 1e-2, 1e4, **p)
        np.testing.assert_array_equal(fast.status, ref.status)
        crossing = fast.status == sj.Status.CROSSING
        np.testing.assert_allclose(fast.value[crossing], ref.value[crossing], rtol=1e-9)
    finally:
        unregister(hidden.name)


def test_coarse_hurwitz_bound_decides_only_what_the_fine_one_decides():
    # the scan's bound (3 R + 8) eps T_S is at least the first-order bound of
    # the tier-1 test, so whatever it decides the fine test decides alike
    from squealjax.kernels import quartic

    rng = np.random.default_rng(15)
    n = 200_000
    # two complex pairs sigma_j +- i w_j, one of them lightly damped or
    # lightly unstable (|sigma| down to 1e-14 w): H3 a small difference of large terms
    w = 10.0 ** rng.uniform(-1, 3, (2, n))
    sigma = np.stack([-np.abs(rng.normal(size=n)) * w[0] * 10.0 ** rng.uniform(-3, 0, n),
                      rng.choice([-1.0, 1.0], n) * w[1] * 10.0 ** rng.uniform(-14, -1, n)])
    p, q = -2.0 * sigma, sigma**2 + w**2  # factors x^2 + p x + q
    c = np.stack([np.ones(n), p[0] + p[1], q[0] + q[1] + p[0] * p[1], p[0] * q[1] + p[1] * q[0], q[0] * q[1]])
    sums = np.abs(c) * (1.0 + rng.uniform(0, 1e3, c.shape) * (rng.uniform(size=c.shape) < 0.1))
    c, sums = tuple(jnp.asarray(x) for x in c), tuple(jnp.asarray(x) for x in sums)
    for rounding in (12.0, 60.0):
        s_coarse, u_coarse = (np.asarray(x) for x in quartic._hurwitz_decided_by_sums(c, sums, rounding))
        _, s_fine, u_fine = (np.asarray(x) for x in quartic._hurwitz_of_shifted(c, sums, rounding=rounding))
        assert not (s_coarse & ~s_fine).any() and not (u_coarse & ~u_fine).any()
        assert s_coarse.any() and u_coarse.any()
        assert (s_coarse | u_coarse).mean() > 0.9 * (s_fine | u_fine).mean()


def _user_model(name, build, parameters, **kw):
    return sj.register(sj.Model(name=name, title="test", reference="test", ndof=2, parameters=parameters,
                                matrices=build, **kw))


def test_entry_powers_that_meet_only_zeros_and_cancelling_builders():
    # K12 = x (circulatory) never reaches the quartic's powers on its own
    def circulatory(p):
        M = sj.matrix([[p["m"], 0.0], [0.0, p["m"]]])
        D = sj.matrix([[p["c"], 0.0], [0.0, p["c"]]])
        return M, D, sj.matrix([[p["k"], p["kc"]], [-p["kc"], p["k"]]])

    # K12 = x A - x B with A ~ B: the coefficient is 1, the builder's terms 1e9
    def cancelling(p):
        e = p["x"] * p["A"] - p["x"] * p["B"]
        M = sj.matrix([[1.0, 0.0], [0.0, 1.0]])
        D = sj.matrix([[p["c"], 0.0], [0.0, p["c"]]])
        return M, D, sj.matrix([[1.0, e], [-e, 1.0]])

    P = sj.Parameter
    circ = _user_model("laurent-circ", circulatory, (P("m", "kg", 1.0, "m", 0.0, lower_open=True),
                       P("c", "-", 0.1, "c", 0.0), P("k", "-", 100.0, "k", 0.0), P("kc", "-", 1.0, "kc", 0.0)))
    canc = _user_model("laurent-cancel", cancelling, (P("x", "-", 1.0, "x", 0.0, lower_open=True),
                       P("A", "-", 1e9, "a", 0.0), P("B", "-", 1e9 - 1.0, "b", 0.0), P("c", "-", 1.0, "c", 0.0)))
    try:
        cval = 1.0 + 2.0**-24  # a crossing just above x = c, where the builder rounds most
        for mdl, over, lo, hi, kw in [(circ, "kc", 0.1, 10.0, {}),
                                      (canc, "x", cval + 1.5e-8, 1.5, {"c": cval})]:
            fast = sj.critical_result(mdl, over, lo, hi, **kw)
            ref = sj.Options(method="eigenvalues").critical_result(mdl, over, lo, hi, **kw)
            assert fast.status == ref.status == sj.Status.CROSSING
            np.testing.assert_allclose(fast.value, ref.value, rtol=1e-9)
        values, _ = canc.resolve({"c": cval}, exclude=("x",))
        lq = quartic_laurent.laurent_quartic(canc, "x", values)
        assert lq is not None and float(lq.entries[2][1].mags[1]) > 1e9  # the bound sees the builder's terms
        scan = tuple(cval + k * 1e-9 for k in range(-60, 61, 3))
        flags = _both_scans(canc, "x", scan, {"c": np.array([cval])})[0]
        s0, u0, s1, u1 = (flags[:, j] for j in range(4))
        assert not ((s0 & u1) | (u0 & s1)).any()
    finally:
        unregister(circ.name)
        unregister(canc.name)


def test_a_dependent_default_beyond_laurent_arithmetic_means_the_general_scan():
    def build(p):
        M = sj.matrix([[1.0, 0.0], [0.0, 1.0]])
        D = sj.matrix([[p["c"], 0.0], [0.0, p["c"]]])
        return M, D, sj.matrix([[p["k"], p["kc"]], [-p["kc"], p["k"] + p["kc"]]])

    P = sj.Parameter
    mdl = _user_model("laurent-depdef", build, (P("k", "-", 100.0, "k", 0.0), P("kc", "-", 1.0, "kc", 0.0),
                      P("c", "-", 0.1, "c", 0.0, default_rule="0.01*sqrt(k)")),
                      dependent_defaults={"c": lambda p: 0.01 * jnp.sqrt(p["k"])})
    try:
        assert mdl.laurent_entries({"kc": jnp.float64(5.0)}, "k") is None
        assert mdl.laurent_entries({"k": jnp.float64(5.0)}, "kc") is not None
        fast = sj.critical_result(mdl, "k", 1.0, 1e4, kc=np.array([0.5, 5.0]))
        ref = sj.Options(method="eigenvalues").critical_result(mdl, "k", 1.0, 1e4, kc=np.array([0.5, 5.0]))
        np.testing.assert_array_equal(fast.status, ref.status)
        np.testing.assert_array_equal(np.isnan(fast.value), np.isnan(ref.value))
    finally:
        unregister(mdl.name)


def test_negative_powers_and_scans_reaching_zero_take_the_general_scan():
    mdl = model("vonwagner")
    values, _ = mdl.resolve({}, exclude=("Omega",))
    assert critical_hurwitz._laurent_classifier(mdl, "Omega", values, (1.0, 2.0)) is not None
    assert critical_hurwitz._laurent_classifier(mdl, "Omega", values, (0.0, 2.0)) is None  # 1/Omega at 0
    values, _ = model("shin").resolve({}, exclude=("N",))
    assert critical_hurwitz._laurent_classifier(model("shin"), "N", values, (0.0, 2.0)) is not None


def _shifted_at_points(name, over, p, scan):
    """The Laurent scan's shifted coefficients of each point, as floats."""
    mdl = model(name)
    values, _ = mdl.resolve(p, exclude=(over,))
    n = len(next(iter(p.values())))
    out = []
    for i in range(n):
        q = {k: float(np.broadcast_to(v, (n,))[i]) for k, v in values.items()}
        lq, shifted, _ = critical_hurwitz._laurent_shifted(mdl, over, q, scan)
        out.append((lq.rounding(), tuple({k: (float(v), float(b)) for k, (v, b) in c.items()} for c in shifted)))
    return out


def test_expanded_hurwitz_is_within_its_bound_of_the_exact_expansion():
    # the exact H3 of the computed c_ik, in rational arithmetic (an
    # independent expansion), against LaurentHurwitz's float64 one: each
    # coefficient within its stated bound, and the evaluation at scan values
    # within its own, on random points (damped, undamped, no friction)
    from fractions import Fraction

    rng = np.random.default_rng(21)
    p = R.random_params("vonwagner", rng, 24, exclude=("Omega",))
    p["d"][:4] = 0.0
    p["mu"][4:8] = 0.0
    scan = tuple(float(x) for x in sj.Search().scan(1e-2, 1e4))
    for rounding, shifted in _shifted_at_points("vonwagner", "Omega", p, scan):
        sign = -1.0 if next(iter(shifted[0].values()))[0] < 0 else 1.0
        signed = tuple({k: (sign * v, b) for k, (v, b) in c.items()} for c in shifted)
        hl = quartic_laurent.LaurentHurwitz(signed, rounding)
        exact = {}

        def mul(a, b):
            out = {}
            for j, x in a.items():
                for k, y in b.items():
                    out[j + k] = out.get(j + k, 0) + x * y
            return out

        c4, c3, c2, c1, c0 = ({k: Fraction(v) for k, (v, _) in c.items()} for c in signed)
        for sgn, part in ((1, mul(mul(c3, c2), c1)), (-1, mul(mul(c4, c1), c1)), (-1, mul(mul(c3, c3), c0))):
            for k, v in part.items():
                exact[k] = exact.get(k, 0) + sgn * v
        assert set(exact) == set(hl.powers)
        for k in hl.powers:
            # the float64 expansion's own rounding: well inside the stated
            # bound, which also covers the c_ik's rounding from the model
            err = abs(Fraction(float(hl.values[k])) - exact[k])
            assert err <= (hl.coefficient_rounding - 3 * rounding) * EPS * Fraction(float(hl.sums[k])), k
        for x in scan[::9]:
            value = sum(float(hl.values[k]) * x**k for k in hl.powers)
            true = float(sum(v * Fraction(x) ** k for k, v in exact.items()))
            bound = hl.evaluation_rounding * EPS * sum(float(hl.sums[k]) * x**k for k in hl.powers)
            assert abs(value - true) <= bound


def test_constant_sign_agrees_with_the_scan_and_the_lapack_search():
    # where constant_sign decides, the scan kernel says the same (stable or
    # unstable at every value, no change); the API, which skips those points'
    # scan and scans the rest on H3 alone, answers bit for bit as the H3
    # scan kernel alone on every point (with the general scan's statuses and
    # changes), and as LAPACK's search
    rng = np.random.default_rng(22)
    n = 1024
    p = R.random_params("vonwagner", rng, n, exclude=("Omega",))
    p["d"][:64] = 0.0  # undamped: c3 comes from the shift alone
    p["mu"][64:128] = 0.0  # no friction
    mdl = model("vonwagner")
    values, shape = mdl.resolve(p, exclude=("Omega",))
    search = sj.Search()
    scan = tuple(float(x) for x in search.scan(1e-2, 1e4))
    code = np.asarray(batching.evaluate(critical_hurwitz.constant_sign, (mdl, "Omega", scan), values, shape, 512))
    static = (mdl, "Omega", scan, search.is_log(1e-2, 1e4), search.rtol)
    value, status, changes, fallback = (np.asarray(x) for x in batching.evaluate(
        critical_hurwitz.critical_point_hurwitz, static, values, shape, 512))
    stable, unstable = code == critical_hurwitz.SIGN_STABLE, code == critical_hurwitz.SIGN_UNSTABLE
    assert 0.2 < stable.mean() < 0.9  # about half, as the docstring says
    assert (status[stable] == sj.Status.STABLE).all() and (changes[stable] == 0).all()
    assert (status[unstable] == sj.Status.UNSTABLE_AT_LO).all() and (changes[unstable] == 0).all()
    assert (fallback[stable | unstable] == critical_hurwitz.FALLBACK_NONE).all()
    fast = sj.critical_result(mdl, "Omega", 1e-2, 1e4, **p)
    h3 = [np.asarray(x) for x in batching.evaluate(critical_hurwitz.critical_point_hurwitz_h3, static, values,
                                                   shape, 512)]
    # the rest: later passes answer
    keep = (fallback == critical_hurwitz.FALLBACK_NONE) & (h3[3] == critical_hurwitz.FALLBACK_NONE)
    assert keep.mean() > 0.9
    np.testing.assert_array_equal(fast.status[keep], status[keep])
    np.testing.assert_array_equal(fast.changes[keep], changes[keep])
    np.testing.assert_array_equal(fast.value[keep], h3[0][keep])
    np.testing.assert_allclose(fast.value[keep], value[keep], rtol=1e-9)  # ITP's, see the next test
    ref = sj.Options(method="eigenvalues").critical_result(mdl, "Omega", 1e-2, 1e4,
                                                           **{k: v[stable | unstable] for k, v in p.items()})
    np.testing.assert_array_equal(ref.status, fast.status[stable | unstable])
    np.testing.assert_array_equal(ref.changes, 0)


@pytest.mark.parametrize("name, over, lo, hi", [
    ("vonwagner", "Omega", 1e-2, 1e4), ("vonwagner", "N0", 10.0, 3e4), ("popp", "mu", 1e-3, 2.0),
    ("popp-preload", "mu", 1e-3, 2.0),
])
def test_h3_scan_answers_as_the_general_scan(name, over, lo, hi):
    # Where constant_sign says SIGN_CHANGES (c4, c3, c1, c0 keep their signs),
    # the scan on H3 alone gives the general scan's statuses and stability
    # changes bit for bit wherever both vouch for them (only their rounding
    # bands differ, so a point may be flagged by one and not the other:
    # rarely), and its crossings to 1e-9 relative: both are the unstable end
    # of a bracket narrower than rtol = 1e-10 around the same root, or a
    # point where the value is rounding noise (up to ~2e-10 from the root
    # where the growth rate crosses flatly), found by ITP in the one and by
    # the bracket closed around H3's estimate in the other; on points it
    # does not certify (SIGN_UNKNOWN: half of Popp's), the H3 kernel flags
    # every point for the reference search instead of answering
    mdl = model(name)
    rng = np.random.default_rng(24)
    # (Popp's model over mu: 0.6% of its points are SIGN_CHANGES)
    p = R.random_params(name, rng, 4096 if name == "popp" else 1024, exclude=(over,))
    if name == "vonwagner":
        p["d"][:32] = 0.0  # undamped: c3 comes from the shift alone
    values, shape = mdl.resolve(p, exclude=(over,))
    search = sj.Search()
    scan = tuple(float(x) for x in search.scan(lo, hi))
    code = np.asarray(batching.evaluate(critical_hurwitz.constant_sign, (mdl, over, scan), values, shape, 256))
    static = (mdl, over, scan, search.is_log(lo, hi), search.rtol)
    changes = np.flatnonzero(code == critical_hurwitz.SIGN_CHANGES)
    assert changes.size >= 10
    # what SIGN_CHANGES claims, checked independently (numpy: the monic
    # quartic's coefficients from the state matrix's LAPACK eigenvalues, shifted
    # by the kernel's s = max(base(lo), base(hi)) of the references' tolerance,
    # i.e. the elementary symmetric functions of lambda_i - s): c3, c1, c0 > 0
    # at every scan value, so only H3 decides there
    point = {k: np.asarray(v)[changes] if np.ndim(v) else v for k, v in p.items()}
    defaults = {q.name: q.default for q in mdl.parameters}

    def state(x):
        return R.state_matrix(*R.matrices(name, {**point, over: np.full(changes.size, x)}, defaults))

    shift = np.maximum(R.stability_tolerance(state(scan[0])), R.stability_tolerance(state(scan[-1])))
    for x in scan:
        mu = np.linalg.eigvals(state(x)) - shift[:, None]  # roots of the shifted quartic
        c3 = -mu.sum(-1).real
        c1 = -sum(mu[:, i] * mu[:, j] * mu[:, k] for i in range(4) for j in range(i + 1, 4)
                  for k in range(j + 1, 4)).real
        c0 = np.prod(mu, axis=-1).real
        assert (c3 > 0).all() and (c1 > 0).all() and (c0 > 0).all(), x
    general, h3 = ([np.asarray(x) for x in batching.evaluate(fn, static, values, shape, 256, at=changes)]
                   for fn in (critical_hurwitz.critical_point_hurwitz, critical_hurwitz.critical_point_hurwitz_h3))
    both = (general[3] == critical_hurwitz.FALLBACK_NONE) & (h3[3] == critical_hurwitz.FALLBACK_NONE)
    # (Popp's preloaded crossings are mostly ill-conditioned: both flag them alike)
    assert np.mean(general[3] != h3[3]) <= 0.01 and both.sum() >= min(20, changes.size)
    if name == "vonwagner":  # (Popp's SIGN_CHANGES points are all stable on the range)
        assert (general[1][both] == sj.Status.CROSSING).sum() >= 20
    for g, h in zip(general[1:3], h3[1:3]):
        np.testing.assert_array_equal(h[both], g[both])
    np.testing.assert_allclose(h3[0][both], general[0][both], rtol=1e-9)
    np.testing.assert_array_equal(np.isnan(h3[0][both]), np.isnan(general[0][both]))
    unknown = np.flatnonzero(code == critical_hurwitz.SIGN_UNKNOWN)
    if unknown.size:
        fallback = np.asarray(batching.evaluate(critical_hurwitz.critical_point_hurwitz_h3, static, values, shape,
                                                256, at=unknown)[3])
        assert (fallback == critical_hurwitz.FALLBACK_REFERENCE).all()
    assert unknown.size > 100 or name != "popp"


def test_constant_sign_applies_only_where_its_proof_does():
    mdl = model("vonwagner")
    assert critical_hurwitz.constant_sign_applies(mdl, "Omega", (1.0, 2.0))
    assert not critical_hurwitz.constant_sign_applies(mdl, "Omega", (0.0, 2.0))  # 1/Omega at 0
    assert not critical_hurwitz.constant_sign_applies(model("shin"), "N", (0.0, 2.0))  # x <= 0 (Descartes)
    assert critical_hurwitz.constant_sign_applies(model("shin"), "N", (1.0, 2.0))
    # the kernel agrees: where it does not apply, it decides nothing
    values, shape = mdl.resolve({}, exclude=("Omega",))
    code = batching.evaluate(critical_hurwitz.constant_sign, (mdl, "Omega", (0.0, 2.0)), values, shape, 8)
    assert int(np.asarray(code)) == critical_hurwitz.SIGN_UNKNOWN


@pytest.mark.parametrize("name, over, lo, hi", [
    ("vonwagner", "k", 1e5, 1e8), ("vonwagner", "N0", 10.0, 3e4), ("vonwagner", "r", 0.05, 0.3),
    ("popp", "mu", 1e-3, 2.0), ("popp-preload", "mu", 1e-3, 2.0),
])
def test_constant_sign_prepass_on_other_parameters_matches_the_lapack_search(name, over, lo, hi):
    # the pre-pass decides part of these points (some unstable over the
    # whole range, for N0), and the API's answers equal LAPACK's search
    mdl = model(name)
    rng = np.random.default_rng(23)
    p = R.random_params(name, rng, 256, exclude=(over,))
    scan = tuple(float(x) for x in sj.Search().scan(lo, hi))
    assert critical_hurwitz.constant_sign_applies(mdl, over, scan)
    values, shape = mdl.resolve(p, exclude=(over,))
    code = np.asarray(batching.evaluate(critical_hurwitz.constant_sign, (mdl, over, scan), values, shape, 256))
    assert np.isin(code, (critical_hurwitz.SIGN_STABLE, critical_hurwitz.SIGN_UNSTABLE)).sum() >= 4
    fast = sj.critical_result(mdl, over, lo, hi, **p)
    ref = sj.Options(method="eigenvalues").critical_result(mdl, over, lo, hi, **p)
    np.testing.assert_array_equal(fast.status, ref.status)
    np.testing.assert_array_equal(fast.changes, ref.changes)
    crossing = fast.status == sj.Status.CROSSING
    np.testing.assert_allclose(fast.value[crossing], ref.value[crossing], rtol=1e-9)
    np.testing.assert_array_equal(np.isnan(fast.value), np.isnan(ref.value))


def test_laurent_entries_of_incomplete_parameters_is_an_error_not_none():
    # None means "not Laurent": a missing value must not read as that
    from squealjax.errors import ParameterError

    mdl = model("vonwagner")
    values, _ = mdl.resolve({}, exclude=("Omega",))
    assert mdl.laurent_entries(values, "Omega") is not None
    values.pop("d")
    with pytest.raises(ParameterError, match=r"no value for parameters \['d'\]"):
        mdl.laurent_entries(values, "Omega")
    with pytest.raises(ParameterError, match="no value for parameters"):
        mdl.laurent_entries({}, "Omega")
