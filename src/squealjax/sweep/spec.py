"""Sweep files: TOML text -> a validated, frozen :class:`SweepSpec`.

The format is documented for users in ``docs/sweep-files.md``. Everything is
checked here, before any computation: unknown keys, wrong types, empty or
out-of-bounds axes, unknown parameter names, a parameter given twice, cyclic
or unsafe derived expressions. Every error is a
:class:`~squealjax.errors.SpecError` of the form ``"<source>: <key>: <what is
wrong and how to fix it>"``.

What cannot be checked without evaluating the whole grid (a derived parameter
leaving its physical range somewhere) is checked chunk by chunk by
:func:`squealjax.sweep.grid.check_chunk_values`.
"""

from __future__ import annotations

import hashlib
import json
import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np

from squealjax.errors import ParameterError, SpecError, UnknownModelError, describe_toml_error
from squealjax.io.hdf5 import COMPRESSION
from squealjax.kernels.critical import Search
from squealjax.models import Model
from squealjax.models import model as lookup_model
from squealjax.models import models as all_models
from squealjax.sweep.expr import Expression
from squealjax.sweep.sample import KINDS as SAMPLE_KINDS
from squealjax.sweep.sample import SAMPLE_AXIS, Distribution, SampleSpec

#: Points per compiled chunk when the file does not say.
DEFAULT_CHUNK_SIZE = 65536
#: Most values one axis may have (its values are held in memory).
MAX_AXIS_POINTS = 100_000_000
#: Most grid points of one sweep file: its chunk table (a few hundred bytes a
#: chunk of 65536 points) and the file's progress datasets are held whole;
#: 10^11 points take ~1.5 million chunks (and ~1.5 hours at 2e7 critical
#: speeds a second on 2 cores). Larger studies are several sweep files.
MAX_POINTS = 10**11
#: Version of the canonical form hashed by :attr:`SweepSpec.digest`.
DIGEST_FORMAT = 1

TOP_KEYS = (
    "title",
    "description",
    "model",
    "outputs",
    "method",
    "chunk_size",
    "compression",
    "params",
    "axes",
    "derived",
    "critical",
    "plot",
    "sample",
)
SAMPLE_KEYS = ("n", "seed", "operating", "confidence", "distributions")
RANGE_AXIS_KEYS = ("start", "stop", "num", "scale")
AXIS_KEYS = (*RANGE_AXIS_KEYS, "values")
AXIS_SCALES = ("linear", "log")
CRITICAL_KEYS = ("over", "lo", "hi", "scan_points", "rtol", "spacing")
PLOT_KEYS = ("contours", "contour_label")
#: Every output a sweep can store. ``status`` and ``changes`` come with ``critical``.
OUTPUTS = ("critical", "status", "changes", "growth_rate", "frequency", "damping_ratio", "eigenvalues", "stable", "hopf")
CRITICAL_OUTPUTS = ("critical", "status", "changes")
DEFAULT_OUTPUTS = ("growth_rate", "frequency", "damping_ratio")
METHODS = ("auto", "eigenvalues")
SENSITIVITY_PREFIX = "sensitivity_"  # outputs "sensitivity_<p>": d critical / d p


@dataclass(frozen=True, eq=False)
class Axis:
    """One axis of the grid.

    Attributes:
        name: the model parameter swept along it.
        values: float64, 1-D, read-only; in the model's unit of ``name``.
        scale: ``"linear"`` or ``"log"`` (from start/stop/num) or
            ``"explicit"`` (a list of values).
    """

    name: str
    values: np.ndarray
    scale: str

    def __post_init__(self) -> None:
        values = np.asarray(self.values, dtype=np.float64)
        if values.ndim != 1 or values.shape[0] == 0:
            raise SpecError(f"axis {self.name!r}: values must be a non-empty 1-D array, got shape {values.shape}")
        if values.flags.writeable:  # a private, read-only copy: a spec never changes
            values = np.array(values, dtype=np.float64, order="C")
            values.setflags(write=False)
        object.__setattr__(self, "values", values)

    def __reduce__(self):  # pickling (e.g. to Dask workers) keeps the values read-only
        return (Axis, (self.name, np.asarray(self.values), self.scale))

    def __len__(self) -> int:
        return int(self.values.shape[0])


@dataclass(frozen=True)
class CriticalSpec:
    """The ``[critical]`` table: search ``over`` in ``[lo, hi]`` with ``search``."""

    over: str
    lo: float
    hi: float
    search: Search = field(default_factory=Search)


@dataclass(frozen=True)
class PlotSpec:
    """The ``[plot]`` table: optional hints for figures."""

    contours: Expression | None = None
    contour_label: str | None = None


@dataclass(frozen=True, eq=False)
class SweepSpec:
    """A validated sweep file.

    Attributes:
        model: registered model name.
        params: fixed parameter values (model units).
        axes: the grid's axes, outer axis first (C order).
        derived: ``(name, expression)`` pairs in evaluation order (every
            name an expression uses is an axis, a fixed parameter, an earlier
            derived parameter or a model default).
        critical: the critical-parameter search, or None.
        outputs: the quantities to store; ``status`` and ``changes`` follow
            ``critical`` when it is there.
        method: stability indicator, ``"auto"`` or ``"eigenvalues"``.
        chunk_size: most grid points per compiled chunk.
        compression: the result file's storage filter, ``"gzip"`` (the
            default, read by every HDF5 tool), ``"lzf"`` (h5py only, less
            CPU) or ``"none"`` (least CPU, largest file); see
            :data:`squealjax.io.hdf5.COMPRESSION`. Not part of
            :attr:`digest`: it changes how the numbers are stored, never
            which (a resumed file keeps its own).
        title, description: free text, or None.
        plot: figure hints.
        text: the TOML text as read.
        source: where it came from (a path, or ``"<string>"``).
        sample: the ``[sample]`` table (scatter), or None. With it, the grid's
            innermost axis is ``sample`` (the sample index) and the sampled
            parameters take a value per index.
    """

    model: str
    params: dict[str, float]
    axes: tuple[Axis, ...]
    derived: tuple[tuple[str, Expression], ...]
    critical: CriticalSpec | None
    outputs: tuple[str, ...]
    method: str = "auto"
    chunk_size: int = DEFAULT_CHUNK_SIZE
    compression: str = "gzip"
    title: str | None = None
    description: str | None = None
    plot: PlotSpec = field(default_factory=PlotSpec)
    text: str = ""
    source: str = "<string>"
    sample: SampleSpec | None = None

    @property
    def shape(self) -> tuple[int, ...]:
        """Grid shape: the axis lengths, outer first."""
        return tuple(len(a) for a in self.axes)

    @property
    def size(self) -> int:
        """Number of grid points."""
        return math.prod(self.shape)

    @property
    def axis_names(self) -> tuple[str, ...]:
        return tuple(a.name for a in self.axes)

    @property
    def derived_names(self) -> tuple[str, ...]:
        return tuple(name for name, _ in self.derived)

    @property
    def model_obj(self) -> Model:
        """The registered :class:`~squealjax.Model`."""
        return lookup_model(self.model)

    def axis(self, name: str) -> Axis:
        for a in self.axes:
            if a.name == name:
                return a
        raise KeyError(f"{name!r} is not an axis of this sweep; axes: {', '.join(self.axis_names)}")

    def canonical(self) -> dict:
        """The semantic content as plain JSON-able data (what :attr:`digest` hashes).

        Includes everything that decides the stored numbers and their chunk
        layout: model (name and parameter defaults), params, axis values
        (hashed), derived formulas (normalised), critical search, outputs,
        method and chunk_size. Excludes title, description, plot hints,
        compression (how the numbers are stored, not which), comments and
        formatting.
        """
        mdl = self.model_obj
        crit = None
        if self.critical is not None:
            c = self.critical
            crit = {
                "over": c.over,
                "lo": c.lo,
                "hi": c.hi,
                "scan_points": c.search.scan_points,
                "rtol": c.search.rtol,
                "spacing": c.search.spacing,
            }
        return {
            "format": DIGEST_FORMAT,
            "model": self.model,
            "model_defaults": {p.name: float(p.default) for p in mdl.parameters},
            "params": {k: float(v) for k, v in sorted(self.params.items())},
            "axes": [
                {
                    "name": a.name,
                    "num": len(a),
                    "sha256": hashlib.sha256(np.ascontiguousarray(a.values, dtype="<f8").tobytes()).hexdigest(),
                }
                for a in self.axes
            ],
            "derived": [[name, expr.canonical] for name, expr in self.derived],
            "critical": crit,
            "outputs": list(self.outputs),
            "method": self.method,
            "chunk_size": self.chunk_size,
            "sample": self.sample.as_dict() if self.sample is not None else None,
        }

    @cached_property
    def digest(self) -> str:
        """sha256 hex digest of :meth:`canonical` as sorted, compact JSON.

        Equal for files that differ only in comments, whitespace, key order
        inside tables (but not ``[derived]``'s, hashed in file order, nor the
        order of ``outputs``), title/description/plot, or how equal axis
        values are written; different when anything that changes the results
        changes.
        """
        blob = json.dumps(self.canonical(), sort_keys=True, separators=(",", ":"), allow_nan=False)
        return hashlib.sha256(blob.encode()).hexdigest()

    @property
    def options(self):
        """:class:`squealjax.Options` with this sweep's search, chunk size and method."""
        from squealjax.analysis import Options

        search = self.critical.search if self.critical is not None else Search()
        return Options(search=search, chunk_size=self.chunk_size, method=self.method)


# ---------------------------------------------------------------------------
# parsing


def read_text_file(path: str | Path, kind: str) -> str:
    """The UTF-8 text of ``path``; SpecError naming the ``kind`` of file and the path otherwise."""
    p = Path(path)
    try:
        return p.read_text(encoding="utf-8-sig")  # a byte-order mark (Notepad) is not TOML: dropped
    except FileNotFoundError:
        raise SpecError(f"{kind} {str(p)!r} does not exist; check the path") from None
    except IsADirectoryError:
        raise SpecError(f"{kind} {str(p)!r} is a directory, not a TOML file") from None
    except UnicodeDecodeError as exc:
        raise SpecError(f"{kind} {str(p)!r} is not UTF-8 text: {exc.reason} at byte {exc.start}") from None
    except OSError as exc:
        raise SpecError(f"{kind} {str(p)!r} cannot be read: {exc.strerror or exc}") from None


def load_spec(path: str | Path) -> SweepSpec:
    """Read and validate the sweep file at ``path``.

    Raises:
        SpecError: the file cannot be read (naming the path) or is malformed.
    """
    return parse_spec(read_text_file(path, "sweep file"), source=str(Path(path)))


def parse_spec(text: str, source: str = "<string>") -> SweepSpec:
    """Parse and validate sweep-file TOML ``text``; ``source`` names it in errors."""
    return _Parser(text, source).parse()


def _kind(value: object) -> str:
    """How TOML calls the type of ``value``, for messages."""
    if isinstance(value, bool):
        return "a boolean"
    if isinstance(value, int):
        return "an integer"
    if isinstance(value, float):
        return "a float"
    if isinstance(value, str):
        return "a string"
    if isinstance(value, list):
        return "an array"
    if isinstance(value, dict):
        return "a table"
    return "a date/time"


def _show(value: object) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, dict):
        return "{...}"
    return repr(value)


class _Parser:
    def __init__(self, text: str, source: str) -> None:
        self.text = text
        self.source = source

    # -- helpers ------------------------------------------------------------
    def error(self, key: str | None, message: str) -> SpecError:
        where = f"{key}: " if key else ""
        return SpecError(f"{self.source}: {where}{message}")

    def table(self, value: object, key: str, valid: tuple[str, ...] | None) -> dict:
        if not isinstance(value, dict):
            raise self.error(key, f"must be a table, got {_show(value)} ({_kind(value)}); write [{key}] and keys below it")
        if valid is not None:
            self.known_keys(value, key, valid)
        return value

    def known_keys(self, table: Mapping, key: str | None, valid: tuple[str, ...]) -> None:
        for k in table:
            if k not in valid:
                where = f"{key}.{k}" if key else k
                raise self.error(where, f"unknown key {k!r}; valid keys{' in [' + key + ']' if key else ''}: {', '.join(valid)}")

    def string(self, value: object, key: str) -> str:
        if not isinstance(value, str):
            raise self.error(key, f"must be a string, got {_show(value)} ({_kind(value)}); put it in quotes")
        return value

    def number(self, value: object, key: str) -> float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            hint = "; write it without quotes" if isinstance(value, str) else ""
            raise self.error(key, f"must be a number, got {_show(value)} ({_kind(value)}){hint}")
        try:
            x = float(value)
        except OverflowError:
            raise self.error(key, f"the number {value} is too large for float64") from None
        if not math.isfinite(x):
            raise self.error(key, f"must be finite, got {_show(value)}")
        return x

    def integer(self, value: object, key: str, minimum: int) -> int:
        if isinstance(value, bool) or not isinstance(value, int):
            hint = ""
            if isinstance(value, float) and value.is_integer():
                hint = f"; write {int(value)} without a decimal point"
            elif isinstance(value, str):
                hint = "; write it without quotes"
            raise self.error(key, f"must be an integer >= {minimum}, got {_show(value)} ({_kind(value)}){hint}")
        if value < minimum:
            raise self.error(key, f"must be an integer >= {minimum}, got {value}")
        return value

    def check_value(self, mdl: Model, name: str, values: np.ndarray, key: str) -> None:
        try:
            mdl.check_value(name, values, what=name)
        except ParameterError as exc:
            raise self.error(key, f"{exc}; use values within that range") from None

    def parameter(self, mdl: Model, name: str, key: str) -> None:
        if name not in mdl.parameter_names:
            raise self.error(
                key, f"{name!r} is not a parameter of model {mdl.name!r}; valid names: {', '.join(mdl.parameter_names)}"
            )

    def expression(self, value: object, key: str, allowed) -> Expression:
        text = self.string(value, key)
        try:
            return Expression.parse(text, allowed)
        except SpecError as exc:
            raise self.error(key, str(exc)) from None

    # -- the file -------------------------------------------------------------
    def parse(self) -> SweepSpec:
        try:
            doc = tomllib.loads(self.text)
        except tomllib.TOMLDecodeError as exc:
            raise self.error(None, f"invalid TOML: {describe_toml_error(exc, self.text)}") from None
        self.known_keys(doc, None, TOP_KEYS)

        title = self.string(doc["title"], "title") if "title" in doc else None
        description = self.string(doc["description"], "description") if "description" in doc else None

        if "model" not in doc:
            raise self.error(
                "model", f"missing; name the model, e.g. model = \"vonwagner\" (valid: {self.model_list()})"
            )
        model_name = self.string(doc["model"], "model")
        try:
            mdl = lookup_model(model_name)
        except UnknownModelError:
            raise self.error("model", f"unknown model {model_name!r}; valid models: {self.model_list()}") from None

        method = self.string(doc.get("method", "auto"), "method")
        if method not in METHODS:
            raise self.error("method", f"unknown method {method!r}; valid: {', '.join(map(repr, METHODS))}")
        chunk_size = self.integer(doc.get("chunk_size", DEFAULT_CHUNK_SIZE), "chunk_size", 1)
        compression = self.string(doc.get("compression", "gzip"), "compression")
        if compression not in COMPRESSION:
            raise self.error("compression", f"unknown compression {compression!r}; valid: "
                             f"{', '.join(map(repr, COMPRESSION))} (gzip: every HDF5 tool reads it; "
                             "lzf: h5py only, less CPU; none: least CPU, largest file)")

        # where each parameter gets its value from, to catch one given twice
        owner: dict[str, str] = {}

        def claim(name: str, where: str, key: str) -> None:
            if name in owner:
                raise self.error(
                    key,
                    f"{name!r} is given both in {owner[name]} and in {where}; a parameter takes its value "
                    "from one place only: remove one of them",
                )
            owner[name] = where

        critical = self.parse_critical(doc, mdl)

        params: dict[str, float] = {}
        for name, raw in self.table(doc.get("params", {}), "params", None).items():
            key = f"params.{name}"
            self.parameter(mdl, name, key)
            claim(name, "[params]", key)
            if isinstance(raw, dict):
                raise self.error(key, "is a table; a fixed value is a number here (to sweep it, move it to [axes])")
            if isinstance(raw, list):
                raise self.error(key, "is an array; a fixed value is one number (to sweep it, move it to [axes])")
            value = self.number(raw, key)
            self.check_value(mdl, name, np.asarray(value), key)
            params[name] = value

        axes = []
        raw_axes = self.table(doc.get("axes", {}), "axes", None)
        sample = self.parse_sample(doc, mdl, claim, critical)
        if not raw_axes and sample is None:
            raise self.error(
                "axes",
                "a sweep needs at least one axis; add e.g. [axes] mu = { start = 0.1, stop = 1.0, num = 100 }",
            )
        for name, raw in raw_axes.items():
            key = f"axes.{name}"
            self.parameter(mdl, name, key)
            claim(name, "[axes]", key)
            axes.append(self.parse_axis(mdl, name, raw, key))
        if sample is not None:
            if SAMPLE_AXIS in raw_axes:
                raise self.error(f"axes.{SAMPLE_AXIS}", f"{SAMPLE_AXIS!r} is the axis of [sample]; rename the axis")
            values = np.arange(sample.n, dtype=np.float64)
            values.setflags(write=False)
            axes.append(Axis(SAMPLE_AXIS, values, "index"))
        points = math.prod(len(a) for a in axes)
        if points > MAX_POINTS:
            shape = " x ".join(f"{a.name} {len(a)}" for a in axes)
            raise self.error("axes", f"the grid has {points:.3g} points ({shape}); at most {MAX_POINTS:.0e} are "
                             "allowed in one sweep file: use fewer points or split the study into several files")
        varying_names = [a.name for a in axes] + (list(sample.names) if sample else [])

        raw_derived = self.table(doc.get("derived", {}), "derived", None)
        expressions: dict[str, Expression] = {}
        names = mdl.parameter_names
        for name, raw in raw_derived.items():
            key = f"derived.{name}"
            self.parameter(mdl, name, key)
            claim(name, "[derived]", key)
            expressions[name] = self.expression(raw, key, names)
        if critical is not None:
            claim(critical.over, "[critical] as over", "critical.over")
        derived = self.order_derived(mdl, expressions, params, varying_names, critical)

        outputs = self.parse_outputs(doc, critical, mdl)
        plot = self.parse_plot(doc, mdl, expressions, params, varying_names, critical)

        return SweepSpec(
            model=model_name,
            params=params,
            axes=tuple(axes),
            derived=derived,
            critical=critical,
            outputs=outputs,
            method=method,
            chunk_size=chunk_size,
            compression=compression,
            title=title,
            description=description,
            plot=plot,
            sample=sample,
            text=self.text,
            source=self.source,
        )

    def model_list(self) -> str:
        return ", ".join(m.name for m in all_models())

    def parse_axis(self, mdl: Model, name: str, raw: object, key: str) -> Axis:
        if not isinstance(raw, dict):
            raise self.error(
                key,
                f"must be a table such as {{ start = 0.1, stop = 1.0, num = 100 }} or {{ values = [1.0, 2.0] }}, "
                f"got {_show(raw)} ({_kind(raw)}); a single fixed value belongs in [params]",
            )
        self.known_keys(raw, key, AXIS_KEYS)
        if "values" in raw:
            extra = [k for k in RANGE_AXIS_KEYS if k in raw]
            if extra:
                raise self.error(
                    f"{key}.{extra[0]}",
                    "an axis is either { values = [...] } or { start, stop, num[, scale] }, not both; remove one",
                )
            listed = raw["values"]
            if not isinstance(listed, list):
                raise self.error(f"{key}.values", f"must be an array of numbers, got {_show(listed)} ({_kind(listed)})")
            if not listed:
                raise self.error(f"{key}.values", "is empty; an axis needs at least one value")
            if len(listed) > MAX_AXIS_POINTS:
                raise self.error(f"{key}.values", f"has {len(listed)} values; at most {MAX_AXIS_POINTS} are allowed")
            values = np.array([self.number(v, f"{key}.values[{i}]") for i, v in enumerate(listed)], dtype=np.float64)
            scale = "explicit"
        else:
            missing = [k for k in ("start", "stop", "num") if k not in raw]
            if missing:
                raise self.error(
                    f"{key}.{missing[0]}",
                    "missing; an axis is { start = ..., stop = ..., num = ...[, scale = \"log\"] } "
                    "or { values = [...] }",
                )
            start = self.number(raw["start"], f"{key}.start")
            stop = self.number(raw["stop"], f"{key}.stop")
            num = self.integer(raw["num"], f"{key}.num", 1)
            if num > MAX_AXIS_POINTS:
                raise self.error(f"{key}.num", f"is {num}; at most {MAX_AXIS_POINTS} points per axis are allowed")
            scale = self.string(raw.get("scale", "linear"), f"{key}.scale")
            if scale not in AXIS_SCALES:
                raise self.error(f"{key}.scale", f"unknown scale {scale!r}; valid: 'linear', 'log'")
            if scale == "log":
                if not (start > 0 and stop > 0):
                    raise self.error(
                        f"{key}.{'start' if start <= 0 else 'stop'}",
                        f"a log axis needs start > 0 and stop > 0, got start = {start!r}, stop = {stop!r}; "
                        "use scale = \"linear\" or positive ends",
                    )
                values = np.geomspace(start, stop, num)
            else:
                values = np.linspace(start, stop, num)
            values[0] = start  # exact ends, whatever rounding geomspace does
            if num > 1:
                values[-1] = stop
        self.check_value(mdl, name, values, key)
        values = np.ascontiguousarray(values, dtype=np.float64)
        values.setflags(write=False)
        return Axis(name, values, scale)

    def parse_sample(self, doc: Mapping, mdl: Model, claim, critical) -> SampleSpec | None:
        if "sample" not in doc:
            return None
        raw = self.table(doc["sample"], "sample", SAMPLE_KEYS)
        if "n" not in raw:
            raise self.error("sample.n", "missing; give the number of samples, e.g. n = 10000")
        n = self.integer(raw["n"], "sample.n", 1)
        if n > MAX_AXIS_POINTS:  # the sample index is an axis, held in memory as one
            raise self.error("sample.n", f"is {n}; at most {MAX_AXIS_POINTS} samples are allowed")
        seed = self.integer(raw.get("seed", 0), "sample.seed", 0)
        operating = None
        if "operating" in raw:
            if critical is None:
                raise self.error(
                    "sample.operating", "is a value of critical.over, so it needs a [critical] table; add one"
                )
            operating = self.number(raw["operating"], "sample.operating")
            self.check_value(mdl, critical.over, np.asarray(operating), "sample.operating")
        confidence = self.number(raw.get("confidence", 0.95), "sample.confidence")
        if not 0 < confidence < 1:
            raise self.error("sample.confidence", f"must be in (0, 1), got {confidence!r}")
        dists = self.table(raw.get("distributions", {}), "sample.distributions", None)
        if not dists:
            raise self.error(
                "sample.distributions",
                'is empty; add e.g. [sample.distributions] mu = { dist = "normal", mean = 0.6, std = 0.03 }',
            )
        out = []
        for name, spec in dists.items():
            key = f"sample.distributions.{name}"
            self.parameter(mdl, name, key)
            claim(name, "[sample.distributions]", key)
            if critical is not None and name == critical.over:
                raise self.error(key, f"{name!r} is searched over (critical.over); it cannot also be sampled")
            table = self.table(spec, key, None)
            kind = self.string(table.get("dist", ""), f"{key}.dist")
            if kind not in SAMPLE_KINDS:
                raise self.error(f"{key}.dist", f"unknown distribution {kind!r}; valid: {', '.join(SAMPLE_KINDS)}")
            first, second = SAMPLE_KINDS[kind]
            self.known_keys(table, key, ("dist", first, second))
            for k in (first, second):
                if k not in table:
                    raise self.error(f"{key}.{k}", f"missing; a {kind} distribution needs {first} and {second}")
            a = self.number(table[first], f"{key}.{first}")
            b = self.number(table[second], f"{key}.{second}")
            if kind == "uniform" and not a < b:
                raise self.error(key, f"low must be less than high, got low = {a!r} >= high = {b!r}")
            if kind != "uniform" and not b > 0:
                raise self.error(f"{key}.std", f"the scatter must be positive, got std = {b!r}")
            if kind == "lognormal" and not a > 0:
                raise self.error(f"{key}.mean", f"a lognormal mean must be positive, got {a!r}")
            if kind == "uniform":
                self.check_value(mdl, name, np.asarray([a, b]), key)
            out.append(Distribution(name, kind, a, b))
        return SampleSpec(n, seed, tuple(out), operating, confidence)

    def parse_critical(self, doc: Mapping, mdl: Model) -> CriticalSpec | None:
        if "critical" not in doc:
            return None
        raw = self.table(doc["critical"], "critical", CRITICAL_KEYS)
        for k in ("over", "lo", "hi"):
            if k not in raw:
                raise self.error(
                    f"critical.{k}",
                    'missing; [critical] needs over, lo and hi, e.g. over = "Omega", lo = 1e-2, hi = 1e4',
                )
        over = self.string(raw["over"], "critical.over")
        self.parameter(mdl, over, "critical.over")
        lo = self.number(raw["lo"], "critical.lo")
        hi = self.number(raw["hi"], "critical.hi")
        if not lo < hi:
            raise self.error("critical.lo", f"must be less than critical.hi, got lo = {lo!r} >= hi = {hi!r}")
        self.check_value(mdl, over, np.asarray(lo), "critical.lo")
        self.check_value(mdl, over, np.asarray(hi), "critical.hi")
        scan_points = self.integer(raw.get("scan_points", Search.scan_points), "critical.scan_points", 2)
        rtol = self.number(raw.get("rtol", Search.rtol), "critical.rtol")
        if not 0 < rtol < 1e-2:
            raise self.error("critical.rtol", f"must be in (0, 1e-2), got {rtol!r}")
        spacing = self.string(raw.get("spacing", Search.spacing), "critical.spacing")
        if spacing not in ("auto", "log", "linear"):
            raise self.error("critical.spacing", f"unknown spacing {spacing!r}; valid: 'auto', 'log', 'linear'")
        if spacing == "log" and lo <= 0:
            raise self.error("critical.spacing", f'"log" needs lo > 0, got lo = {lo!r}; use "linear"')
        try:
            search = Search(scan_points=scan_points, rtol=rtol, spacing=spacing)
        except ParameterError as exc:  # pragma: no cover - checked above
            raise self.error("critical", str(exc)) from None
        return CriticalSpec(over, lo, hi, search)

    def parse_outputs(self, doc: Mapping, critical: CriticalSpec | None, mdl: Model) -> tuple[str, ...]:
        if "outputs" not in doc:
            return CRITICAL_OUTPUTS if critical is not None else DEFAULT_OUTPUTS
        raw = doc["outputs"]
        if not isinstance(raw, list):
            raise self.error("outputs", f"must be an array of names, got {_show(raw)} ({_kind(raw)}); e.g. outputs = [\"critical\"]")
        if not raw:
            raise self.error("outputs", f"is empty; list at least one of {', '.join(OUTPUTS)}")
        seen: list[str] = []
        for i, name in enumerate(raw):
            name = self.string(name, f"outputs[{i}]")
            if name.startswith(SENSITIVITY_PREFIX):
                target = name[len(SENSITIVITY_PREFIX):]
                if target not in mdl.parameter_names:
                    raise self.error(
                        "outputs",
                        f"{name!r}: model {mdl.name!r} has no parameter {target!r}; "
                        f"valid names: {', '.join(mdl.parameter_names)}",
                    )
                if critical is not None and target == critical.over:
                    raise self.error("outputs", f"{name!r}: cannot differentiate with respect to critical.over")
            elif name not in OUTPUTS:
                raise self.error(
                    "outputs",
                    f"unknown output {name!r}; valid outputs: {', '.join(OUTPUTS)}, {SENSITIVITY_PREFIX}<parameter>",
                )
            if name in seen:
                raise self.error("outputs", f"lists {name!r} twice; list each output once")
            seen.append(name)
        needs = [n for n in seen if n in CRITICAL_OUTPUTS + ("hopf",) or n.startswith(SENSITIVITY_PREFIX)]
        if needs and critical is None:
            raise self.error(
                "outputs",
                f"{needs[0]!r} needs a [critical] table "
                '(e.g. [critical] over = "Omega", lo = 1e-2, hi = 1e4); add one or remove it from outputs',
            )
        if critical is not None and "critical" not in seen:
            raise self.error(
                "outputs",
                "a [critical] table is given but outputs does not list \"critical\"; add it or remove [critical]",
            )
        out: list[str] = []
        for name in seen:
            if name in ("status", "changes"):
                continue  # placed right after "critical"
            out.append(name)
            if name == "critical":
                out += ["status", "changes"]
        return tuple(out)

    def parse_plot(self, doc, mdl, expressions, params, axis_names, critical) -> PlotSpec:
        if "plot" not in doc:
            return PlotSpec()
        raw = self.table(doc["plot"], "plot", PLOT_KEYS)
        contours = None
        if "contours" in raw:
            contours = self.expression(raw["contours"], "plot.contours", mdl.parameter_names)
            self.dependencies(mdl, "plot.contours", contours, expressions, params, axis_names, critical)
        label = self.string(raw["contour_label"], "plot.contour_label") if "contour_label" in raw else None
        return PlotSpec(contours, label)

    # -- derived parameters -------------------------------------------------
    def dependencies(self, mdl, key, expr, expressions, params, axis_names, critical) -> set[str]:
        """Derived parameters that ``expr`` needs first, looking through the
        dependent defaults (von Wagner's Phi = 2*Theta) of parameters not given."""
        over = critical.over if critical is not None else None
        need: set[str] = set()
        seen: set[str] = set()

        def visit(name: str, via: list[str]) -> None:
            if name in seen:
                return
            seen.add(name)
            if name == over:
                chain = "".join(f"{v!r}, whose default follows " for v in via)
                raise self.error(
                    key,
                    f"uses {chain}{name!r}, which is searched over (critical.over), so it has no value here; "
                    + (f"give {via[0]!r} a value in [params] or [derived]" if via else "use another parameter"),
                )
            if name in expressions:
                need.add(name)
            elif name in params or name in axis_names:
                return
            elif name in mdl.dependent_defaults:
                for dep in dependent_default_inputs(mdl, name):
                    visit(dep, [*via, name])

        for n in sorted(expr.names):
            visit(n, [])
        return need

    def order_derived(self, mdl, expressions, params, axis_names, critical) -> tuple[tuple[str, Expression], ...]:
        deps = {
            name: self.dependencies(mdl, f"derived.{name}", expr, expressions, params, axis_names, critical)
            for name, expr in expressions.items()
        }
        order: list[str] = []
        done: set[str] = set()
        remaining = list(expressions)  # file order, kept where dependencies allow
        while remaining:
            for name in remaining:
                if deps[name] <= done:
                    order.append(name)
                    done.add(name)
                    remaining.remove(name)
                    break
            else:
                cycle = self.find_cycle(deps, remaining)
                raise self.error(
                    f"derived.{cycle[0]}",
                    "derived parameters depend on each other in a cycle: "
                    + " -> ".join(cycle)
                    + "; define one of them from axes or [params] instead",
                )
        return tuple((name, expressions[name]) for name in order)

    @staticmethod
    def find_cycle(deps: Mapping[str, set[str]], remaining: list[str]) -> list[str]:
        start = remaining[0]
        path = [start]
        while True:
            nxt = sorted(d for d in deps[path[-1]] if d in remaining)[0]
            if nxt in path:
                return [*path[path.index(nxt) :], nxt]
            path.append(nxt)


class _Recorder(Mapping):
    """A mapping of model defaults that records which keys are read."""

    def __init__(self, values: Mapping[str, float]) -> None:
        self.values = values
        self.read: list[str] = []

    def __getitem__(self, key: str):
        self.read.append(key)
        return np.float64(self.values[key])

    def __iter__(self):
        return iter(self.values)

    def __len__(self) -> int:
        return len(self.values)


def dependent_default_inputs(mdl: Model, name: str) -> tuple[str, ...]:
    """The parameters that the dependent default of ``name`` reads, found by
    calling its rule once on the model defaults."""
    rec = _Recorder({k: v for k, v in mdl.defaults.items() if k != name})
    try:
        mdl.dependent_defaults[name](rec)
    except Exception:  # noqa: BLE001 - a rule we cannot probe: assume it reads everything
        return tuple(n for n in mdl.parameter_names if n != name)
    return tuple(dict.fromkeys(rec.read))


__all__ = [
    "AXIS_KEYS",
    "CRITICAL_KEYS",
    "DEFAULT_CHUNK_SIZE",
    "METHODS",
    "OUTPUTS",
    "PLOT_KEYS",
    "TOP_KEYS",
    "Axis",
    "CriticalSpec",
    "PlotSpec",
    "SweepSpec",
    "dependent_default_inputs",
    "load_spec",
    "parse_spec",
]
