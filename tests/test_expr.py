"""The safe expression parser of sweep files: what it rejects, and what it computes."""

import math

import numpy as np
import pytest

from squealjax.errors import SpecError
from squealjax.sweep.expr import MAX_DEPTH, MAX_LENGTH, Expression

NAMES = ("mu", "N0", "r", "k")


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("__import__('os').system('echo hi')", r"attribute access \('\.system'\) is not allowed"),
        ("__import__('os')", r"unknown function '__import__'; allowed functions: sqrt, exp"),
        ("mu.real", r"expression 'mu\.real': attribute access \('\.real'\) is not allowed"),
        ("(lambda: 1)()", r"lambda is not allowed"),
        ("lambda x: x", r"lambda is not allowed"),
        ("mu[0]", r"subscript \('\[\.\.\.\]'\) is not allowed"),
        ("'abc'", r"string 'abc' is not allowed"),
        ("mu * 'abc'", r"string 'abc' is not allowed"),
        ("[x for x in mu]", r"comprehension is not allowed"),
        ("sum(x for x in (1, 2))", r"unknown function 'sum'"),
        ("sqrt(x=mu)", r"keyword argument \(x=\.\.\.\) in sqrt\(\) is not allowed"),
        ("sqrt(*mu)", r"starred argument"),
        ("mu if k else r", r"conditional expression"),
        ("mu > 1", r"comparison is not allowed"),
        ("mu and k", r"'and'/'or' is not allowed"),
        ("True", r"boolean True is not allowed"),
        ("1j * mu", r"complex number 1j is not allowed"),
        ("mu // 2", r"operator '//' is not allowed"),
        ("mu % 2", r"operator '%' is not allowed"),
        ("~mu", r"operator '~' is not allowed"),
        ("(mu, k)", r"tuple display is not allowed"),
        ("(y := 2)", r"assignment expression"),
        ("f'{mu}'", r"f-string is not allowed"),
        ("None", r"constant None is not allowed"),
        ("sqrt(mu, k)", r"sqrt\(\) takes 1 argument, got 2"),
        ("min(mu)", r"min\(\) takes at least 2 arguments, got 1"),
        ("np.sqrt(mu)", r"attribute access \('\.sqrt'\)"),
        ("mu(2)", r"unknown function 'mu'"),
    ],
)
def test_rejects_everything_outside_the_grammar(text, match):
    with pytest.raises(SpecError, match=match):
        Expression.parse(text, NAMES)


def test_unknown_name_lists_the_allowed_names():
    with pytest.raises(SpecError, match=r"expression '2 \* Omega': unknown name 'Omega'; allowed names: N0, k, mu, r"):
        Expression.parse("2 * Omega", NAMES)
    with pytest.raises(SpecError, match=r"'sqrt' is a function: call it"):
        Expression.parse("sqrt", NAMES)


def test_syntax_error_gives_the_position():
    with pytest.raises(SpecError, match=r"expression '1800 / \* mu' is not valid syntax at column \d+"):
        Expression.parse("1800 / * mu", NAMES)
    with pytest.raises(SpecError, match=r"is empty"):
        Expression.parse("   ", NAMES)
    with pytest.raises(SpecError, match=r"must be a string"):
        Expression.parse(3.0, NAMES)  # type: ignore[arg-type]


def test_limits_length_and_depth():
    with pytest.raises(SpecError, match=rf"at most {MAX_LENGTH} are allowed"):
        Expression.parse("+".join(["mu"] * 400), NAMES)
    deep = "(" * (MAX_DEPTH + 5) + "mu" + ")" * (MAX_DEPTH + 5)
    Expression.parse(deep, NAMES)  # parentheses alone add no depth
    with pytest.raises(SpecError, match=r"nested more than \d+ levels deep"):
        Expression.parse("-" * (MAX_DEPTH + 5) + "mu", NAMES)
    with pytest.raises(SpecError, match=r"too deeply nested|nested more than|not valid syntax"):
        Expression.parse("(" * 300 + "mu" + ")" * 300, NAMES)
    with pytest.raises(SpecError, match=r"too large for float64"):
        Expression.parse("1" + "0" * 400, NAMES)
    with pytest.raises(SpecError, match=r"not finite"):
        Expression.parse("1e999 * mu", NAMES)


def test_names_and_constants():
    e = Expression.parse("2 * pi * mu * r * N0 + e", NAMES)
    assert e.names == frozenset({"mu", "r", "N0"})
    assert e.text == "2 * pi * mu * r * N0 + e"
    # a parameter named like a constant shadows the constant
    assert float(Expression.parse("e", ("e",)).evaluate({"e": 2.0})) == 2.0


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("1800 / mu", lambda mu, k: 1800 / mu),
        ("2 ** 3 - -mu + +k", lambda mu, k: 8.0 + mu + k),
        ("(mu + 1) * (k - 2) / 3", lambda mu, k: (mu + 1) * (k - 2) / 3),
        ("mu ** 0.5 * 2 ** -1", lambda mu, k: np.sqrt(mu) / 2),
        ("sqrt(mu) + exp(mu) + log(k) + log10(k)", lambda mu, k: np.sqrt(mu) + np.exp(mu) + np.log(k) + np.log10(k)),
        ("sin(mu) * cos(k) + tan(mu)", lambda mu, k: np.sin(mu) * np.cos(k) + np.tan(mu)),
        ("asin(mu) + arcsin(mu) + acos(mu) + arccos(mu)", lambda mu, k: 2 * np.arcsin(mu) + 2 * np.arccos(mu)),
        ("atan(k) - arctan(mu)", lambda mu, k: np.arctan(k) - np.arctan(mu)),
        ("sinh(mu) + cosh(mu) + tanh(mu)", lambda mu, k: np.sinh(mu) + np.cosh(mu) + np.tanh(mu)),
        ("abs(mu - k)", lambda mu, k: np.abs(mu - k)),
        ("min(mu, k) + max(mu, k)", lambda mu, k: np.minimum(mu, k) + np.maximum(mu, k)),
        ("max(mu, k, 3)", lambda mu, k: np.maximum(np.maximum(mu, k), 3)),
        ("hypot(mu, k)", lambda mu, k: np.hypot(mu, k)),
        ("2 * pi * mu / e", lambda mu, k: 2 * math.pi * mu / math.e),
        ("7", lambda mu, k: np.float64(7.0)),
    ],
)
def test_evaluates_like_numpy_with_broadcasting(text, expected):
    mu = np.linspace(0.1, 0.9, 5)[:, None]
    k = np.linspace(1.0, 4.0, 3)[None, :]
    got = Expression.parse(text, NAMES).evaluate({"mu": mu, "k": k})
    want = np.asarray(expected(mu, k))
    assert got.dtype == np.float64
    assert got.shape == want.shape  # (5, 3) from broadcasting; () for a constant
    np.testing.assert_allclose(got, want, rtol=1e-15, atol=0)


def test_integer_arithmetic_is_float64():
    e = Expression.parse("1 / 2 + 10 ** 20 * 10 ** 20", ())
    assert e.evaluate({}).dtype == np.float64
    assert float(e.evaluate({})) == 0.5 + 1e40
    assert e.evaluate({}).shape == ()


def test_invalid_operations_give_nan_or_inf_without_raising():
    e = Expression.parse("sqrt(mu) / k", NAMES)
    out = e.evaluate({"mu": np.array([-1.0, 4.0]), "k": np.array([1.0, 0.0])})
    assert np.isnan(out[0]) and np.isinf(out[1])


def test_missing_value_is_reported():
    with pytest.raises(SpecError, match=r"no value given for 'k'"):
        Expression.parse("mu * k", NAMES).evaluate({"mu": 1.0})


def test_canonical_ignores_spacing_and_redundant_parentheses():
    a = Expression.parse("1800/mu", NAMES)
    b = Expression.parse("  (1800) / (mu)", NAMES)
    assert a.text != b.text and a.canonical == b.canonical
    assert a.canonical != Expression.parse("1801/mu", NAMES).canonical
