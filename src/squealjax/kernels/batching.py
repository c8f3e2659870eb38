"""Run a per-point kernel over many points: vmap, jit, fixed-size padded chunks.

Points are processed in chunks whose size is a power of two (of 16 for cheap
kernels, see :data:`CHEAP_SIZE_GROWTH`) up to ``chunk_size`` (compiled
lengths rounded up to a multiple of :data:`LANES`),
so a handful of compiled shapes serve every request; the last chunk is padded by repeating its final valid point (valid parameters, so no
NaN or out-of-range value is ever traced) and the padding is dropped.
Chunks of LAPACK-free kernels are dealt out to the CPU devices in turn
(:mod:`squealjax.devices`: one per core), so all cores compute (see
:func:`evaluate`'s ``spread``).
"""

from __future__ import annotations

import collections
import contextlib
import functools
from collections.abc import Callable, Mapping

import jax
import jax.extend
import jax.numpy as jnp
import numpy as np

from squealjax import memory_maps
from squealjax._precision import float64
from squealjax.devices import IN_FLIGHT_PER_DEVICE, compiler_options, compute_devices
from squealjax.kernels.lapack_order import LAPACK_LOCK

#: Default number of points per compiled chunk: large enough to amortise the
#: dispatch overhead, small enough that a chunk's intermediates stay in cache
#: and in memory (a critical-speed chunk holds chunk_size x scan_points flags).
DEFAULT_CHUNK_SIZE = 1 << 14
#: Default chunk of the stability classification (see ``Options.stability_chunk_size``).
CLASSIFICATION_CHUNK_SIZE = 1 << 16
#: ``min_chunk`` of ``is_stable``'s tier-1b pass (the points tier 1 left
#: open): running 1024 points where 3 need it costs ~0.03 ms, compiling
#: another shape ~0.3 s.
FALLBACK_MIN_CHUNK = 1 << 10
#: ``min_chunk`` of the critical search's second pass (the points whose
#: crossing needs more ITP steps, ~1e-4 of von Wagner's): that kernel costs
#: ~1 us a point (48 steps), so 1024 points for the usual handful cost ~1 ms,
#: as much as 4000 points' first pass; 256 keeps few shapes to compile.
SLOW_PASS_MIN_CHUNK = 256
#: ``min_chunk`` of the reference (LAPACK) search on the points a fast
#: kernel hands over, usually one to three per call: ~1.2 ms a point to run,
#: ~4 s a shape to compile (a sweep compiled it for 1 and for 2 points).
REFERENCE_MIN_CHUNK = 4


@functools.lru_cache(maxsize=256)
def compiled(point_fn: Callable, *static, names: tuple[str, ...] | None = None,
             fixed_names: tuple[str, ...] | None = None, device=None, looped: bool = False) -> Callable:
    """``jit(vmap(point_fn(*static, params)))`` with varying params batched
    along axis 0 and fixed params broadcast. ``static`` must be hashable.

    With ``names``, the function is ``fn(arrays, offsets, fixed)``, what
    :func:`evaluate` hands over: the varying params as a tuple of float64
    arrays in the order of ``names``, each of length ``width + HEAD``, whose
    points are ``arrays[i][offsets[i] : offsets[i] + width]`` (``offsets``
    int32 ``(len(names),)``, each in ``[0, HEAD - 1]``). The slack lets a chunk
    be a 64-byte aligned window of the caller's own array, which JAX takes
    without copying (see :class:`_Inputs`); the slicing fuses into the
    kernel's loop. With ``fixed_names`` as well, ``fixed`` is one float64
    array ``(len(fixed_names),)`` of the scalar parameters in that order
    (each argument costs the dispatch ~8 us: 70 -> 30 us a chunk for six
    varying parameters and five scalars). ``device``: the jit is pinned to it (its numpy
    arguments then go straight there, in JAX's C++ dispatch: ~20 us for a
    chunk of six parameters, against ~140 us for ``device_put`` of them).
    The jits of every device wrap one and the same Python function
    (:func:`_chunk_function`), so JAX traces a kernel once for all devices
    (its trace cache is keyed on the function): only XLA's compilation is
    repeated per device. ``looped`` (with ``names``): the chunk is computed
    in the body of a one-pass loop that writes it into the output (see
    :func:`evaluate`).
    """
    # a new kernel is about to be compiled: make room for its memory mappings
    # first, as XLA crashes the process at Linux's limit (squealjax.memory_maps)
    memory_maps.relieve()
    options = compiler_options() or None  # 512-bit vectors where they help (squealjax.devices)
    run = _chunk_function(point_fn, *static, names=names, fixed_names=fixed_names, looped=looped)
    if device is None:
        return jax.jit(run, compiler_options=options)
    pinned = jax.sharding.SingleDeviceSharding(device)
    return jax.jit(run, in_shardings=pinned, out_shardings=pinned, compiler_options=options)


@functools.lru_cache(maxsize=256)
def _chunk_function(point_fn: Callable, *static, names: tuple[str, ...] | None,
                    fixed_names: tuple[str, ...] | None, looped: bool = False) -> Callable:
    """The Python function :func:`compiled` jits (see there), one per kernel
    and layout whatever the device."""

    def per_point(varying, fixed):
        return point_fn(*static, {**fixed, **varying})

    if names is None:
        return jax.vmap(per_point, in_axes=(0, None))

    def run(arrays, offsets, fixed):
        width = arrays[0].shape[0] - HEAD

        def chunk(arrays, offsets, fixed, start):
            if fixed_names is not None:
                fixed = {name: fixed[i] for i, name in enumerate(fixed_names)}
            columns = {name: jax.lax.dynamic_slice(a, (offsets[i] + start,), (width,))
                       for i, (name, a) in enumerate(zip(names, arrays))}
            return jax.vmap(per_point, in_axes=(0, None))(columns, fixed)

        if not looped:
            return chunk(arrays, offsets, fixed, 0)
        # One pass, but a trip count XLA cannot know (offsets are below HEAD),
        # so the loop stays a loop and its body is compiled as such. The
        # chunk is traced once, for its output shapes and the body both
        # (eval_shape and then the body traced it twice: ~1.4 s of the fast
        # eigenvalues' 2.8 s trace).
        traced, shapes = jax.make_jaxpr(chunk, return_shape=True)(arrays, offsets, fixed, jnp.int32(0))
        chunk_jaxpr = jax.extend.core.jaxpr_as_fun(traced)
        out_tree = jax.tree_util.tree_structure(shapes)

        def body(i, out):
            start = i * width
            result = jax.tree_util.tree_unflatten(
                out_tree, chunk_jaxpr(*jax.tree_util.tree_leaves((arrays, offsets, fixed)), start))
            return jax.tree_util.tree_map(
                lambda o, r: jax.lax.dynamic_update_slice(o, r, (start,) + (jnp.int32(0),) * (r.ndim - 1)),
                out, result)

        zeros = jax.tree_util.tree_map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)
        return jax.lax.fori_loop(0, 1 + offsets[0] // HEAD, body, zeros)

    return run


def clear_caches() -> None:
    """Forget every kernel :func:`compiled` made, and its trace: the next
    call traces afresh (a module constant read at trace time, changed by a
    test, then takes effect; clearing :func:`compiled` alone would not, JAX
    would reuse the trace of the same :func:`_chunk_function`)."""
    compiled.cache_clear()
    _chunk_function.cache_clear()


#: Compiled chunk lengths are multiples of this (AVX-512's doubles per
#: vector): XLA's CPU code computes the elements past a vector loop's last
#: full vector with scalar code, whose multiply-adds may be contracted
#: differently (measured: 1-ulp differences in the eigenvalues of 57 of 500
#: popp points between 7-point chunks and one chunk), so a point's result
#: would depend on where its chunk ended.
LANES = 32


#: A spread call of at least this many points that would fit in one chunk
#: is split over the devices (where that makes at most
#: :data:`MAX_SPLIT_CHUNKS_PER_DEVICE` chunks a device; e.g. ``is_stable``'s second pass on
#: the ~3% of 10^6 points its first leaves open: 3.6 ms on one device).
#: Below it, one chunk on the first device: a second device would compile
#: the kernel's shape once more (0.3-4 s) to save a few milliseconds.
SPLIT_MIN = 8192


#: A call split as :data:`SPLIT_MIN` says is split only where that makes
#: at most this many chunks per device; else it stays one chunk on one
#: device. A chunk costs ~0.2 ms of dispatching and collecting, more than
#: the cheap kernels' compute on a few thousand points, and the ladder of
#: lengths (``size_growth`` 16) can make many small chunks of one chunk's
#: worth: 16 of 4096 for 65536 points. Measured on 2 devices, alternating
#: in one process (median ms, one chunk against the split): is_stable on
#: 65536 points 3.7 against 6.6, on 40000 2.5 against 3.2; eigenvalues on
#: 16384 3.0 against 6.0; critical speeds on 16384 12.8 against 16.0; no
#: call slower (12000 to 100000 points). Splits into a few chunks (is_stable
#: on 8192-16384 points: 2-4 of 4096) are kept.
MAX_SPLIT_CHUNKS_PER_DEVICE = 2


#: ``size_growth`` of :func:`evaluate` for cheap kernels (a microsecond a
#: point or less): a call below one chunk is padded to the next of 16, 256,
#: 4096, ... points (at most the chunk size), so a kernel is compiled for at
#: most four lengths instead of one per power of two (3-7 s each for the
#: eigenvalue and critical-speed kernels, which is what a test suite or an
#: interactive session of varied calls spends its time on). The padding
#: costs at most one chunk's run (16384 critical speeds: ~5 ms).
CHEAP_SIZE_GROWTH = 16


def padded_size(n: int, chunk_size: int, growth: int = 2) -> int:
    """Compiled chunk length for ``n`` points: the next power of ``growth``
    (an integer >= 2), at most ``chunk_size``."""
    size = 1
    while size < n and size < chunk_size:
        size *= growth
    return min(size, chunk_size) if n > 0 else 1


#: Host buffers JAX can take without its slow copy: on the CPU a 64-byte
#: aligned numpy array is taken over almost for free (it is aliased, not
#: copied), an unaligned one is copied at ~3.5 GB/s (512 KB: 230-630 us),
#: longer than the stability kernel needs for those points.
ALIGNMENT = 64
#: Slack elements at the end of each chunk's parameter array: an aligned
#: window starts up to ``HEAD - 1`` points before the chunk's first point
#: (float64: ALIGNMENT / 8 elements per alignment period).
HEAD = ALIGNMENT // 8


def _aligned_empty(shape: tuple[int, ...], dtype=np.float64) -> np.ndarray:
    """An uninitialised C-contiguous array whose data is :data:`ALIGNMENT`-aligned."""
    nbytes = int(np.prod(shape, dtype=np.int64)) * np.dtype(dtype).itemsize
    raw = np.empty(nbytes + ALIGNMENT, dtype=np.uint8)
    offset = (-raw.ctypes.data) % ALIGNMENT
    return raw[offset : offset + nbytes].view(dtype).reshape(shape)


def _take_padded(row: np.ndarray, v: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """``row`` holding ``v[idx]`` first and the last of them repeated after
    (valid parameters in the padding, so no NaN or out-of-range value is
    traced); ``idx`` non-empty, every index in ``[0, len(v))`` (checked by
    :class:`_Layout`, which also makes negative ones positive)."""
    n = idx.size
    # mode="clip": the indices are known to be in range, and numpy's default
    # check of each one doubles the gather (5 parameters of half of 2^20
    # points, as the critical search's scan takes them: 19 -> 9.5 ms)
    if v.dtype == row.dtype:
        np.take(v, idx, out=row[:n], mode="clip")
    else:
        row[:n] = np.take(v, idx, mode="clip")
    row[n:] = row[n - 1]
    return row


class _Inputs:
    """The chunks' varying parameters, as JAX takes them fastest.

    A chunk's parameter is, where it can be, a window of the caller's array
    that starts at a 64-byte boundary up to ``HEAD - 1`` points before the
    chunk (its offset says where the chunk starts in it): JAX aliases such
    an array instead of copying it, so the points are never copied on the
    calling thread (stacking six parameters of 2^20 points cost ~7 ms there,
    against ~2 ms for handing the windows over). Where no such window fits
    (the first points of a misaligned array, the last chunk, a strided
    array), the parameter is copied into a row of an aligned buffer at
    offset 0, the chunk padded by repeating its final valid point (valid
    parameters, so no NaN or out-of-range value is ever traced). A buffer
    is aliased too, so it is reused only after its chunk has finished."""

    def __init__(self, arrays: list[np.ndarray], size: int, width: int, at: np.ndarray | None = None):
        # at: flat indices, each in [0, len(arrays[i])) (as _Layout checks and normalises them)
        self.arrays, self.size, self.width, self.free, self.at = arrays, size, width, [], at
        # the index of each array's first point on an ALIGNMENT boundary
        # (None: no window ever, e.g. a strided array, or points taken at `at`)
        self.first_aligned = [
            ((-a.ctypes.data) % ALIGNMENT) // a.itemsize
            if at is None and a.flags.c_contiguous and a.dtype == np.float64 and a.ctypes.data % a.itemsize == 0
            else None
            for a in arrays
        ]

    def fill(self, start: int):
        """``(arrays, offsets, n, buffer)``: the points ``start : start + n``
        (``n <= size``; of ``at``, where given) as :func:`compiled` takes
        them, and the copy buffer they use (None: all windows) for
        :meth:`release`. Points at ``at`` are gathered chunk by chunk into
        the buffer (gathering all of them first, on this thread before any
        chunk could start, took 4-24 ms for five parameters of 2^19 points,
        and the gathered arrays, not aligned, were copied once more)."""
        parts, offsets, buf = [], np.zeros(len(self.arrays), np.int32), None
        total = self.arrays[0].shape[0] if self.at is None else self.at.size
        n = min(self.size, total - start)
        idx = None if self.at is None else self.at[start : start + n]
        for i, (v, first) in enumerate(zip(self.arrays, self.first_aligned)):
            if idx is not None:
                if buf is None:
                    buf = self.free.pop() if self.free else _aligned_empty((len(self.arrays), self.width + HEAD))
                parts.append(_take_padded(buf[i], v, idx))
                continue
            if first is not None:
                offset = (start - first) % HEAD
                begin = start - offset
                if begin >= 0 and begin + self.width + HEAD <= total:
                    parts.append(v[begin : begin + self.width + HEAD])
                    offsets[i] = offset
                    continue
            if buf is None:
                buf = self.free.pop() if self.free else _aligned_empty((len(self.arrays), self.width + HEAD))
            row, part = buf[i], v[start : start + n]
            row[:n] = part
            row[n:] = part[-1]
            parts.append(row)
        return tuple(parts), offsets, n, buf

    def release(self, buf: np.ndarray | None) -> None:
        if buf is not None:
            self.free.append(buf)


def dispatch_chunk(fn: Callable, batch: tuple, n: int, fixed: dict, device=None):
    """Start compiled ``fn`` (:func:`compiled` with ``names``, pinned to
    ``device`` unless that is None) on ``batch`` = ``(arrays, offsets)``
    (from :meth:`_Inputs.fill`, its first ``n`` points valid); ``fixed``:
    the scalar parameters (as :func:`compiled` takes them: a dict, or one
    float64 array with ``fixed_names``). Returns ``(n, outputs)``
    with the outputs still computing (JAX dispatches asynchronously):
    :func:`collect` waits for them."""
    with float64():
        return n, fn(*batch, fixed)


def collect(pending) -> object:
    """Numpy outputs of a :func:`dispatch_chunk`, padding dropped."""
    n, out = pending
    return jax.tree_util.tree_map(lambda a: np.asarray(a)[:n], out)


class _Results:
    """The outputs of all chunks, copied into arrays of the full length as
    each chunk finishes: the copy overlaps the chunks still computing (one
    concatenation at the end ran after all of them: ~15% of a fast kernel's
    call), and the chunks' buffers are freed as they go."""

    def __init__(self, total: int):
        self.total = total
        self.arrays = None

    def put(self, start: int, piece) -> None:
        """Copy one chunk's numpy outputs (padding dropped) to ``start``."""
        if self.arrays is None:
            self.arrays = jax.tree_util.tree_map(lambda a: np.empty((self.total,) + a.shape[1:], a.dtype), piece)
        jax.tree_util.tree_map(lambda full, a: full.__setitem__(slice(start, start + a.shape[0]), a),
                               self.arrays, piece)


class _Scattered:
    """:class:`_Results` for :func:`evaluate`'s ``into``: each chunk's
    outputs written into the caller's full arrays at the points ``at``."""

    def __init__(self, into, at: np.ndarray):
        self.into, self.at = into, at

    def arrays(self):
        """The caller's arrays (a callable ``into`` called now, once)."""
        if callable(self.into):
            self.into = self.into()
        return self.into

    def put(self, start: int, piece) -> None:
        idx = self.at[start : start + jax.tree_util.tree_leaves(piece)[0].shape[0]]
        jax.tree_util.tree_map(lambda full, a: full.__setitem__(idx, a), self.arrays(), piece)


class _Layout:
    """How a call's parameters go to the compiled chunks (see :func:`compiled`).

    Attributes:
        total, shape: the number of points and their shape (``(len(at),)``
            with ``at``).
        names: the varying parameters, sorted (the same parameters given in
            another keyword order share the compilation).
        varying: their flat float64 arrays, in the order of ``names`` (all
            the points of ``params``, also with ``at``).
        at: the flat indices of the points evaluated, or None for all.
        fixed_names, fixed: where every scalar parameter is float64, their
            sorted names and one array of their values (one dispatch
            argument, not one each); else None and the dict of them.
    """

    def __init__(self, params: Mapping[str, np.ndarray], shape: tuple[int, ...], at: np.ndarray | None = None):
        total = int(np.prod(shape, dtype=np.int64))
        fixed = {k: v for k, v in params.items() if v.ndim == 0}
        varying = {k: np.broadcast_to(v, shape).reshape(-1) for k, v in params.items() if v.ndim > 0}
        if not varying:  # every value a scalar: vmap still needs one mapped axis
            # the same one whichever keywords were given, so that scalar calls of
            # a kernel share one program (a layout costs the eigenvalue and
            # critical kernels 4-9 s to trace and compile)
            name = min(fixed)
            varying = {name: np.broadcast_to(fixed.pop(name), (total,))}
        if at is not None:
            # the points are taken at `at` chunk by chunk (_Inputs.fill), not here
            at = np.asarray(at, dtype=np.int64).reshape(-1)
            if at.size == 0:
                raise ValueError("evaluate(at=...) needs at least one index")
            lowest = at.min()
            if lowest < -total or at.max() >= total:
                raise IndexError(f"evaluate(at=...): an index is out of range for {total} points")
            if lowest < 0:  # counted from the end, as numpy does: the gathers take them as positive
                at = np.where(at < 0, at + total, at)
            total, shape = int(at.size), (int(at.size),)
        self.at = at
        self.total, self.shape = total, shape
        self.names = tuple(sorted(varying))
        self.varying = [varying[k] for k in self.names]
        floats = all(np.asarray(v).dtype == np.float64 for v in fixed.values())
        self.fixed_names = tuple(sorted(fixed)) if floats else None
        self.fixed = np.array([fixed[k] for k in self.fixed_names], dtype=np.float64) if floats else fixed

    def kernels(self, point_fn: Callable, static: tuple, devices: list, looped: bool) -> dict:
        """``{device: compiled chunk function of point_fn}`` for ``devices``."""
        return {d: compiled(point_fn, *static, names=self.names, fixed_names=self.fixed_names, device=d,
                            looped=looped) for d in devices}


def _width(size: int) -> int:
    """The compiled length of a chunk of ``size`` points (a multiple of :data:`LANES`)."""
    return -(-size // LANES) * LANES


def _chunk_length(total: int, chunk_size: int, min_chunk: int, size_growth: int, spread: bool) -> int:
    """Points a chunk of :func:`evaluate` (see its ``min_chunk``, ``size_growth``, ``spread``)."""
    size = max(padded_size(total, chunk_size, size_growth), min(min_chunk, chunk_size))
    ndev = len(compute_devices()) if spread else 1
    if ndev > 1 and SPLIT_MIN <= total <= size:
        # one chunk's worth, but enough to share out: a chunk per device, or
        # where the next length holds them all, several of the length below
        # (so the lengths stay those of size_growth's ladder), unless that
        # makes more than MAX_SPLIT_CHUNKS_PER_DEVICE a device
        split = padded_size(-(-total // ndev), chunk_size, size_growth)
        if split >= total:
            split //= size_growth
        split = max(split, min(min_chunk, chunk_size))
        if -(-total // split) <= MAX_SPLIT_CHUNKS_PER_DEVICE * ndev:
            size = split
    return size


class _Pipeline:
    """Chunks in flight, finished in the order they were started.

    Several chunks: dealt out to the CPU devices (one per core, see
    squealjax.devices) in turn, a few in flight per device, so the cores
    compute side by side while this thread pads and copies the next ones.
    A single chunk (fewer than SPLIT_MIN points) runs on the first device
    only (another device would compile the kernel once more for little),
    committed to it like the first of several, so one- and many-chunk calls
    share a compilation. Kernels that are not spread keep one chunk in
    flight: independent computations may run at once even on one device,
    which is what jaxlib's LAPACK kernels must not do (see :func:`evaluate`'s
    ``spread``).

    :meth:`start` dispatches a chunk to the next device in turn (JAX runs it
    asynchronously); :meth:`settle` waits for the oldest until at most
    ``keep`` are in flight, handing each one's numpy outputs (padding
    dropped) to the callback it was started with. A callback may start more
    (a second stage on a first stage's results): they queue behind the
    chunks in flight, and the same loop waits for them.
    """

    def __init__(self, chunks: int, spread: bool):
        self.devices = compute_devices()[: max(1, chunks)] if spread else [None]
        self.window = IN_FLIGHT_PER_DEVICE * len(self.devices) if spread else 1
        self.turn, self.queue = 0, collections.deque()

    def start(self, fns: dict, batch: tuple, n: int, fixed, done: Callable) -> None:
        device = self.devices[self.turn % len(self.devices)]
        self.turn += 1
        self.queue.append((dispatch_chunk(fns[device], batch, n, fixed, device), done))

    def settle(self, keep: int = 0) -> None:
        """Wait for the oldest chunks until at most ``keep`` are in flight."""
        while len(self.queue) > keep:
            pending, done = self.queue.popleft()
            done(collect(pending))


def _start_chunks(pipeline: _Pipeline, fns: dict, layout: _Layout, size: int, done: Callable) -> None:
    """Start ``fns`` on every point of ``layout``, ``size`` points a chunk;
    ``done(start, outputs)`` as each finishes (the last few may still be in
    flight on return: ``pipeline.settle()``)."""
    width = _width(size)
    inputs = _Inputs(layout.varying, size, width, layout.at)
    # The scalars go with each chunk as the numpy values they are: the pinned
    # jit's C++ dispatch places them in a few us; device_put of the dict,
    # once per device and call, cost ~65 us a scalar (is_stable on 2^20 von
    # Wagner points, two calls of five scalars on two devices: 15 -> 12 ms).
    for start in range(0, layout.total, size):
        arrays, offsets, n, buf = inputs.fill(start)

        def finished(piece, start=start, buf=buf):
            done(start, piece)
            inputs.release(buf)  # its chunk is done: the buffer may be refilled

        pipeline.start(fns, (arrays, offsets), n, layout.fixed, finished)
        pipeline.settle(pipeline.window - 1)


def _empty_outputs(point_fn: Callable, static: tuple, layout: _Layout, looped: bool):
    """Empty outputs of the kernel's per-point shapes (a call of no points)."""
    fn = compiled(point_fn, *static, names=layout.names, fixed_names=layout.fixed_names, looped=looped)
    with float64():
        column = jax.ShapeDtypeStruct((1 + HEAD,), np.float64)
        spec = jax.eval_shape(fn, (column,) * len(layout.names), np.zeros(len(layout.names), np.int32), layout.fixed)
    return jax.tree_util.tree_map(lambda s: np.empty(layout.shape + s.shape[1:], s.dtype), spec)


def evaluate(
    point_fn: Callable,
    static: tuple,
    params: Mapping[str, np.ndarray],
    shape: tuple[int, ...],
    chunk_size: int = DEFAULT_CHUNK_SIZE,
    at: np.ndarray | None = None,
    spread: bool = False,
    min_chunk: int = 1,
    looped: bool = False,
    size_growth: int = 2,
    into=None,
):
    """Evaluate ``point_fn(*static, point_params)`` at every point of ``shape``.

    Args:
        point_fn: per-point kernel; returns an array or a tuple of arrays.
        static: hashable leading arguments (model, parameter name, ...).
        params: float64 numpy arrays broadcastable to ``shape``.
        shape: the broadcast shape of the points.
        chunk_size: maximum points per compiled call.
        at: optional int array of flat (C-order) indices into ``shape``:
            evaluate only those points (a fast kernel's fallback); non-empty.
        spread: deal the chunks out to all CPU devices, so they run side by
            side. Only for kernels without LAPACK calls: jaxlib's batched
            LAPACK kernels (``eig``, ...) split their batch over XLA's
            intra-op thread pool and wait for it, so two of them running at
            once on two devices can hold every pool thread while waiting
            (observed: ``dgeev`` on a 2-thread pool, a deadlock; the same
            holds for two LAPACK calls of one program, which
            :mod:`squealjax.kernels.lapack_order` keeps in a chain).
            ``tests/test_devices.py`` checks the spread kernels' jaxprs.
            A kernel that is not spread runs one chunk at a time, holding
            :data:`squealjax.kernels.lapack_order.LAPACK_LOCK`: two threads
            of the caller never run two such programs at once either.
        min_chunk: pad a call of fewer points to this many (at most
            ``chunk_size``): a cheap kernel's fallback passes on a few
            points then share one compiled shape instead of compiling once
            per power of two (each ~2 s for the critical kernel).
        looped: compile each chunk as the body of a loop of one pass (its
            trip count hidden from XLA) that writes the chunk's results into
            the output with ``dynamic_update_slice``. XLA's CPU code for the
            cheap closed-form kernels is faster so (measured through this
            function, 2^20 von Wagner points on 2 cores: tier-1
            classification +7-14%, fast eigenvalues +8-11%), and slower for
            the critical search (-10%). The arithmetic may be contracted
            differently (1-ulp differences in 2.4% of the fast eigenvalues),
            so a kernel must be evaluated either always looped or never, for
            a point's result not to depend on the call: the callers in
            :mod:`squealjax.analysis` fix it per kernel.
        size_growth: a call of fewer points than ``chunk_size`` is padded
            to the next power of this: 2 (the default) for costly kernels
            (LAPACK's, ~1 ms a point for a reference search), where padding
            costs more than compiling another length;
            :data:`CHEAP_SIZE_GROWTH` for cheap ones.
        into: with ``at``, numpy arrays for the kernel's outputs (the same
            tree, dtypes and per-point shapes) over all the flat points of
            ``shape`` (e.g. a first pass's results): each chunk's outputs
            are written into them at ``at`` as the chunk finishes, instead of
            into arrays of ``len(at)`` points that the caller would then
            scatter (for half of 2^20 points: the allocation and one more
            pass over four outputs, on the calling thread). A callable
            ``into`` is called once for them, when the first chunk has
            finished: the caller's
            allocating and filling them (page faults included: ~4 ms of
            four outputs of 2^20 points) then overlaps the chunks in flight
            instead of keeping the devices idle before the first.

    Returns:
        The kernel's outputs as numpy arrays of shape ``shape + per-point
        shape``, or ``(len(at),) + per-point shape`` with ``at``: fresh,
        writable arrays of this call (a caller may write into them); with
        ``into``, ``into`` itself (or what the callable returned).
    """
    layout = _Layout(params, shape, at)
    if into is not None and layout.at is None:
        raise ValueError("evaluate(into=...) needs at=...: the points to write")
    if layout.total == 0:  # no points (an empty axis)
        return _empty_outputs(point_fn, static, layout, looped)
    size = _chunk_length(layout.total, chunk_size, min_chunk, size_growth, spread)
    pipeline = _Pipeline(-(-layout.total // size), spread)
    results = _Results(layout.total) if into is None else _Scattered(into, layout.at)
    with contextlib.nullcontext() if spread else LAPACK_LOCK:
        _start_chunks(pipeline, layout.kernels(point_fn, static, pipeline.devices, looped), layout, size, results.put)
        pipeline.settle()
    if into is not None:
        return results.arrays()
    return jax.tree_util.tree_map(lambda a: a.reshape(layout.shape + a.shape[1:]), results.arrays)


#: Points a chunk of :func:`evaluate_refined`'s second stage (its last one
#: padded to this or to ``min_chunk``: two compiled lengths).
REFINE_CHUNK = 1 << 12


class _Staged:
    """The second stage's points of :func:`evaluate_refined`, their
    parameters gathered as each first-stage chunk finishes, into aligned
    buffers of ``batch`` points (JAX aliases them: a buffer handed over is
    never refilled).

    Gathered then, a chunk's points are still in the shared cache (its
    parameters were read by the chunk's program just before): gathering
    ~2200 of 2^20 random von Wagner points after the first stage, when they
    were long evicted, took ~190 us of the calling thread (~13000 cache
    misses, ~86 ns a point) while the devices were idle; gathered chunk by
    chunk, overlapped with the chunks in flight, ~52 ns a point (~30 us for
    a chunk's ~600, with one tier-1b pick a group in the program)."""

    def __init__(self, layout: _Layout, batch: int):
        self.layout, self.batch = layout, batch
        self.buf, self.idx, self.count = None, [], 0

    def add(self, idx: np.ndarray) -> list:
        """Gather the points ``idx`` (flat, of the layout); returns the full
        batches ``(idx, buffer)`` it completed."""
        full = []
        while idx.size:
            if self.buf is None:
                self.buf = _aligned_empty((len(self.layout.varying), _width(self.batch) + HEAD))
            take = idx[: self.batch - self.count]
            at = take if self.layout.at is None else self.layout.at[take]
            for row, v in zip(self.buf, self.layout.varying):
                np.take(v, at, out=row[self.count : self.count + take.size], mode="clip")
            self.idx.append(take)
            self.count += take.size
            idx = idx[take.size :]
            if self.count == self.batch:
                full.append(self.flush(_width(self.batch)))  # the compiled length: a multiple of LANES
        return full

    def flush(self, width: int):
        """``(idx, (arrays, offsets))`` of the points gathered so far, as
        :func:`compiled` takes them at chunk length ``width`` (>= their
        number, a multiple of :data:`LANES`, at most the buffer's),
        padded by repeating the last; the buffer is not reused."""
        n, buf = self.count, self.buf
        for row in buf:
            row[n : width + HEAD] = row[n - 1]
        idx = np.concatenate(self.idx) if len(self.idx) > 1 else self.idx[0]
        self.buf, self.idx, self.count = None, [], 0
        return idx, (tuple(row[: width + HEAD] for row in buf), np.zeros(len(buf), np.int32))


def evaluate_refined(
    first_fn: Callable,
    second_fn: Callable,
    static: tuple,
    params: Mapping[str, np.ndarray],
    shape: tuple[int, ...],
    chunk_size: int,
    open_code: int,
    *,
    min_chunk: int = FALLBACK_MIN_CHUNK,
    looped: bool = False,
    size_growth: int = CHEAP_SIZE_GROWTH,
) -> tuple[np.ndarray, np.ndarray, int, np.ndarray]:
    """A cheap classifier and its refinement: ``first_fn`` at every point,
    then ``second_fn`` at the points it left open (output ``open_code``).

    The same codes as ``evaluate(first_fn, ...)`` followed by
    ``evaluate(second_fn, ..., at=<its open points>)`` (elementwise kernels:
    bit for bit), but the second stage overlaps the first instead of
    following it: each first-stage chunk's open points are gathered as soon
    as it finishes (:class:`_Staged`), and every :data:`REFINE_CHUNK` of
    them start the second kernel on the next device, behind the first
    stage's chunks in flight.
    (Gathering, after the whole first stage, the ~3% of 2^20 von Wagner
    points tier 1 leaves open took 1-3 ms of one thread, numpy's gather
    being ~7 ns an element, while the other core waited; overlapped,
    ``is_stable`` measured ~8% faster.) Both kernels are spread over the
    devices (LAPACK-free kernels only: see :func:`evaluate`'s ``spread``).

    Args:
        first_fn, second_fn: per-point kernels returning one integer code
            each, of the same dtype.
        static, params, shape, chunk_size, looped, size_growth: as for
            :func:`evaluate` (``looped`` for the first kernel; the second
            is never looped).
        open_code: the code of an undecided point.
        min_chunk: the second stage's last chunk is padded to at least this
            many points.

    Returns:
        ``(codes, still_open, first_open, above)``: the flat codes (fresh,
        writable), the sorted flat indices of the points the second stage
        left open too, how many the first left open, and the sorted flat
        indices of the first stage's codes above ``open_code`` (found in
        the same pass over each chunk's codes as its open points, not in
        one more pass over all of them after the last).
    """
    layout = _Layout(params, shape)
    if layout.total == 0:
        codes = _empty_outputs(first_fn, static, layout, looped).reshape(-1)
        return codes, np.zeros(0, np.int64), 0, np.zeros(0, np.int64)
    size = _chunk_length(layout.total, chunk_size, 1, size_growth, True)
    pipeline = _Pipeline(-(-layout.total // size), True)
    first, second = (layout.kernels(fn, static, pipeline.devices, lp)
                     for fn, lp in ((first_fn, looped), (second_fn, False)))
    results = _Results(layout.total)
    batch = min(REFINE_CHUNK, chunk_size)
    staged = _Staged(layout, batch)
    still_open, above, counts = [], [], {"first_open": 0}

    def start_second(idx, inputs):
        def finished(codes):
            results.arrays[idx] = codes
            still_open.append(idx[codes == open_code])

        pipeline.start(second, inputs, idx.size, layout.fixed, finished)

    def first_done(start, codes):
        results.put(start, codes)
        local = np.flatnonzero(codes >= open_code)
        if local.size:
            which = codes[local]
            if which.max() > open_code:
                above.append(local[which > open_code] + start)
                local = local[which == open_code]
            counts["first_open"] += local.size
            for idx, inputs in staged.add(local + start):
                start_second(idx, inputs)

    _start_chunks(pipeline, first, layout, size, first_done)
    pipeline.settle()  # the last first-stage chunks stage their open points too
    if staged.count:
        start_second(*staged.flush(_width(_chunk_length(staged.count, batch, min_chunk, size_growth, spread=False))))
        pipeline.settle()
    left = np.sort(np.concatenate(still_open)) if still_open else np.zeros(0, np.int64)
    marked = np.concatenate(above) if above else np.zeros(0, np.int64)
    return results.arrays, left, counts["first_open"], marked
