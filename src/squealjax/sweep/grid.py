"""The grid of a sweep, cut into hyperslab chunks, and the parameter values of each chunk.

A grid of shape ``(n0, n1, ..., n_{d-1})`` (outer axis first, C order) is cut
into hyperslabs of at most ``chunk_size`` points: take the outermost axis
``j`` whose inner block ``prod(shape[j+1:])`` fits in ``chunk_size``; a chunk
fixes one index on each axis before ``j``, takes a run of
``L = min(shape[j], chunk_size // prod(shape[j+1:]))`` indices on axis ``j``
(the last run of a row may be shorter) and every index on the axes after
``j``. So every chunk is also one contiguous range ``[offset, offset + size)``
of the C-order flattened grid, and the chunks, in order, tile it from 0 to
``prod(shape)``.

Chunks differ in size (the last run of each row is short), while a compiled
kernel wants one shape: pad a chunk's points up to :func:`chunk_capacity`
(e.g. with :func:`pad_points`) and drop the padding from the results.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping
from dataclasses import dataclass

import numpy as np

from squealjax._precision import float64
from squealjax.errors import SpecError
from squealjax.sweep.expr import Expression
from squealjax.sweep.sample import SAMPLE_AXIS
from squealjax.sweep.spec import SweepSpec


@dataclass(frozen=True)
class Chunk:
    """One hyperslab of the grid.

    Attributes:
        index: position in the chunk order (0-based).
        slices: one ``slice(start, stop)`` per axis (step 1).
        shape: the hyperslab's shape, ``stop - start`` per axis.
        size: number of points, ``prod(shape)``.
        offset: index of its first point in the C-order flattened grid; the
            chunk is the flat range ``[offset, offset + size)``.
    """

    index: int
    slices: tuple[slice, ...]
    shape: tuple[int, ...]
    size: int
    offset: int = 0


@dataclass(frozen=True)
class _Layout:
    shape: tuple[int, ...]
    split: int  # axis j that is cut into runs
    run: int  # run length L on axis j
    runs: int  # runs per row of axis j
    inner: int  # prod(shape[j+1:])
    count: int

    @classmethod
    def of(cls, shape: tuple[int, ...], chunk_size: int) -> _Layout:
        shape = tuple(shape)
        for n in shape:
            if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
                raise SpecError(f"grid shape must be positive integers, got {shape!r}")
        if isinstance(chunk_size, bool) or not isinstance(chunk_size, (int, np.integer)) or chunk_size < 1:
            raise SpecError(f"chunk_size must be a positive integer, got {chunk_size!r}")
        shape = tuple(int(n) for n in shape)
        if not shape:  # a single point
            return cls((), 0, 1, 1, 1, 1)
        split = len(shape) - 1
        for j in range(len(shape)):
            if math.prod(shape[j + 1 :]) <= chunk_size:
                split = j
                break
        inner = math.prod(shape[split + 1 :])
        run = min(shape[split], chunk_size // inner)
        runs = -(-shape[split] // run)
        return cls(shape, split, run, runs, inner, math.prod(shape[:split]) * runs)

    def chunk(self, index: int) -> Chunk:
        if not 0 <= index < self.count:
            raise IndexError(f"chunk index {index} out of range: the grid has {self.count} chunks")
        if not self.shape:
            return Chunk(index, (), (), 1, 0)
        j = self.split
        row, r = divmod(index, self.runs)
        outer = np.unravel_index(row, self.shape[:j]) if j else ()
        start = r * self.run
        stop = min(start + self.run, self.shape[j])
        slices = (
            tuple(slice(int(i), int(i) + 1) for i in outer)
            + (slice(start, stop),)
            + tuple(slice(0, n) for n in self.shape[j + 1 :])
        )
        shape = (1,) * j + (stop - start,) + self.shape[j + 1 :]
        offset = (row * self.shape[j] + start) * self.inner
        return Chunk(index, slices, shape, (stop - start) * self.inner, offset)


def chunk_layout(shape: tuple[int, ...], chunk_size: int) -> list[Chunk]:
    """Every chunk of a grid of ``shape``, in order (see the module docstring)."""
    return list(iter_chunks(shape, chunk_size))


def iter_chunks(shape: tuple[int, ...], chunk_size: int) -> Iterator[Chunk]:
    """The chunks of :func:`chunk_layout`, one at a time."""
    layout = _Layout.of(shape, chunk_size)
    for i in range(layout.count):
        yield layout.chunk(i)


def count_chunks(shape: tuple[int, ...], chunk_size: int) -> int:
    """Number of chunks, without building them."""
    return _Layout.of(shape, chunk_size).count


def chunk_at(shape: tuple[int, ...], chunk_size: int, index: int) -> Chunk:
    """Chunk number ``index`` (0-based), without building the others."""
    return _Layout.of(shape, chunk_size).chunk(index)


def chunk_capacity(shape: tuple[int, ...], chunk_size: int) -> int:
    """Size of the largest chunk (``<= chunk_size``): the one padded size
    every chunk fits, so a kernel compiles once."""
    layout = _Layout.of(shape, chunk_size)
    return layout.run * layout.inner


def pad_points(values: Mapping[str, np.ndarray], size: int) -> dict[str, np.ndarray]:
    """Pad each flat array to length ``size`` by repeating its last value.

    Repeating a real point keeps the padding within physical bounds, so it
    can be evaluated and discarded.
    """
    out = {}
    for name, v in values.items():
        v = np.asarray(v)
        if v.shape[0] > size:
            raise ValueError(f"cannot pad {name!r} of length {v.shape[0]} to the smaller size {size}")
        out[name] = np.pad(v, (0, size - v.shape[0]), mode="edge") if v.shape[0] < size else v
    return out


# ---------------------------------------------------------------------------
# parameter values


def derived_names(spec: SweepSpec) -> tuple[str, ...]:
    """Names of the derived parameters, in evaluation order."""
    return tuple(name for name, _ in spec.derived)


class _Env(Mapping):
    """Name -> value for expressions: given values first, then the model's
    dependent defaults (computed from this same mapping), then its defaults."""

    def __init__(self, spec: SweepSpec, values: Mapping[str, np.ndarray]) -> None:
        self.model = spec.model_obj
        self.values = {**{k: np.float64(v) for k, v in spec.params.items()}, **values}
        self.defaults = self.model.defaults
        self.computing: set[str] = set()

    def __getitem__(self, name: str):
        if name in self.values:
            return self.values[name]
        rule = self.model.dependent_defaults.get(name)
        if rule is not None and name not in self.computing:
            self.computing.add(name)
            try:
                with float64():
                    value = np.asarray(rule(self), dtype=np.float64)
            finally:
                self.computing.discard(name)
            self.values[name] = value
            return value
        if name in self.defaults:
            return np.float64(self.defaults[name])
        raise KeyError(name)

    def __iter__(self):
        return iter(self.defaults)

    def __len__(self) -> int:
        return len(self.defaults)


def _axis_points(spec: SweepSpec, slices: tuple[slice, ...]) -> tuple[dict[str, np.ndarray], tuple[int, ...]]:
    if len(slices) != len(spec.axes):
        raise ValueError(f"need one slice per axis ({len(spec.axes)}), got {len(slices)}")
    pieces = [a.values[s] for a, s in zip(spec.axes, slices, strict=True)]
    shape = tuple(len(p) for p in pieces)
    out = {}
    for i, (axis, piece) in enumerate(zip(spec.axes, pieces, strict=True)):
        view = piece.reshape((1,) * i + (-1,) + (1,) * (len(shape) - i - 1))
        out[axis.name] = np.broadcast_to(view, shape).ravel()  # ravel copies: C-contiguous float64
    if spec.sample is not None:  # the sampled parameters' values at these sample indices
        out.update(spec.sample.draw(out[SAMPLE_AXIS].astype(np.int64)))
    return out, shape


def _with_derived(spec: SweepSpec, values: dict[str, np.ndarray], size: int) -> dict[str, np.ndarray]:
    env = _Env(spec, values)
    for name, expr in spec.derived:
        v = expr.evaluate(env)
        v = np.ascontiguousarray(np.broadcast_to(v, (size,)), dtype=np.float64)
        env.values[name] = v
        values[name] = v
    return values


def chunk_points(spec: SweepSpec, chunk: Chunk) -> dict[str, np.ndarray]:
    """Values of every axis and derived parameter at the chunk's points.

    Returns:
        ``{name: float64 array of length chunk.size}`` in C order of the
        hyperslab, axes first (outer first) then derived parameters in
        evaluation order. Fixed ``[params]`` are not included (they are
        scalars: ``spec.params``); dependent defaults that are not given are
        left to the model.
    """
    values, _ = _axis_points(spec, chunk.slices)
    return _with_derived(spec, values, chunk.size)


def evaluate_on_grid(spec: SweepSpec, expression: Expression, slices: tuple[slice, ...] | None = None) -> np.ndarray:
    """Value of ``expression`` (e.g. ``spec.plot.contours``) on a hyperslab of the grid.

    Args:
        spec: the sweep.
        expression: may use any model parameter except ``critical.over``.
        slices: one slice per axis; the whole grid if None.

    Returns:
        float64 array of the hyperslab's shape.
    """
    if slices is None:
        slices = tuple(slice(None) for _ in spec.axes)
    values, shape = _axis_points(spec, slices)
    size = math.prod(shape)
    values = _with_derived(spec, values, size)
    v = expression.evaluate(_Env(spec, values))
    return np.ascontiguousarray(np.broadcast_to(v, (size,)), dtype=np.float64).reshape(shape)


def check_chunk_values(spec: SweepSpec, values: Mapping[str, np.ndarray]) -> None:
    """Check the derived parameters of one chunk (as :func:`chunk_points` returns them).

    Raises:
        SpecError: naming the derived parameter and its formula, the first
            grid point (its axis values) where it is non-finite or outside its
            model bounds, and the bound.
    """
    mdl = spec.model_obj
    if spec.sample is not None:
        for dist in spec.sample.distributions:
            v = np.asarray(values[dist.name])
            p = mdl.parameter(dist.name)
            bad = ~(np.isfinite(v) & p.contains(v))
            if bad.any():
                k = int(np.argmax(bad))
                raise SpecError(
                    f"{spec.source}: sample.distributions.{dist.name}: sample {int(values[SAMPLE_AXIS][k])} is "
                    f"{dist.name} = {float(v[k]):.10g} {p.unit}, outside its physical range {p.bounds_text()}; "
                    "narrow the distribution or choose one that stays in range (lognormal, uniform)"
                )
    for name, expr in spec.derived:
        v = np.asarray(values[name])
        p = mdl.parameter(name)
        with np.errstate(invalid="ignore"):
            bad = ~(np.isfinite(v) & p.contains(v))
        if not bad.any():
            continue
        k = int(np.argmax(bad))
        value = float(v[k])
        at = ", ".join(f"{a} = {float(values[a][k]):.10g}" for a in spec.axis_names)
        what = "is not finite" if not math.isfinite(value) else f"is outside its physical range {p.bounds_text()}"
        raise SpecError(
            f"{spec.source}: derived.{name} = {expr.text!r} gives {name} = {value:.10g} {p.unit}, which {what}, "
            f"at the grid point {at}; change the formula or the axes so that {name!r} stays within "
            f"{p.bounds_text()} {p.unit}"
        )


def check_grid(spec: SweepSpec) -> None:
    """:func:`check_chunk_values` on every chunk: the whole grid, before a run.

    Cheap next to the sweep itself (numpy, a few formulas per point); does
    nothing when there are no derived parameters.
    """
    if not spec.derived and spec.sample is None:
        return
    for chunk in iter_chunks(spec.shape, spec.chunk_size):
        check_chunk_values(spec, chunk_points(spec, chunk))


__all__ = [
    "Chunk",
    "check_chunk_values",
    "check_grid",
    "chunk_at",
    "chunk_capacity",
    "chunk_layout",
    "chunk_points",
    "count_chunks",
    "derived_names",
    "evaluate_on_grid",
    "iter_chunks",
    "pad_points",
]
