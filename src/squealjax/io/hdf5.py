"""HDF5 stability maps: a crash-safe streaming writer and a reader.

Layout of a result file (documented for users in docs/file-format.md):

    /<output>            one dataset per output, shaped like the grid
                         (eigenvalues: eigenvalues_re, eigenvalues_im with a
                         trailing 'mode' dimension); attrs: units, long_name
    /axes/<name>         1-D axis values in grid order, HDF5 dimension scales
                         attached to every map; also hard-linked at the root
                         (the same dataset) so netCDF readers such as xarray's
                         h5netcdf engine find the dimensions
    /derived/<name>      grid-shaped values of each derived parameter
    /_progress/chunk_start, chunk_stop   (n_chunks, ndim) hyperslab bounds
    /_progress/chunk_done                (n_chunks,) int8, 1 once written
    root attributes      model, spec (TOML text), spec_digest, params (JSON),
                         units (JSON), tolerances, versions, complete, ...

Why it survives ``kill -9``: every dataset is created, at full size with a
fill value, before the first chunk is computed; a chunk's data is written and
flushed *before* its ``chunk_done`` flag is set and flushed again. A killed
writer therefore leaves a file that opens (measured here: without per-chunk
flushes it never did) and whose done flags never claim unwritten data. No
compressed storage chunk straddles two computation chunks, so each is written
once and never reallocated (a rewritten one's freed space, reused in the same
flush, left undecodable chunks after a kill).
Resume rewrites every chunk not marked done. SWMR was not used: a killed SWMR
writer leaves consistency flags that block reopening for append.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np

from squealjax.errors import ResultFileError
from squealjax.io import deflate

FORMAT_NAME = "squealjax-map"
FORMAT_VERSION = 1


@dataclass(frozen=True)
class Dataset:
    """A grid-shaped dataset to create: dtype, fill value, trailing shape, metadata."""

    name: str
    dtype: str
    fill: float | int
    units: str = ""
    long_name: str = ""
    trailing: tuple[int, ...] = ()
    group: str = ""  # "" for the root, "derived" for derived parameters
    trailing_axis: str | None = None  # name of the trailing dimension (one of Layout.trailing_axes)


#: The storage filters a result file may use (``compression`` in a sweep
#: file), as h5py's ``create_dataset`` arguments. gzip (deflate after the
#: byte shuffle) is read by every HDF5 tool (MATLAB, h5dump, netCDF-C);
#: h5py's own lzf by h5py and what builds on it (xarray's h5netcdf engine,
#: pandas) only. The writer deflates gzip datasets' chunks itself
#: (:mod:`squealjax.io.deflate`: by ISA-L where the isal package is installed,
#: 16 ms of CPU for a 10^6-point critical map's three datasets, 4.56 MB; else)
#: with zlib's run-length strategy, its nearly random byte planes stored: on a
#: 10^6-point critical map (float64 ``critical``: 8 MB raw) 13-19 ms of CPU for 5.0 MB (37-58 ms in one
#: run-length stream a chunk), against ~100 ms for 4.4 MB by HDF5's filter at
#: level 1 (lzf: 4.45 MB, ~46 ms; none: 8 MB, its chunks written whole by the
#: writer too). On a machine whose cores all compute, that time comes out of
#: the kernels (the sweep took 1.50-1.78x the kernel alone with HDF5's gzip,
#: 1.30-1.31x with the writer's, 1.12-1.22x uncompressed, in session 18).
COMPRESSION = {
    "gzip": {"compression": "gzip", "compression_opts": 1, "shuffle": True},
    "lzf": {"compression": "lzf", "shuffle": True},
    "none": {},
}


@dataclass(frozen=True)
class Layout:
    """Everything needed to create a result file before any chunk is computed.

    Attributes:
        axes: ``[(name, values, units)]`` outer axis first.
        datasets: the grid-shaped datasets (outputs and derived parameters).
        chunks: ``(start, stop)`` index arrays, shape ``(n_chunks, ndim)`` each:
            the hyperslab of each computation chunk.
        attrs: root attributes (JSON-serialisable values or strings).
        digest: identifies the sweep; resume refuses a different one.
        trailing_axes: ``[(name, values)]`` for trailing dimensions (e.g. mode).
        compression: the storage chunks' filter, a key of :data:`COMPRESSION`.
    """

    axes: Sequence[tuple[str, np.ndarray, str]]
    datasets: Sequence[Dataset]
    chunk_start: np.ndarray
    chunk_stop: np.ndarray
    attrs: Mapping[str, object]
    digest: str
    trailing_axes: Sequence[tuple[str, np.ndarray]] = field(default_factory=tuple)
    compression: str = "gzip"

    def __post_init__(self):
        if self.compression not in COMPRESSION:  # before any file is opened
            raise ValueError(f"unknown compression {self.compression!r}; valid: {', '.join(map(repr, COMPRESSION))}")

    @property
    def shape(self) -> tuple[int, ...]:
        return tuple(len(v) for _, v, _ in self.axes)


def _storage_chunks(shape: tuple[int, ...], trailing: tuple[int, ...], itemsize: int,
                    unit: tuple[int, ...] | None = None) -> tuple[int, ...]:
    # ~256 KiB storage chunks, trailing dimensions kept whole, inner axes first.
    # With ``unit`` (the computation chunks' block shape), no storage chunk
    # straddles two computation chunks: along an axis that the computation
    # chunks cut, the storage chunk length divides the block length (the whole
    # block, up to 4x the target size, or its largest divisor that fits). So
    # every compressed storage chunk is written once, whole: HDF5 never
    # reallocates one and reuses the freed space, which is what left a killed
    # writer's file with undecodable chunks (measured: 23 of 30 kills with
    # 64-point chunks in one storage chunk, 0 of 40 aligned).
    target = max(1, (256 * 1024) // (itemsize * int(np.prod(trailing, dtype=np.int64) or 1)))
    chunks = []
    remaining = target
    for i in reversed(range(len(shape))):
        n = shape[i]
        block = n if unit is None else min(int(unit[i]), n)
        if block >= n:  # the axis is not cut (or no unit): any length works
            c = max(1, min(n, remaining))
        elif block <= 4 * remaining:
            c = block
        else:
            c = max(d for d in range(1, min(block, remaining) + 1) if block % d == 0)
        chunks.append(c)
        remaining = max(1, remaining // c)
    return tuple(reversed(chunks)) + trailing


#: The HDF5 format signature (its superblock's first 8 bytes).
HDF5_SIGNATURE = b"\x89HDF\r\n\x1a\n"


def has_hdf5_signature(path: Path) -> bool:
    """Whether ``path`` starts like an HDF5 file: the signature at byte 0,
    512, 1024, 2048, ... (where the format allows the superblock after a user
    block), damaged or truncated files included."""
    try:
        size = path.stat().st_size
        with open(path, "rb") as fh:
            offset = 0
            while offset + len(HDF5_SIGNATURE) <= size:
                fh.seek(offset)
                if fh.read(len(HDF5_SIGNATURE)) == HDF5_SIGNATURE:
                    return True
                offset = 512 if offset == 0 else 2 * offset
    except OSError:
        return False
    return False


class _Locked(ResultFileError):
    """Another process holds the file (HDF5's file lock)."""


class SpecMismatch(ResultFileError):
    """:meth:`ResultWriter.resume` of a file another sweep spec wrote;
    ``stored_spec``: that spec's TOML text (the file's ``spec`` attribute),
    for the caller to say what differs."""

    def __init__(self, message: str, stored_spec: str | None):
        super().__init__(message)
        self.stored_spec = stored_spec


def _open(path: Path, mode: str) -> h5py.File:
    try:
        return h5py.File(path, mode)
    except BlockingIOError as exc:
        raise _Locked(
            f"{path} is open for writing by another process (another sweep?); wait for it or write elsewhere"
        ) from exc
    except OSError as exc:
        text = str(exc)
        if "unable to lock file" in text.lower():
            raise _Locked(
                f"{path} is locked by another process (another sweep is writing it?); wait for it or write elsewhere"
            ) from exc
        if path.is_file() and not has_hdf5_signature(path):
            raise ResultFileError(f"{path} is not an HDF5 file; choose another -o") from exc
        if path.is_file() and mode != "w":
            raise ResultFileError(
                f"{path} is a damaged or truncated HDF5 file ({text}); it cannot be read or resumed: "
                "pass --force to write it afresh (its computed chunks are lost) or choose another -o"
            ) from exc
        # h5py's text repeats HDF5's flags; the system's reason says it all
        reason = os.strerror(exc.errno) if isinstance(getattr(exc, "errno", None), int) else text
        raise ResultFileError(f"cannot {'create' if mode == 'w' else 'open'} {path}: {reason}; "
                              "check that its directory exists and is writable, or choose another -o") from exc


class ResultWriter:
    """Streams chunks into a result file. Use :meth:`create` or :meth:`resume`."""

    def __init__(self, path: Path, file: h5py.File):
        self.path = path
        self._file = file
        self.chunk_done = file["_progress/chunk_done"][...].astype(bool)
        start = file["_progress/chunk_start"][...]
        stop = file["_progress/chunk_stop"][...]
        self._slices = [tuple(slice(int(a), int(b)) for a, b in zip(s, e)) for s, e in zip(start, stop)]
        # dataset path -> (the open dataset, its storage where the writer encodes its chunks, see io.deflate)
        self._datasets: dict[str, tuple[h5py.Dataset, deflate.Storage | None]] = {}
        self._done = file["_progress/chunk_done"]

    # -- opening ----------------------------------------------------------
    @classmethod
    def create(cls, path: str | os.PathLike, layout: Layout, *, force: bool = False) -> ResultWriter:
        """Create ``path`` with every dataset at full size. An existing file is
        refused unless ``force`` (then it is replaced)."""
        path = Path(path)
        if path.is_dir():
            raise ResultFileError(f"{path} is a directory; -o takes the result file's path, e.g. {path / 'map.h5'}")
        if path.exists() and not force:
            raise ResultFileError(
                f"{path} already exists; pass --resume to finish it, --force to replace it, or choose another -o"
            )
        if not path.parent.exists():
            raise ResultFileError(f"directory {path.parent} does not exist; create it or choose another -o")
        if not path.parent.is_dir():
            raise ResultFileError(f"{path.parent} is a file, not a directory; choose another -o")
        if path.exists():
            # --force replaces result files, never anything else (a sweep file given as -o by mistake)
            if path.stat().st_size and not has_hdf5_signature(path):  # an empty file holds nothing to lose
                raise ResultFileError(f"{path} exists and is not an HDF5 file, so --force does not replace it; "
                                      "delete it yourself or choose another -o")
            # Replacing a file another writer holds would corrupt its sweep: probe the lock first
            # (a damaged file, which no writer holds, is replaced).
            try:
                _open(path, "r+").close()
            except _Locked:
                raise
            except ResultFileError:
                pass
        f = _open(path, "w")
        try:
            cls._write_layout(f, layout)
            f.flush()
        except OSError as exc:
            f.close()
            raise ResultFileError(f"cannot write {path}: {exc} (disk full or not writable?)") from exc
        except BaseException:
            f.close()
            raise
        return cls(path, f)

    @staticmethod
    def _write_layout(f: h5py.File, layout: Layout) -> None:
        shape = layout.shape
        f.attrs["format"] = FORMAT_NAME
        f.attrs["format_version"] = FORMAT_VERSION
        f.attrs["spec_digest"] = layout.digest
        f.attrs["complete"] = False
        f.attrs["axis_order"] = json.dumps([name for name, _, _ in layout.axes])
        for key, value in layout.attrs.items():
            f.attrs[key] = value if isinstance(value, (str, int, float, bool, np.ndarray)) else json.dumps(value)
        axes = f.create_group("axes")
        scales = []
        for name, values, units in layout.axes:
            ds = axes.create_dataset(name, data=np.asarray(values, dtype=np.float64))
            ds.attrs["units"] = units
            ds.make_scale(name)
            f[name] = ds  # hard link: netCDF readers look for dimensions in the same group
            scales.append(ds)
        trailing_scales = {}
        for name, values in layout.trailing_axes:
            ds = axes.create_dataset(name, data=np.asarray(values))
            ds.make_scale(name)
            f[name] = ds
            trailing_scales[name] = ds
        # the first computation chunk is a full block: every storage chunk lies inside one block
        unit = (tuple(int(b - a) for a, b in zip(layout.chunk_start[0], layout.chunk_stop[0]))
                if len(layout.chunk_start) and shape else None)
        for spec in layout.datasets:
            group = f.require_group(spec.group) if spec.group else f
            full = shape + spec.trailing
            dtype = np.dtype(spec.dtype)
            ds = group.create_dataset(
                spec.name,
                shape=full,
                dtype=dtype,
                fillvalue=spec.fill,
                chunks=_storage_chunks(shape, spec.trailing, dtype.itemsize, unit),
                # the sweep file's choice (see COMPRESSION: gzip's chunks are
                # deflated by the writer, level 1 is what other writers of
                # the file would use)
                **COMPRESSION[layout.compression],
            )
            ds.attrs["units"] = spec.units
            ds.attrs["long_name"] = spec.long_name or spec.name
            for i, scale in enumerate(scales):
                ds.dims[i].attach_scale(scale)
            if spec.trailing_axis is not None:
                ds.dims[len(shape)].attach_scale(trailing_scales[spec.trailing_axis])
                ds.attrs["trailing_axis"] = spec.trailing_axis
        prog = f.create_group("_progress")
        prog.create_dataset("chunk_start", data=np.asarray(layout.chunk_start, dtype=np.int64))
        prog.create_dataset("chunk_stop", data=np.asarray(layout.chunk_stop, dtype=np.int64))
        prog.create_dataset("chunk_done", data=np.zeros(len(layout.chunk_start), dtype=np.int8))

    @classmethod
    def resume(cls, path: str | os.PathLike, digest: str) -> ResultWriter:
        """Reopen a partly written file of the same sweep (same ``digest``)."""
        path = Path(path)
        if not path.exists():
            raise ResultFileError(f"{path} does not exist, so there is nothing to resume; run without --resume")
        f = _open(path, "r+")
        try:
            if f.attrs.get("format") != FORMAT_NAME or "_progress" not in f:
                raise ResultFileError(f"{path} is not a squealjax result file; choose another -o or pass --force")
            if f.attrs.get("spec_digest") != digest:
                stored = f.attrs.get("spec")
                raise SpecMismatch(
                    f"{path} was written by a different sweep spec (digest {f.attrs.get('spec_digest')!r}); "
                    "resume with the spec that created it, or pass --force to start over",
                    _decode(stored) if stored is not None else None,
                )
        except BaseException:
            f.close()
            raise
        return cls(path, f)

    # -- writing ----------------------------------------------------------
    @property
    def n_chunks(self) -> int:
        return len(self._slices)

    def slices(self, index: int) -> tuple[slice, ...]:
        return self._slices[index]

    def write(self, index: int, arrays: Mapping[str, np.ndarray], encoded: Mapping[str, list] | None = None) -> None:
        """Write chunk ``index``: ``{dataset path: array of the hyperslab's shape}``;
        then flush, mark it done, flush again. ``encoded``: what
        :meth:`encode` made of these arrays, stored as it is."""
        sl = self._slices[index]
        try:
            for name, values in arrays.items():
                self._write_region(name, sl, values, None if encoded is None else encoded.get(name))
            self._file.flush()
            self._done[index] = 1
            self._file.flush()
        except OSError as exc:
            raise ResultFileError(f"cannot write chunk {index} to {self.path}: {exc} (disk full?)") from exc
        self.chunk_done[index] = True

    def encode(self, index: int, arrays: Mapping[str, np.ndarray]) -> dict[str, list]:
        """The storage chunks of chunk ``index``'s arrays, encoded as
        :meth:`write` would (``{dataset path: [(chunk offset, bytes)]}``), for
        the datasets whose storage this writer has met already (the others
        are left to :meth:`write`). Numpy and zlib or ISA-L only, no HDF5 call: another
        thread may encode one chunk while this writer writes another."""
        sl = self._slices[index]
        out = {}
        for name, values in arrays.items():
            known = self._datasets.get(name)
            if known is not None and known[1] is not None:
                chunks = self._encoded(known[1], sl, values)
                if chunks is not None:
                    out[name] = chunks
        return out

    @staticmethod
    def _encoded(storage: deflate.Storage, sl: tuple[slice, ...], values: np.ndarray) -> list | None:
        values = np.asarray(values)
        start = tuple(s.start for s in sl) + (0,) * (values.ndim - len(sl))
        return deflate.encoded_chunks(storage, start, values)

    def _write_region(self, name: str, sl: tuple[slice, ...], values: np.ndarray, encoded: list | None = None) -> None:
        # gzip datasets: whole storage chunks deflated by io.deflate (half the
        # CPU of HDF5's filter, and the GIL released meanwhile), and those of
        # unfiltered ones written as they are (h5py's selections cost more
        # than the copy); lzf, or a region of partial chunks, through h5py
        if name not in self._datasets:  # opening a dataset costs ~0.2 ms under h5py's lock: once
            ds = self._file[name]
            self._datasets[name] = (ds, deflate.Storage.direct(ds))
        ds, storage = self._datasets[name]
        if storage is not None:
            if encoded is None:
                encoded = self._encoded(storage, sl, values)
            if encoded is not None:
                for offset, data in encoded:
                    ds.id.write_direct_chunk(offset, data)
                return
        ds[sl] = values

    def read(self, name: str) -> np.ndarray:
        """The whole dataset ``name`` as written so far."""
        return self._file[name][...]

    def write_whole(self, name: str, values: np.ndarray) -> None:
        """Write a whole dataset (e.g. computed from the complete grid), then flush."""
        try:
            self._file[name][...] = values
            self._file.flush()
        except OSError as exc:
            raise ResultFileError(f"cannot write {name} to {self.path}: {exc} (disk full?)") from exc

    def finish(self) -> None:
        """Mark the file complete (only when every chunk is done)."""
        if self.chunk_done.all():
            self._file.attrs["complete"] = True
            self._file.flush()

    def close(self) -> None:
        if self._file.id.valid:
            self._file.close()

    def __enter__(self) -> ResultWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# -- reading ---------------------------------------------------------------
@dataclass
class SweepResult:
    """A loaded stability map.

    Attributes:
        path: the file.
        maps: ``{output name: array of the grid's shape}`` (``eigenvalues``:
            complex128 with a trailing mode axis).
        axes: ``{axis name: 1-D array}``, outer axis first.
        derived: ``{derived parameter: grid-shaped array}``.
        units: ``{name: unit}`` for maps, axes and derived parameters.
        attrs: root attributes (JSON attributes decoded).
        done: bool array of the grid's shape: which points were computed.
        complete: True once every chunk has been written.
        trailing: ``{map name: name of its trailing dimension}`` for maps
            with one more dimension than the grid (``eigenvalues``: ``mode``).
        samples: ``{sampled parameter: grid-shaped values}`` of a sweep with
            a ``[sample]`` table (the grid's last axis is ``sample``).
    """

    path: Path
    maps: dict[str, np.ndarray]
    axes: dict[str, np.ndarray]
    derived: dict[str, np.ndarray]
    units: dict[str, str]
    attrs: dict[str, object]
    done: np.ndarray
    complete: bool
    trailing: dict[str, str] = field(default_factory=dict)
    samples: dict[str, np.ndarray] = field(default_factory=dict)

    @property
    def shape(self) -> tuple[int, ...]:
        return tuple(len(v) for v in self.axes.values())

    @property
    def model(self) -> str:
        return str(self.attrs.get("model", ""))

    @property
    def spec_text(self) -> str:
        return str(self.attrs.get("spec", ""))

    def __getitem__(self, name: str) -> np.ndarray:
        for table in (self.maps, self.derived, self.samples, self.axes):
            if name in table:
                return table[name]
        raise KeyError(f"{name!r} is not in {self.path}; it has {sorted(self.maps) + sorted(self.derived)}")

    def to_xarray(self):
        """The maps as an ``xarray.Dataset`` with labelled dimensions and units
        (needs the optional ``xarray`` extra)."""
        try:
            import xarray as xr
        except ImportError:
            raise ImportError("to_xarray() needs xarray: pip install 'squealjax[xarray]'") from None
        dims = list(self.axes)
        coords = {n: (n, v, {"units": self.units.get(n, "")}) for n, v in self.axes.items()}
        variables = {}
        for name, values in {**self.maps, **self.derived, **self.samples}.items():
            extra = [self.trailing.get(name, f"{name}_index")] if values.ndim > len(dims) else []
            variables[name] = (dims + extra, values, {"units": self.units.get(name, "")})
        variables["done"] = (dims, self.done)
        attrs = {k: (v if isinstance(v, (str, int, float)) else json.dumps(v, default=str))
                 for k, v in self.attrs.items()}
        return xr.Dataset(variables, coords=coords, attrs=attrs)


def _decode(value):
    if isinstance(value, bytes):
        value = value.decode()
    if isinstance(value, np.generic):
        return value.item()
    return value


def load(path: str | os.PathLike) -> SweepResult:
    """Load a result file, complete or partly written (then ``done`` says which
    points hold results; the others hold fill values: NaN, or -1 for codes)."""
    path = Path(path)
    if not path.exists():
        raise ResultFileError(f"{path} does not exist")
    try:
        f = h5py.File(path, "r")
    except OSError:
        try:  # a file being written holds a lock; reading flushed chunks is still safe
            f = h5py.File(path, "r", locking=False)
        except OSError as exc:
            raise ResultFileError(f"cannot read {path}: {exc}") from exc
    with f:
        if f.attrs.get("format") != FORMAT_NAME:
            raise ResultFileError(f"{path} is not a squealjax result file (no 'format' attribute)")
        axes = {name: f["axes"][name][...] for name in _axis_order(f)}
        units = {name: _decode(f["axes"][name].attrs.get("units", "")) for name in axes}
        maps, derived, trailing = {}, {}, {}
        for name, obj in f.items():
            if isinstance(obj, h5py.Dataset) and name not in f["axes"]:
                maps[name] = obj[...]
                units[name] = _decode(obj.attrs.get("units", ""))
                if "trailing_axis" in obj.attrs:
                    trailing[name] = _decode(obj.attrs["trailing_axis"])
        if "eigenvalues_re" in maps:
            maps["eigenvalues"] = maps.pop("eigenvalues_re") + 1j * maps.pop("eigenvalues_im")
            units["eigenvalues"] = units.pop("eigenvalues_re")
            units.pop("eigenvalues_im", None)
            trailing["eigenvalues"] = "mode"
        samples = {}
        for group, table in (("derived", derived), ("samples", samples)):
            if group in f:
                for name, obj in f[group].items():
                    table[name] = obj[...]
                    units[name] = _decode(obj.attrs.get("units", ""))
        attrs = {}
        for key, value in f.attrs.items():
            value = _decode(value)
            if key in ("params", "units", "tolerances", "versions", "critical", "outputs", "sample") and isinstance(value, str):
                try:
                    value = json.loads(value)
                except ValueError:
                    pass
            attrs[key] = value
        shape = tuple(len(v) for v in axes.values())
        done = np.zeros(shape, dtype=bool)
        flags = f["_progress/chunk_done"][...]
        for s, e, flag in zip(f["_progress/chunk_start"][...], f["_progress/chunk_stop"][...], flags):
            if flag:
                done[tuple(slice(int(a), int(b)) for a, b in zip(s, e))] = True
        complete = bool(attrs.get("complete", False)) and bool(flags.all())
    return SweepResult(path, maps, axes, derived, units, attrs, done, complete, trailing, samples)


def _axis_order(f: h5py.File) -> list[str]:
    order = f.attrs.get("axis_order")
    if order is not None:
        return list(json.loads(_decode(order)))
    return list(f["axes"])
