"""The ``squealjax`` command line. Each command parses its options, calls the
public API and prints; no numerics live here. Errors are printed once, in one
line that says what to fix, with exit status 1."""

from __future__ import annotations

import functools
import json
import math
import os
import signal
import sys
import threading
from pathlib import Path
from typing import Annotated, Optional

import typer

from squealjax.errors import SquealjaxError

app = typer.Typer(
    name="squealjax",
    help="Where does a disk brake start to squeal? Flutter-instability analysis of minimal brake models.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


@app.callback()
def _setup() -> None:
    """Before any command: the persistent compilation cache (a second run of
    the same sweep loads its compiled kernels instead of compiling them).
    ``SQUEALJAX_COMPILATION_CACHE=off`` disables it; a folder name moves it."""
    from squealjax import compilation_cache

    compilation_cache.enable()


def _fail(message: str) -> None:
    typer.echo(f"error: {message}", err=True)
    raise typer.Exit(1)


def command(*args, **kwargs):
    """``app.command`` that turns squealjax errors into a one-line message and exit 1."""

    def wrap(fn):
        @functools.wraps(fn)
        def run(*a, **k):
            try:
                return fn(*a, **k)
            except SquealjaxError as exc:
                _fail(str(exc))

        return app.command(*args, **kwargs)(run)

    return wrap


SetOption = Annotated[
    Optional[list[str]],
    typer.Option("--set", "-s", help="Parameter value NAME=VALUE (SI units, see `squealjax models`); repeatable."),
]
JsonOption = Annotated[bool, typer.Option("--json", help="Print one JSON object instead of text.")]


def parse_assignments(assignments: list[str] | None) -> dict[str, float]:
    """``["k=6e6", "mu=0.5"]`` -> ``{"k": 6e6, "mu": 0.5}``; bad items raise ParameterError."""
    from squealjax.errors import ParameterError

    values: dict[str, float] = {}
    for item in assignments or []:
        name, sep, text = item.partition("=")
        name = name.strip()
        if not sep or not name:
            raise ParameterError(f"--set expects NAME=VALUE, got {item!r}")
        try:
            value = float(text)
        except ValueError:
            raise ParameterError(f"--set {name}: {text!r} is not a number") from None
        if name in values:
            raise ParameterError(f"--set {name} is given twice")
        values[name] = value
    return values


def _complex_pairs(lam) -> list[list[float]]:
    return [[float(z.real), float(z.imag)] for z in lam]


@command("models")
def models_command(
    name: Annotated[Optional[str], typer.Argument(help="Show only this model.")] = None,
    as_json: JsonOption = False,
) -> None:
    """List the registered models and their parameters (name, unit, default, bounds)."""
    import squealjax as sj

    chosen = [sj.model(name)] if name else list(sj.models())
    if as_json:
        typer.echo(json.dumps({
            m.name: {
                "title": m.title, "reference": m.reference, "ndof": m.ndof, "notes": m.notes,
                "parameters": [
                    {"name": p.name, "unit": p.unit, "default": p.default, "description": p.description,
                     "bounds": p.bounds_text(), "default_rule": p.default_rule}
                    for p in m.parameters
                ],
            }
            for m in chosen
        }, indent=2))
        return
    for m in chosen:
        typer.echo(f"{m.name}  ({m.ndof} DOF)  {m.title}")
        typer.echo(f"  source: {m.reference}")
        for p in m.parameters:
            default = f"{p.default:g}" + (f" (= {p.default_rule})" if p.default_rule else "")
            typer.echo(f"  {p.name:<8} {default:<18} {p.unit:<10} {p.bounds_text():<14} {p.description}")
        if m.notes:
            typer.echo(f"  note: {m.notes}")
        typer.echo("")


@command("eig")
def eig_command(
    model: Annotated[str, typer.Argument(help="Model name (see `squealjax models`).")],
    set_: SetOption = None,
    as_json: JsonOption = False,
) -> None:
    """Eigenvalues of the state matrix at one operating point, least stable first.

    Prints each eigenvalue (1/s) with its frequency (Hz) and damping ratio, and
    whether the steady sliding state is stable.
    """
    import squealjax as sj

    params = parse_assignments(set_)
    lam = sj.eigenvalues(model, **params)
    stable = bool(sj.is_stable(model, **params))
    if as_json:
        typer.echo(json.dumps({"model": model, "params": params, "eigenvalues": _complex_pairs(lam), "stable": stable}))
        return
    typer.echo(f"{'Re (1/s)':>16} {'Im (1/s)':>16} {'f (Hz)':>12} {'zeta':>12}")
    for z in lam:
        zeta = -z.real / abs(z) if abs(z) > 0 else math.nan
        typer.echo(f"{z.real:16.9g} {z.imag:16.9g} {abs(z.imag) / (2 * math.pi):12.6g} {zeta:12.4g}")
    typer.echo("stable" if stable else "UNSTABLE (squeal)")


@command("critical")
def critical_command(
    model: Annotated[str, typer.Argument(help="Model name (see `squealjax models`).")],
    over: Annotated[str, typer.Option("--over", help="Parameter to search over, e.g. Omega.")],
    lo: Annotated[float, typer.Option("--lo", help="Lower end of the search range (unit of --over).")],
    hi: Annotated[float, typer.Option("--hi", help="Upper end of the search range (unit of --over).")],
    set_: SetOption = None,
    scan_points: Annotated[int, typer.Option(help="Scan values in \\[lo, hi] before bisection.")] = 128,
    rtol: Annotated[float, typer.Option(help="Relative tolerance of the bisection.")] = 1e-12,
    as_json: JsonOption = False,
) -> None:
    """Smallest value of --over in [--lo, --hi] where the model is unstable.

    Prints it with its onset record.

    Status: 'crossing' (found), 'unstable_at_lo' (critical = lo) or 'stable'
    (no instability on the range; critical is null in --json). Also reported:
    the onset frequency (Hz) of the crossing mode, the crossing slope
    d(Re lambda)/d(over), the least-stable eigenvalue at --hi, every
    stability change on the range (re-stabilisation), and the mechanism
    (mode coupling or negative damping).
    """
    import squealjax as sj
    from squealjax.kernels.onset import Mechanism
    from squealjax.onset import hopf_with

    params = parse_assignments(set_)
    opts = sj.Options(search=sj.Search(scan_points=scan_points, rtol=rtol))
    rec = hopf_with(opts, model, over, lo, hi, params)
    status = sj.Status(int(rec.status)).name.lower()
    value = float(rec.critical)
    unit = sj.model(model).parameter(over).unit

    def num(x):
        x = float(x)
        return None if math.isnan(x) else x

    changes = [
        {"value": float(v), "direction": "loses stability" if int(d) > 0 else "regains stability"}
        for v, d in zip(rec.change_values, rec.change_directions) if int(d) != 0
    ]
    mechanism = Mechanism(int(rec.mechanism)).name.lower()
    if as_json:
        typer.echo(json.dumps({
            "model": model, "over": over, "lo": lo, "hi": hi, "params": params,
            "critical": num(value), "status": status, "unit": unit,
            "stability_changes": int(rec.changes), "changes": changes,
            "onset_frequency_hz": num(rec.onset_frequency), "crossing_slope": num(rec.crossing_slope),
            "growth_rate_at_hi": num(rec.growth_at_hi), "frequency_at_hi_hz": num(rec.frequency_at_hi),
            "mechanism": mechanism,
        }))
        return
    if status == "stable":
        typer.echo(f"stable for {over} in [{lo:g}, {hi:g}] {unit}")
    elif status == "unstable_at_lo":
        typer.echo(f"already unstable at {over} = lo = {lo:g} {unit}")
    else:
        typer.echo(f"{over}_crit = {value:.12g} {unit}")
        typer.echo(f"  onset frequency  {float(rec.onset_frequency):.6g} Hz  ({mechanism.replace('_', ' ')})")
        typer.echo(f"  crossing slope   {float(rec.crossing_slope):.6g} (1/s) per {unit}")
    typer.echo(f"  at {over} = hi: growth rate {float(rec.growth_at_hi):.6g} 1/s, frequency {float(rec.frequency_at_hi):.6g} Hz")
    if len(changes) > 1 or int(rec.changes) > 1:
        typer.echo(f"  {int(rec.changes)} stability changes on the scan:")
        for c in changes:
            typer.echo(f"    {over} = {c['value']:.10g} {unit}: {c['direction']}")


@command("sensitivity")
def sensitivity_command(
    model: Annotated[str, typer.Argument(help="Model name (see `squealjax models`).")],
    over: Annotated[str, typer.Option("--over", help="Parameter searched over, e.g. Omega.")],
    lo: Annotated[float, typer.Option("--lo", help="Lower end of the search range.")],
    hi: Annotated[float, typer.Option("--hi", help="Upper end of the search range.")],
    wrt: Annotated[list[str], typer.Option("--wrt", help="Parameter to differentiate with respect to; repeatable.")],
    set_: SetOption = None,
    as_json: JsonOption = False,
) -> None:
    """Derivatives of the critical value with respect to design parameters.

    Computed by the implicit function theorem on the crossing eigenvalue's
    real part, with exact (autodiff) derivatives of the state matrix: no
    finite differences. Units: unit of --over per unit of each --wrt.
    """
    import squealjax as sj
    from squealjax.derivatives import sensitivity_with

    params = parse_assignments(set_)
    res = sensitivity_with(sj.Options(), model, over, lo, hi, wrt, params)
    mdl = sj.model(model)
    value = float(res.critical)
    status = sj.Status(int(res.status)).name.lower()
    derivs = {p: float(v) for p, v in res.derivatives.items()}
    if as_json:
        clean = {p: (None if math.isnan(v) else v) for p, v in derivs.items()}
        typer.echo(json.dumps({"model": model, "over": over, "critical": None if math.isnan(value) else value,
                               "status": status, "derivatives": clean}))
        return
    if status != "crossing":
        typer.echo(f"no crossing ({status}): no derivative")
        return
    typer.echo(f"{over}_crit = {value:.12g} {mdl.parameter(over).unit}")
    for p, v in derivs.items():
        typer.echo(f"  d {over}_crit / d {p:<6} = {v: .8g} ({mdl.parameter(over).unit}) per ({mdl.parameter(p).unit})")


@command("verify")
def verify_command(
    model: Annotated[str, typer.Argument(help="Model name (see `squealjax models`).")],
    set_: SetOption = None,
    over: Annotated[Optional[str], typer.Option("--over", help="Parameter to set with --at (e.g. Omega).")] = None,
    at: Annotated[Optional[float], typer.Option("--at", help="Value of --over (its unit).")] = None,
    output: Annotated[Optional[Path], typer.Option("--output", "-o", help="Plot the response to this PNG.")] = None,
    as_json: JsonOption = False,
) -> None:
    """Check the eigenvalue prediction in the time domain.

    Integrates M q'' + D q' + K q = 0 from a small perturbation (implicit
    Gauss-Legendre Runge-Kutta of order 6, no numerical damping), measures the
    envelope growth rate and the dominant frequency of the response, and
    prints them beside the least-stable eigenvalue. Just below a critical
    value the response decays; just above it grows at the predicted rate.
    """
    from squealjax.timedomain import plot_response, verify

    params = parse_assignments(set_)
    if (over is None) != (at is None):
        from squealjax.errors import ParameterError

        raise ParameterError("--over and --at go together: give both (e.g. --over Omega --at 31) or neither")
    r = verify(model, over=over, at=at, **params)
    sim = r.simulation
    if output is not None:
        plot_response(sim, output, measurement=r.simulated)
    data = {
        "model": model, "params": params, "over": over, "at": at,
        "simulated": {"growth_rate": r.simulated.growth_rate, "frequency_hz": r.simulated.frequency},
        "predicted": {"growth_rate": r.predicted_growth_rate, "frequency_hz": r.predicted_frequency},
        "growth_error": r.growth_error, "frequency_error": r.frequency_error, "agrees": bool(r.agrees()),
        "steps": int(sim.n_steps), "dt": float(sim.dt), "t_end": float(sim.t_end), "method": sim.method,
    }
    if as_json:
        typer.echo(json.dumps(data, default=float))
        return
    typer.echo(f"{'':<12}{'growth rate (1/s)':>20}{'frequency (Hz)':>18}")
    typer.echo(f"{'simulated':<12}{r.simulated.growth_rate:>20.8g}{r.simulated.frequency:>18.8g}")
    typer.echo(f"{'eigenvalue':<12}{r.predicted_growth_rate:>20.8g}{r.predicted_frequency:>18.8g}")
    typer.echo(f"{sim.n_steps:,} steps of {sim.dt:.3g} s ({sim.method}), t_end = {sim.t_end:.4g} s; "
               f"{'the simulation confirms the prediction' if r.agrees() else 'DISAGREES with the prediction'}")
    typer.echo("response " + ("grows: unstable (squeal)" if r.simulated.growth_rate > 0 else "decays: stable"))
    if output is not None:
        typer.echo(f"wrote {output}")


@command("optimize")
def optimize_command(
    spec_path: Annotated[Path, typer.Argument(help="Optimisation problem (TOML), e.g. sweeps/optimize_fig12.toml.")],
    output: Annotated[Optional[Path], typer.Option("--output", "-o", help="Write the optimisation path (HDF5).")] = None,
    force: Annotated[bool, typer.Option("--force", help="Replace an existing --output file.")] = False,
    as_json: JsonOption = False,
) -> None:
    """Maximise or minimise the critical value, or the margin to an operating value.

    The design parameters vary within bounds, under equality constraints.

    Uses exact gradients (implicit function theorem + autodiff) with SciPy's
    SLSQP from several starts; prints the optimum, the active bounds and the
    improvement over the start. Needs: pip install 'squealjax\\[optimize]'.
    See docs/optimize.md.
    """
    from squealjax.optimize import load_problem, main_text, solve, write_path

    problem = load_problem(spec_path)
    result = solve(problem)
    if output is not None:
        write_path(result, output, force=force)
    typer.echo(json.dumps(result.to_dict()) if as_json else main_text(result))
    if output is not None and not as_json:
        typer.echo(f"wrote {output}")


@command("derive")
def derive_cmd(
    file: Annotated[Path, typer.Argument(help="TOML mechanics description, or a shipped one: wobbling_disk, hoffmann_block.")],
    check: Annotated[Optional[str], typer.Option("--check", help="Compare with this built-in model (e.g. vonwagner) and list every differing term; exit status 1 if any differs.")] = None,
    latex: Annotated[bool, typer.Option("--latex", help="Also print M, D, K and the balance in LaTeX.")] = False,
) -> None:
    """Derive the linearised M, D, K of a mechanics description by Kane's method.

    Prints M, D, K term by term and the zeroth-order balance (e.g. the driving
    torque M_A). Needs the optional extra: pip install 'squealjax\\[symbolic]'.
    Derivations are cached in ~/.cache/squealjax/symbolic.
    """
    try:
        from squealjax.symbolic.cli import derive_command
    except ImportError as exc:
        _fail(str(exc))
    derive_command(file, check, latex)


# -- sweeps -----------------------------------------------------------------
SpecArg = Annotated[Path, typer.Argument(help="Sweep file (TOML), e.g. sweeps/fig10_pad_stiffness.toml.")]
QuietOption = Annotated[bool, typer.Option("--quiet", "-q", help="No progress bar.")]
SchedulerOption = Annotated[
    Optional[str],
    typer.Option("--scheduler", metavar="tcp://HOST:8786",
                 help="Compute the chunks on the Dask cluster with this scheduler; this process writes the file. "
                      "Needs pip install 'squealjax\\[distributed]'; see docs/distributed.md."),
]
WorkersOption = Annotated[
    Optional[int],
    typer.Option("--workers", metavar="N",
                 help="Compute the chunks on a local Dask cluster of N worker processes (1 thread each). "
                      "Needs pip install 'squealjax\\[distributed]'."),
]


class _ProgressBar:
    """A rich progress bar (points, points/s, ETA); silent when stderr is not a terminal."""

    def __init__(self, total: int, label: str, quiet: bool):
        from rich.console import Console
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

        console = Console(stderr=True)
        self._bar = Progress(
            TextColumn("{task.description}", markup=False),  # a file name, not Rich markup
            BarColumn(), MofNCompleteColumn(),
            TextColumn("points  {task.fields[rate]}"), TimeElapsedColumn(), TextColumn("ETA"), TimeRemainingColumn(),
            console=console, disable=quiet or not console.is_terminal, transient=False,
        )
        self._task = self._bar.add_task(label, total=total, rate="")
        self._start = None

    def __enter__(self):
        import time

        self._bar.__enter__()
        self._start = time.perf_counter()
        return self

    def __exit__(self, *exc):
        self._bar.__exit__(*exc)

    def __call__(self, p) -> None:
        import time

        elapsed = max(time.perf_counter() - self._start, 1e-9)
        self._bar.update(self._task, completed=p.points_done, rate=f"{p.points_done / elapsed:,.0f}/s")


def _run_one(spec, out: Path, *, resume: bool, force: bool, quiet: bool,
             scheduler: str | None = None, workers: int | None = None) -> None:
    from squealjax.sweep.run import run_sweep

    with _ProgressBar(spec.size, out.name, quiet) as bar:
        run_sweep(spec, out, resume=resume, force=force, progress=bar, scheduler=scheduler, workers=workers)


@command("sweep")
def sweep_command(
    spec_path: SpecArg,
    output: Annotated[Path, typer.Option("--output", "-o", help="Result file (HDF5) to write.")],
    resume: Annotated[bool, typer.Option("--resume", help="Finish a partly written file of the same spec.")] = False,
    force: Annotated[bool, typer.Option("--force", help="Replace an existing output file.")] = False,
    quiet: QuietOption = False,
    scheduler: SchedulerOption = None,
    workers: WorkersOption = None,
) -> None:
    """Evaluate a sweep file chunk by chunk and stream the maps to HDF5.

    Each chunk is written and flushed as soon as it is computed, so an
    interrupted sweep (Ctrl-C, kill -9) leaves a readable file; rerun the same
    command with --resume to finish it. An existing output is never
    overwritten unless --force is given. With --scheduler or --workers the
    chunks are Dask tasks and this process is still the only writer.
    """
    from squealjax.sweep.run import SweepInterrupted
    from squealjax.sweep.spec import load_spec

    if scheduler is not None or workers is not None:
        from squealjax.sweep.distributed import _check_cluster_args, _import_distributed

        _check_cluster_args(scheduler, workers)
        _import_distributed()  # before parsing: the install hint comes first
    spec = load_spec(spec_path)
    terminated = []

    def on_sigterm(signum, frame):  # a batch scheduler's or timeout's stop: as Ctrl-C, with its message
        terminated.append(signum)
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, on_sigterm) if threading.current_thread() is threading.main_thread() else None
    try:
        _run_one(spec, output, resume=resume, force=force, quiet=quiet, scheduler=scheduler, workers=workers)
    except SweepInterrupted as exc:
        typer.echo(str(exc), err=True)
        raise typer.Exit(TERMINATED if terminated else INTERRUPTED) from None
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
    typer.echo(f"wrote {output} ({spec.size} points)")


@command("plan")
def plan_command(
    spec_path: SpecArg,
    calibrate: Annotated[bool, typer.Option(help="Time one chunk to estimate the run time.")] = True,
    as_json: JsonOption = False,
    scheduler: SchedulerOption = None,
    workers: WorkersOption = None,
) -> None:
    """Size a sweep without running it: points, chunks, file size and time.

    The time estimate comes from computing one chunk (twice: compile, then
    steady state); nothing is written. With --scheduler the chunk is timed on
    a worker of that cluster and the time is spread over its worker threads;
    with --workers N (no cluster is started) over N local workers.
    """
    from squealjax.sweep.run import describe_seconds, plan
    from squealjax.sweep.spec import load_spec

    cluster = None
    if scheduler is not None or workers is not None:
        from squealjax.sweep.distributed import _check_cluster_args, _import_distributed, plan_distributed

        _check_cluster_args(scheduler, workers)
        _import_distributed()
        spec = load_spec(spec_path)
        cluster = plan_distributed(spec, scheduler=scheduler, workers=workers, calibrate=calibrate)
        p = cluster.plan
    else:
        spec = load_spec(spec_path)
        p = plan(spec, calibrate=calibrate)
    if as_json:
        extra = cluster.as_dict() if cluster else {"tasks": p.chunks, "cluster": None}
        typer.echo(json.dumps({"spec": str(spec_path), "shape": list(spec.shape), **p.as_dict(), **extra}))
        return
    shape = " x ".join(f"{a.name}[{len(a.values)}]" for a in spec.axes)
    typer.echo(f"sweep      {spec_path}  (model {spec.model})")
    typer.echo(f"grid       {shape} = {p.points:,} points")
    typer.echo(f"chunks     {p.chunks:,} of {p.chunk_size:,} points")
    typer.echo(f"outputs    {', '.join(spec.outputs)}")
    typer.echo(f"file size  {p.bytes_uncompressed / 1e6:,.1f} MB uncompressed (gzip makes smooth maps smaller)")
    if cluster is None:
        typer.echo(f"tasks      {p.chunks:,} chunks, run in this process (no cluster; --workers N or --scheduler ADDR "
                   "for Dask)")
    else:
        from squealjax.sweep.distributed import describe_tasks

        typer.echo(f"tasks      {describe_tasks(cluster)}")
    if p.seconds_per_point is not None and cluster is None:
        typer.echo(f"compile    {describe_seconds(p.compile_seconds)} (once per run)")
        typer.echo(f"time       {describe_seconds(p.estimated_seconds)} ({1 / p.seconds_per_point:,.0f} points/s on this machine)")
    elif p.seconds_per_point is not None:
        typer.echo(f"compile    {describe_seconds(p.compile_seconds)} (once per kernel shape: workers share the "
                   "persistent compilation cache)")
        typer.echo(f"time       {describe_seconds(cluster.estimated_seconds)} with {cluster.parallel} worker threads "
                   f"({1 / p.seconds_per_point:,.0f} points/s per thread, timed on {cluster.calibrated_on}; "
                   "plus a few ms per task)")
    elif cluster is not None and cluster.cluster and not cluster.workers:
        typer.echo("time       unknown: no workers are connected to the scheduler yet")


@command("info")
def info_command(
    path: Annotated[Path, typer.Argument(help="Result file (HDF5).")],
    as_json: JsonOption = False,
) -> None:
    """Summarise a result file: model, axes, outputs, completion, headline numbers."""
    import numpy as np

    from squealjax.io.hdf5 import load

    r = load(path)
    summary = {
        "path": str(path), "model": r.model, "title": r.attrs.get("title", ""), "complete": r.complete,
        "points_done": int(r.done.sum()), "points": int(r.done.size),
        "axes": {n: {"num": len(v), "min": float(v.min()), "max": float(v.max()), "units": r.units.get(n, "")}
                 for n, v in r.axes.items()},
        "outputs": {}, "params": r.attrs.get("params", {}),
    }
    for name, values in r.maps.items():
        finite = np.isfinite(values.real) if np.iscomplexobj(values) else np.isfinite(values)
        entry = {"units": r.units.get(name, ""), "shape": list(values.shape)}
        if name not in ("status", "changes", "stable", "eigenvalues") and finite.any():
            entry.update(min=float(np.nanmin(values)), max=float(np.nanmax(values)))
        if name == "status":
            entry.update({s: int(np.sum(values == code)) for s, code in
                          (("crossing", 0), ("unstable_at_lo", 1), ("stable", 2), ("not_computed", -1))})
        summary["outputs"][name] = entry
    if as_json:
        typer.echo(json.dumps(summary, indent=2, default=str))
        return
    typer.echo(f"{path}: model {r.model}; {summary['title']}")
    typer.echo(f"  {'complete' if r.complete else 'PARTIAL'}: {summary['points_done']:,} of {summary['points']:,} points done")
    for n, a in summary["axes"].items():
        typer.echo(f"  axis   {n:<10} {a['num']:>6} values in [{a['min']:.4g}, {a['max']:.4g}] {a['units']}")
    for n, e in summary["outputs"].items():
        rng = f" in [{e['min']:.6g}, {e['max']:.6g}]" if "min" in e else ""
        counts = "".join(f" {k}={e[k]}" for k in ("crossing", "unstable_at_lo", "stable", "not_computed") if k in e)
        typer.echo(f"  output {n:<14}{rng} {e['units']}{counts}")
    for n in r.derived:
        typer.echo(f"  derived {n}")
    if "sample" in r.axes and "critical" in r.maps and not r.axes.keys() - {"sample"}:
        from squealjax.scatter import propensity

        p = propensity(r)
        typer.echo(f"  scatter: {int(p.n):,} samples; {r.attrs.get('critical', {}).get('over', '')}_crit mean "
                   f"{float(p.critical_mean):.6g}, std {float(p.critical_std):.4g}, stable on range {float(p.share_stable):.1%}")
        if p.operating is not None:
            typer.echo(f"  P(unstable at {p.operating:g}) = {float(p.p_unstable):.4f} "
                       f"[{float(p.ci_low):.4f}, {float(p.ci_high):.4f}] ({p.confidence:.0%} Wilson interval)")


@command("plot")
def plot_command(
    path: Annotated[Path, typer.Argument(help="Result file (HDF5).")],
    output: Annotated[Path, typer.Option("--output", "-o", help="Figure file (.png, .pdf, .svg).")],
) -> None:
    """Draw the figure that fits the file: root locus, curve, or coloured map."""
    from squealjax.io.hdf5 import load
    from squealjax.plot import plot_result

    plot_result(load(path), output)
    typer.echo(f"wrote {output}")


@command("reproduce")
def reproduce_command(
    out: Annotated[Path, typer.Option("--out", help="Directory for the HDF5 files and PNG figures.")] = Path("out"),
    sweeps: Annotated[Optional[Path], typer.Option(help="Directory of the paper's sweep files.")] = None,
    skip_maps: Annotated[bool, typer.Option("--skip-maps", help="Skip the 10^6-point 2-D maps.")] = False,
    force: Annotated[bool, typer.Option("--force/--no-force", help="Recompute files that already exist.")] = True,
    quiet: QuietOption = False,
) -> None:
    """The main job: the paper's sweeps (Figs. 9-12 and two 2-D maps) and their figures.

    Writes their HDF5 files and PNG figures into --out and prints the headline numbers."""
    from squealjax.reproduce import reproduce

    reproduce(out, sweeps_dir=sweeps, skip_maps=skip_maps, force=force,
              runner=lambda spec, path: _run_one(spec, path, resume=False, force=force, quiet=quiet),
              echo=typer.echo)


@command("bench")
def bench_command(
    points: Annotated[int, typer.Option(min=1024, help="Points of the stability and eigenvalue rows.")] = 1 << 20,
    critical_points: Annotated[int, typer.Option(min=64, help="Points of the critical-speed row (one call; a second row times "
                                                                 "2^16 of them).")] = 1 << 20,
    sweep_points: Annotated[int, typer.Option(min=0, help="Points of the end-to-end sweep row (0: skip it).")] = 1 << 20,
    reps: Annotated[int, typer.Option(min=1, help="Steady-state repetitions per row at least (the best counts).")] = 3,
    min_time: Annotated[float, typer.Option(min=0.0, help="Repeat each row's call until its steady calls took this "
                                                          "long (seconds; at most 50 calls).")] = 1.0,
    experiments: Annotated[bool, typer.Option("--experiments/--no-experiments",
                                              help="Also measure 1 vs 2 cores and the compilation cache "
                                                   "(fresh processes).")] = True,
    out: Annotated[Path, typer.Option("--out", help="JSON file for the results.")] = Path("bench.json"),
    markdown: Annotated[Optional[Path], typer.Option("--markdown", help="Also write the tables as Markdown "
                                                     "to this file.")] = None,
) -> None:
    """Throughput of the kernels against LAPACK baselines on the same random points.

    Rows: numpy.linalg.eigvals and jax.vmap(jnp.linalg.eigvals) (baselines), the
    eigenvalue, stability and critical-speed kernels (fast path and LAPACK path),
    a numpy bisection baseline, and a critical-speed sweep to HDF5 end to end.
    Prints points/s, ratios to the baselines, compile time, peak RSS and accuracy
    against LAPACK, and writes the same with the machine's CPU and core count as
    JSON. A full run takes about 2-3 minutes on 2 cores; the defaults are the
    issue's sizes. benchmarks/bench.py in a checkout runs the same into
    benchmarks/results/latest.json.
    """
    from squealjax import benchmark

    argv = ["--points", str(points), "--critical-points", str(critical_points), "--sweep-points",
            str(sweep_points), "--reps", str(reps), "--min-time", str(min_time), "--out", str(out),
            "--critical-ref-points", str(min(2048, critical_points)),
            "--numpy-critical-points", str(min(1024, critical_points))]
    if not experiments:
        argv.append("--no-experiments")
    if markdown is not None:
        argv += ["--markdown", str(markdown)]
    benchmark.main(argv)


#: Exit statuses of an interrupted sweep: Ctrl-C (SIGINT) and SIGTERM, as a shell reports them.
INTERRUPTED, TERMINATED = 128 + signal.SIGINT, 128 + signal.SIGTERM


def main() -> None:  # pragma: no cover - console entry point (tests run it in subprocesses)
    """The ``squealjax`` command. An interrupted sweep exits at once, without
    the interpreter's teardown: its file is closed by then, but XLA may still
    be compiling or computing on its own threads, and tearing the interpreter
    down under them segfaulted (3 of 4 interrupts during a first compilation,
    after the message, with exit status -11 instead of 130)."""
    try:
        app()
    except SystemExit as exc:
        if exc.code in (INTERRUPTED, TERMINATED):
            sys.stdout.flush()
            sys.stderr.flush()
            os._exit(exc.code)
        raise


if __name__ == "__main__":  # pragma: no cover
    main()
