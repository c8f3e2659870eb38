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
import functools
from collections.abc import Callable, Mapping

import jax
import jax.extend
import jax.numpy as jnp
import numpy as np

from squealjax import memory_maps
from squealjax._precision import float64
from squealjax.devices import IN_FLIGHT_PER_DEVICE, compiler_options, compute_devices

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
#: is split into one chunk per device (e.g. ``is_stable``'s second pass on
#: the ~3% of 10^6 points its first leaves open: 3.6 ms on one device).
#: Below it, one chunk on the first device: a second device would compile
#: the kernel's shape once more (0.3-4 s) to save a few milliseconds.
SPLIT_MIN = 8192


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

    def __init__(self, arrays: list[np.ndarray], size: int, width: int):
        self.arrays, self.size, self.width, self.free = arrays, size, width, []
        # the index of each array's first point on an ALIGNMENT boundary
        # (None: no window ever, e.g. a strided array)
        self.first_aligned = [
            ((-a.ctypes.data) % ALIGNMENT) // a.itemsize
            if a.flags.c_contiguous and a.dtype == np.float64 and a.ctypes.data % a.itemsize == 0 else None
            for a in arrays
        ]

    def fill(self, start: int):
        """``(arrays, offsets, n, buffer)``: the points ``start : start + n``
        (``n <= size``) as :func:`compiled` takes them, and the copy buffer
        they use (None: all windows) for :meth:`release`."""
        parts, offsets, buf = [], np.zeros(len(self.arrays), np.int32), None
        total = self.arrays[0].shape[0]  # every array holds all the points
        n = min(self.size, total - start)
        for i, (v, first) in enumerate(zip(self.arrays, self.first_aligned)):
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

    def take(self, start: int, pending) -> None:
        piece = collect(pending)
        if self.arrays is None:
            self.arrays = jax.tree_util.tree_map(lambda a: np.empty((self.total,) + a.shape[1:], a.dtype), piece)
        n = pending[0]
        jax.tree_util.tree_map(lambda full, a: full.__setitem__(slice(start, start + n), a), self.arrays, piece)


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
            (observed: ``dgeev`` on a 2-thread pool, a deadlock).
            ``tests/test_devices.py`` checks the spread kernels' jaxprs.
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

    Returns:
        The kernel's outputs as numpy arrays of shape ``shape + per-point
        shape``, or ``(len(at),) + per-point shape`` with ``at``: fresh,
        writable arrays of this call (a caller may write into them).
    """
    total = int(np.prod(shape, dtype=np.int64))
    fixed = {k: v for k, v in params.items() if v.ndim == 0}
    varying_full = {k: np.broadcast_to(v, shape).reshape(-1) for k, v in params.items() if v.ndim > 0}
    if at is not None:
        at = np.asarray(at, dtype=np.int64).reshape(-1)
        if at.size == 0:
            raise ValueError("evaluate(at=...) needs at least one index")
        total, shape = int(at.size), (int(at.size),)
        varying_full = {k: v[at] for k, v in varying_full.items()}
    if not varying_full:  # every value a scalar: vmap still needs one mapped axis
        # the same one whichever keywords were given, so that scalar calls of
        # a kernel share one program (a layout costs the eigenvalue and
        # critical kernels 4-9 s to trace and compile)
        name = min(fixed)
        varying_full = {name: np.broadcast_to(fixed.pop(name), (total,))}
    # sorted: the same parameters given in another keyword order share the compilation
    names = tuple(sorted(varying_full))
    # float64 scalars travel as one array (one dispatch argument, not one each)
    fixed_names = tuple(sorted(fixed)) if all(np.asarray(v).dtype == np.float64 for v in fixed.values()) else None
    if fixed_names is not None:
        fixed = np.array([fixed[k] for k in fixed_names], dtype=np.float64)
    if total == 0:  # no points (an empty axis): empty outputs of the kernel's per-point shapes
        fn = compiled(point_fn, *static, names=names, fixed_names=fixed_names, looped=looped)
        with float64():
            column = jax.ShapeDtypeStruct((1 + HEAD,), np.float64)
            spec = jax.eval_shape(fn, (column,) * len(names), np.zeros(len(names), np.int32), fixed)
        return jax.tree_util.tree_map(lambda s: np.empty(shape + s.shape[1:], s.dtype), spec)
    size = max(padded_size(total, chunk_size, size_growth), min(min_chunk, chunk_size))  # points a chunk
    ndev = len(compute_devices()) if spread else 1
    if ndev > 1 and SPLIT_MIN <= total <= size:
        # one chunk's worth, but enough to share out: a chunk per device, or
        # where the next length holds them all, several of the length below
        # (so the lengths stay those of size_growth's ladder)
        size = padded_size(-(-total // ndev), chunk_size, size_growth)
        if size >= total:
            size //= size_growth
        size = max(size, min(min_chunk, chunk_size))
    width = -(-size // LANES) * LANES  # its compiled length
    starts = range(0, total, size)
    # Several chunks: dealt out to the CPU devices (one per core, see
    # squealjax.devices) in turn, a few in flight per device, so the cores
    # compute side by side while this thread pads and copies the next ones.
    # A single chunk (fewer than SPLIT_MIN points) runs on the first device
    # only (another device would compile the kernel once more for little),
    # committed to it like the first of several, so one- and many-chunk
    # calls share a compilation.
    # Kernels that are not spread keep one chunk in flight: independent
    # computations may run at once even on one device, which is what
    # jaxlib's LAPACK kernels must not do (see ``spread``).
    if spread:
        devices = compute_devices()[: max(1, len(starts))]
    else:
        devices = [None]
    window = IN_FLIGHT_PER_DEVICE * len(devices) if spread else 1
    # The scalars go with each chunk as the numpy values they are: the pinned
    # jit's C++ dispatch places them in a few us; device_put of the dict,
    # once per device and call, cost ~65 us a scalar (is_stable on 2^20 von
    # Wagner points, two calls of five scalars on two devices: 15 -> 12 ms).
    fns = {d: compiled(point_fn, *static, names=names, fixed_names=fixed_names, device=d, looped=looped)
           for d in devices}
    inputs, results, in_flight = _Inputs([varying_full[k] for k in names], size, width), _Results(total), collections.deque()

    def finish():
        start, buf, pending = in_flight.popleft()
        results.take(start, pending)
        inputs.release(buf)  # its chunk is done: the buffer may be refilled

    for i, start in enumerate(starts):
        device = devices[i % len(devices)]
        arrays, offsets, n, buf = inputs.fill(start)
        in_flight.append((start, buf, dispatch_chunk(fns[device], (arrays, offsets), n, fixed, device)))
        if len(in_flight) >= window:
            finish()
    while in_flight:
        finish()
    return jax.tree_util.tree_map(lambda a: a.reshape(shape + a.shape[1:]), results.arrays)
