"""squealjax.symbolic: models derived from mechanics by Kane's method.

The shipped descriptions must reproduce the paper's printed equations
exactly (symbolic equality), the compiled models must agree with the
built-in ones, and derivations are served from the on-disk cache.
"""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

sp = pytest.importorskip("sympy")

import squealjax as sj  # noqa: E402
import squealjax.symbolic as sym  # noqa: E402
from squealjax.symbolic import (  # noqa: E402
    Contact,
    Coordinate,
    Damper,
    Description,
    DescriptionError,
    Force,
    Param,
    Particle,
    Spring,
)


@pytest.fixture(scope="module", autouse=True)
def cache_dir(tmp_path_factory):
    """Every derivation of this module caches into a fresh directory."""
    folder = tmp_path_factory.mktemp("symbolic-cache")
    old = os.environ.get("SQUEALJAX_CACHE_DIR")
    os.environ["SQUEALJAX_CACHE_DIR"] = str(folder)
    yield folder
    if old is None:
        os.environ.pop("SQUEALJAX_CACHE_DIR", None)
    else:
        os.environ["SQUEALJAX_CACHE_DIR"] = old


@pytest.fixture(scope="module")
def disk():
    return sym.wobbling_disk()


@pytest.fixture(scope="module")
def block():
    return sym.hoffmann_block()


def zero(X) -> bool:
    return sp.simplify(X) == sp.zeros(*X.shape)


# -- eq. (36) and eq. (3), term by term ------------------------------------------
def test_wobbling_disk_reproduces_eq36_term_by_term(disk):
    h, r, Theta, Phi, k_t, d_t, k, d, N0, mu, Omega = sp.symbols("h r Theta Phi k_t d_t k d N0 mu Omega")
    M = sp.Matrix([[Theta, 0], [0, Theta]])
    D = sp.Matrix([
        [mu * N0 * h**2 / (2 * r * Omega) + 2 * d * r**2 + d_t, Phi * Omega],
        [-Phi * Omega - mu * d * h * r, d_t],
    ])
    K = sp.Matrix([
        [k_t + 2 * k * r**2 + N0 * h, mu * N0 * h**2 / (2 * r)],
        [-mu * (k * h * r + 2 * N0 * r), k_t + (1 + mu**2) * N0 * h],
    ])
    assert disk.coordinates == ("q1", "q2")
    assert zero(disk.M - M)
    assert zero(disk.D - D)
    assert zero(disk.K - K)
    assert sp.simplify(disk.balance["M_A"] - 2 * mu * r * N0) == 0  # eq. (35)
    assert disk.contact_forces == {"pad1": N0, "pad2": N0}
    assert set(disk.parameters) == {"h", "r", "Theta", "Phi", "k_t", "d_t", "k", "d", "N0", "mu", "Omega"}


def test_hoffmann_block_reproduces_eq3(block):
    m, k1, k2, k3, a1, a2, mu, F_N = sp.symbols("m k1 k2 k3 alpha1 alpha2 mu F_N")
    k11 = k1 * sp.cos(a1) ** 2 + k2 * sp.cos(a2) ** 2
    k12 = k1 * sp.sin(a1) * sp.cos(a1) + k2 * sp.sin(a2) * sp.cos(a2)
    k22 = k1 * sp.sin(a1) ** 2 + k2 * sp.sin(a2) ** 2 + k3
    assert zero(block.M - sp.Matrix([[m, 0], [0, m]]))
    assert block.D == sp.zeros(2, 2)
    assert zero(block.K - sp.Matrix([[k11, k12 - mu * k3], [k12, k22]]))
    # F_N and the belt speed fix the steady state but do not enter M, D, K
    assert block.parameters == ("m", "k1", "k2", "k3", "alpha1", "alpha2", "mu")
    assert block.balance == {"F_x": -mu * F_N, "F_y": F_N}


def reduce_trig(expr, angle):
    """``expr`` as a polynomial in c = cos(angle), s = sin(angle), reduced
    modulo c**2 + s**2 - 1 (numerator only): 0 iff ``expr`` vanishes identically."""
    c, s = sp.symbols("_c _s")
    expr = sp.expand(sp.expand_trig(expr)).subs({sp.cos(angle): c, sp.sin(angle): s})
    numerator, _ = sp.fraction(sp.together(expr))
    return sp.reduced(sp.expand(numerator), [c**2 + s**2 - 1], c, s)[1]


def test_pads_at_any_angle_psi_leave_the_characteristic_polynomial_unchanged(disk):
    base = sym.wobbling_disk_description()
    contacts = tuple(
        dataclasses.replace(c, base_point=c.base_point.replace("-r*N.y", "r*(sin(psi)*N.x - cos(psi)*N.y)"))
        for c in base.contacts
    )
    assert all("psi" in c.base_point for c in contacts)
    rotated = dataclasses.replace(
        base, name="wobbling_disk_psi", contacts=contacts,
        parameters=base.parameters + (Param("psi", "rad", 0.0, "angle of the pads", -4.0, 4.0),),
    )
    dm = sym.derive(rotated)
    psi, lam = sp.Symbol("psi"), sp.Symbol("lambda")
    assert "psi" in dm.parameters  # the matrices themselves do change with psi ...
    R = sp.Matrix([[sp.cos(psi), -sp.sin(psi)], [sp.sin(psi), sp.cos(psi)]])
    for X, X0 in ((dm.M, disk.M), (dm.D, disk.D), (dm.K, disk.K)):
        assert all(reduce_trig(e, psi) == 0 for e in X - R * X0 * R.T)  # ... as R X R^T (MODELS.md)
    # ... but not the characteristic polynomial: symbolically (reduced modulo cos(psi)**2 + sin(psi)**2 = 1),
    difference = dm.characteristic_polynomial(lam) - disk.characteristic_polynomial(lam)
    assert reduce_trig(difference, psi) == 0
    # and numerically at random points
    f = sp.lambdify([lam, *dm.symbols.values()], difference / disk.characteristic_polynomial(lam), "numpy")
    rng = np.random.default_rng(3)
    for _ in range(20):
        values = [p.default * rng.uniform(0.5, 1.5) if p.default else rng.uniform(-3, 3)
                  for p in rotated.parameters]
        z = complex(rng.normal() * 100, rng.normal() * 1e4)
        assert abs(f(z, *values)) < 1e-12


# -- the compiled models ------------------------------------------------------------
def random_points(model_name: str, n: int, seed: int, exclude=()):
    """Each parameter uniformly within +-50 % of its default, inside its bounds."""
    rng = np.random.default_rng(seed)
    points = {}
    for p in sj.model(model_name).parameters:
        if p.name not in exclude:
            v = p.default * rng.uniform(0.5, 1.5, n)
            points[p.name] = np.where(p.contains(v), v, p.default)
    return points


def test_derived_wobbling_disk_equals_builtin_vonwagner(disk):
    model = disk.to_model("vonwagner-derived", register=True, replace=True)
    try:
        assert sj.model("vonwagner-derived") is model
        assert model.parameter_names == sj.model("vonwagner").parameter_names
        assert disk.compare("vonwagner") == []
        pts = random_points("vonwagner", 64, seed=1)
        a = sj.eigenvalues("vonwagner", **pts)
        b = sj.eigenvalues("vonwagner-derived", **pts)
        np.testing.assert_array_less(np.abs(a - b), 1e-12 * np.abs(a))
        # Phi follows Theta when not given, as in the built-in model
        np.testing.assert_allclose(sj.eigenvalues("vonwagner-derived", Theta=0.2),
                                   sj.eigenvalues("vonwagner", Theta=0.2), rtol=1e-12)
        pts = random_points("vonwagner", 40, seed=2, exclude=("Omega",))
        # and the default point last (one batch: a scalar call would compile
        # a program of its own for each model)
        defaults = sj.model("vonwagner").defaults
        pts = {k: np.append(v, defaults[k]) for k, v in pts.items()}
        ca = sj.critical("vonwagner", "Omega", 1e-2, 1e4, **pts)
        cb = sj.critical("vonwagner-derived", "Omega", 1e-2, 1e4, **pts)
        assert np.isfinite(ca).sum() > 20
        np.testing.assert_array_equal(np.isnan(ca), np.isnan(cb))
        ok = np.isfinite(ca)
        # the matrices agree to rounding, not bitwise; the two-DOF critical search
        # ends where the Hurwitz value is rounding noise (~1e-11 relative)
        np.testing.assert_array_less(np.abs(ca[ok] - cb[ok]), 1e-10 * ca[ok])
        # the default point: the paper's critical speed (29.77 rad/s), in both
        assert cb[-1] == pytest.approx(ca[-1], rel=1e-10) and ca[-1] == pytest.approx(29.77, abs=0.01)
    finally:
        sj.unregister("vonwagner-derived")


def test_derived_hoffmann_block_equals_builtin_hoffmann(block):
    assert block.compare("hoffmann") == []
    model = block.to_model("hoffmann-derived")
    pts = random_points("hoffmann", 32, seed=4)
    a = sj.eigenvalues("hoffmann", **pts)
    b = sj.eigenvalues(model, **pts)
    np.testing.assert_array_less(np.abs(a - b), 1e-12 * np.abs(a))
    assert float(sj.critical(model, "mu", 0.0, 5.0)) == pytest.approx(
        float(sj.critical("hoffmann", "mu", 0.0, 5.0)), rel=1e-12)


def test_generated_code_is_plain_jax(disk):
    source = disk.source()
    assert "sympy" not in source
    fn = disk._function()[1]
    for value in fn.__globals__.values():
        assert not (getattr(value, "__module__", None) or "").startswith("sympy"), value
        assert not getattr(value, "__name__", "").startswith("sympy"), value


def test_compare_lists_every_differing_term(disk):
    diffs = disk.compare("popp")
    assert any(line.startswith("K[2,1]: derived") for line in diffs)
    assert any("parameter 'Omega' enters the derived model" in line for line in diffs)
    # eqs. (23)-(24) taken literally (friction direction on the disk, not on the pads) flip
    # the friction terms of D11, D21, K12 and K21 (MODELS.md): exactly those are listed
    h, r, k, d, N0, mu, Omega, Phi = sp.symbols("h r k d N0 mu Omega Phi")
    D, K = disk.D.as_mutable(), disk.K.as_mutable()
    D[0, 0] -= 2 * mu * N0 * h**2 / (2 * r * Omega)
    D[1, 0] = -Phi * Omega + mu * d * h * r
    K[0, 1], K[1, 0] = -K[0, 1], -K[1, 0]
    slipped = dataclasses.replace(disk, D=sp.ImmutableMatrix(D), K=sp.ImmutableMatrix(K))
    diffs = [line for line in slipped.compare("vonwagner") if not line.startswith("sample point")]
    assert [line.split(":")[0] for line in diffs] == ["D[1,1]", "D[2,1]", "K[1,2]", "K[2,1]"]
    assert any(line.startswith("sample point 1: N0=") for line in slipped.compare("vonwagner"))


# -- the cache ------------------------------------------------------------------------
def test_second_derivation_is_served_from_the_cache(tmp_path):
    description = sym.hoffmann_block_description()
    count = sym.derivation_count()
    first = sym.derive(description, directory=tmp_path)
    assert not first.from_cache
    assert sym.derivation_count() == count + 1
    files = list(tmp_path.glob("*.json"))
    assert [f.stem for f in files] == [first.key] and len(first.key) == 64
    data = json.loads(files[0].read_text())
    assert data["K"][0][1].endswith("- k3*mu") and "srepr" in data
    second = sym.derive(description, directory=tmp_path)
    assert second.from_cache
    assert sym.derivation_count() == count + 1  # not re-derived
    for a, b in ((first.M, second.M), (first.D, second.D), (first.K, second.K)):
        assert a == b
    assert first.balance == second.balance
    # another description is another key; a corrupt entry is re-derived
    other = dataclasses.replace(description, notes="changed")
    assert other.key(sym.VERSION) != first.key
    files[0].write_text("{not json")
    third = sym.derive(description, directory=tmp_path)
    assert not third.from_cache and sym.derivation_count() == count + 2
    assert sym.derive(description, directory=tmp_path).from_cache


def test_shipped_disk_rederives_to_the_cached_matrices_and_uses_the_default_cache(disk, cache_dir):
    # the module fixture points the default cache at a temporary directory
    assert sym.cache_dir() == Path(cache_dir) / "symbolic"
    assert (sym.cache_dir() / f"{disk.key}.json").is_file()
    count = sym.derivation_count()
    again = sym.wobbling_disk()
    assert again.from_cache and sym.derivation_count() == count
    fresh = sym.wobbling_disk(cache=False)
    assert fresh.K == disk.K and not fresh.from_cache


# -- a user-written three-DOF model ------------------------------------------------------
def two_mass_pad() -> Description:
    P = Param
    return Description(
        name="two_mass_pad",
        title="pad and back plate on a belt (a user-written three-DOF model)",
        coordinates=(Coordinate("x1", unit="m"), Coordinate("y1", unit="m"), Coordinate("x2", unit="m")),
        parameters=(
            P("m1", "kg", 0.5, "pad mass", 0.0, lower_open=True),
            P("m2", "kg", 1.5, "back-plate mass", 0.0, lower_open=True),
            P("k0", "N/m", 4e4, "back-plate mounting", 0.0),
            P("c0", "N s/m", 2.0, "back-plate damping", 0.0),
            P("k1", "N/m", 2e4, "first inclined spring", 0.0),
            P("k2", "N/m", 1e4, "second inclined spring", 0.0),
            P("alpha1", "rad", 0.5235987755982988, "inclination of k1", -3.2, 3.2),
            P("alpha2", "rad", 2.6179938779914944, "inclination of k2", -3.2, 3.2),
            P("k3", "N/m", 2e4, "contact stiffness", 0.0),
            P("c3", "N s/m", 1.0, "contact damping", 0.0),
            P("mu", "-", 0.3, "friction coefficient", 0.0),
            P("F_N", "N", 100.0, "normal force", 0.0),
            P("v_B", "m/s", 1.0, "belt speed", 0.0, lower_open=True),
        ),
        particles=(Particle("pad", "m1", "x1*N.x + y1*N.y"), Particle("plate", "m2", "x2*N.x")),
        springs=(
            Spring("0", "plate", "k0", direction="N.x", name="mount"),
            Spring("plate", "pad", "k1", direction="cos(alpha1)*N.x + sin(alpha1)*N.y"),
            Spring("plate", "pad", "k2", direction="cos(alpha2)*N.x + sin(alpha2)*N.y"),
        ),
        dampers=(Damper("0", "plate", "c0", direction="N.x"),),
        forces=(Force("pad", "F_x*N.x + F_y*N.y"),),
        unknowns=("F_x", "F_y"),
        contacts=(Contact("belt", surface="N", surface_point="0", normal="-N.y", base="pad", base_point="pad",
                          direction="N.y", preload="F_N", stiffness="k3", damping="c3", mu="mu",
                          surface_velocity="v_B*N.x"),),
    )


def test_user_three_dof_description_derives_compiles_and_sweeps(tmp_path):
    dm = sym.derive(two_mass_pad())
    k1, k2, k3, a1, a2, mu, c3 = sp.symbols("k1 k2 k3 alpha1 alpha2 mu c3")
    k12 = k1 * sp.sin(a1) * sp.cos(a1) + k2 * sp.sin(a2) * sp.cos(a2)
    assert dm.ndof == 3
    assert sp.simplify(dm.K[0, 1] - (k12 - mu * k3)) == 0
    assert sp.simplify(dm.K[0, 2] + k1 * sp.cos(a1) ** 2 + k2 * sp.cos(a2) ** 2) == 0
    assert sp.simplify(dm.D[0, 1] + mu * c3) == 0  # the contact damper's force carries friction too
    model = dm.to_model(register=True, replace=True)
    try:
        assert model.ndof == 3 and sj.eigenvalues("two_mass_pad").shape == (6,)
        k0 = np.geomspace(1e3, 1e6, 4)
        crit = sj.critical("two_mass_pad", "mu", 0.0, 3.0, k0=k0)
        assert crit.shape == (4,) and np.all(np.isfinite(crit)) and np.all(crit > 0)
        assert np.all(sj.is_stable("two_mass_pad", mu=0.9 * crit, k0=k0))
        assert not np.any(sj.is_stable("two_mass_pad", mu=1.01 * crit, k0=k0))
        spec = sj.parse_spec(
            'model = "two_mass_pad"\noutputs = ["critical"]\n'
            '[axes]\nk0 = { start = 1e3, stop = 1e6, num = 4, scale = "log" }\n'
            '[critical]\nover = "mu"\nlo = 0.0\nhi = 3.0\n'
        )
        out = sj.run_sweep(spec, tmp_path / "sweep.h5")
        res = sj.load(out)
        np.testing.assert_allclose(np.asarray(res.maps["critical"]).ravel(), crit, rtol=1e-12)
    finally:
        sj.unregister("two_mass_pad")


def test_geometric_spring_with_tension_gives_the_string_stiffness():
    """A spring along the line a -> b (no fixed direction), tension T at the
    point: lateral stiffness T/L, axial k; the prestress is solved for."""
    P = Param
    desc = Description(
        name="tensioned_spring",
        coordinates=(Coordinate("x", unit="m"), Coordinate("y", unit="m")),
        parameters=(P("m", "kg", 1.0, lower=0.0, lower_open=True), P("k", "N/m", 1e3, lower=0.0),
                    P("T", "N", 10.0, lower=0.0), P("L", "m", 0.5, lower=0.0, lower_open=True),
                    P("c", "N s/m", 0.1, lower=0.0)),
        particles=(Particle("mass", "m", "x*N.x + y*N.y"),),
        springs=(Spring("L*N.y", "mass", "k", preload="T"),),
        dampers=(Damper("L*N.y", "mass", "c"),),
        forces=(Force("mass", "F_x*N.x + F_y*N.y"),),
        unknowns=("F_x", "F_y"),
    )
    dm = sym.derive(desc, cache=False)
    m, k, T, L, c = sp.symbols("m k T L c")
    assert zero(dm.K - sp.Matrix([[T / L, 0], [0, k]]))
    assert zero(dm.D - sp.Matrix([[0, 0], [0, c]]))
    assert dm.balance == {"F_x": 0, "F_y": -T}


# -- bad input -------------------------------------------------------------------------
def _replace_contact(desc, index=0, **changes):
    contacts = list(desc.contacts)
    contacts[index] = dataclasses.replace(contacts[index], **changes)
    return dataclasses.replace(desc, contacts=tuple(contacts))


@pytest.mark.parametrize(
    "change, message",
    [
        (lambda w, h: _replace_contact(w, direction="N.x"), "does not determine the contact point"),
        (lambda w, h: _replace_contact(w, base_point="-r*N.y"), "is not on the surface"),
        (lambda w, h: dataclasses.replace(w, spins=(dataclasses.replace(w.spins[0], value="0"),)),
         "sliding speed is zero"),
        (lambda w, h: _replace_contact(h, surface_velocity="0"), "friction direction is undefined"),
        (lambda w, h: dataclasses.replace(w, parameters=w.parameters + (Param("t"),)), "reserved name (time)"),
        (lambda w, h: dataclasses.replace(w, parameters=w.parameters + (Param("N"),)),
         "reserved name (the inertial frame)"),
        (lambda w, h: dataclasses.replace(w, parameters=w.parameters + (Param("sqrt"),)), "reserved name"),
        (lambda w, h: dataclasses.replace(h, unknowns=(), forces=()),
         "not an equilibrium: zeroth-order residual equation of x: -F_N*mu; equation of y: F_N"),
        (lambda w, h: _replace_contact(w, 1, preload="2*N0"), "not an equilibrium"),
        (lambda w, h: _replace_contact(w, preload="__import__('os').system('true')"), "unknown function"),
        (lambda w, h: _replace_contact(w, preload="N0.real"), "is not a frame"),
        (lambda w, h: _replace_contact(w, preload="N1"), "unknown name 'N1'"),
        (lambda w, h: _replace_contact(w, direction="2*N.z"), "must be a unit vector"),
        (lambda w, h: _replace_contact(w, normal="D.z"), "give the outward normal"),
        (lambda w, h: dataclasses.replace(w, parameters=w.parameters[:3] + (
            dataclasses.replace(w.parameters[3], default_rule="2*q1"),) + w.parameters[4:]), "only the other parameters"),
        (lambda w, h: _replace_contact(w, surface="wheel"), "is not 'N', a body or a particle"),
        (lambda w, h: dataclasses.replace(w, parameters=w.parameters[:-1] + (Param("h"),)), "already used"),
    ],
)
def test_bad_descriptions_get_clear_errors(change, message):
    desc = change(sym.wobbling_disk_description(), sym.hoffmann_block_description())
    with pytest.raises(DescriptionError, match=message.replace("(", r"\(").replace(")", r"\)").replace("*", r"\*")):
        sym.derive(desc, cache=False)


# -- the TOML form -----------------------------------------------------------------------
def test_toml_description_file(tmp_path):
    text = (Path(sym.__file__).parent / "descriptions" / "hoffmann_block.toml").read_text()
    path = tmp_path / "block.toml"
    path.write_text(text)
    assert sym.load_description(path) == sym.hoffmann_block_description()
    path.write_text(text.replace('name = "belt"', 'name = "belt"\nfriction = 0.2'))
    with pytest.raises(DescriptionError, match=r"contacts\[0\]: unknown key\(s\) \['friction'\]; valid keys"):
        sym.load_description(path)
    path.write_text("name = 'x'\n")
    with pytest.raises(DescriptionError, match="missing top-level key 'coordinates'"):
        sym.load_description(path)
    path.write_text("name = \n")
    with pytest.raises(DescriptionError, match="not valid TOML"):
        sym.load_description(path)


# -- the CLI body ------------------------------------------------------------------------
def test_derive_command_prints_matrices_balance_and_check(capsys, tmp_path):
    import typer

    from squealjax.symbolic.cli import derive_command

    assert derive_command(Path("wobbling_disk"), "vonwagner", True) == []
    out = capsys.readouterr().out
    assert "K[2,1] = -2*N0*mu*r - h*k*mu*r" in out
    assert "M_A = 2*N0*mu*r" in out
    assert r"\Theta" in out and "LaTeX" in out
    assert "check against 'vonwagner': identical" in out

    path = tmp_path / "block.toml"
    path.write_text((Path(sym.__file__).parent / "descriptions" / "hoffmann_block.toml").read_text())
    assert derive_command(path, "hoffmann", False) == []
    out = capsys.readouterr().out
    assert "F_x = -F_N*mu" in out and "LaTeX" not in out and "identical" in out

    with pytest.raises(typer.Exit) as exc:
        derive_command(Path("hoffmann_block"), "shin", False)
    assert exc.value.exit_code == 1
    out = capsys.readouterr().out
    assert "differing term(s):" in out and "K[1,2]: derived" in out

    assert derive_command(Path("hoffmann_block"), None, False) is None
    with pytest.raises(DescriptionError, match="shipped description: wobbling_disk, hoffmann_block"):
        derive_command(tmp_path / "missing.toml", None, False)


def test_missing_sympy_gives_a_clear_import_error():
    code = (
        "import sys; sys.modules['sympy'] = None\n"
        "try:\n    import squealjax.symbolic\n"
        "except ImportError as exc:\n    print(exc)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert "pip install 'squealjax[symbolic]'" in out.stdout, out.stderr
