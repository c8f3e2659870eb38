"""Laurent polynomials in one parameter, for reading a model's structure.

A model builder written with ``+ - * /`` and integer powers in a parameter
``x`` (von Wagner's ``Omega`` enters as ``1/Omega`` and ``Phi*Omega``) gives
matrices whose entries are Laurent polynomials ``sum_k c_k x^k``. Calling
the builder with ``x`` replaced by :meth:`Laurent.variable` returns those
polynomials, coefficient by coefficient, computed by the builder's own
arithmetic: no symbolic algebra and no interpolation. Anything else a
builder does with ``x`` (``jnp.sqrt(x)``, ``x ** 0.5``, dividing by
``1 + x``, comparing it) raises, and the caller then treats the model as
general (:meth:`squealjax.models.Model.laurent_entries` returns None).

Coefficients are whatever the builder computes them from (floats, numpy or
JAX arrays, tracers). Terms that are a Python ``0`` are dropped, so a model's
structural zeros cost nothing in kernels that loop over the terms.
"""

from __future__ import annotations

import numbers

__all__ = ["Laurent", "NotLaurent"]


class NotLaurent(TypeError):
    """The builder did something with the variable that leaves Laurent polynomials."""


def _is_zero(c) -> bool:
    return isinstance(c, numbers.Number) and c == 0


class Laurent:
    """``sum_k terms[k] * x**k`` (``k`` any integer), coefficients of any array type.

    Args:
        terms: ``{power: coefficient}``; Python zeros are dropped.
    """

    # numpy would otherwise try to build object arrays from it; JAX arrays
    # already defer to unknown operand types, so their operators return
    # NotImplemented and Python calls the reflected method here.
    __array_ufunc__ = None
    __array_priority__ = 1000

    def __init__(self, terms: dict[int, object]):
        self.terms = {int(k): v for k, v in terms.items() if not _is_zero(v)}

    @classmethod
    def variable(cls) -> Laurent:
        """The variable ``x`` itself."""
        return cls({1: 1.0})

    @classmethod
    def lift(cls, value) -> Laurent:
        """``value`` as a Laurent polynomial (a constant unless it is one already)."""
        return value if isinstance(value, Laurent) else cls({0: value})

    @property
    def powers(self) -> tuple[int, ...]:
        return tuple(sorted(self.terms))

    def _monomial(self, what: str) -> tuple[int, object]:
        if len(self.terms) != 1:
            raise NotLaurent(f"{what} a Laurent polynomial of {len(self.terms)} terms is not one")
        ((k, c),) = self.terms.items()
        return k, c

    # -- arithmetic ------------------------------------------------------------
    def __add__(self, other):
        other = Laurent.lift(other)
        terms = dict(self.terms)
        for k, c in other.terms.items():
            terms[k] = terms[k] + c if k in terms else c
        return Laurent(terms)

    __radd__ = __add__

    def __neg__(self):
        return Laurent({k: -c for k, c in self.terms.items()})

    def __pos__(self):
        return self

    def __sub__(self, other):
        return self + (-Laurent.lift(other))

    def __rsub__(self, other):
        return Laurent.lift(other) + (-self)

    def __mul__(self, other):
        other = Laurent.lift(other)
        terms: dict[int, object] = {}
        for j, a in self.terms.items():
            for k, b in other.terms.items():
                p = a * b
                terms[j + k] = terms[j + k] + p if j + k in terms else p
        return Laurent(terms)

    __rmul__ = __mul__  # IEEE products commute exactly

    def __truediv__(self, other):
        if not isinstance(other, Laurent):
            return Laurent({k: c / other for k, c in self.terms.items()})
        k, c = other._monomial("dividing by")
        return Laurent({j - k: a / c for j, a in self.terms.items()})

    def __rtruediv__(self, other):
        k, c = self._monomial("dividing by")
        return Laurent({-k: other / c})

    def __pow__(self, n):
        if not (isinstance(n, numbers.Integral) or (isinstance(n, float) and n.is_integer())):
            raise NotLaurent(f"a Laurent polynomial to the power {n!r} (not an integer) is not one")
        n = int(n)
        if n < 0:
            k, c = self._monomial("a negative power of")
            return Laurent({k * n: c**n})
        result = Laurent({0: 1.0})
        for _ in range(n):
            result = result * self
        return result

    def __bool__(self):
        raise NotLaurent("a Laurent polynomial has no truth value (the builder branches on the variable)")

    def __float__(self):
        raise NotLaurent("a Laurent polynomial is not a number")

    def __repr__(self) -> str:
        return "Laurent(" + " + ".join(f"{c!r}*x^{k}" for k, c in sorted(self.terms.items())) + ")"
