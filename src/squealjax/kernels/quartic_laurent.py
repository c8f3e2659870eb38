"""The characteristic quartic along one parameter, as Laurent polynomials.

Where a two-DOF model's ``M, D, K`` are Laurent polynomials in a parameter
``x`` (:meth:`squealjax.models.Model.laurent_entries`; von Wagner's model in
``Omega``, ``k``, ``mu``, ``N0``, ``r``, ...), so is every coefficient of
``det(lambda^2 M + lambda D + K)``::

    a_i(x) = sum_k a_ik x^k

and so are the coefficients ``c_i(x)`` of the quartic shifted by a constant
``s`` (``lambda = mu + s``). The ``c_ik`` are computed once per point; at each
value of a scan in ``x`` the shifted Lienard-Chipart test of
:mod:`squealjax.kernels.quartic` then needs only ``c_i(x)`` and their
abs-sums, a dot product with the scan value's powers each (~75 operations a
value for von Wagner's ``Omega`` against ~260 for rebuilding the model and
its coefficients; the terms of the model's structural zeros never appear).

Rounding. The quartic test's rounding model (``c_i`` within
``COEFFICIENT_ROUNDING * eps`` of its abs-sum ``S_i``, the sum of the
absolute values of its product terms) is replaced by one counted for this
evaluation, :func:`rounding`: a product term of ``a_ik`` is a product of
two entry coefficients (1 rounding), summed with the others of its power
(``n - 1``); the shift by ``s`` (powers of ``s`` and binomials: 4, one
product, 4 additions); the evaluation at ``x`` (the power ``x^k``, ``|k|``
roundings, one product, ``K - 1`` additions over the ``K`` powers); and
``4 * depth`` for the entries: the builder's entries at ``x`` and the
coefficients here are each within ``depth * eps`` of the exact Laurent
entries, relative to their magnitudes (:mod:`squealjax.models.laurent`:
the builder's intermediates are bounded too, so a builder that cancels
inside a coefficient widens the band instead of breaking the bound), and
each product term holds two entries. The abs-sums ``S_ik`` are the sums of
the terms' magnitudes per power, so ``sum_k S_ik |x|^k`` bounds the direct
evaluation's ``S_i`` from above.
"""

from __future__ import annotations

import math

import numpy as np

from squealjax.models.laurent import Laurent

__all__ = ["LaurentHurwitz", "LaurentQuartic", "laurent_quartic", "power_values", "powers_table"]

def _products(plus, minus):
    """``{power: (value, abs_sum)}`` of ``sum(x*y for plus) - sum(x*y for minus)``
    over pairs of Laurent entries, and the largest number of terms of one power."""
    terms: dict[int, list] = {}
    for sign, pairs in ((1.0, plus), (-1.0, minus)):
        for x, y in pairs:
            for j, a in x.terms.items():
                for k, b in y.terms.items():
                    # the bound: the entries' magnitudes, which cover any
                    # cancellation inside the builder's own coefficients
                    terms.setdefault(j + k, []).append((sign, a * b, x.mags[j] * y.mags[k]))
    out = {}
    for power, ts in terms.items():
        value = sum((t if sg > 0 else -t for sg, t, _ in ts[1:]), ts[0][1] if ts[0][0] > 0 else -ts[0][1])
        bound = sum((m for _, _, m in ts[1:]), ts[0][2])
        out[power] = (value, bound)
    return out, max((len(ts) for ts in terms.values()), default=0)


class LaurentQuartic:
    """The quartic's coefficients ``a4 .. a0`` as ``{power: (value, abs_sum)}`` each.

    Attributes:
        coefficients: five dicts, ``a4`` first; a missing power is zero.
        entries: ``(M, D, K)`` as tuples of :class:`Laurent` entries.
        max_terms: the most product terms of one coefficient of one power.
    """

    def __init__(self, entries):
        (m11, m12, m21, m22), (d11, d12, d21, d22), (k11, k12, k21, k22) = entries
        self.entries = entries
        parts = [
            _products([(m11, m22)], [(m12, m21)]),
            _products([(m11, d22), (d11, m22)], [(m12, d21), (d12, m21)]),
            _products([(m11, k22), (d11, d22), (k11, m22)], [(m12, k21), (d12, d21), (k12, m21)]),
            _products([(d11, k22), (k11, d22)], [(d12, k21), (k12, d21)]),
            _products([(k11, k22)], [(k12, k21)]),
        ]
        self.coefficients = tuple(p[0] for p in parts)
        self.max_terms = max(p[1] for p in parts)
        self.depth = max(e.depth for X in entries for e in X)

    @property
    def powers(self) -> tuple[int, ...]:
        """Powers of the quartic's coefficients."""
        return tuple(sorted({k for c in self.coefficients for k in c}))

    @property
    def all_powers(self) -> tuple[int, ...]:
        """Powers of the coefficients and of the entries (an entry's power may
        meet only structural zeros and so not reach the quartic)."""
        return tuple(sorted(set(self.powers) | {k for X in self.entries for e in X for k in e.terms}))

    def entries_at(self, x, xp=None):
        """``(M, D, K)`` entry tuples at ``x`` (a number or an array; zeros as
        0.0); ``xp``: ``{k: x^k}`` for :attr:`all_powers`, if already computed."""
        xp = xp if xp is not None else power_values(x, self.all_powers)
        return tuple(tuple(_evaluate(e.terms, xp) for e in X) for X in self.entries)

    def coefficients_at(self, x):
        """``(a4, ..., a0)`` at ``x`` (``x > 0`` where a negative power appears)."""
        xp = power_values(x, self.powers)
        return tuple(_evaluate({k: v for k, (v, _) in c.items()}, xp) for c in self.coefficients)

    def shifted(self, s):
        """``(c4, ..., c0)`` of the quartic shifted by ``s > 0``, each
        ``{power: (value, abs_sum)}``: ``c_ik = sum_m binom(m, i) s^(m-i) a_mk``,
        the abs-sums shifted alike (they bound the shifted terms' abs-sums)."""
        a = self.coefficients  # a[0] = a4, ..., a[4] = a0: degree m = 4 - index
        spow = [None, s, s * s, s * s * s, (s * s) * (s * s)]
        out = []
        for i in range(4, -1, -1):  # c4 first
            c: dict[int, tuple] = {}
            for m in range(i, 5):
                q = None if m == i else math.comb(m, i) * spow[m - i]
                for k, (v, b) in a[4 - m].items():
                    tv, tb = (v, b) if q is None else (q * v, q * b)
                    c[k] = (c[k][0] + tv, c[k][1] + tb) if k in c else (tv, tb)
            out.append(c)
        return tuple(out)

    def rounding(self) -> float:
        """Roundings (in eps, relative to the evaluated abs-sum) of a shifted
        coefficient evaluated at a scan value, counted as in the module docstring."""
        powers = self.powers
        power = max((abs(k) for k in powers), default=0)  # x^k: |k| roundings at most
        return float(self.max_terms + 9 + power + len(powers) + 4 * self.depth)


def _evaluate(terms, xp):
    """``sum_k terms[k] * xp[k]`` (0.0 for no terms; the first term not added to a zero)."""
    products = [c * xp[k] for k, c in sorted(terms.items())]
    return sum(products[1:], products[0]) if products else 0.0


def power_values(x, powers):
    """``{k: x^k}``: integer powers by repeated products of ``x`` or ``1 / x``
    (one division, shared by the negative powers)."""
    inv = 1.0 / x if any(k < 0 for k in powers) else None
    out = {}
    for k in powers:
        base = x if k >= 0 else inv
        v = 1.0 if k == 0 else base
        for _ in range(abs(k) - 1):
            v = v * base
        out[k] = v
    return out


def _times(p, q):
    """``{power: (value, abs_sum, terms)}`` of the product of two such Laurent
    polynomials; ``terms``: elementary products summed into the coefficient."""
    out: dict[int, tuple] = {}
    for j, (a, am, an) in p.items():
        for k, (b, bm, bn) in q.items():
            t = (a * b, am * bm, an * bn)
            out[j + k] = (out[j + k][0] + t[0], out[j + k][1] + t[1], out[j + k][2] + t[2]) if j + k in out else t
    return out


class LaurentHurwitz:
    """``H3 = c3 c2 c1 - c4 c1^2 - c3^2 c0`` of a shifted Laurent quartic as
    one Laurent polynomial ``sum_k h_k x^k``, with rigorous error bounds.

    Attributes:
        values: ``{k: h_k}``.
        sums: ``{k: T_k}``, the sum of the magnitudes (abs-sums) of the
            elementary products that make ``h_k``; ``T_k = 0`` only where
            every one of them is an exact zero.
        coefficient_rounding: ``h_k`` is within ``coefficient_rounding * eps
            * T_k`` of the exact ``H3``'s coefficient (first order).
        evaluation_rounding: the direct sum ``sum_k h_k x^k`` is within
            ``evaluation_rounding * eps * sum_k T_k |x|^k`` of the exact
            ``H3(x)`` (first order).

    Rounding. Each ``c_ik`` is within ``r eps S_ik`` of the exact one
    (``r`` = :meth:`LaurentQuartic.rounding`, which also counts an
    evaluation at ``x`` and so covers the coefficients alone), so a product
    of three is within ``3 r eps`` of its magnitude, plus 2 for its own two
    multiplications; the nested sums of a coefficient's ``N_k`` elementary
    products add at most ``N_k - 1`` roundings to each, and the two
    subtractions of the three products 2: ``3 r + N + 3`` with ``N`` the
    largest ``N_k``. Evaluating at ``x`` (as :func:`power_values`: ``|k|``
    roundings for ``x^k``, one for the product, ``K - 1`` for the sum over
    ``K`` powers) adds ``max |k| + K`` relative to ``sum_k |h_k| |x|^k <=
    sum_k T_k |x|^k`` (to first order).

    Args:
        shifted: :meth:`LaurentQuartic.shifted`'s ``(c4, ..., c0)`` with ``c4``
            positive (every ``c_i``'s values times ``c4``'s sign).
        rounding: :meth:`LaurentQuartic.rounding`.
    """

    def __init__(self, shifted, rounding: float):
        c4, c3, c2, c1, c0 = ({k: (v, b, 1) for k, (v, b) in c.items()} for c in shifted)
        parts = [(1.0, _times(_times(c3, c2), c1)), (-1.0, _times(_times(c4, c1), c1)),
                 (-1.0, _times(_times(c3, c3), c0))]
        values: dict[int, object] = {}
        sums: dict[int, object] = {}
        count: dict[int, int] = {}
        for sign, part in parts:
            for k, (v, b, n) in part.items():
                v = v if sign > 0 else -v
                values[k] = values[k] + v if k in values else v
                sums[k] = sums[k] + b if k in sums else b
                count[k] = count.get(k, 0) + n
        self.values, self.sums = values, sums
        self.coefficient_rounding = float(3 * rounding + max(count.values(), default=0) + 3)
        powers = self.powers
        self.evaluation_rounding = self.coefficient_rounding + max((abs(k) for k in powers), default=0) + len(powers)

    @property
    def powers(self) -> tuple[int, ...]:
        return tuple(sorted(self.values))


def laurent_quartic(model, over, params) -> LaurentQuartic | None:
    """The model's quartic as Laurent polynomials in ``over`` (None where the
    model is not Laurent in it, or has not two degrees of freedom)."""
    if model.ndof != 2:
        return None
    entries = model.laurent_entries(params, over)
    return None if entries is None else LaurentQuartic(entries)


def powers_table(powers, scan) -> dict[int, np.ndarray]:
    """``{k: x^k for the scan values}``, float64, as :func:`power_values` rounds them."""
    x = np.asarray(scan, dtype=np.float64)
    return {k: np.broadcast_to(v, x.shape).copy() for k, v in power_values(x, powers).items()}
