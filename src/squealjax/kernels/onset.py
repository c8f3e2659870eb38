"""The Hopf (flutter onset) record of one point: every stability change along
``[lo, hi]``, and at the first loss of stability the crossing mode's
frequency, its crossing slope and the mechanism.

Per point, like :func:`squealjax.kernels.critical.critical_point`: one scan of
the stability indicator, then a fixed number of bisection steps for each of
the first ``max_changes`` stability changes on the scan (all vmapped, fixed
shapes, no raising), in one loop that evaluates the indicator in one place
(:func:`_scan_and_refine`). At the first destabilising change ``c`` the eigenvalue
with the largest real part is the crossing one; its derivative follows from
first-order perturbation theory, ``d lambda = y^H (dA) x / (y^H x)`` with
``x``, ``y`` its right and left eigenvectors and ``dA`` the derivative of the
state matrix along ``over`` (forward-mode autodiff of M, D, K, then
:func:`squealjax.kernels.state.state_matrix_tangents`), so no finite difference
is involved.
"""

from __future__ import annotations

import enum

import jax
import jax.numpy as jnp

from squealjax.kernels import state
from squealjax.kernels.lapack_order import after
from squealjax.kernels.pointwise import Indicator, Params, state_matrix
from squealjax.kernels.critical import Status
from squealjax.models import Model

#: Relative frequency gap ``|Im l_c - Im l_p| / |l_c|`` between the crossing
#: eigenvalue and its nearest partner (upper half-plane) below which an onset
#: is classed as mode coupling: the two modes' frequencies have approached
#: (for undamped models they merge exactly at the boundary). A mode that
#: crosses with no partner that close is classed as negative damping.
COUPLING_GAP = 0.05


class Mechanism(enum.IntEnum):
    """How the first loss of stability happens (stored as int8)."""

    NONE = 0  #: no crossing on the range (stable, or unstable already at lo)
    MODE_COUPLING = 1  #: two modes' frequencies approach and merge at the crossing
    NEGATIVE_DAMPING = 2  #: a single mode's damping changes sign, no partner nearby


def hopf_point(
    model: Model,
    indicator: Indicator,
    over: str,
    scan: jnp.ndarray,
    log_spacing: bool,
    steps: int,
    max_changes: int,
    params: Params,
):
    """The onset record at one point.

    Returns a dict of scalars / ``(max_changes,)`` arrays:
        critical (float64), status (int8 Status), changes (int32, on the scan),
        change_values (float64, NaN-padded: the unstable end of each refined
        change), change_directions (int8: +1 loses, -1 regains stability,
        0 padding), onset_frequency (Hz), crossing_slope (d Re lambda /
        d over at the crossing, 1/s per unit of over), growth_at_hi (1/s),
        frequency_at_hi (Hz), mechanism (int8 Mechanism).
    """

    def unstable(x):
        return indicator(model, {**params, over: x}) > 0

    flags, values, directions, n_changes = _scan_and_refine(unstable, scan, log_spacing, steps, max_changes)
    valid = jnp.arange(max_changes) < n_changes
    values = jnp.where(valid, values, jnp.nan)
    directions = jnp.where(valid, directions, 0).astype(jnp.int8)

    status = jnp.where(
        flags[0], Status.UNSTABLE_AT_LO, jnp.where(jnp.any(flags), Status.CROSSING, Status.STABLE)
    ).astype(jnp.int8)
    crossing = status == Status.CROSSING
    # the first change of a point stable at lo is its first loss of stability
    c = jnp.where(crossing, values[0], scan[0])
    critical = jnp.where(crossing, c, jnp.where(status == Status.UNSTABLE_AT_LO, scan[0], jnp.nan))

    # Every LAPACK call below in a chain after the search's own
    # (squealjax.kernels.lapack_order): the parameters after the search (M
    # may not depend on `over`, so its LU would otherwise run beside it), the
    # state matrix and its derivative from one solve, the eigenproblem at hi
    # after the crossing's.
    later = after(params, c)

    def matrices(x):
        return model.build({**later, over: x})

    (M, D, K), (dM, dD, dK) = jax.jvp(matrices, (c,), (jnp.ones_like(c),))
    A, dA = state.state_matrix_tangents(M, D, K, dM[None], dD[None], dK[None])
    dA = dA[0]
    lam, left, right = jax.lax.linalg.eig(A, compute_left_eigenvectors=True, compute_right_eigenvectors=True)
    k = jnp.argmax(jnp.where(lam.imag >= 0, lam.real, -jnp.inf))  # of a pair, the upper member
    lam_c, x, y = lam[k], right[:, k], left[:, k]
    dlam = jnp.vdot(y, dA.astype(lam.dtype) @ x) / jnp.vdot(y, x)
    onset_frequency = jnp.abs(lam_c.imag) / (2 * jnp.pi)
    slope = dlam.real

    others = jnp.where((jnp.arange(lam.shape[0]) != k) & (lam.imag >= 0), jnp.abs(lam.imag - jnp.abs(lam_c.imag)), jnp.inf)
    gap = jnp.min(others) / jnp.maximum(jnp.abs(lam_c), 1e-300)
    mechanism = jnp.where(
        crossing, jnp.where(gap < COUPLING_GAP, Mechanism.MODE_COUPLING, Mechanism.NEGATIVE_DAMPING), Mechanism.NONE
    ).astype(jnp.int8)

    lam_hi = jnp.linalg.eigvals(state_matrix(model, {**later, over: after(scan[-1], lam)}))
    top = lam_hi[jnp.argmax(lam_hi.real)]
    nan = jnp.nan
    return {
        "critical": critical,
        "status": status,
        "changes": n_changes,
        "change_values": values,
        "change_directions": directions,
        "onset_frequency": jnp.where(crossing, onset_frequency, nan),
        "crossing_slope": jnp.where(crossing, slope, nan),
        "growth_at_hi": top.real,
        "frequency_at_hi": jnp.abs(top.imag) / (2 * jnp.pi),
        "mechanism": mechanism,
    }


def _scan_and_refine(unstable, scan, log_spacing, steps, max_changes):
    """``(flags, values, directions, changes)``: the scan's flags ``(S,)``,
    the first ``max_changes`` stability changes refined by ``steps``
    bisection steps each (the unstable end of each bracket, and +1 where
    stability is lost, -1 where regained; padding beyond ``changes``
    arbitrary) and the number of changes on the scan.

    One loop evaluates ``unstable`` in one place, on ``max_changes`` values
    a pass: first the scan's values, ``max_changes`` at a time, then all
    brackets' midpoints, one bisection step a pass. A scan and a bisection
    written as two computations compiled the tiered indicator twice (as
    :func:`squealjax.kernels.critical._scan_and_bisect` explains): the Hopf
    record of von Wagner's model on 1000 points, first call, on the 2-vCPU
    Xeon: 21.9 s with two copies (14.1 s of it XLA's compile), 12.4 s with one
    (7.7 s). The scan's values, ``max_changes`` a pass instead of all at
    once, cost more loop passes: 4096 points 3.59 -> 4.03 s warm (as
    ``critical_point``'s ``one_loop`` trades run time for compiling). On 300
    random points of each of four models every output was the same bit for
    bit as the two computations', except 4 Popp crossings within rounding of
    the boundary, which moved by < 3e-14 relative: a midpoint that close is
    rounding noise either way, far below the bisection's tolerance."""
    S, m = scan.shape[0], max_changes
    passes = -(-S // m)
    # the scan padded to whole passes with its last value (a valid one:
    # nothing out of range is ever evaluated); the padding's flags are dropped
    scan_padded = jnp.concatenate([scan, jnp.full((passes * m - S,), scan[-1], scan.dtype)])

    def brackets(flags):
        flips = flags[1:] != flags[:-1]
        (where,) = jnp.nonzero(flips, size=m, fill_value=S - 2)
        return scan[where], scan[where + 1], flags[where]

    def body(i, carry):
        flags, a, b, lo_unstable = carry
        scanning = i < passes
        a0, b0, lo0 = brackets(flags[:S])
        first = i == passes
        a, b, lo_unstable = jnp.where(first, a0, a), jnp.where(first, b0, b), jnp.where(first, lo0, lo_unstable)
        mid = jnp.sqrt(a * b) if log_spacing else 0.5 * (a + b)
        start = jnp.minimum(i, passes - 1) * m
        x = jnp.where(scanning, jax.lax.dynamic_slice(scan_padded, (start,), (m,)), mid)
        u = jax.vmap(unstable)(x)
        flags = jnp.where(scanning, jax.lax.dynamic_update_slice(flags, u, (start,)), flags)
        same_as_a = u == lo_unstable  # flags[where] != flags[where + 1]: [a, b] keeps a change
        a_new, b_new = jnp.where(same_as_a, mid, a), jnp.where(same_as_a, b, mid)
        return flags, jnp.where(scanning, a, a_new), jnp.where(scanning, b, b_new), lo_unstable

    zeros = jnp.zeros(m, scan.dtype)
    init = (jnp.zeros(passes * m, bool), zeros, zeros, jnp.zeros(m, bool))
    flags, a, b, lo_unstable = jax.lax.fori_loop(0, passes + steps, body, init)
    flags = flags[:S]
    if steps == 0:  # no pass took the brackets from the flags
        a, b, lo_unstable = brackets(flags)
    n_changes = jnp.sum(flags[1:] != flags[:-1]).astype(jnp.int32)
    # report the unstable end, like critical_point
    values = jnp.where(lo_unstable, a, b)
    directions = jnp.where(lo_unstable, -1, 1).astype(jnp.int8)
    return flags, values, directions, n_changes
