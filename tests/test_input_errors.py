"""Every input error is raised before anything is traced, as a squealjax error
whose message names the offending value and what is valid (messages pinned)."""

import re

import numpy as np
import pytest

import squealjax as sj

VW_NAMES = "h, r, Theta, Phi, k_t, d_t, k, d, N0, mu, Omega"


def _raises(exc, message):
    return pytest.raises(exc, match="^" + re.escape(message) + "$")


# -- unknown names ----------------------------------------------------------
@pytest.mark.parametrize(
    "call",
    [
        lambda: sj.eigenvalues("nope"),
        lambda: sj.least_stable("nope"),
        lambda: sj.is_stable("nope"),
        lambda: sj.critical("nope", "mu", 0.0, 1.0),
        lambda: sj.model("nope"),
    ],
)
def test_unknown_model_lists_valid_models(call):
    with pytest.raises(sj.UnknownModelError, match=r"^unknown model 'nope'; valid models: (.+, )?hoffmann, popp, popp-preload, shin, vonwagner(, .+)?$"):
        call()


def test_unknown_model_error_is_a_key_error_with_a_plain_message():
    with pytest.raises(KeyError) as info:
        sj.model("vonWagner")
    assert str(info.value).startswith("unknown model 'vonWagner'; valid models: ")
    assert isinstance(info.value, sj.SquealjaxError)


@pytest.mark.parametrize("fn", [sj.eigenvalues, sj.least_stable, sj.is_stable])
def test_unknown_parameter_lists_valid_names(fn):
    with _raises(sj.ParameterError, f"model 'vonwagner' has no parameter 'omega'; valid names: {VW_NAMES}"):
        fn("vonwagner", omega=10.0)


def test_unknown_parameter_in_critical():
    with _raises(sj.ParameterError, "model 'shin' has no parameter 'mu'; valid names: m1, m2, c1, c2, k1, k2, N, alpha"):
        sj.critical("shin", "N", 0.0, 1.0, mu=0.3)


def test_unknown_over_lists_valid_names():
    with _raises(sj.ParameterError, f"model 'vonwagner' has no parameter 'omega'; valid names: {VW_NAMES}"):
        sj.critical("vonwagner", "omega", 1.0, 10.0)


def test_over_also_given_as_parameter():
    msg = "'Omega' is searched over (over='Omega'), so it cannot also be given as a parameter; remove it"
    with _raises(sj.ParameterError, msg):
        sj.critical("vonwagner", "Omega", 1.0, 10.0, Omega=3.0)
    with _raises(sj.ParameterError, msg):
        sj.critical_result("vonwagner", "Omega", 1.0, 10.0, Omega=np.array([3.0, 4.0]))


# -- physical bounds ----------------------------------------------------------
@pytest.mark.parametrize(
    "model, name, value, unit",
    [
        ("hoffmann", "m", 0.0, "kg"),
        ("hoffmann", "m", -1.0, "kg"),
        ("shin", "m1", -0.5, "kg"),
        ("shin", "m2", 0.0, "kg"),
        ("popp", "m", 0.0, "kg"),
        ("popp", "J", 0.0, "kg m^2"),
        ("popp-preload", "J", -1e-4, "kg m^2"),
        ("vonwagner", "Theta", -1.0, "kg m^2"),
        ("vonwagner", "Theta", 0.0, "kg m^2"),
        ("vonwagner", "Phi", 0.0, "kg m^2"),
        ("vonwagner", "r", 0.0, "m"),
        ("vonwagner", "h", -0.02, "m"),
        ("vonwagner", "Omega", 0.0, "rad/s"),
        ("vonwagner", "Omega", -5.0, "rad/s"),
    ],
)
def test_non_positive_mass_inertia_radius_speed(model, name, value, unit):
    msg = f"parameter {name!r} of model {model!r} = {value!r} {unit} is outside its physical range (0, inf)"
    with _raises(sj.ParameterError, msg):
        sj.eigenvalues(model, **{name: value})
    with _raises(sj.ParameterError, msg):
        sj.is_stable(model, **{name: value})


def test_out_of_range_element_of_an_array_is_named():
    with _raises(sj.ParameterError, "parameter 'r' of model 'vonwagner' = -0.1 m is outside its physical range (0, inf)"):
        sj.eigenvalues("vonwagner", r=np.array([0.1, 0.2, -0.1, 0.0]))


def test_negative_stiffness_and_friction():
    with _raises(sj.ParameterError, "parameter 'k' of model 'vonwagner' = -1.0 N/m is outside its physical range [0, inf)"):
        sj.eigenvalues("vonwagner", k=-1.0)
    with _raises(sj.ParameterError, "parameter 'mu' of model 'hoffmann' = -0.1 - is outside its physical range [0, inf)"):
        sj.is_stable("hoffmann", mu=-0.1)


def test_zero_stiffness_and_damping_are_allowed():
    assert np.all(np.isfinite(sj.eigenvalues("vonwagner", d=0.0, d_t=0.0, k=0.0)))


def test_omega_non_positive_in_a_search_range():
    with _raises(sj.ParameterError, "lo of the search over 'Omega' = 0.0 rad/s is outside its physical range (0, inf)"):
        sj.critical("vonwagner", "Omega", 0.0, 10.0)
    with _raises(sj.ParameterError, "lo of the search over 'Omega' = -1.0 rad/s is outside its physical range (0, inf)"):
        sj.critical_result("vonwagner", "Omega", -1.0, 10.0)
    with _raises(sj.ParameterError, "hi of the search over 'alpha1' = 4.0 rad is outside its physical range [-3.14159, 3.14159]"):
        sj.critical("hoffmann", "alpha1", 0.0, 4.0)


# -- range ------------------------------------------------------------------
@pytest.mark.parametrize("lo, hi", [(10.0, 1.0), (10.0, 10.0)])
def test_lo_not_below_hi(lo, hi):
    with _raises(sj.ParameterError, f"lo must be less than hi, got lo={lo!r} >= hi={hi!r}"):
        sj.critical("vonwagner", "Omega", lo, hi)


def test_lo_hi_not_numbers():
    with _raises(sj.ParameterError, "lo and hi must be numbers, got lo='a', hi=10"):
        sj.critical("vonwagner", "Omega", "a", 10)


@pytest.mark.parametrize("lo, hi", [(np.nan, 10.0), (1.0, np.inf), (-np.inf, 1.0)])
def test_lo_hi_not_finite(lo, hi):
    with _raises(sj.ParameterError, f"lo and hi must be finite, got lo={float(lo)!r}, hi={float(hi)!r}"):
        sj.critical("shin", "alpha", lo, hi)


# -- non-finite values ---------------------------------------------------------
@pytest.mark.parametrize("value, shown", [(np.nan, "nan"), (np.inf, "inf"), (-np.inf, "-inf"),
                                          (np.array([0.3, np.nan]), "nan"), ([0.1, 0.2, np.inf], "inf")])
def test_non_finite_values(value, shown):
    msg = f"parameter 'mu' of model 'vonwagner' must be finite, got {shown}"
    for call in (
        lambda: sj.eigenvalues("vonwagner", mu=value),
        lambda: sj.least_stable("vonwagner", mu=value),
        lambda: sj.is_stable("vonwagner", mu=value),
        lambda: sj.critical("vonwagner", "Omega", 1.0, 10.0, mu=value),
    ):
        with _raises(sj.ParameterError, msg):
            call()


def test_not_a_number():
    with _raises(sj.ParameterError, "parameter 'mu' of model 'vonwagner' must be a number or an array of numbers, got 'abc'"):
        sj.eigenvalues("vonwagner", mu="abc")


# -- shapes -----------------------------------------------------------------
def test_shapes_that_do_not_broadcast():
    msg = (
        "parameter arrays of model 'vonwagner' do not broadcast together (mu: (3,), N0: (4,)); "
        "give arrays of equal shape, or shapes numpy can broadcast (e.g. (n, 1) with (1, m))"
    )
    with _raises(sj.ParameterError, msg):
        sj.eigenvalues("vonwagner", mu=np.ones(3) * 0.5, N0=np.ones(4) * 1e3)
    with _raises(sj.ParameterError, msg):
        sj.critical("vonwagner", "Omega", 1.0, 10.0, mu=np.ones(3) * 0.5, N0=np.ones(4) * 1e3)
    with pytest.raises(sj.ParameterError, match=r"do not broadcast together \(mu: \(2, 3\), N0: \(2,\)\)"):
        sj.is_stable("vonwagner", mu=np.full((2, 3), 0.5), N0=np.full(2, 1e3))


# -- settings ----------------------------------------------------------------
def test_bad_options():
    with _raises(sj.ParameterError, "chunk_size must be a positive integer, got 0"):
        sj.Options(chunk_size=0)
    # more indicators may be registered later: pin the start of the list
    with pytest.raises(sj.ParameterError, match=r"^unknown method 'fast'; valid: 'auto', 'eigenvalues'"):
        sj.Options(method="fast")
    with _raises(sj.ParameterError, "scan_points must be an integer in [2, 1048576], got 1"):
        sj.Search(scan_points=1)
    with _raises(sj.ParameterError, "scan_points must be an integer in [2, 1048576], got 2097152"):
        sj.Search(scan_points=1 << 21)
    with _raises(sj.ParameterError, "rtol must be in (0, 1e-2), got 0.5"):
        sj.Search(rtol=0.5)
    with _raises(sj.ParameterError, "spacing must be 'auto', 'log' or 'linear', got 'geo'"):
        sj.Search(spacing="geo")


def test_errors_are_value_errors_and_squealjax_errors():
    with pytest.raises(ValueError):
        sj.eigenvalues("vonwagner", Omega=-1.0)
    with pytest.raises(sj.SquealjaxError):
        sj.critical("vonwagner", "Omega", 2.0, 1.0)


@pytest.mark.parametrize("function", ["is_stable", "eigenvalues", "least_stable"])
def test_large_arrays_are_checked_inside_the_kernel_with_the_same_messages(function):
    # the fast paths check arrays of more than PYTHON_CHECK_MAX_SIZE elements
    # in the kernel's loop and then report the first bad value exactly as
    # Model.check_value does
    from squealjax import analysis

    n = analysis.PYTHON_CHECK_MAX_SIZE + 100
    good = np.linspace(1e6, 1e7, n)
    cases = [
        ({"k": np.r_[good, -1.0]}, "'k' of model 'vonwagner' = -1.0 N/m is outside its physical range [0, inf)"),
        ({"mu": np.r_[np.full(n, 0.5), np.nan]}, "'mu' of model 'vonwagner' must be finite, got nan"),
        ({"Omega": np.r_[np.inf, np.ones(n)]}, "'Omega' of model 'vonwagner' must be finite, got inf"),
    ]
    call = getattr(sj, function)
    for params, message in cases:
        with pytest.raises(sj.ParameterError) as info:
            call("vonwagner", **params)
        assert message in str(info.value)
    # the reference path checks before computing, with the same message
    with pytest.raises(sj.ParameterError, match="outside its physical range"):
        getattr(sj.Options(method="eigenvalues"), function)("vonwagner", k=np.r_[good[:100], -1.0])
    if function == "is_stable":
        assert sj.is_stable("vonwagner", k=good).shape == good.shape


def test_large_arrays_of_a_critical_search_are_checked_by_its_pre_pass_before_any_scan(monkeypatch):
    # the two-DOF search's constant-sign pre-pass checks arrays of more than
    # PYTHON_CHECK_MAX_SIZE elements in its loop: the same messages as
    # Model.check_value, raised before a scan kernel is started; where the
    # pre-pass does not apply (Hoffmann's model) Python checks them first
    from squealjax import analysis
    from squealjax.kernels import batching, critical_hurwitz

    n = analysis.PYTHON_CHECK_MAX_SIZE + 100
    good_k, good_mu = np.linspace(1e6, 1e7, n + 1), np.full(n + 1, 0.5)
    started = []
    evaluate = batching.evaluate

    def recording(point_fn, *args, **kwargs):
        started.append(point_fn.__name__)
        return evaluate(point_fn, *args, **kwargs)

    monkeypatch.setattr(batching, "evaluate", recording)
    cases = [
        (dict(k=np.r_[good_k[:n], -1.0], mu=good_mu),
         "'k' of model 'vonwagner' = -1.0 N/m is outside its physical range [0, inf)"),
        (dict(k=good_k, mu=np.r_[good_mu[:n], np.nan]), "'mu' of model 'vonwagner' must be finite, got nan"),
    ]
    for params, message in cases:
        with pytest.raises(sj.ParameterError) as info:
            sj.critical_result("vonwagner", "Omega", 1e-2, 1e4, **params)
        assert message in str(info.value)
    assert started == ["constant_sign_checked"] * 2  # no scan kernel ran
    assert not set(started) & {k.__name__ for k in critical_hurwitz.SCAN_KERNELS.values()}
    started.clear()
    with pytest.raises(sj.ParameterError, match="'k1' of model 'hoffmann' = -1.0 N/m is outside its physical range"):
        sj.critical("hoffmann", "mu", 0.0, 1.0, k1=np.r_[np.full(n, 1.0), -1.0])
    assert started == []


def test_small_arrays_and_scalars_are_checked_before_anything_is_compiled():
    # a bad value in a small call gets its error at once, not after a first
    # compilation of the kernel (several seconds)
    from compile_count import counting_compiles

    with counting_compiles() as compiles:
        for function in ("is_stable", "eigenvalues", "least_stable"):
            with pytest.raises(sj.ParameterError, match="'c1' of model 'popp' = -1.0 N/m is outside"):
                getattr(sj, function)("popp", c1=np.r_[np.full(300, 1e5), -1.0], mu=np.full(301, 0.4))
            with pytest.raises(sj.ParameterError, match="'m1' of model 'shin' = 0.0 kg is outside"):
                getattr(sj, function)("shin", m1=0.0, N=np.linspace(1.0, 50.0, 17))
    assert compiles == []


@pytest.mark.parametrize("method", ["auto", "eigenvalues"])
@pytest.mark.parametrize("size", [1, (1 << 16) + 1])  # checked in Python / in the kernel's loop
def test_values_beyond_the_magnitude_limit_are_refused(method, size):
    # k = 1e150 N/m overflowed the quartic's coefficients into NaN, which read as "stable"
    from squealjax.models._base import MAGNITUDE_LIMIT

    opts = sj.Options(method=method)
    k = np.full(size, 6e6)
    k[-1] = 1e150
    with pytest.raises(sj.ParameterError, match=r"'k' of model 'vonwagner' = 1e\+150 N/m is beyond 1e\+30"):
        opts.is_stable("vonwagner", k=k)
    with pytest.raises(sj.ParameterError, match="beyond 1e"):
        opts.critical_result("vonwagner", "Omega", 1e-2, 1e4, k=k[-1:])
    with pytest.raises(sj.ParameterError, match="beyond 1e"):
        opts.critical_result("vonwagner", "Omega", 1e-2, 2 * MAGNITUDE_LIMIT)
    assert opts.is_stable("vonwagner", k=MAGNITUDE_LIMIT).shape == ()  # the limit itself is allowed


@pytest.mark.parametrize("method", ["auto", "eigenvalues"])
def test_a_margin_that_overflows_is_an_error_not_stable(method):
    # a user model whose matrices overflow float64 within the limit: k^16
    def build(p):
        return (sj.matrix([[1.0, 0.0], [0.0, 1.0]]), sj.matrix([[0.1, 0.0], [0.0, 0.1]]),
                sj.matrix([[p["k"] ** 16, 1.0], [-1.0, p["k"]]]))

    mdl = sj.Model(name="overflow-k16", title="t", reference="test", ndof=2,
                   parameters=(sj.Parameter("k", "N/m", 2.0, "stiffness", 0.0),), matrices=build)
    opts = sj.Options(method=method)
    assert opts.is_stable(mdl, k=2.0)
    with pytest.raises(sj.ParameterError, match="no finite stability margin at 1 point.*k=1e\\+25.*overflow"):
        opts.is_stable(mdl, k=np.array([2.0, 1e25]))


def test_eigenvalues_the_closed_forms_overflow_on_come_from_lapack():
    # extreme but allowed values: the quartic's coefficients overflow, the
    # balanced state matrix does not (eigenvalues from 0 to 7.9e39 1/s)
    point = {"h": 52738563667.503265, "r": 1.4392371105915585, "Theta": 4.625452723123883e-10,
             "k_t": 1.2033854189017441e-14, "d_t": 0.010104958504656597, "k": 7969280.447293084,
             "d": 9.854498252207245, "N0": 813847424859.1088, "Omega": 85.31590089240923, "mu": 0.39718607394206606}
    ref = sj.Options(method="eigenvalues")
    lam = sj.eigenvalues("vonwagner", **point)
    assert np.isfinite(lam).all()
    np.testing.assert_array_equal(lam, ref.eigenvalues("vonwagner", **point))  # routed to LAPACK
    import references as R  # and right: scipy's geev on the matrices built by hand

    exact = R.eigvals_scipy(R.state_matrix(*R.matrices("vonwagner", {**point, "Phi": 2 * point["Theta"]})))
    assert R.match_distance(lam, exact) <= 1e-12 * np.abs(exact).max()
    ls, lr = sj.least_stable("vonwagner", **point), ref.least_stable("vonwagner", **point)
    assert np.isfinite(ls.growth_rate) and ls.growth_rate == lr.growth_rate
