"""Independent float64 references for the core-engine tests.

Everything here is plain numpy/scipy, written from the formulas in
``shared/MODELS.md`` (von Wagner, Hochlenert & Hagedorn, J. Sound Vib. 302
(2007), eqs. (1)-(5) and (36)). Nothing imports ``squealjax.models`` or the
kernels: the matrices, the state matrix, the eigenvalues, the stability
tolerance and the critical-parameter search are all re-implemented, so a test
comparing the package with this module compares two independent codes.

All builders are vectorised: parameters are scalars or arrays that broadcast,
matrices come back with shape ``broadcast(params) + (n, n)``.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import scipy.linalg

EPS = np.finfo(np.float64).eps

#: Parameter names of each model, in the order MODELS.md lists them.
PARAMETER_NAMES = {
    "vonwagner": ("h", "r", "Theta", "Phi", "k_t", "d_t", "k", "d", "N0", "mu", "Omega"),
    "shin": ("m1", "m2", "c1", "c2", "k1", "k2", "N", "alpha"),
    "hoffmann": ("m", "k1", "k2", "k3", "alpha1", "alpha2", "mu"),
    "popp": ("m", "J", "d1", "d2", "c1", "c2", "c3", "s", "h", "mu"),
    "popp-preload": ("m", "J", "d1", "d2", "c1", "c2", "c3", "s", "h", "mu", "N0"),
}

#: von Wagner et al., Section 4 (MODELS.md table). Phi defaults to 2*Theta.
PAPER_DEFAULTS = {
    "h": 0.02,
    "r": 0.13,
    "Theta": 0.16,
    "Phi": 0.32,
    "k_t": 1.88e7,
    "d_t": 0.1,
    "k": 6.0e6,
    "d": 5.0,
    "N0": 3000.0,
    "mu": 0.6,
    "Omega": 5 * math.pi,
}

NDOF = {name: 2 for name in PARAMETER_NAMES}


# ---------------------------------------------------------------------------
# M, D, K by hand
# ---------------------------------------------------------------------------
def _stack(rows):
    """Nested lists of broadcastable entries -> array of shape broadcast + (n, m)."""
    flat = np.broadcast_arrays(*[np.asarray(e, dtype=np.float64) for row in rows for e in row])
    n, m = len(rows), len(rows[0])
    out = np.stack(flat, axis=-1)
    return out.reshape(out.shape[:-1] + (n, m))


def vonwagner_matrices(h, r, Theta, Phi, k_t, d_t, k, d, N0, mu, Omega):
    """Eq. (36)."""
    M = _stack([[Theta, 0], [0, Theta]])
    D = _stack(
        [
            [mu * N0 * h**2 / (2 * r * Omega) + 2 * d * r**2 + d_t, Phi * Omega],
            [-Phi * Omega - mu * d * h * r, d_t],
        ]
    )
    K = _stack(
        [
            [k_t + 2 * k * r**2 + N0 * h, mu * N0 * h**2 / (2 * r)],
            [-mu * (k * h * r + 2 * N0 * r), k_t + (1 + mu**2) * N0 * h],
        ]
    )
    return M, D, K


def shin_matrices(m1, m2, c1, c2, k1, k2, N, alpha):
    """Eqs. (1)-(2), linearised: the falling friction law adds -N*alpha damping."""
    na = N * alpha
    M = _stack([[m1, 0], [0, m2]])
    D = _stack([[c1 - na, na], [na, c2 - na]])
    K = _stack([[k1, 0], [0, k2]])
    return M, D, K


def hoffmann_entries(k1, k2, k3, alpha1, alpha2):
    """(k11, k12, k21, k22) of eq. (3), without the friction term."""
    c1, s1, c2, s2 = np.cos(alpha1), np.sin(alpha1), np.cos(alpha2), np.sin(alpha2)
    k11 = k1 * c1**2 + k2 * c2**2
    k12 = k1 * s1 * c1 + k2 * s2 * c2
    k22 = k1 * s1**2 + k2 * s2**2 + k3
    return k11, k12, k12, k22


def hoffmann_matrices(m, k1, k2, k3, alpha1, alpha2, mu):
    """Eq. (3)."""
    k11, k12, k21, k22 = hoffmann_entries(k1, k2, k3, alpha1, alpha2)
    zero = 0 * m
    M = _stack([[m, zero], [zero, m]])
    D = _stack([[zero, zero], [zero, zero]])
    K = _stack([[k11, k12 - mu * k3], [k21, k22]])
    return M, D, K


def hoffmann_mu_crit(k1, k2, k3, alpha1, alpha2):
    """Closed-form flutter boundary of eq. (3), valid for k21 > 0:
    (k11 - k22)^2 + 4 k21 (k12 - mu k3) = 0."""
    k11, k12, k21, k22 = hoffmann_entries(k1, k2, k3, alpha1, alpha2)
    return ((k11 - k22) ** 2 / (4 * k21) + k12) / k3


def popp_matrices(m, J, d1, d2, c1, c2, c3, s, h, mu):
    """Eq. (4)."""
    zero = 0 * m
    M = _stack([[m, zero], [zero, J]])
    D = _stack([[d1, zero], [zero, d2]])
    K = _stack([[c1 + c3, -c3 * s], [-c3 * (s - mu * h), c2 + c3 * (s**2 - mu * h * s)]])
    return M, D, K


def popp_preload_matrices(m, J, d1, d2, c1, c2, c3, s, h, mu, N0):
    """Eq. (5), as printed (note the + mu*h*s)."""
    zero = 0 * m
    M = _stack([[m, zero], [zero, J]])
    D = _stack([[d1, zero], [zero, d2]])
    K = _stack(
        [
            [c1 + c3, -c3 * s],
            [-c3 * (s - mu * h), c2 + c3 * (s**2 + mu * h * s) + 2 * N0 * (h * (1 + mu**2) + mu * s)],
        ]
    )
    return M, D, K


BUILDERS = {
    "vonwagner": vonwagner_matrices,
    "shin": shin_matrices,
    "hoffmann": hoffmann_matrices,
    "popp": popp_matrices,
    "popp-preload": popp_preload_matrices,
}


def complete(name, params, defaults):
    """Fill parameters the caller did not give: von Wagner's Phi follows 2*Theta,
    everything else takes ``defaults``."""
    full = dict(params)
    for p in PARAMETER_NAMES[name]:
        if p in full:
            continue
        if name == "vonwagner" and p == "Phi":
            full[p] = 2 * np.asarray(full.get("Theta", defaults["Theta"]), dtype=np.float64)
        else:
            full[p] = defaults[p]
    return full


def matrices(name, params, defaults=None):
    """(M, D, K) of a built-in model by hand; ``params`` may omit names given in ``defaults``."""
    full = complete(name, params, defaults or {})
    return BUILDERS[name](**{p: np.asarray(full[p], dtype=np.float64) for p in PARAMETER_NAMES[name]})


# ---------------------------------------------------------------------------
# state matrix, eigenvalues, stability
# ---------------------------------------------------------------------------
def state_matrix(M, D, K, dtype=np.float64):
    """A = [[0, I], [-M^-1 K, -M^-1 D]] in ``dtype``, shape (..., 2n, 2n)."""
    M, D, K = (np.asarray(X, dtype=dtype) for X in (M, D, K))
    batch = np.broadcast_shapes(M.shape[:-2], D.shape[:-2], K.shape[:-2])
    n = M.shape[-1]
    M, D, K = (np.broadcast_to(X, batch + (n, n)) for X in (M, D, K))
    Minv = np.linalg.inv(M)
    A = np.zeros(batch + (2 * n, 2 * n), dtype=dtype)
    A[..., :n, n:] = np.eye(n, dtype=dtype)
    A[..., n:, :n] = -(Minv @ K)
    A[..., n:, n:] = -(Minv @ D)
    return A


def eigvals_scipy(A):
    """scipy.linalg.eigvals point by point (LAPACK geev), complex, shape (..., m)."""
    A = np.asarray(A)
    flat = A.reshape((-1,) + A.shape[-2:])
    out = np.stack([scipy.linalg.eigvals(a) for a in flat])
    return out.reshape(A.shape[:-1])


def balanced(A):
    """(B, ||B||_inf): B = S^-1 A S with S = diag(I, s I), s = sqrt(||A21|| / ||A12||),
    the state matrix with its off-diagonal blocks balanced (same eigenvalues)."""
    A = np.asarray(A)
    n = A.shape[-1] // 2
    a = np.abs(A)
    n12 = np.max(a[..., :n, n:].sum(-1), axis=-1)
    n21 = np.max(a[..., n:, :n].sum(-1), axis=-1)
    s = np.ones_like(n12)
    ok = (n12 > 0) & (n21 > 0)
    s[ok] = np.sqrt(n21[ok] / n12[ok])
    B = A.copy()
    B[..., :n, n:] *= s[..., None, None]
    B[..., n:, :n] /= s[..., None, None]
    return B, np.max(np.abs(B).sum(-1), axis=-1)


def stability_tolerance(A, factor=1000.0):
    """The documented base tolerance: factor * eps * ||B||_inf (B: :func:`balanced`)."""
    eps = np.finfo(np.asarray(A).dtype).eps
    return factor * eps * balanced(A)[1]


def condition_numbers(B):
    """Eigenvalues and their condition numbers ||x_i|| ||y_i|| / |y_i^H x_i|, with the
    left eigenvectors taken from X^-1 (rows of X^-1 are y_i^H with y_i^H x_i = 1)."""
    lam, X = np.linalg.eig(B)
    try:
        Yh = np.linalg.inv(X)
    except np.linalg.LinAlgError:  # an exactly defective matrix somewhere in the batch
        Yh = np.linalg.pinv(X)
    kappa = np.linalg.norm(X, axis=-2) * np.linalg.norm(Yh, axis=-1)
    return lam, kappa


def margin(A, factor=1000.0):
    """max_i (Re lambda_i - tol_i), tol_i = min(factor eps ||B|| kappa_i, factor sqrt(eps) ||B||):
    > 0 iff unstable (the package's documented rule, re-implemented).
    factor = 0: the bare sign of max Re(lambda)."""
    A = np.asarray(A)
    if factor == 0:
        return max_real(A)
    B, norm = balanced(A)
    eps = np.finfo(A.dtype).eps
    lam, kappa = condition_numbers(B)
    base = (factor * eps * norm)[..., None]
    tol = np.minimum(base * np.nan_to_num(kappa, nan=np.inf), base / np.sqrt(eps))
    return np.max(lam.real - tol, axis=-1)


def max_real(A):
    """max Re(lambda), numpy (batched geev)."""
    return np.max(np.linalg.eigvals(A).real, axis=-1)


def unstable(A, factor=1000.0):
    """Reference classification (see :func:`margin`)."""
    return margin(A, factor) > 0


def least_stable(lam):
    """(growth [1/s], frequency [Hz], damping ratio) of the eigenvalue with the largest real part."""
    idx = np.argmax(lam.real, axis=-1)
    top = np.take_along_axis(lam, idx[..., None], axis=-1)[..., 0]
    return top.real, np.abs(top.imag) / (2 * np.pi), -top.real / np.abs(top)


def match_distance(a, b):
    """max_k |a_k - b_pi(k)| minimised over permutations pi, per row (shape (...,))."""
    a, b = np.broadcast_arrays(np.asarray(a), np.asarray(b))
    m = a.shape[-1]
    dist = np.abs(a[..., :, None] - b[..., None, :])  # (..., m, m)
    best = np.full(a.shape[:-1], np.inf)
    rows = np.arange(m)
    for perm in itertools.permutations(range(m)):
        best = np.minimum(best, np.max(dist[..., rows, list(perm)], axis=-1))
    return best


# ---------------------------------------------------------------------------
# slow critical-parameter reference: dense scan + bisection, numpy eigenvalues
# ---------------------------------------------------------------------------
def critical(
    state_fn,
    lo,
    hi,
    npoints,
    *,
    scan_points=400,
    log=None,
    rtol=1e-14,
    factor=1000.0,
):
    """Smallest x in [lo, hi] where ``state_fn(x)`` is unstable, for ``npoints`` points.

    Args:
        state_fn: ``x -> A`` with x of shape (npoints,) or (S, npoints),
            returning state matrices of shape x.shape + (m, m).
        lo, hi: the range.
        scan_points: size of the dense scan (geometric if ``log``).
        log: geometric scan/bisection; default: lo > 0 and hi/lo >= 10.
        rtol: relative width the bracket is bisected down to.
        factor: stability tolerance factor (0: the bare sign of max Re).

    Returns:
        (value, status, changes): float64 (npoints,), status 0 crossing /
        1 unstable at lo / 2 stable, number of stability changes on the scan.
    """
    if log is None:
        log = lo > 0 and hi / lo >= 10
    scan = np.geomspace(lo, hi, scan_points) if log else np.linspace(lo, hi, scan_points)
    scan[0], scan[-1] = lo, hi
    xs = np.broadcast_to(scan[:, None], (scan_points, npoints))
    flags = unstable(state_fn(xs), factor)  # (S, P)
    found = flags.any(axis=0)
    first = np.argmax(flags, axis=0)
    changes = np.sum(flags[1:] != flags[:-1], axis=0)
    status = np.where(flags[0], 1, np.where(found, 0, 2))
    a = scan[np.maximum(first - 1, 0)].copy()
    b = scan[first].copy()
    active = status == 0
    for _ in range(200):
        if not np.any(active & (b - a > rtol * np.abs(b))):
            break
        mid = np.sqrt(a * b) if log else 0.5 * (a + b)
        u = unstable(state_fn(mid), factor)
        a = np.where(u, a, mid)
        b = np.where(u, mid, b)
    value = np.where(status == 0, b, np.where(status == 1, lo, np.nan))
    return value, status, changes


def model_critical(name, over, lo, hi, params, defaults, **kw):
    """:func:`critical` for a built-in model; ``params`` are 1-D arrays of equal length
    (or scalars), ``over`` not among them."""
    full = complete(name, params, defaults)
    full.pop(over, None)
    if name == "vonwagner" and over == "Theta" and "Phi" not in params:
        raise NotImplementedError("Phi follows Theta: give Phi explicitly")
    npoints = int(np.prod(np.broadcast_shapes(*(np.shape(v) for v in full.values()))))
    full = {k: np.broadcast_to(np.asarray(v, dtype=np.float64), (npoints,)) for k, v in full.items()}

    def state_fn(x):
        args = {k: np.broadcast_to(v, x.shape) for k, v in full.items()}
        args[over] = x
        return state_matrix(*BUILDERS[name](**args))

    return critical(state_fn, lo, hi, npoints, **kw)


# ---------------------------------------------------------------------------
# random points within sensible physical ranges
# ---------------------------------------------------------------------------
def _uniform(a, b):
    return lambda rng, n: rng.uniform(a, b, n)


def _log_uniform(a, b):
    return lambda rng, n: np.exp(rng.uniform(np.log(a), np.log(b), n))


#: Sampling ranges per model and parameter (all varied at once).
RANGES = {
    "vonwagner": {
        "h": _uniform(0.01, 0.04),
        "r": _uniform(0.08, 0.2),
        "Theta": _uniform(0.08, 0.3),
        "Phi": _uniform(1.6, 2.0),  # times Theta (perpendicular-axis theorem: Phi <= 2 Theta)
        "k_t": _log_uniform(5e6, 5e7),
        "d_t": _log_uniform(0.01, 1.0),
        "k": _log_uniform(1e6, 2e7),
        "d": _uniform(0.0, 20.0),
        "N0": _uniform(500.0, 6000.0),
        "mu": _uniform(0.1, 0.9),
        "Omega": _log_uniform(1.0, 300.0),
    },
    "shin": {
        "m1": _uniform(0.2, 1.0),
        "m2": _uniform(1.0, 5.0),
        "c1": _uniform(0.5, 5.0),
        "c2": _uniform(1.0, 10.0),
        "k1": _log_uniform(1e4, 5e4),
        "k2": _log_uniform(5e4, 2e5),
        "N": _uniform(100.0, 3000.0),
        "alpha": _uniform(-2e-3, 1e-2),
    },
    "hoffmann": {
        "m": _uniform(0.5, 2.0),
        "k1": _uniform(1e4, 3e4),
        "k2": _uniform(0.5e4, 1.5e4),
        "k3": _uniform(1e4, 3e4),
        "alpha1": _uniform(0.3, 0.7),
        "alpha2": _uniform(2.2, 2.8),
        "mu": _uniform(0.0, 1.5),
    },
    "popp": {
        "m": _uniform(0.5, 2.0),
        "J": _uniform(3e-4, 1e-3),
        "d1": _uniform(0.0, 2.0),
        "d2": _uniform(0.0, 2e-3),
        "c1": _log_uniform(5e4, 2e5),
        "c2": _log_uniform(50.0, 200.0),
        "c3": _log_uniform(5e4, 2e5),
        "s": _uniform(-0.02, 0.02),
        "h": _uniform(0.01, 0.03),
        "mu": _uniform(0.0, 1.5),
    },
}
RANGES["popp-preload"] = {**RANGES["popp"], "N0": _uniform(0.0, 500.0)}


def random_params(name, rng, n, exclude=()):
    """``n`` random points of model ``name``: every parameter varied at once."""
    out = {p: f(rng, n) for p, f in RANGES[name].items() if p not in exclude}
    if name == "vonwagner" and "Phi" in out:
        out["Phi"] = out["Phi"] * out.get("Theta", PAPER_DEFAULTS["Theta"])
    return out


def random_hoffmann(rng, n, mu_max=5.0):
    """Random Hoffmann stiffness/mass points (no ``mu``) with k21 > 0 and
    0.05 < mu_crit < mu_max, and their closed-form mu_crit."""
    out = {p: np.empty(0) for p in ("m", "k1", "k2", "k3", "alpha1", "alpha2")}
    crit = np.empty(0)
    while crit.size < n:
        p = random_params("hoffmann", rng, 4 * n, exclude=("mu",))
        stiff = {k: p[k] for k in ("k1", "k2", "k3", "alpha1", "alpha2")}
        mc = hoffmann_mu_crit(**stiff)
        ok = (hoffmann_entries(**stiff)[2] > 0) & (mc > 0.05) & (mc < mu_max)
        out = {k: np.concatenate([out[k], p[k][ok]]) for k in out}
        crit = np.concatenate([crit, mc[ok]])
    return {k: v[:n] for k, v in out.items()}, crit[:n]
