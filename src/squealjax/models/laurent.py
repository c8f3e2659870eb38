"""Laurent polynomials in one parameter, for reading a model's structure.

A model builder written with ``+ - * /`` and integer powers in a parameter
``x`` (von Wagner's ``Omega`` enters as ``1/Omega`` and ``Phi*Omega``) gives
matrices whose entries are Laurent polynomials ``sum_k c_k x^k``. Calling
the builder with ``x`` replaced by :meth:`Laurent.variable` returns those
polynomials, coefficient by coefficient, computed by the builder's own
arithmetic: no symbolic algebra and no interpolation. Anything else a
builder does with ``x`` (``jnp.sqrt(x)``, ``x ** 0.5``, dividing by
``1 + x``, comparing it, ``x == 0``) raises, and the caller then treats the
model as general (:meth:`squealjax.models.Model.laurent_entries` returns None).

Rounding (running error analysis, first order). Each term also carries a
magnitude ``m_k >= |c_k|`` that bounds the terms it was computed from
(sums add magnitudes, products multiply them), and the polynomial its
``depth``, the most operations on the way from the variable to it. Every
intermediate value the builder computes at a number ``x`` is one of these
polynomials evaluated there, so the builder's rounding error in an entry is
at most ``depth * eps * sum_k m_k |x|^k``, and so is the error of each
coefficient ``c_k`` relative to ``m_k``. A builder whose terms cancel inside
one coefficient (``x*A - x*B`` with ``A ~ B``) therefore gets the large
magnitude it deserves, not the small ``|A - B|``.

Coefficients are whatever the builder computes them from (floats, numpy or
JAX arrays, tracers); arithmetic among them outside the variable is the same
in the builder and here, so it needs no allowance. Terms that are a Python
``0`` of magnitude ``0`` are dropped, so a model's structural zeros cost
nothing in kernels that loop over the terms.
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

    Attributes:
        terms: ``{power: coefficient}``.
        mags: ``{power: magnitude}``, ``>= |coefficient|`` (see the module docstring).
        depth: operations from the variable to this polynomial (a Python int).
    """

    # numpy would otherwise try to build object arrays from it; JAX arrays
    # already defer to unknown operand types, so their operators return
    # NotImplemented and Python calls the reflected method here.
    __array_ufunc__ = None
    __array_priority__ = 1000
    __hash__ = object.__hash__

    def __init__(self, terms: dict, mags: dict | None = None, depth: int = 0):
        mags = {k: abs(v) for k, v in terms.items()} if mags is None else mags
        keep = [k for k in terms if not (_is_zero(terms[k]) and _is_zero(mags[k]))]
        self.terms = {int(k): terms[k] for k in keep}
        self.mags = {int(k): mags[k] for k in keep}
        self.depth = int(depth)

    @classmethod
    def variable(cls) -> Laurent:
        """The variable ``x`` itself."""
        return cls({1: 1.0})

    @classmethod
    def lift(cls, value) -> Laurent:
        """``value`` as a Laurent polynomial (an exact constant unless it is one already)."""
        return value if isinstance(value, Laurent) else cls({0: value})

    @property
    def powers(self) -> tuple[int, ...]:
        return tuple(sorted(self.terms))

    def _monomial(self, what: str) -> tuple[int, object, object]:
        if len(self.terms) != 1:
            raise NotLaurent(f"{what} a Laurent polynomial of {len(self.terms)} terms is not one")
        ((k, c),) = self.terms.items()
        return k, c, self.mags[k]

    # -- arithmetic ------------------------------------------------------------
    def __add__(self, other):
        other = Laurent.lift(other)
        terms, mags = dict(self.terms), dict(self.mags)
        for k, c in other.terms.items():
            if k in terms:
                terms[k], mags[k] = terms[k] + c, mags[k] + other.mags[k]
            else:
                terms[k], mags[k] = c, other.mags[k]
        return Laurent(terms, mags, max(self.depth, other.depth) + 1)

    __radd__ = __add__  # IEEE sums commute exactly

    def __neg__(self):
        return Laurent({k: -c for k, c in self.terms.items()}, dict(self.mags), self.depth)

    def __pos__(self):
        return self

    def __sub__(self, other):
        return self + (-Laurent.lift(other))

    def __rsub__(self, other):
        return Laurent.lift(other) + (-self)

    def __mul__(self, other):
        other = Laurent.lift(other)
        terms: dict = {}
        mags: dict = {}
        count: dict = {}
        for j, a in self.terms.items():
            for k, b in other.terms.items():
                p, m = a * b, self.mags[j] * other.mags[k]
                if j + k in terms:
                    terms[j + k], mags[j + k] = terms[j + k] + p, mags[j + k] + m
                else:
                    terms[j + k], mags[j + k] = p, m
                count[j + k] = count.get(j + k, 0) + 1
        # relative errors of the factors add, one for the product, and the
        # sum of a power's products one per addition
        sums = max(count.values(), default=1) - 1
        return Laurent(terms, mags, self.depth + other.depth + 1 + sums)

    __rmul__ = __mul__  # IEEE products commute exactly

    def __truediv__(self, other):
        if not isinstance(other, Laurent):
            return Laurent({k: c / other for k, c in self.terms.items()},
                           {k: m / abs(other) for k, m in self.mags.items()}, self.depth + 1)
        k, c, m = other._monomial("dividing by")
        # |error of a/c| <= eps (r_a m_a / |c| + r_c m_a m_c / c^2 + |a / c|)
        scale = m / (c * c)
        return Laurent({j - k: a / c for j, a in self.terms.items()},
                       {j - k: ma * scale for j, ma in self.mags.items()}, self.depth + other.depth + 1)

    def __rtruediv__(self, other):
        k, c, m = self._monomial("dividing by")
        return Laurent({-k: other / c}, {-k: abs(other) * m / (c * c)}, self.depth + 1)

    def __pow__(self, n):
        if not (isinstance(n, numbers.Integral) or (isinstance(n, float) and n.is_integer())):
            raise NotLaurent(f"a Laurent polynomial to the power {n!r} (not an integer) is not one")
        n = int(n)
        if n < 0:
            self._monomial("a negative power of")
            return 1.0 / (self ** (-n))
        result = Laurent({0: 1.0})
        for _ in range(n):
            result = result * self
        return result

    def __bool__(self):
        raise NotLaurent("a Laurent polynomial has no truth value (the builder branches on the variable)")

    def __eq__(self, other):
        raise NotLaurent("comparing a Laurent polynomial (the builder compares the variable)")

    __ne__ = __eq__

    def __float__(self):
        raise NotLaurent("a Laurent polynomial is not a number")

    def __repr__(self) -> str:
        return "Laurent(" + " + ".join(f"{c!r}*x^{k}" for k, c in sorted(self.terms.items())) + ")"
