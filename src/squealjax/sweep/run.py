"""Drive a sweep: spec -> chunks -> kernels -> HDF5, in process.

Each chunk of the grid (a hyperslab, see :mod:`squealjax.sweep.grid`) is
padded to ``spec.chunk_size`` points, so every chunk runs the same compiled
kernel; the padding repeats the chunk's last point (valid parameters) and is
dropped before writing. Kernels are called through the public API
(:class:`squealjax.Options`), so a sweep's numbers are exactly those of
``squealjax.critical`` / ``eigenvalues`` at the same points.

Each chunk is computed in one part per CPU device (one device per core, see
:mod:`squealjax.devices`), which the LAPACK-free kernels (the two-DOF fast
paths) run side by side, so one chunk keeps every core busy.

Compute and I/O overlap: while the main thread computes a group of
consecutive chunks (:data:`GROUP_POINTS`; JAX releases the GIL), one writer
thread writes the group before, chunk by chunk, and at most one group waits
in memory, so peak memory is a few chunks whatever the sweep's size. The
last group's writes come after the last kernel, with a core idle: there a
second thread encodes every other chunk (gzip: deflated by
:mod:`squealjax.io.deflate`, ISA-L or zlib releasing the GIL) while the writer
writes the one before (the 10^6-point benchmark map's last 7.8-8.6 ms
became 5.2-7.0 ms). Earlier groups' writes run beside the kernels on the
same cores, where a second encoder would only take from them.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from squealjax import __version__
from squealjax.analysis import Options
from squealjax.devices import compute_devices
from squealjax.errors import ResultFileError, SquealjaxError
from squealjax.io.hdf5 import Dataset, Layout, ResultWriter, SpecMismatch
from squealjax.kernels import state
from squealjax.onset import FIELDS as HOPF_FIELDS
from squealjax.onset import MAX_CHANGES, hopf_with
from squealjax.derivatives import sensitivity_with
from squealjax.sweep import grid
from squealjax.sweep.sample import SAMPLE_AXIS
from squealjax.sweep.spec import SENSITIVITY_PREFIX, SweepSpec, parse_spec

OUTPUT_UNITS = {"growth_rate": "1/s", "frequency": "Hz", "damping_ratio": "-", "stable": "-"}
OUTPUT_NAMES = {
    "critical": "critical value",
    "status": "critical search status (0 crossing, 1 unstable at lo, 2 stable on range, -1 not computed)",
    "changes": "stability changes along the scan (-1 not computed)",
    "growth_rate": "growth rate max Re(lambda) of the least-stable eigenvalue",
    "frequency": "frequency |Im(lambda)|/2pi of the least-stable eigenvalue",
    "damping_ratio": "damping ratio -Re(lambda)/|lambda| of the least-stable eigenvalue",
    "stable": "1 stable, 0 unstable, -1 not computed",
    "eigenvalues_re": "real part of the eigenvalues, by decreasing real part",
    "eigenvalues_im": "imaginary part of the eigenvalues, by decreasing real part",
    "onset_frequency": "frequency Im(lambda)/2pi of the crossing eigenvalue at the critical value",
    "crossing_slope": "d Re(lambda)/d over of the crossing eigenvalue at the critical value",
    "growth_at_hi": "growth rate of the least-stable eigenvalue at hi",
    "frequency_at_hi": "frequency of the least-stable eigenvalue at hi",
    "mechanism": "onset mechanism: 1 mode coupling, 2 negative damping, 0 no crossing, -1 not computed",
    "change_values": "every stability change on the scan (unstable side; NaN padding)",
    "change_directions": "+1 loses stability, -1 regains it, 0 padding",
    "branch_order": "root-locus branches: take_along_axis(eigenvalues, branch_order, -1) keeps each mode in one "
    "column along the axis (-1 until the sweep is complete)",
    "unstable_at_operating": "1 unstable at [sample] operating value of critical.over, 0 stable, -1 not computed",
}


class SweepInterrupted(SquealjaxError):
    """The sweep was interrupted (Ctrl-C); the file is consistent and resumable."""


@dataclass(frozen=True)
class Progress:
    """What a progress callback receives after each chunk."""

    points_done: int
    points_total: int
    chunks_done: int
    chunks_total: int


def padded_size(spec: SweepSpec) -> int:
    """Points per compiled kernel call: the largest chunk (small sweeps need no
    more than their own size)."""
    return grid.chunk_capacity(spec.shape, spec.chunk_size)


#: A sweep chunk is split over the CPU devices only where each part keeps
#: at least this many points (smaller calls are dominated by their overhead).
MIN_DEVICE_CHUNK = 1024
#: Kernel calls are at most this many points, so a group of chunks (see
#: :data:`GROUP_POINTS`) is several calls, several in flight per device
#: (:data:`squealjax.devices.IN_FLIGHT_PER_DEVICE`).
MAX_KERNEL_CHUNK = 32768
#: Consecutive chunks are computed together, up to this many points (and
#: :data:`MAX_GROUP` chunks) a call: each call ends by waiting for its last
#: kernel and runs its fallback passes while the devices idle, so fewer,
#: larger calls keep them busier (10^6-point critical map, 2 cores: 1.6x
#: the kernel's time with one 65536-point chunk a call, 1.4x with two; with
#: the faster critical kernel of session 17, uncompressed, 1.21-1.27x with
#: 131072 points a call, 1.14-1.15x with 262144, 1.15x with 524288; gzip
#: 1.50-1.57x for all three, its compression competing with the kernel for
#: the two cores; 1.30x since the writer deflates the chunks itself, see
#: squealjax.io.deflate). Calls of 262144 points took what one call of 2^20
#: did (0.256 against 0.259 s, best of 5). Since chunks are four in flight
#: per device (session 27), 524288 points a call measured faster than 262144
#: (two runs of 8-14 alternating rounds, medians: gzip 257 -> 221 and 279 ->
#: 245 ms, uncompressed 228 -> 204 and 242 -> 219 ms; the whole map in one
#: call, 2^20, slower again: its writes all come after the last kernel). A
#: group in memory is ~100-200 bytes a point with every output, two of them
#: at once. The chunks stay the file's units (written, marked done and
#: resumed one by one); results do not depend on the grouping.
GROUP_POINTS = 524288
MAX_GROUP = 8


def kernel_chunk_size(size: int) -> int:
    """Points per kernel call for sweep chunks of ``size`` points: the chunk
    split evenly over the CPU devices (:mod:`squealjax.devices`), so that one
    sweep chunk keeps every core busy, and at most :data:`MAX_KERNEL_CHUNK`."""
    devices = len(compute_devices())
    if devices > 1 and size >= devices * MIN_DEVICE_CHUNK:
        size = -(-size // devices)
    return min(size, MAX_KERNEL_CHUNK)


def options_for(spec: SweepSpec) -> Options:
    search = spec.critical.search if spec.critical else Options().search
    kernel = kernel_chunk_size(padded_size(spec))
    return Options(search=search, chunk_size=kernel, stability_chunk_size=kernel, method=spec.method)


def layout_for(spec: SweepSpec) -> Layout:
    """The file layout of ``spec``: every dataset, axis and chunk, before computing."""
    model = spec.model_obj
    chunks = grid.chunk_layout(spec.shape, spec.chunk_size)
    start = np.array([[s.start for s in c.slices] for c in chunks], dtype=np.int64)
    stop = np.array([[s.stop for s in c.slices] for c in chunks], dtype=np.int64)
    datasets: list[Dataset] = []
    trailing_axes = []
    for out in spec.outputs:
        if out == "critical":
            unit = model.parameter(spec.critical.over).unit
            datasets += [
                Dataset("critical", "f8", np.nan, unit, f"critical {spec.critical.over}"),
                Dataset("status", "i1", -1, "-", OUTPUT_NAMES["status"]),
                Dataset("changes", "i4", -1, "-", OUTPUT_NAMES["changes"]),
            ]
        elif out == "eigenvalues":
            n = 2 * model.ndof
            trailing_axes.append(("mode", np.arange(n)))
            datasets += [
                Dataset("eigenvalues_re", "f8", np.nan, "1/s", OUTPUT_NAMES["eigenvalues_re"], (n,), trailing_axis="mode"),
                Dataset("eigenvalues_im", "f8", np.nan, "1/s", OUTPUT_NAMES["eigenvalues_im"], (n,), trailing_axis="mode"),
            ]
            if len(spec.axes) == 1:
                datasets.append(Dataset("branch_order", "i1", -1, "-", OUTPUT_NAMES["branch_order"], (n,),
                                        trailing_axis="mode"))
        elif out in ("status", "changes"):
            continue  # written with "critical"
        elif out.startswith(SENSITIVITY_PREFIX):
            over = spec.critical.over
            p = out[len(SENSITIVITY_PREFIX):]
            datasets.append(Dataset(out, "f8", np.nan, f"({model.parameter(over).unit}) per ({model.parameter(p).unit})",
                                    f"d {over}_crit / d {p}"))
        elif out == "hopf":
            unit = model.parameter(spec.critical.over).unit
            K = MAX_CHANGES
            trailing_axes.append(("change", np.arange(K)))
            datasets += [
                Dataset("onset_frequency", "f8", np.nan, "Hz", OUTPUT_NAMES["onset_frequency"]),
                Dataset("crossing_slope", "f8", np.nan, f"1/s per {unit}", OUTPUT_NAMES["crossing_slope"]),
                Dataset("growth_at_hi", "f8", np.nan, "1/s", OUTPUT_NAMES["growth_at_hi"]),
                Dataset("frequency_at_hi", "f8", np.nan, "Hz", OUTPUT_NAMES["frequency_at_hi"]),
                Dataset("mechanism", "i1", -1, "-", OUTPUT_NAMES["mechanism"]),
                Dataset("change_values", "f8", np.nan, unit, OUTPUT_NAMES["change_values"], (K,), trailing_axis="change"),
                Dataset("change_directions", "i1", 0, "-", OUTPUT_NAMES["change_directions"], (K,), trailing_axis="change"),
            ]
        elif out == "stable":
            datasets.append(Dataset("stable", "i1", -1, "-", OUTPUT_NAMES["stable"]))
        else:
            datasets.append(Dataset(out, "f8", np.nan, OUTPUT_UNITS[out], OUTPUT_NAMES[out]))
    for name, _ in spec.derived:
        datasets.append(Dataset(name, "f8", np.nan, model.parameter(name).unit, f"derived {name}", group="derived"))
    if spec.sample is not None:
        for dist in spec.sample.distributions:
            datasets.append(Dataset(dist.name, "f8", np.nan, model.parameter(dist.name).unit,
                                    f"sampled {dist.name} ({dist.kind})", group="samples"))
        if spec.sample.operating is not None:
            datasets.append(Dataset("unstable_at_operating", "i1", -1, "-", OUTPUT_NAMES["unstable_at_operating"]))
    axes = [(a.name, a.values, "-" if a.name == SAMPLE_AXIS else model.parameter(a.name).unit) for a in spec.axes]
    return Layout(axes, datasets, start, stop, _attributes(spec), spec.digest, trailing_axes, spec.compression)


def _attributes(spec: SweepSpec) -> dict[str, object]:
    import h5py
    import jax

    model = spec.model_obj
    opts = options_for(spec)
    attrs: dict[str, object] = {
        "model": spec.model,
        "spec": spec.text,
        "spec_source": str(spec.source),
        "title": spec.title or "",
        "description": spec.description or "",
        "params": {k: float(v) for k, v in spec.params.items()},
        "units": {p.name: p.unit for p in model.parameters},
        "outputs": list(spec.outputs),
        "method": spec.method,
        "chunk_size": spec.chunk_size,
        "tolerances": {
            "stability_tolerance": (
                f"Re(lambda_i) > {state.STABILITY_TOLERANCE_FACTOR:g} * kappa_i * eps * ||B||_inf "
                "(B: block-balanced state matrix, kappa_i: eigenvalue condition number, capped at 1/sqrt(eps))"
            ),
            "critical_rtol": opts.search.rtol,
            "scan_points": opts.search.scan_points,
            "spacing": opts.search.spacing,
        },
        "versions": {"squealjax": __version__, "jax": jax.__version__, "numpy": np.__version__, "h5py": h5py.__version__},
        "squealjax_version": __version__,
    }
    if spec.critical:
        attrs["critical"] = {"over": spec.critical.over, "lo": spec.critical.lo, "hi": spec.critical.hi}
    if spec.sample is not None:
        attrs["sample"] = spec.sample.as_dict()
    if spec.plot.contours is not None:
        attrs["plot_contours"] = spec.plot.contours.text
        attrs["plot_contour_label"] = spec.plot.contour_label or spec.plot.contours.text
    for name, value in spec.params.items():
        attrs[f"param_{name}"] = float(value)
    return attrs


def compute_chunk(spec: SweepSpec, opts: Options, values: dict[str, np.ndarray], shape: tuple[int, ...],
                  size: int | None = None) -> dict[str, np.ndarray]:
    """Run the requested outputs on one chunk's flat point values.

    ``values`` maps axis and derived names to 1-D arrays of equal length
    ``<= size`` (default ``padded_size(spec)``); they are padded to that
    size so every chunk uses the same compiled shapes (``opts`` from
    :func:`options_for`). Returns ``{dataset path: array of shape}``.
    """
    n = len(next(iter(values.values())))
    names = set(spec.model_obj.parameter_names)
    point = grid.pad_points({k: v for k, v in values.items() if k in names}, size or padded_size(spec))
    params = {**{k: np.float64(v) for k, v in spec.params.items()}, **point}
    out: dict[str, np.ndarray] = {}

    def put(name, arr):
        arr = np.asarray(arr)[:n]
        out[name] = arr.reshape(shape + arr.shape[1:])

    for name in spec.outputs:
        if name == "critical" and "hopf" in spec.outputs:
            c = spec.critical
            rec = hopf_with(opts, spec.model, c.over, c.lo, c.hi, params)
            for field in HOPF_FIELDS:
                put(field, getattr(rec, field))
        elif name == "critical":
            c = spec.critical
            res = opts.critical_result(spec.model, c.over, c.lo, c.hi, **params)
            put("critical", res.value)
            put("status", res.status)
            put("changes", res.changes)
        elif name == "eigenvalues":
            lam = opts.eigenvalues(spec.model, **params)
            put("eigenvalues_re", lam.real)
            put("eigenvalues_im", lam.imag)
        elif name == "stable":
            put("stable", opts.is_stable(spec.model, **params).astype(np.int8))
    wrt = [n[len(SENSITIVITY_PREFIX):] for n in spec.outputs if n.startswith(SENSITIVITY_PREFIX)]
    if wrt:
        c = spec.critical
        sens = sensitivity_with(opts, spec.model, c.over, c.lo, c.hi, wrt, params)
        for p in wrt:
            put(SENSITIVITY_PREFIX + p, sens.derivatives[p])
    if {"growth_rate", "frequency", "damping_ratio"} & set(spec.outputs):
        ls = opts.least_stable(spec.model, **params)
        for name in ("growth_rate", "frequency", "damping_ratio"):
            if name in spec.outputs:
                put(name, getattr(ls, name))
    for name, _ in spec.derived:
        put(f"derived/{name}", values[name])
    if spec.sample is not None:
        for name in spec.sample.names:
            put(f"samples/{name}", values[name])
        if spec.sample.operating is not None:
            at = {**params, spec.critical.over: np.float64(spec.sample.operating)}
            put("unstable_at_operating", (~opts.is_stable(spec.model, **at)).astype(np.int8))
    return out


def run_sweep(
    spec: SweepSpec,
    out: str | Path,
    *,
    resume: bool = False,
    force: bool = False,
    progress: Callable[[Progress], None] | None = None,
    scheduler: str | None = None,
    workers: int | None = None,
) -> Path:
    """Evaluate ``spec`` into the HDF5 file ``out``, chunk by chunk.

    Args:
        spec: a parsed sweep (:func:`squealjax.sweep.spec.load_spec`).
        out: result file path.
        resume: finish a partly written file of the same spec.
        force: replace an existing file.
        progress: called after each chunk is written.
        scheduler: compute the chunks on the Dask cluster at this address
            (e.g. ``tcp://HOST:8786``); this process stays the only writer.
        workers: compute them on a local Dask cluster of this many worker
            processes. With neither (the default) the sweep runs in this
            process and Dask is not imported. See
            :mod:`squealjax.sweep.distributed`.

    Raises:
        ResultFileError: existing file without ``resume``/``force``, a file
            of another spec, a file held by another writer, a write failure.
        SpecError: a derived parameter outside its physical range.
        SweepInterrupted: Ctrl-C; the chunks written so far are kept.
    """
    if scheduler is not None or workers is not None:
        from squealjax.sweep.distributed import run_sweep_distributed

        return run_sweep_distributed(spec, out, resume=resume, force=force, progress=progress,
                                     scheduler=scheduler, workers=workers)
    out = Path(out)
    if resume and force:
        raise SquealjaxError("--resume and --force contradict each other: choose one")
    if resume and out.exists():
        try:
            writer = ResultWriter.resume(out, spec.digest)
        except SpecMismatch as exc:
            raise ResultFileError(f"{exc}{_spec_difference(exc.stored_spec, spec)}") from None
    else:
        if resume:
            raise SquealjaxError(f"{out} does not exist, so there is nothing to resume; run without --resume")
        grid.check_grid(spec)  # a derived value out of range fails before any file is made
        writer = ResultWriter.create(out, layout_for(spec), force=force)
    opts = options_for(spec)
    chunks = grid.chunk_layout(spec.shape, spec.chunk_size)
    total_points = spec.size
    done_points = sum(c.size for c, d in zip(chunks, writer.chunk_done) if d)
    done_chunks = int(writer.chunk_done.sum())
    pending: tuple[Future, list] | None = None  # (writes in flight, their chunks)

    def settle() -> None:
        nonlocal pending, done_points, done_chunks
        if pending is None:
            return
        future, group = pending
        pending = None
        future.result()
        for chunk in group:
            done_points += chunk.size
            done_chunks += 1
            if progress:
                progress(Progress(done_points, total_points, done_chunks, len(chunks)))

    def write_group(parts, encoder: ThreadPoolExecutor | None = None) -> None:
        # with an encoder (the last group, written after the last kernel while
        # a core idles) every other chunk is encoded on its thread meanwhile
        ahead = {k: encoder.submit(writer.encode, *parts[k]) for k in range(1, len(parts), 2)} if encoder else {}
        for k, (index, arrays) in enumerate(parts):
            writer.write(index, arrays, ahead[k].result() if k in ahead else None)

    todo = [chunk for chunk in chunks if not writer.chunk_done[chunk.index]]
    capacity = padded_size(spec)
    per_group = max(1, min(MAX_GROUP, GROUP_POINTS // capacity))
    try:
        with ThreadPoolExecutor(max_workers=1, thread_name_prefix="squealjax-writer") as pool, \
                ThreadPoolExecutor(max_workers=1, thread_name_prefix="squealjax-encoder") as encoder:
            try:
                for g in range(0, len(todo), per_group):
                    group = todo[g : g + per_group]
                    pieces = [grid.chunk_points(spec, chunk) for chunk in group]
                    values = {k: np.concatenate([p[k] for p in pieces]) for k in pieces[0]}
                    flat = compute_chunk(spec, opts, values, (sum(chunk.size for chunk in group),),
                                         size=len(group) * capacity)
                    parts, start = [], 0
                    for chunk in group:
                        stop = start + chunk.size
                        parts.append((chunk.index, {k: v[start:stop].reshape(chunk.shape + v.shape[1:])
                                                    for k, v in flat.items()}))
                        start = stop
                    settle()  # at most one group's writes in flight: memory stays flat
                    last = g + per_group >= len(todo)
                    pending = (pool.submit(write_group, parts, encoder if last else None), group)
                settle()
            except KeyboardInterrupt:
                settle()
                raise SweepInterrupted(
                    f"interrupted: {done_chunks} of {len(chunks)} chunks are in {out}; "
                    "finish it with the same command and --resume"
                ) from None
        if writer.chunk_done.all() and "eigenvalues" in spec.outputs and len(spec.axes) == 1:
            writer.write_whole("branch_order", _branch_order(writer, spec))
        writer.finish()
    finally:
        writer.close()
    return out


def _spec_difference(stored_text: str | None, spec: SweepSpec) -> str:
    """``"; it differs in: ..."`` naming the canonical entries (what the
    digest hashes) in which the file's own spec and ``spec`` differ, or ""
    where the file's spec cannot be read."""
    if not stored_text:
        return ""
    try:
        stored = parse_spec(stored_text, "<stored>").canonical()
    except SquealjaxError:  # another version's spec: the digest says enough
        return ""
    new = spec.canonical()

    def flat(d, prefix=""):
        out = {}
        for k, v in d.items():
            if isinstance(v, dict):
                out.update(flat(v, f"{prefix}{k}."))
            elif isinstance(v, list) and v and all(isinstance(x, dict) and "name" in x for x in v):
                for x in v:  # the axes, by name
                    out.update(flat({n: y for n, y in x.items() if n != "name"}, f"{prefix}{k}.{x['name']}."))
            else:
                out[f"{prefix}{k}"] = v
        return out

    a, b = flat(stored), flat(new)
    keys = sorted(k for k in a.keys() | b.keys() if a.get(k) != b.get(k))
    if not keys:
        return ""

    def show(key):
        if key.endswith(".sha256"):
            return f"{key[: -len('.sha256')]} (its values)"
        return f"{key} ({a.get(key, '(none)')!r} in the file, {b.get(key, '(none)')!r} now)"

    return "; it differs in: " + ", ".join(show(k) for k in keys)


def _branch_order(writer: ResultWriter, spec: SweepSpec) -> np.ndarray:
    """Mode identities along a 1-D eigenvalue sweep (needs the whole axis, so
    it is computed once every chunk is written)."""
    from squealjax.rootlocus import track

    lam = writer.read("eigenvalues_re") + 1j * writer.read("eigenvalues_im")
    return track(lam, spec.axes[0].values).astype(np.int8)


@dataclass(frozen=True)
class Plan:
    """What a sweep will cost, from its spec and a short calibration run."""

    points: int
    chunks: int
    chunk_size: int
    bytes_uncompressed: int
    compile_seconds: float | None
    seconds_per_point: float | None

    @property
    def estimated_seconds(self) -> float | None:
        return None if self.seconds_per_point is None else self.seconds_per_point * self.points

    def as_dict(self) -> dict[str, object]:
        return {
            "points": self.points,
            "chunks": self.chunks,
            "chunk_size": self.chunk_size,
            "bytes_uncompressed": self.bytes_uncompressed,
            "compile_seconds": self.compile_seconds,
            "seconds_per_point": self.seconds_per_point,
            "estimated_seconds": self.estimated_seconds,
        }


def plan(spec: SweepSpec, *, calibrate: bool = True) -> Plan:
    """Size a sweep without running it. Every grid point's derived and
    sampled values are checked, as :func:`run_sweep` checks them before it
    writes anything (numpy: ~0.3 s per 10^7 points), so a plan that passes
    is a sweep that starts. With ``calibrate``, one chunk of the grid's first
    points is computed twice (compile, then steady state) to estimate the
    time; nothing is written."""
    grid.check_grid(spec)
    layout = layout_for(spec)
    per_point = 0
    for ds in layout.datasets:
        per_point += np.dtype(ds.dtype).itemsize * int(np.prod(ds.trailing, dtype=np.int64) or 1)
    n_chunks = grid.count_chunks(spec.shape, spec.chunk_size)
    compile_s = per_point_s = None
    if calibrate:
        first = next(iter(grid.iter_chunks(spec.shape, spec.chunk_size)))
        values = grid.chunk_points(spec, first)
        opts = options_for(spec)
        t0 = time.perf_counter()
        compute_chunk(spec, opts, values, first.shape)
        t1 = time.perf_counter()
        compute_chunk(spec, opts, values, first.shape)
        t2 = time.perf_counter()
        per_point_s = (t2 - t1) / padded_size(spec)  # a padded chunk costs a full chunk
        compile_s = max(0.0, (t1 - t0) - (t2 - t1))
    return Plan(spec.size, n_chunks, spec.chunk_size, per_point * spec.size, compile_s, per_point_s)


def describe_seconds(seconds: float | None) -> str:
    if seconds is None or not math.isfinite(seconds):
        return "unknown"
    if seconds < 120:
        return f"{seconds:.1f} s"
    if seconds < 7200:
        return f"{seconds / 60:.1f} min"
    return f"{seconds / 3600:.1f} h"

