"""Throughput of squealjax's kernels against LAPACK baselines, side by side.

    squealjax bench [--points N] [--out bench.json]
    .venv/bin/python benchmarks/bench.py [--points N]     # writes benchmarks/results/latest.json

All rows run on the same random von Wagner points (k, d, N0, mu, r and Omega
varied at once; the critical-speed rows drop Omega). Each row reports points
per second in steady state (best of ``--reps`` calls after a first call),
the compile time (first call minus steady state), the process's peak RSS
after the row, and its accuracy against the LAPACK reference. Then two
experiments: how the public API scales from one core to all (pinned to one
core, all cores on one JAX device, one device per core as squealjax sets up
by default; see :mod:`squealjax.devices`) for is_stable, eigenvalues and
critical speeds, with the CPU time a point costs in each, the compiled
kernels alone timed on the pinned core (times the cores: the most these
kernels can reach on the machine, the *ceiling*) and, for comparison, one
pinned one-core process a core side by side (what the cores give where
nothing is shared in a process); and JAX's persistent compilation cache
(cold vs. warm process).
The table is printed and written to JSON (``--out``).
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import os
import platform
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

#: How worker processes run this module (``python -m``: works installed or from a checkout).
_SELF = [sys.executable, "-m", "squealjax.benchmark"]

#: Parameter ranges of the benchmark points (several varied at once).
RANGES = {
    "k": ("log", 1e6, 2e7),
    "d": ("lin", 0.0, 20.0),
    "N0": ("lin", 500.0, 6000.0),
    "mu": ("lin", 0.1, 0.9),
    "r": ("lin", 0.08, 0.2),
    "Omega": ("log", 1.0, 300.0),
}

#: Targets of the throughput issue (see benchmarks/README.md).
TARGETS = {
    "stability": "≥200M points/s and ≥500x vmap(eigvals)",
    "cores": "2 cores ≥1.8x one",
    "eigenvalues": "≥30x vmap(eigvals), error ≤1e-10|λ|",
    "critical": "≥5M points/s and ≥2000x numpy bisection",
    "sweep": "end-to-end within 1.5x of the kernel",
}


def make_points(n: int, seed: int = 0, omega: bool = True) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    out = {}
    for name, (kind, lo, hi) in RANGES.items():
        if name == "Omega" and not omega:
            continue
        u = rng.uniform(0.0, 1.0, n)
        out[name] = np.exp(np.log(lo) + u * (np.log(hi) - np.log(lo))) if kind == "log" else lo + u * (hi - lo)
    return out


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # kB on Linux


def cpu_info() -> dict[str, object]:
    model = platform.processor() or "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {"cpu": model, "cores": os.cpu_count(), "python": platform.python_version()}


#: :func:`timed` repeats a call at least this long in all (seconds of steady
#: calls), so that a fast row is the best of many calls, as timeit's
#: autorange does: on the 2-vCPU VMs this project runs on, a 40 ms call's
#: best of 3 read 1.38e7 eigenvalue points/s in one run and its best of 10
#: 2.53e7 in the next (the other core's load comes and goes). Baselines and
#: kernels alike: every row is timed the same way.
#: :func:`main` sets it from ``--min-time`` (and passes that on to its
#: worker processes).
MIN_STEADY_S = 1.0
#: ... and at most this many steady calls.
MAX_REPS = 50


def timed(fn, reps: int, min_time: float | None = None, cpu: dict | None = None) -> tuple[object, float, float]:
    """(result, first-call seconds, best steady-state seconds): ``fn`` once,
    then at least ``reps`` more times and until those took ``min_time`` in
    all (default :data:`MIN_STEADY_S`), but no more than ``max(reps,
    MAX_REPS)`` times; ``reps == 0``: the first call only.

    ``cpu``: a dict to fill with the steady calls' medians (seconds a call):
    ``wall_s``, ``caller_cpu_s`` (the calling thread's CPU time: the API's
    Python, dispatches, gathers and copies, which share the cores with the
    devices' threads) and ``process_cpu_s`` (all threads); their clocks are
    read outside the timed window."""
    min_time = MIN_STEADY_S if min_time is None else min_time
    t0 = time.perf_counter()
    out = fn()
    first = time.perf_counter() - t0
    best = first if reps == 0 else math.inf
    done, spent, calls = 0, 0.0, []
    while reps and (done < reps or spent < min_time) and done < max(reps, MAX_REPS):
        # the process's window encloses the thread's, so a call's caller CPU
        # never reads above its process CPU (read side by side, it did by a
        # few microseconds on short calls; medians keep a per-call order)
        p0 = time.process_time()
        c0 = time.thread_time()
        t0 = time.perf_counter()
        out = fn()
        dt = time.perf_counter() - t0
        c1 = time.thread_time()
        calls.append((dt, c1 - c0, time.process_time() - p0))
        best, done, spent = min(best, dt), done + 1, spent + dt
    if cpu is not None and calls:
        cpu.update(zip(("wall_s", "caller_cpu_s", "process_cpu_s"), (float(x) for x in np.median(calls, axis=0))))
    return out, first, best


# ---------------------------------------------------------------------------
# reference state matrices and eigenvalues (numpy, LAPACK)
# ---------------------------------------------------------------------------
def matrices(points: dict[str, np.ndarray]):
    """M, D, K of von Wagner's model at the points (the package's model, batched)."""
    import jax
    import jax.numpy as jnp

    import squealjax as sj

    mdl = sj.model("vonwagner")
    values, shape = mdl.resolve(points)
    values = {k: jnp.asarray(np.broadcast_to(v, shape)) for k, v in values.items()}
    with jax.enable_x64(True):
        return tuple(np.asarray(X) for X in jax.jit(jax.vmap(mdl.build))(values))


def state_matrices(M, D, K) -> np.ndarray:
    n = M.shape[0]
    Minv = np.linalg.inv(M)
    A = np.zeros((n, 4, 4))
    A[:, :2, 2:] = np.eye(2)
    A[:, 2:, :2] = -(Minv @ K)
    A[:, 2:, 2:] = -(Minv @ D)
    return A


def match_error(lam: np.ndarray, ref: np.ndarray) -> float:
    """max over points of min over permutations of max |lam - ref_perm| / max |ref|."""
    dist = np.abs(lam[:, :, None] - ref[:, None, :])
    best = np.full(lam.shape[0], np.inf)
    for perm in itertools.permutations(range(4)):
        best = np.minimum(best, dist[:, range(4), list(perm)].max(-1))
    return float(np.max(best / np.abs(ref).max(-1)))


def numpy_vonwagner(points: dict[str, np.ndarray]) -> np.ndarray:
    """State matrices of eq. (36) in plain numpy (the paper's defaults for the rest)."""
    p = {"h": 0.02, "r": 0.13, "Theta": 0.16, "k_t": 1.88e7, "d_t": 0.1, "k": 6.0e6, "d": 5.0,
         "N0": 3000.0, "mu": 0.6, "Omega": 5 * np.pi, **points}
    p.setdefault("Phi", 2 * np.asarray(p["Theta"]))
    n = max(np.size(v) for v in p.values())
    p = {k: np.broadcast_to(np.asarray(v, dtype=float), (n,)) for k, v in p.items()}
    h, r, Th, Ph, kt, dt, k, d, N0, mu, Om = (p[x] for x in ("h", "r", "Theta", "Phi", "k_t", "d_t", "k", "d",
                                                             "N0", "mu", "Omega"))
    D = np.stack([np.stack([mu * N0 * h**2 / (2 * r * Om) + 2 * d * r**2 + dt, Ph * Om], -1),
                  np.stack([-Ph * Om - mu * d * h * r, dt], -1)], -2)
    K = np.stack([np.stack([kt + 2 * k * r**2 + N0 * h, mu * N0 * h**2 / (2 * r)], -1),
                  np.stack([-mu * (k * h * r + 2 * N0 * r), kt + (1 + mu**2) * N0 * h], -1)], -2)
    A = np.zeros((n, 4, 4))
    A[:, 0, 2] = A[:, 1, 3] = 1.0
    A[:, 2:, :2] = -K / Th[:, None, None]
    A[:, 2:, 2:] = -D / Th[:, None, None]
    return A


def numpy_critical(points: dict[str, np.ndarray], lo: float, hi: float, scan_points: int = 128,
                   rtol: float = 1e-12) -> np.ndarray:
    """The numpy baseline of the critical speed: geometric scan + bisection,
    vectorised over the points, LAPACK eigenvalues of stacked 4 x 4 matrices
    at every step, stability by ``max Re(lambda) > 0`` (no tolerance)."""
    n = len(next(iter(points.values())))
    scan = np.geomspace(lo, hi, scan_points)

    def unstable(omega):
        return np.linalg.eigvals(numpy_vonwagner(dict(points, Omega=omega))).real.max(-1) > 0

    flags = np.stack([unstable(np.full(n, x)) for x in scan])
    first = np.argmax(flags, axis=0)
    found = flags.any(axis=0) & ~flags[0]
    a = scan[np.maximum(first - 1, 0)]
    b = scan[first]
    steps = math.ceil(math.log2(math.log(scan[1] / scan[0]) / math.log1p(rtol))) + 1
    for _ in range(steps):
        mid = np.sqrt(a * b)
        u = unstable(mid)
        a, b = np.where(u, a, mid), np.where(u, mid, b)
    return np.where(found, b, np.nan)


# ---------------------------------------------------------------------------
# rows
# ---------------------------------------------------------------------------
def run_rows(n: int, n_crit: int, n_crit_ref: int, n_numpy_crit: int, reps: int) -> list[dict]:
    import jax
    import jax.numpy as jnp

    import squealjax as sj
    from squealjax.kernels import batching, critical_hurwitz, pair_roots, quartic

    rows: list[dict] = []
    points = make_points(n, seed=1)
    M, D, K = matrices(points)
    A = state_matrices(M, D, K)

    def row(name, kind, n_points, first, best, accuracy=None, note="", cpu=None):
        r = {
            "row": name, "kind": kind, "points": n_points, "points_per_s": n_points / best,
            "steady_s": best, "compile_s": max(first - best, 0.0), "peak_rss_mb": peak_rss_mb(),
            "accuracy": accuracy, "note": note,
        }
        if cpu:
            r["cpu"] = cpu
        rows.append(r)
        print(f"  {name:42s} {r['points_per_s']:12.4g} pts/s  compile {r['compile_s']:6.2f}s", flush=True)
        return r

    # -- eigenvalue baselines ---------------------------------------------
    # the baselines get as many calls as the kernels they are compared with
    ref, first, best = timed(lambda: np.linalg.eigvals(A), reps)
    row("numpy.linalg.eigvals (stacked 4x4)", "baseline-eig", n, first, best, note="LAPACK geev, the reference")
    with jax.enable_x64(True):
        vm = jax.jit(jax.vmap(jnp.linalg.eigvals))
        Aj = jnp.asarray(A)
        lam, first, best = timed(lambda: np.asarray(jax.block_until_ready(vm(Aj))), reps)
    sub = slice(0, min(n, 100_000))
    row("jax.jit(jax.vmap(jnp.linalg.eigvals))", "baseline-eig", n, first, best,
        accuracy={"max_rel_err": match_error(lam[sub], ref[sub])})

    # -- eigenvalues --------------------------------------------------------
    with jax.enable_x64(True):
        Mj, Dj, Kj = (jnp.asarray(x) for x in (M, D, K))
        declined = float(np.mean(~np.asarray(jax.jit(pair_roots.pair_roots)(Mj, Dj, Kj)[2])))
    cpu = {}
    lam, first, best = timed(lambda: sj.eigenvalues("vonwagner", **points), reps, cpu=cpu)
    row("squealjax eigenvalues (auto: pair roots)", "eigenvalues", n, first, best, cpu=cpu,
        accuracy={"max_rel_err": match_error(lam[sub], ref[sub]), "general_path_share": declined},
        note="public API: two-pair closed form + one Newton step per pair, the general factorisation where declined")
    with jax.enable_x64(True):
        pr = jax.jit(jax.vmap(pair_roots.eigenvalues_matrices))
        lam, first, best = timed(lambda: np.asarray(jax.block_until_ready(pr(Mj, Dj, Kj))), reps)
        row("pair_roots kernel", "eigenvalues", n, first, best,
            accuracy={"max_rel_err": match_error(lam[sub], ref[sub])}, note="M, D, K in, one call, one device")
        roots = jax.jit(quartic.quartic_roots, static_argnums=3)
        for refine in (False, True):
            lam, first, best = timed(lambda: np.asarray(jax.block_until_ready(roots(Mj, Dj, Kj, refine))), reps)
            row(f"quartic_roots kernel (refine={refine})", "eigenvalues", n, first, best,
                accuracy={"max_rel_err": match_error(lam[sub], ref[sub])}, note="M, D, K in, one call")
    nref = min(n, 200_000)
    pref = {k: v[:nref] for k, v in points.items()}
    lam, first, best = timed(lambda: sj.Options(method="eigenvalues").eigenvalues("vonwagner", **pref), 1)
    row("squealjax eigenvalues (method='eigenvalues')", "eigenvalues", nref, first, best,
        accuracy={"max_rel_err": match_error(lam[: sub.stop], ref[: min(nref, sub.stop)])}, note="LAPACK path")

    # -- stability ----------------------------------------------------------
    stable_cpu = {}
    stable, first, best = timed(lambda: sj.is_stable("vonwagner", **points), reps, cpu=stable_cpu)
    ref_stable, rfirst, rbest = timed(lambda: sj.Options(method="eigenvalues").is_stable("vonwagner", **points), 0)
    disagree = int(np.sum(stable != ref_stable))
    # which stage of is_stable decides: tier 1, tier 1b on its open points (in
    # the chunk's program, or after it where the program had no room), the
    # tiered indicator on the rest
    mdl_s = sj.model("vonwagner")
    values_s, shape_s = mdl_s.resolve(points)
    _, (open_host, open1b) = sj.Options().stability_codes(mdl_s, values_s, shape_s)
    with jax.enable_x64(True):
        tier1_codes = batching.evaluate(quartic.hurwitz_class, (mdl_s,), values_s, shape_s,
                                        batching.CLASSIFICATION_CHUNK_SIZE, looped=True)
    tier_share = {"open_after_tier1": float(np.mean(tier1_codes == quartic.CLASS_OPEN)),
                  "open_after_program": open_host / n, "open_after_tier1b": open1b / n}
    row("squealjax is_stable (auto: tier 1, 1b, tiered)", "stability", n, first, best, cpu=stable_cpu,
        accuracy={"disagreements": disagree, **tier_share},
        note="public API (checks, chunking, padding): tier 1 and tier 1b in each chunk's program, tier 1b "
        "again on the open points it had no room for, the tiered indicator on what is left")
    # the compiled chunk program alone, on device arrays, chunk by chunk
    tier1 = kernel_alone("stability", points, reps)
    row("tier-1 + 1b chunk program alone (device arrays)", "stability", tier1["points"], tier1["first_s"],
        tier1["best_s"], accuracy={"open_fraction": tier_share["open_after_program"]},
        note=f"the API's chunk program of quartic.hurwitz_class_refined (looped), chunks of {tier1['chunk']} "
        f"over {tier1['devices']} device(s), no Python checks or copies; open points not decided")
    row("squealjax is_stable (method='eigenvalues')", "stability", n, rfirst, rbest,
        note="LAPACK geev with eigenvectors (the reference rule); timed once")

    # -- critical speed -----------------------------------------------------
    cpoints = make_points(n_crit, seed=2, omega=False)
    critical_cpu = {}
    res, first, best = timed(lambda: sj.critical_result("vonwagner", "Omega", 1e-2, 1e4, **cpoints), reps,
                             cpu=critical_cpu)
    sub_ref = {k: v[:n_crit_ref] for k, v in cpoints.items()}
    ref_res, rfirst, rbest = timed(
        lambda: sj.Options(method="eigenvalues").critical_result("vonwagner", "Omega", 1e-2, 1e4, **sub_ref), 0)
    cvalues, cshape = sj.model("vonwagner").resolve(cpoints, exclude=("Omega",))
    with jax.enable_x64(True):
        codes = np.asarray(batching.evaluate(critical_hurwitz.constant_sign, critical_static()[:3], cvalues, cshape))
        # points the scan kernels and the later passes (as the API runs them) hand on to the tiered search
        flags = np.full(codes.shape, critical_hurwitz.FALLBACK_NONE, np.int8)
        for code, kernel in critical_hurwitz.SCAN_KERNELS.items():
            at = np.flatnonzero(codes == code)
            if at.size:
                flags[at] = np.asarray(batching.evaluate(kernel, critical_static(), cvalues, cshape, at=at)[3])
        for flag, kernel in critical_hurwitz.LATER_PASSES:
            again = np.flatnonzero(flags == flag)
            if again.size:
                flags[again] = np.asarray(batching.evaluate(kernel, critical_static(), cvalues, cshape, at=again)[3])
        flagged = int(np.sum(flags != critical_hurwitz.FALLBACK_NONE))
    scanned_share = float(np.mean(np.isin(codes, list(critical_hurwitz.SCAN_KERNELS))))
    h3_share = float(np.mean(codes == critical_hurwitz.SIGN_CHANGES))
    a, b = res.value[:n_crit_ref], ref_res.value
    both = np.isfinite(a) & np.isfinite(b)
    rel = float(np.max(np.abs(a[both] - b[both]) / np.abs(b[both]))) if both.any() else 0.0
    row("squealjax critical Omega (auto)", "critical", n_crit, first, best, cpu=critical_cpu,
        accuracy={"max_rel_diff_vs_eigenvalues": rel,
                  "status_disagreements": int(np.sum(res.status[:n_crit_ref] != ref_res.status)),
                  "compared_points": int(n_crit_ref)},
        note="constant-sign pre-pass (Descartes on the expanded H3), then scan 128 + ITP on the shifted "
        f"Hurwitz value on the rest, rtol 1e-12, lo=1e-2, hi=1e4 (scanned: {scanned_share:.2%} of points, "
        f"{h3_share:.2%} on H3 alone; fallback to the tiered search: {flagged} points)")
    # the same on a smaller call: each call's later passes (the slow crossings'
    # second ITP pass, the reference search on the few flagged points) take
    # a few ms however many points it has
    small = min(n_crit, 1 << 16)
    spoints = {k: v[:small] for k, v in cpoints.items()}
    _, sfirst, sbest = timed(lambda: sj.critical_result("vonwagner", "Omega", 1e-2, 1e4, **spoints), reps)
    row(f"squealjax critical Omega (auto), {small} points a call", "critical", small, sfirst, sbest,
        note="as above on the first points: the later passes' fixed cost per call shows")
    row("squealjax critical Omega (method='eigenvalues')", "critical", n_crit_ref, rfirst, rbest,
        note=f"LAPACK path on the first {n_crit_ref} points, timed once")
    npts = {k: v[:n_numpy_crit] for k, v in cpoints.items()}
    t0 = time.perf_counter()
    nvals = numpy_critical(npts, 1e-2, 1e4)
    elapsed = time.perf_counter() - t0
    fin = np.isfinite(nvals) & np.isfinite(res.value[:n_numpy_crit])
    nrel = float(np.max(np.abs(nvals[fin] - res.value[:n_numpy_crit][fin]) / np.abs(nvals[fin]))) if fin.any() else 0.0
    row("numpy bisection baseline (critical Omega)", "baseline-critical", n_numpy_crit, elapsed, elapsed,
        accuracy={"max_rel_diff_vs_auto": nrel},
        note=f"vectorised over {n_numpy_crit} points, timed once and extrapolated per point; "
        "bare sign of max Re (no tolerance), so values differ by the tolerance's ~1e-9")

    # -- critical parameter of the other two-DOF models ----------------------
    for name, over, lo, hi in OTHER_CRITICAL:
        opoints = spread_points(name, over, min(n_crit, OTHER_CRITICAL_POINTS), seed=4)
        ores, ofirst, obest = timed(lambda: sj.critical_result(name, over, lo, hi, **opoints), reps)
        handed = _handed_counts(lambda: sj.critical_result(name, over, lo, hi, **opoints))  # compiled by now
        nref_o = min(len(next(iter(opoints.values()))), n_crit_ref // 4)
        sub_o = {k: v[:nref_o] for k, v in opoints.items()}
        oref = sj.Options(method="eigenvalues").critical_result(name, over, lo, hi, **sub_o)
        a, b = ores.value[:nref_o], oref.value
        both = np.isfinite(a) & np.isfinite(b)
        row(f"squealjax critical {over} (auto), {name}", "critical-other", ores.value.size, ofirst, obest,
            accuracy={"max_rel_diff_vs_eigenvalues": float(np.max(np.abs(a[both] - b[both]) / np.abs(b[both])))
                      if both.any() else 0.0,
                      "status_disagreements": int(np.sum(ores.status[:nref_o] != oref.status)),
                      "changes_disagreements": int(np.sum(ores.changes[:nref_o] != oref.changes)),
                      "compared_points": int(nref_o),
                      "kappa_pass_share": handed.get("critical_point_hurwitz_kappa", 0) / ores.value.size,
                      "tiered_search_share": handed.get("_critical_point", 0) / ores.value.size},
            note=f"{over} over [{lo:g}, {hi:g}], every other parameter at its default times a random factor in "
            "[1/2, 2]; shares: points handed to the kappa pass and to the tiered search")
    return rows


#: Critical-parameter rows of the other built-in two-DOF models: ``(model,
#: over, lo, hi)``, on :data:`OTHER_CRITICAL_POINTS` points each (their
#: crossings' pairs are not nearly normal, so they exercise the kappa pass
#: and the tiered search that von Wagner's hardly use).
OTHER_CRITICAL = (("shin", "N", 0.0, 5000.0), ("popp", "mu", 0.0, 2.0))
OTHER_CRITICAL_POINTS = 1 << 14


def spread_points(name: str, over: str, n: int, seed: int = 0) -> dict[str, np.ndarray]:
    """``n`` random points of model ``name``: every parameter but ``over``
    (and those whose default follows a rule) at its default times a
    log-uniform factor in ``[1/2, 2]`` (within the bounds of every built-in
    model's parameters, whose defaults are positive or unbounded)."""
    import squealjax as sj

    rng = np.random.default_rng(seed)
    return {p.name: p.default * np.exp(rng.uniform(-math.log(2.0), math.log(2.0), n))
            for p in sj.model(name).parameters if p.name != over and p.default_rule is None and p.default != 0}


def _handed_counts(call) -> dict[str, int]:
    """How many points each later pass of one ``call`` ran on: the
    :func:`squealjax.kernels.batching.evaluate` calls with ``at``, by kernel
    name (the call's result is discarded)."""
    from squealjax.kernels import batching

    counts: dict[str, int] = {}
    evaluate = batching.evaluate

    def counting(point_fn, *args, at=None, **kw):
        if at is not None:
            counts[point_fn.__name__] = counts.get(point_fn.__name__, 0) + len(at)
        return evaluate(point_fn, *args, at=at, **kw)

    batching.evaluate = counting
    try:
        call()
    finally:
        batching.evaluate = evaluate
    return counts


#: The per-point kernels behind each public call, as :func:`kernel_alone` runs them.
KERNELS_ALONE = {
    "stability": "quartic.hurwitz_class_refined (tier 1, tier 1b on most of its open points)",
    "eigenvalues": "pair_roots.fast_eigenvalues (the API's first pass; random von Wagner points need no second)",
    "critical": "critical_hurwitz.constant_sign (bounds-checked) on every point + the scan kernels "
                "(critical_point_hurwitz_h3 on its SIGN_CHANGES points, critical_point_hurwitz on SIGN_UNKNOWN; "
                "Omega in 1e-2..1e4, "
                "default search: 128 values, rtol 1e-12) on the shares it leaves",
}


def critical_static() -> tuple:
    """The static arguments of the fast critical kernel for the benchmark's
    search (von Wagner, ``Omega`` in 1e-2..1e4, the default :class:`Search`),
    as :meth:`squealjax.Options.critical_result` builds them."""
    import squealjax as sj

    search = sj.Options().search
    scan = tuple(float(x) for x in search.scan(1e-2, 1e4))
    return sj.model("vonwagner"), "Omega", scan, search.is_log(1e-2, 1e4), search.rtol


def kernel_alone(kind: str, points: dict[str, np.ndarray], reps: int) -> dict:
    """Steady-state time of the compiled per-point kernel of ``kind`` (see
    :data:`KERNELS_ALONE`) on ``points``: the public API's own chunk program
    (:func:`squealjax.kernels.batching.compiled` with the API's parameter
    layout, and looped where the API loops it), on chunks already on the
    devices and dealt out over this process's devices in turn as
    :func:`squealjax.kernels.batching.evaluate` does, without its checks,
    copies and later passes (whole chunks only). Returns ``points``, ``chunk``,
    ``devices``, ``first_s``, ``best_s`` and ``points_per_s``."""
    import jax

    import squealjax as sj
    from squealjax import analysis
    from squealjax.kernels import batching, critical_hurwitz, pair_roots, quartic

    mdl = sj.model("vonwagner")
    if kind == "critical":
        # the API's two programs: the constant-sign pre-pass on every point,
        # the scan kernel on the points it leaves (timed here on all, the
        # same code for every point under vmap)
        values, shape = mdl.resolve({k: v for k, v in points.items() if k != "Omega"}, exclude=("Omega",))
        static = critical_static()
        # the pre-pass as the API compiles it, with the bounds check of its inputs
        sign = _program_alone(analysis._bounds_checked(critical_hurwitz.constant_sign), static[:3], False, values,
                              batching.CLASSIFICATION_CHUNK_SIZE, reps)
        with jax.enable_x64(True):
            codes = np.asarray(batching.evaluate(critical_hurwitz.constant_sign, static[:3], values, shape))
        per_point, first_s, out, scan = 1.0 / sign["points_per_s"], sign["first_s"], {}, sign
        for code, kernel in critical_hurwitz.SCAN_KERNELS.items():
            share = float(np.mean(codes == code))
            if share:  # timed on every point (the same code for every point under vmap)
                scan = _program_alone(kernel, static, False, values, batching.DEFAULT_CHUNK_SIZE, reps)
                per_point += share / scan["points_per_s"]
                first_s += scan["first_s"]
                out.update({f"{kernel.__name__}_points_per_s": scan["points_per_s"],
                            f"{kernel.__name__}_share": share})
        return {**scan, **out, "first_s": first_s, "best_s": scan["points"] * per_point,
                "points_per_s": 1.0 / per_point, "constant_sign_points_per_s": sign["points_per_s"],
                "scanned_share": float(np.mean(np.isin(codes, list(critical_hurwitz.SCAN_KERNELS))))}
    else:
        point_fn = quartic.hurwitz_class_refined if kind == "stability" else pair_roots.fast_eigenvalues
        static, looped = (mdl,), True
        values, _ = mdl.resolve(points)
        chunk = batching.CLASSIFICATION_CHUNK_SIZE if kind == "stability" else batching.DEFAULT_CHUNK_SIZE
    return _program_alone(point_fn, static, looped, values, chunk, reps)


def _program_alone(point_fn, static, looped, values, chunk, reps) -> dict:
    """:func:`kernel_alone`'s measurement of one per-point kernel on resolved ``values``."""
    import jax

    from squealjax.kernels import batching

    n = next(v.size for v in values.values() if v.ndim)
    chunk = min(chunk, n)
    names = tuple(sorted(k for k, v in values.items() if v.ndim))
    fixed_names = tuple(sorted(k for k, v in values.items() if not v.ndim))
    fixed = np.array([values[k] for k in fixed_names], dtype=np.float64)
    devices = jax.local_devices()
    fns = {d: batching.compiled(point_fn, *static, names=names, fixed_names=fixed_names, device=d, looped=looped)
           for d in devices}
    offsets = np.zeros(len(names), np.int32)
    with jax.enable_x64(True):
        pieces = []
        for i, s in enumerate(range(0, n - chunk + 1, chunk)):
            device = devices[i % len(devices)]
            # each parameter's chunk with the HEAD slack the chunk program expects
            arrays = tuple(jax.device_put(np.concatenate([values[k][s : s + chunk], np.zeros(batching.HEAD)]), device)
                           for k in names)
            pieces.append((fns[device], arrays, jax.device_put(offsets, device), jax.device_put(fixed, device)))

        def kernel():
            return jax.block_until_ready([fn(a, o, f) for fn, a, o, f in pieces])

        _, first, best = timed(kernel, reps)
    count = chunk * len(pieces)
    return {"points": count, "chunk": chunk, "devices": len(devices), "first_s": first, "best_s": best,
            "points_per_s": count / best}


def add_ratios(rows: list[dict]) -> None:
    by = {r["row"]: r for r in rows}
    np_eig = by["numpy.linalg.eigvals (stacked 4x4)"]["points_per_s"]
    vm_eig = by["jax.jit(jax.vmap(jnp.linalg.eigvals))"]["points_per_s"]
    np_crit = by["numpy bisection baseline (critical Omega)"]["points_per_s"]
    for r in rows:
        if r["kind"] in ("stability", "eigenvalues", "baseline-eig"):
            r["x_numpy_eigvals"] = r["points_per_s"] / np_eig
            r["x_vmap_eigvals"] = r["points_per_s"] / vm_eig
        if r["kind"] in ("critical", "baseline-critical"):
            r["x_numpy_bisection"] = r["points_per_s"] / np_crit


# ---------------------------------------------------------------------------
# experiments in fresh processes: cores, compilation cache
# ---------------------------------------------------------------------------
WORKER_CONFIGS = {
    # pinned to one core: squealjax then makes one CPU device (devices.usable_cores)
    "one-core": {"env": {}, "taskset": "0"},
    # every core, one device: what XLA's own threading gives
    "one-device": {"env": {"SQUEALJAX_CPU_DEVICES": "1"}},
    # every core, one device per core, chunks dealt out in turn (the default)
    "device-per-core": {"env": {}},
    # not the API's configuration but the machine's: one one-core process per
    # core, side by side, each pinned to its own core and timing the same calls
    # at the same moments (their rates summed); what the cores give where
    # nothing is shared in a process (JAX's runtime, its thread pool, the
    # calling thread), against which device-per-core's shortfall is measured
    "process-per-core": {"env": {}, "per_core": True},
}

#: The API calls each worker times, in order.
WORKER_CALLS = ("is_stable", "eigenvalues", "critical")
#: Seconds a process-per-core worker waits at a barrier for the others.
BARRIER_TIMEOUT_S = 900.0


def barrier(folder: str | Path, label: str, rank: int, ranks: int, timeout: float | None = None,
            busy: Callable[[], object] | None = None) -> None:
    """Wait until all ``ranks`` workers sharing ``folder`` have reached
    ``label`` (each leaves a file ``label.rank``), calling ``busy`` over and
    over meanwhile where given (else sleeping); raises RuntimeError after
    ``timeout`` seconds (default :data:`BARRIER_TIMEOUT_S`)."""
    folder = Path(folder)
    timeout = BARRIER_TIMEOUT_S if timeout is None else timeout
    (folder / f"{label}.{rank}").touch()
    deadline = time.monotonic() + timeout
    while True:
        missing = [r for r in range(ranks) if not (folder / f"{label}.{r}").exists()]
        if not missing:
            return
        if time.monotonic() > deadline:
            raise RuntimeError(f"side-by-side worker {rank}: workers {missing} did not reach {label!r} "
                               f"within {timeout:g} s")
        if busy is None:
            time.sleep(0.001)
        else:
            busy()


def worker(config: str, n: int, n_crit: int, reps: int = 3, sync: tuple[str, int, int] | None = None) -> dict:
    """Steady-state public is_stable, eigenvalues and critical_result in this
    process (see WORKER_CONFIGS): each call's ``points_per_s``, ``compile_s``
    and the medians of its steady calls' ``wall_s`` and ``process_cpu_s``
    (all threads: the CPU a call costs, however many cores it ran on).

    ``sync``: ``(folder, rank, ranks)`` of a process-per-core worker: each
    call runs once (compiling) and then waits at a :func:`barrier` until the
    other workers are there too, and after its steady calls it goes on
    calling until they are all done with theirs, so that every timed call
    runs beside the others' (none beside an idle core)."""
    import jax

    import squealjax as sj

    out = {"config": config, "devices": jax.device_count()}
    points = make_points(n, seed=1)
    cpoints = make_points(n_crit, seed=2, omega=False)
    calls = {
        "is_stable": (lambda: sj.is_stable("vonwagner", **points), n),
        "eigenvalues": (lambda: sj.eigenvalues("vonwagner", **points), n),
        "critical": (lambda: sj.critical_result("vonwagner", "Omega", 1e-2, 1e4, **cpoints), n_crit),
    }
    for label in WORKER_CALLS:
        call, count = calls[label]
        cpu: dict = {}
        if sync is None:
            _, first, best = timed(call, reps, cpu=cpu)
        else:
            t0 = time.perf_counter()
            call()
            first = time.perf_counter() - t0
            barrier(sync[0], label, sync[1], sync[2])
            _, _, best = timed(call, reps, cpu=cpu)
            barrier(sync[0], f"{label}.done", sync[1], sync[2], busy=call)
        out[label] = {"points_per_s": count / best, "compile_s": max(first - best, 0.0),
                      "wall_s": cpu.get("wall_s"), "process_cpu_s": cpu.get("process_cpu_s"),
                      "cpu_ns_per_point": None if not cpu else 1e9 * cpu["process_cpu_s"] / count}
    if config == "one-core":  # the kernels alone on one core: times the cores, this machine's ceiling for them
        out["kernels_alone"] = {kind: kernel_alone(kind, points if kind != "critical" else cpoints, reps)["points_per_s"]
                                for kind in KERNELS_ALONE}
    return out


def run_worker(config: str, n: int, n_crit: int) -> dict:
    """The result of :func:`worker` in fresh processes of ``config`` (see
    :data:`WORKER_CONFIGS`); ``{"config", "error": [...]}`` where one failed."""
    cfg = WORKER_CONFIGS[config]
    env = {**os.environ, **cfg["env"]}
    cmd = _SELF + ["--worker", config, "--points", str(n), "--critical-points", str(n_crit),
                   "--min-time", str(MIN_STEADY_S)]
    if (cfg.get("taskset") or cfg.get("per_core")) and shutil.which("taskset") is None:
        return {"config": config, "error": ["taskset not found (util-linux): cannot pin to one core"]}
    if cfg.get("per_core"):
        from squealjax.devices import usable_cores

        cores = sorted(os.sched_getaffinity(0))[: usable_cores()]
        if len(cores) < 2:
            return {"config": config, "error": [f"needs 2 cores or more, {len(cores)} usable"]}
        return _run_side_by_side(config, cmd, env, cores)
    if cfg.get("taskset"):
        cmd = ["taskset", "-c", cfg["taskset"]] + cmd
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        return {"config": config, "error": proc.stderr.strip().splitlines()[-1:] or ["failed"]}
    return json.loads(proc.stdout.strip().splitlines()[-1])


def _run_side_by_side(config: str, cmd: list[str], env: dict, cores: list[int]) -> dict:
    """:func:`run_worker` of a ``per_core`` configuration: ``cmd`` once a
    core, pinned there, the ranks' barriers in one temporary folder. Their
    output goes to files there (no pipe fills up unread), and the first rank
    to fail stops the others (which would wait for it at their next barrier)
    and is the one reported."""
    with tempfile.TemporaryDirectory() as sync:
        folder, procs = Path(sync), []
        try:
            for rank, core in enumerate(cores):
                with open(folder / f"out.{rank}", "w") as out, open(folder / f"err.{rank}", "w") as err:
                    procs.append(subprocess.Popen(
                        ["taskset", "-c", str(core)] + cmd + ["--sync", sync, "--rank", str(rank),
                                                              "--ranks", str(len(cores))],
                        env=env, stdout=out, stderr=err))
            while True:
                codes = [p.poll() for p in procs]  # every one polled (any() would stop at the first running)
                if None not in codes or any(codes):
                    break
                time.sleep(0.05)
        finally:
            for p in procs:
                if p.poll() is None:
                    p.kill()
                p.wait()
        failed = [rank for rank, p in enumerate(procs) if p.returncode != 0]
        if failed:
            first = min(failed, key=lambda rank: (procs[rank].returncode < 0, rank))  # killed ones last
            lines = (folder / f"err.{first}").read_text().strip().splitlines()[-1:] or ["failed"]
            return {"config": config, "error": [f"rank {first}: " + lines[0]]}
        results = [json.loads((folder / f"out.{rank}").read_text().strip().splitlines()[-1])
                   for rank in range(len(procs))]
    return side_by_side(config, results)


def side_by_side(config: str, results: list[dict]) -> dict:
    """One result of the :func:`worker` results of processes that ran side
    by side: their devices and rates summed (the machine's throughput), the
    rest averaged, and each one's rate under ``per_process``."""
    out = {"config": config, "devices": sum(r["devices"] for r in results), "processes": len(results)}
    for label in WORKER_CALLS:
        rows = [r[label] for r in results]
        out[label] = {"points_per_s": sum(r["points_per_s"] for r in rows),
                      "per_process": [r["points_per_s"] for r in rows]}
        for key in ("compile_s", "wall_s", "process_cpu_s", "cpu_ns_per_point"):
            values = [r[key] for r in rows if r.get(key) is not None]
            out[label][key] = sum(values) / len(values) if values else None
    return out


def cache_worker() -> dict:
    """First-call times (compile + run) of is_stable and critical, in this process."""
    import squealjax as sj
    from squealjax import compilation_cache

    cache = os.environ.get("SQJ_BENCH_CACHE")
    if cache:
        compilation_cache.enable(cache)
    pts = make_points(4096, seed=3)
    t0 = time.perf_counter()
    sj.is_stable("vonwagner", **pts)
    t1 = time.perf_counter()
    pts.pop("Omega")
    sj.critical("vonwagner", "Omega", 1e-2, 1e4, **pts)
    t2 = time.perf_counter()
    return {"is_stable_first_s": t1 - t0, "critical_first_s": t2 - t1}


def run_cache_experiment() -> dict:
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        for label, cache in (("no cache", ""), ("cache cold", tmp), ("cache warm", tmp)):
            env = dict(os.environ, SQJ_BENCH_CACHE=cache)
            proc = subprocess.run(_SELF + ["--cache-worker"], env=env,
                                  capture_output=True, text=True, check=False)
            out[label] = (json.loads(proc.stdout.strip().splitlines()[-1]) if proc.returncode == 0
                          else {"error": proc.stderr.strip().splitlines()[-1:]})
    return out


def symbolic_derivation() -> dict:
    """Seconds to derive the shipped wobbling-disk model's ``M, D, K`` from
    its Lagrangian (:mod:`squealjax.symbolic`, a fresh cache folder) and to
    read them back from that cache, in this process; the symbolic models'
    budget is under a minute and under a second. ``{"skipped": why}`` where
    sympy is not installed (it is the optional ``symbolic`` extra)."""
    try:
        import squealjax.symbolic as sym
    except ImportError as exc:
        return {"skipped": str(exc)}
    description = sym.wobbling_disk_description()
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        first = sym.derive(description, directory=tmp)
        t1 = time.perf_counter()
        again = sym.derive(description, directory=tmp)
        t2 = time.perf_counter()
    return {"model": "wobbling disk", "derive_s": t1 - t0, "cached_s": t2 - t1,
            "from_cache": [first.from_cache, again.from_cache]}


# ---------------------------------------------------------------------------
# the sweep row (end-to-end, HDF5)
# ---------------------------------------------------------------------------
def bench_sweep(points: int, kernel_points_per_s: float | None, reps: int = 1, compression: str = "gzip") -> dict:
    """A ``points``-point critical-speed map of von Wagner's model through the
    sweep runner into HDF5, end to end (spec parsing, chunking, kernel,
    writing), against the critical kernel's own throughput; ``compression``:
    the sweep file's (the default gzip, or lzf, none).

    The sweep runner is imported lazily: where ``squealjax.sweep.run`` is
    missing the row is skipped with a note.
    """
    try:
        from squealjax.sweep.run import run_sweep
        from squealjax.sweep.spec import parse_spec
    except ImportError as exc:  # the sweep runner is not there yet
        return {"row": "sweep end-to-end", "skipped": f"squealjax.sweep.run not available ({exc})"}
    side = max(2, int(round(math.sqrt(points))))
    text = f'''
title = "benchmark"
model = "vonwagner"
outputs = ["critical"]
compression = "{compression}"

[axes]
mu = {{ start = 0.1, stop = 0.9, num = {side} }}
N0 = {{ start = 500.0, stop = 6000.0, num = {side} }}

[critical]
over = "Omega"
lo = 1e-2
hi = 1e4
'''
    try:
        spec = parse_spec(text, "<bench>")
    except Exception as exc:  # noqa: BLE001  (report, do not fail the benchmark)
        return {"row": "sweep end-to-end", "skipped": f"could not build the spec: {exc}"}
    from squealjax.sweep.run import options_for

    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "bench.h5"
        # the first run compiles the chunk kernel; then the steady state (compiled kernels reused), as every row
        _, first, elapsed = timed(lambda: run_sweep(spec, out, force=True), max(1, reps))
        size = out.stat().st_size
    # the kernel alone on the same points, same chunk size, in memory
    mu, n0 = np.meshgrid(np.linspace(0.1, 0.9, side), np.linspace(500.0, 6000.0, side), indexing="ij")
    opts = options_for(spec)
    # the first call compiles (points vary in mu and N0 only, as in the sweep)
    _, _, kernel = timed(lambda: opts.critical_result("vonwagner", "Omega", 1e-2, 1e4, mu=mu.reshape(-1),
                                                       N0=n0.reshape(-1)), max(1, reps))
    pps = side * side / elapsed
    from squealjax.io import deflate

    encoder = deflate.ENCODER if compression == "gzip" else None
    return {
        "row": "sweep end-to-end (critical map -> HDF5)" + ("" if compression == "gzip" else f", compression {compression}"),
        "kind": "sweep", "points": side * side,
        "points_per_s": pps, "steady_s": elapsed, "compile_s": max(first - elapsed, 0.0),
        "peak_rss_mb": peak_rss_mb(), "file_mb": size / 2**20, "kernel_s": kernel,
        "sweep_over_kernel": elapsed / kernel,
        "accuracy": {"sweep_over_kernel": elapsed / kernel, "kernel_s": kernel},
        "encoder": encoder,
        "note": f"mu x N0 grid, compression {compression}{f' (deflate by {encoder})' if encoder else ''}, "
        f"kernel chunk {opts.chunk_size}; steady state as every row "
        "(its compile excluded, reported); "
        "kernel_s: Options.critical_result on the same points in memory",
    }


# ---------------------------------------------------------------------------
# output
# ---------------------------------------------------------------------------
#: The public call of each kind of row that :func:`run` times with its CPU clocks.
API_CALLS = {"eigenvalues": "eigenvalues", "stability": "is_stable", "critical": "critical_result"}


def fmt(x, spec=".3g"):
    return "-" if x is None else format(x, spec)


def accuracy_text(row: dict) -> str:
    """A row's accuracy entries as ``key=value, ...`` (floats to 2 digits)."""
    return ", ".join(f"{k}={v:.2g}" if isinstance(v, float) else f"{k}={v}"
                     for k, v in (row.get("accuracy") or {}).items())


def print_table(result: dict) -> None:
    info = result["machine"]
    print()
    print(f"machine: {info['cpu']}, {info['cores']} cores; jax {info['jax']}, numpy {info['numpy']}")
    print(f"{'row':46s} {'points/s':>10s} {'x numpy':>8s} {'x vmap':>8s} {'x bisect':>8s} "
          f"{'compile s':>9s} {'RSS MB':>7s}  accuracy")
    for r in result["rows"]:
        if "skipped" in r:
            print(f"{r['row']:46s} skipped: {r['skipped']}")
            continue
        acc_s = accuracy_text(r)
        print(f"{r['row']:46s} {r['points_per_s']:10.3g} {fmt(r.get('x_numpy_eigvals')):>8s} "
              f"{fmt(r.get('x_vmap_eigvals')):>8s} {fmt(r.get('x_numpy_bisection')):>8s} "
              f"{fmt(r.get('compile_s'), '.2f'):>9s} {r['peak_rss_mb']:7.0f}  {acc_s}")
    timed_rows = [r for r in result["rows"] if r.get("cpu")]
    if timed_rows:
        print("\nsteady calls of the API rows (medians): wall, the calling thread's CPU, the process's CPU:")
        for r in timed_rows:
            c = r["cpu"]
            print(f"  {API_CALLS[r['kind']]:16s} {1e3 * c['wall_s']:8.2f} ms  {1e3 * c['caller_cpu_s']:8.2f} ms  "
                  f"{1e3 * c['process_cpu_s']:8.2f} ms")
    if result.get("cores_experiment"):
        print("\nusing every core (public API, steady-state points/s, fresh process each):")
        for r in result["cores_experiment"]:
            if "error" in r:
                print(f"  {r['config']:18s} failed: {r['error']}")
            else:
                print(f"  {r['config']:18s} devices={r['devices']}  "
                      + "  ".join(f"{k} {r[k]['points_per_s']:.3g} ({fmt(r[k].get('cpu_ns_per_point'), '.3g')} ns "
                                  "CPU a point)" for k in WORKER_CALLS))
        for label, ratio in (result.get("cores_ratio") or {}).items():
            print(f"  all cores / one core, {label}: {ratio:.2f}x")
    if result.get("ceiling"):
        print(f"\nceiling here: {result['ceiling']['cores']} cores x the kernel alone on one pinned core "
              "(no API overhead, perfect scaling):")
        for kind, rate in result["ceiling"]["points_per_s"].items():
            print(f"  {kind:12s} {rate:10.3g} points/s  ({KERNELS_ALONE[kind]})")
    if result.get("cache_experiment"):
        print("\npersistent compilation cache (first call: compile + run, fresh process each):")
        for label, r in result["cache_experiment"].items():
            print(f"  {label:12s} " + ", ".join(f"{k}={v:.2f}" if isinstance(v, float) else f"{k}={v}"
                                              for k, v in r.items()))
    print(symbolic_text(result.get("symbolic")), end="")
    print("\ntargets: " + "; ".join(f"{k}: {v}" for k, v in TARGETS.items()))


def symbolic_text(symbolic: dict | None) -> str:
    """The symbolic derivation's line (console and Markdown), or nothing."""
    if not symbolic:
        return ""
    if "skipped" in symbolic:
        return f"\nSymbolic derivation: skipped ({symbolic['skipped']}).\n"
    return (f"\nSymbolic derivation of the {symbolic['model']} model from its Lagrangian: "
            f"{symbolic['derive_s']:.2f} s, {symbolic['cached_s'] * 1e3:.1f} ms from the cache "
            "(budget: under 60 s, under 1 s).\n")


def _md_row(cells) -> str:
    return "| " + " | ".join(str(c) for c in cells) + " |"


def markdown(result: dict) -> str:
    """``result`` (as :func:`main` writes it to JSON) as the Markdown tables
    ``benchmarks/README.md`` quotes: the machine, every row, the cores
    experiment with the ceiling, the compilation cache. Generated, so the
    quoted numbers are always one run's, never copied by hand."""
    info = result["machine"]
    lines = [f"{info['cpu']}, {info['cores']} cores; jax {info['jax']}, numpy {info['numpy']}; "
             f"{result['args']['points']} points (stability, eigenvalues), "
             f"{result['args']['critical_points']} (critical); {result.get('time', '')}", ""]
    lines += [_md_row(["row", "points/s", "x numpy eigvals", "x vmap eigvals", "x numpy bisection",
                       "compile s", "RSS MB", "accuracy"]), _md_row(["---"] * 8)]
    for r in result["rows"]:
        if "skipped" in r:
            lines.append(_md_row([r["row"], f"skipped: {r['skipped']}"] + [""] * 6))
            continue
        acc = accuracy_text(r)
        lines.append(_md_row([r["row"], fmt(r["points_per_s"]),
                              *("" if r.get(k) is None else fmt(r[k])
                                for k in ("x_numpy_eigvals", "x_vmap_eigvals", "x_numpy_bisection")),
                              fmt(r.get("compile_s"), ".2f"), f"{r['peak_rss_mb']:.0f}", acc]))
    timed_rows = [r for r in result["rows"] if r.get("cpu")]
    if timed_rows:
        lines += ["", "Where the API rows' steady calls go (medians of the calls; CPU time of the calling "
                  "thread, which shares the cores with the devices' threads, and of the process):", "",
                  _md_row(["call", "wall ms", "calling thread CPU ms", "process CPU ms", "process CPU / wall"]),
                  _md_row(["---"] * 5)]
        for r in timed_rows:
            c = r["cpu"]
            lines.append(_md_row([API_CALLS[r["kind"]], fmt(1e3 * c["wall_s"], ".2f"), fmt(1e3 * c["caller_cpu_s"], ".2f"),
                                  fmt(1e3 * c["process_cpu_s"], ".2f"), fmt(c["process_cpu_s"] / c["wall_s"], ".2f")]))
    if result.get("cores_experiment"):
        kernels = WORKER_CALLS
        one = next((r for r in result["cores_experiment"] if r["config"] == "one-core" and "error" not in r), None)
        lines += ["", "Public API, steady-state points/s, a fresh process each "
                  "(in brackets: against the one-core configuration; process-per-core: one one-core process "
                  "a core, side by side, their rates summed):", "",
                  _md_row(["configuration", "devices", *kernels]), _md_row(["---"] * 5)]
        for r in result["cores_experiment"]:
            if "error" in r:
                lines.append(_md_row([r["config"], "failed: " + " ".join(r["error"]), "", "", ""]))
                continue
            cells = [fmt(r[k]["points_per_s"]) + ("" if one is None or r is one else
                                                  f" ({r[k]['points_per_s'] / one[k]['points_per_s']:.2f}x)")
                     for k in kernels]
            lines.append(_md_row([r["config"], r["devices"], *cells]))
        if result.get("ceiling"):
            rates = result["ceiling"]["points_per_s"]
            lines.append(_md_row([f"ceiling: the kernel alone on the pinned core, x {result['ceiling']['cores']}",
                                  "", *(fmt(rates[kind]) for kind in ("stability", "eigenvalues", "critical"))]))
        cpu_rows = [r for r in result["cores_experiment"] if "error" not in r
                    and all(r[k].get("cpu_ns_per_point") is not None for k in kernels)]
        if cpu_rows:  # results of earlier versions have no CPU clocks
            lines += ["", "The CPU time a point costs, all the process's threads (medians of the steady calls, "
                      "ns; in brackets: against the one-core configuration):", "",
                      _md_row(["configuration", *kernels]), _md_row(["---"] * 4)]
            base = one if any(r is one for r in cpu_rows) else None
            for r in cpu_rows:
                lines.append(_md_row([r["config"], *(
                    fmt(r[k]["cpu_ns_per_point"]) + ("" if base is None or r is base else
                                                     f" ({r[k]['cpu_ns_per_point'] / base[k]['cpu_ns_per_point']:.2f}x)")
                    for k in kernels)]))
    if result.get("cache_experiment"):
        lines += ["", "First call (compile + run) in a fresh process, s:", "",
                  _md_row(["", "is_stable", "critical"]), _md_row(["---"] * 3)]
        for label, r in result["cache_experiment"].items():
            lines.append(_md_row([label, fmt(r.get("is_stable_first_s"), ".2f"), fmt(r.get("critical_first_s"), ".2f")]))
    return "\n".join(lines) + "\n" + symbolic_text(result.get("symbolic"))


def argument_parser(default_out: str = "bench.json", default_markdown: str | None = None) -> argparse.ArgumentParser:
    """The options of :func:`main` (``squealjax bench`` passes its own through them)."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=1 << 20, help="points of the stability/eigenvalue rows")
    ap.add_argument("--critical-points", type=int, default=1 << 20,
                    help="points of the critical row (auto), one call; a second row times 2^16 of them")
    ap.add_argument("--critical-ref-points", type=int, default=2048, help="points of the LAPACK critical row")
    ap.add_argument("--numpy-critical-points", type=int, default=1024, help="points of the numpy bisection")
    ap.add_argument("--sweep-points", type=int, default=1 << 20, help="points of the sweep row (0: skip)")
    ap.add_argument("--reps", type=int, default=3, help="steady-state calls of each row at least (the best counts)")
    ap.add_argument("--min-time", type=float, default=MIN_STEADY_S,
                    help="and repeat a row's call until its steady calls took this long, in seconds (at most "
                    f"{MAX_REPS} calls; default: %(default)s)")
    ap.add_argument("--no-experiments", action="store_true", help="skip the cores and cache experiments")
    ap.add_argument("--out", default=default_out, help="JSON file to write (default: %(default)s)")
    ap.add_argument("--markdown", metavar="PATH", default=default_markdown,
                    help="also write the tables as Markdown to PATH (default: %(default)s)")
    ap.add_argument("--render", metavar="JSON", help="print the Markdown tables of an earlier run's JSON file "
                    "and exit (runs nothing)")
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    ap.add_argument("--sync", help=argparse.SUPPRESS)  # a process-per-core worker's barrier folder,
    ap.add_argument("--rank", type=int, default=0, help=argparse.SUPPRESS)  # its rank
    ap.add_argument("--ranks", type=int, default=1, help=argparse.SUPPRESS)  # and the workers in all
    ap.add_argument("--cache-worker", action="store_true", help=argparse.SUPPRESS)
    return ap


def main(argv=None, default_out: str = "bench.json", default_markdown: str | None = None) -> int:
    global MIN_STEADY_S  # --min-time, for timed() in this process
    ap = argument_parser(default_out, default_markdown)
    args = ap.parse_args(argv)
    if not args.min_time >= 0:
        ap.error(f"--min-time must be >= 0 seconds, got {args.min_time}")
    default_min_time, MIN_STEADY_S = MIN_STEADY_S, args.min_time
    try:
        return _main(ap, args)
    finally:  # a caller's next timed() in this process (tests) gets the default again
        MIN_STEADY_S = default_min_time


def _main(ap: argparse.ArgumentParser, args: argparse.Namespace) -> int:
    """:func:`main` after its arguments are parsed."""
    if args.worker:
        sync = (args.sync, args.rank, args.ranks) if args.sync else None
        print(json.dumps(worker(args.worker, args.points, args.critical_points, args.reps, sync=sync)))
        return 0
    if args.cache_worker:
        print(json.dumps(cache_worker()))
        return 0
    if args.render:
        try:
            print(markdown(json.loads(Path(args.render).read_text())), end="")
        except (OSError, ValueError, KeyError, TypeError) as exc:
            ap.error(f"--render {args.render}: not a benchmark result file ({type(exc).__name__}: {exc})")
        return 0

    import jax

    import squealjax  # noqa: F401  (x64)

    machine = {**cpu_info(), "jax": jax.__version__, "numpy": np.__version__,
               "jax_devices": [str(d) for d in jax.devices()]}
    print(f"{machine['cpu']}, {machine['cores']} cores; {args.points} points", flush=True)
    rows = run_rows(args.points, args.critical_points, args.critical_ref_points, args.numpy_critical_points,
                    args.reps)
    add_ratios(rows)
    crit = next(r for r in rows if r["row"] == "squealjax critical Omega (auto)")
    if args.sweep_points:
        print("  sweep end-to-end ...", flush=True)
        rows.append(bench_sweep(args.sweep_points, crit["points_per_s"], args.reps))
        # compressing is computation: with every core running kernels it is not hidden
        rows.append(bench_sweep(args.sweep_points, crit["points_per_s"], args.reps, compression="none"))
    result = {"machine": machine, "args": vars(args), "rows": rows, "targets": TARGETS,
              "time": time.strftime("%Y-%m-%d %H:%M:%S")}
    if not args.no_experiments:
        print("  cores experiment ...", flush=True)
        result["cores_experiment"] = [run_worker(c, min(args.points, 1 << 20), min(args.critical_points, 1 << 20))
                                      for c in WORKER_CONFIGS]
        ok = {r["config"]: r for r in result["cores_experiment"] if "error" not in r}
        if "one-core" in ok:
            result["cores_ratio"] = {
                f"{kernel} ({cfg})": ok[cfg][kernel]["points_per_s"] / ok["one-core"][kernel]["points_per_s"]
                for cfg in ("one-device", "device-per-core", "process-per-core") if cfg in ok
                for kernel in WORKER_CALLS
            }
            # what these kernels could reach here: cores x one pinned core, kernel alone, no overhead
            from squealjax.devices import usable_cores

            cores = usable_cores()
            result["ceiling"] = {"cores": cores,
                                 "points_per_s": {kind: cores * rate
                                                  for kind, rate in ok["one-core"]["kernels_alone"].items()}}
        print("  compilation-cache experiment ...", flush=True)
        result["cache_experiment"] = run_cache_experiment()
        result["symbolic"] = symbolic_derivation()
    print_table(result)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2, default=float))
    print(f"\nwritten {out}")
    if args.markdown:
        Path(args.markdown).parent.mkdir(parents=True, exist_ok=True)
        Path(args.markdown).write_text(markdown(result))
        print(f"written {args.markdown}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
