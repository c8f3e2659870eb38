"""Sweeps end to end: results equal pointwise API calls; HDF5 layout; resume."""

from __future__ import annotations

import json
import subprocess
import sys

import h5py
import numpy as np
import pytest

import squealjax as sj
from squealjax.errors import ResultFileError, SpecError
from squealjax.io.hdf5 import load
from squealjax.sweep.run import run_sweep
from squealjax.sweep.spec import parse_spec

SPEC_2D = """
title = "test map"
model = "vonwagner"
outputs = ["critical", "growth_rate", "frequency", "damping_ratio", "stable"]
chunk_size = 16
[params]
d = 8.0
[axes]
mu = { start = 0.2, stop = 1.0, num = 7 }
k = { start = 1e6, stop = 2e7, num = 5, scale = "log" }
[derived]
N0 = "1800 / mu"
[critical]
over = "Omega"
lo = 1e-2
hi = 1e4
[plot]
contours = "2*mu*r*N0"
"""

SPEC_LOCUS = """
model = "vonwagner"
outputs = ["eigenvalues", "growth_rate"]
[axes]
Omega = { start = 5.0, stop = 60.0, num = 23 }
"""


@pytest.fixture(scope="module")
def map_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("sweep") / "map.h5"
    spec = parse_spec(SPEC_2D)
    run_sweep(spec, path)
    return spec, path


def test_sweep_equals_pointwise_api(map_file):
    spec, path = map_file
    r = load(path)
    mu, k = np.meshgrid(r.axes["mu"], r.axes["k"], indexing="ij")
    expected = sj.critical_result("vonwagner", "Omega", 1e-2, 1e4, mu=mu, k=k, N0=1800 / mu, d=8.0)
    np.testing.assert_array_equal(r.maps["critical"], expected.value)
    np.testing.assert_array_equal(r.maps["status"], expected.status)
    np.testing.assert_array_equal(r.maps["changes"], expected.changes)
    ls = sj.least_stable("vonwagner", mu=mu, k=k, N0=1800 / mu, d=8.0)
    np.testing.assert_allclose(r.maps["growth_rate"], ls.growth_rate, rtol=0, atol=1e-9)
    np.testing.assert_allclose(r.maps["frequency"], ls.frequency, rtol=1e-12)
    stable = sj.is_stable("vonwagner", mu=mu, k=k, N0=1800 / mu, d=8.0)
    np.testing.assert_array_equal(r.maps["stable"], stable.astype(np.int8))
    # derived parameter right at every point
    np.testing.assert_allclose(r.derived["N0"], 1800 / mu, rtol=1e-15)
    assert r.complete and r.done.all()


def test_layout_is_as_documented(map_file):
    spec, path = map_file
    with h5py.File(path, "r") as f:
        for name in ("critical", "status", "changes", "growth_rate", "frequency", "damping_ratio", "stable"):
            ds = f[name]
            assert ds.shape == (7, 5)
            assert ds.compression == "gzip"
            assert [d.label or list(d.keys())[0] for d in ds.dims] == ["mu", "k"]
            assert ds.dims[0][0] == f["axes/mu"] and ds.dims[1][0] == f["axes/k"]
        assert f["critical"].dtype == np.float64 and f["status"].dtype == np.int8
        assert f["critical"].attrs["units"] == "rad/s"
        assert f["axes/k"].attrs["units"] == "N/m"
        np.testing.assert_allclose(f["axes/k"][...], np.geomspace(1e6, 2e7, 5))
        assert f["derived/N0"].shape == (7, 5)
        a = f.attrs
        assert a["model"] == "vonwagner" and a["complete"]
        assert a["spec"] == spec.text
        assert json.loads(a["params"]) == {"d": 8.0} and a["param_d"] == 8.0
        assert json.loads(a["units"])["Omega"] == "rad/s"
        tol = json.loads(a["tolerances"])
        assert tol["critical_rtol"] <= 1e-10
        assert set(json.loads(a["versions"])) >= {"squealjax", "jax", "numpy", "h5py"}
        assert f["_progress/chunk_done"][...].all()


def test_an_unknown_compression_fails_before_a_file_is_made(tmp_path):
    import dataclasses

    from squealjax.sweep.run import layout_for

    layout = layout_for(parse_spec(SPEC_2D))
    with pytest.raises(ValueError, match="unknown compression 'zip'"):
        dataclasses.replace(layout, compression="zip")


@pytest.mark.parametrize("compression, filter_name", [("lzf", "lzf"), ("none", None)])
def test_compression_changes_the_storage_not_the_numbers(map_file, tmp_path, compression, filter_name):
    spec, path = map_file
    other = tmp_path / f"{compression}.h5"
    run_sweep(parse_spec(f'compression = "{compression}"\n' + SPEC_2D), other)
    with h5py.File(path, "r") as f, h5py.File(other, "r") as g:
        assert g.attrs["spec_digest"] == f.attrs["spec_digest"]
        for name in ("critical", "status", "changes", "growth_rate", "stable"):
            assert g[name].compression == filter_name
            np.testing.assert_array_equal(g[name][...], f[name][...])


def test_opens_in_xarray_with_labelled_dimensions(map_file):
    xr = pytest.importorskip("xarray")
    _, path = map_file
    ds = xr.open_dataset(path, engine="h5netcdf")
    assert ds["critical"].dims == ("mu", "k")
    np.testing.assert_allclose(ds["k"].values, np.geomspace(1e6, 2e7, 5))
    ds.close()
    ds2 = load(path).to_xarray()
    assert ds2["critical"].dims == ("mu", "k") and ds2["N0"].dims == ("mu", "k")
    assert ds2["critical"].attrs["units"] == "rad/s"


def test_root_locus_sweep(tmp_path):
    spec = parse_spec(SPEC_LOCUS)
    path = run_sweep(spec, tmp_path / "locus.h5")
    r = load(path)
    lam = r.maps["eigenvalues"]
    assert lam.shape == (23, 4) and lam.dtype == np.complex128
    np.testing.assert_allclose(lam, sj.eigenvalues("vonwagner", Omega=r.axes["Omega"]), rtol=0, atol=1e-9)
    ds = r.to_xarray()
    assert ds["eigenvalues"].dims == ("Omega", "mode")


def test_existing_file_is_never_overwritten_silently(map_file, tmp_path):
    spec, path = map_file
    target = tmp_path / "x.h5"
    target.write_bytes(b"precious")
    with pytest.raises(ResultFileError, match="already exists.*--resume.*--force"):
        run_sweep(spec, target)
    assert target.read_bytes() == b"precious"


def test_force_replaces_result_files_only(map_file, tmp_path):
    spec, _ = map_file
    sweep_file = tmp_path / "map.toml"  # -o given the sweep file by mistake
    sweep_file.write_text(SPEC_2D)
    with pytest.raises(ResultFileError, match="not an HDF5 file, so --force does not replace it"):
        run_sweep(spec, sweep_file, force=True)
    assert sweep_file.read_text() == SPEC_2D
    with pytest.raises(ResultFileError, match="is not an HDF5 file; choose another -o"):
        run_sweep(spec, sweep_file, resume=True)
    with pytest.raises(ResultFileError, match="is a directory; -o takes the result file's path"):
        run_sweep(spec, tmp_path, force=True)
    empty = tmp_path / "empty.h5"
    empty.touch()
    assert load(run_sweep(spec, empty, force=True)).complete


def test_unwritable_outputs_say_why_in_a_line(tmp_path, monkeypatch):
    spec = parse_spec(SPEC_LOCUS)
    not_a_dir = tmp_path / "spec.toml"
    not_a_dir.write_text(SPEC_LOCUS)
    with pytest.raises(ResultFileError, match=r"spec\.toml is a file, not a directory; choose another -o"):
        run_sweep(spec, not_a_dir / "x.h5")
    locked = tmp_path / "ro"
    locked.mkdir()
    import errno

    def refuse(*args, **kwargs):  # as a read-only directory answers (the tests may run as root)
        raise PermissionError(errno.EACCES, "Unable to synchronously create file (unable to open file: ... o_flags = 242)")

    monkeypatch.setattr(h5py, "File", refuse)
    with pytest.raises(ResultFileError, match=r"^cannot create .*x\.h5: Permission denied; check that its directory"):
        run_sweep(spec, locked / "x.h5")


def test_a_damaged_file_is_named_so_and_force_replaces_it(map_file, tmp_path):
    # a partial file cut short (a failed copy, a full disk): not "locked"
    spec, full = map_file
    damaged = tmp_path / "damaged.h5"
    damaged.write_bytes(full.read_bytes()[: full.stat().st_size // 3])
    with pytest.raises(ResultFileError, match="damaged or truncated HDF5 file.*--force to write it afresh"):
        run_sweep(spec, damaged, resume=True)
    r = load(run_sweep(spec, damaged, force=True))
    assert r.complete
    np.testing.assert_array_equal(r.maps["critical"], load(full).maps["critical"])


def test_resume_with_a_different_spec_is_refused(map_file):
    _, path = map_file
    other = parse_spec(SPEC_2D.replace("d = 8.0", "d = 9.0"))
    # and the message says what differs (the file keeps its spec's text)
    with pytest.raises(ResultFileError, match=r"different sweep spec.*it differs in: params\.d \(8\.0 in the file, 9\.0 now\)$"):
        run_sweep(other, path, resume=True)


def test_resume_of_missing_file_and_unwritable_dir(tmp_path):
    spec = parse_spec(SPEC_LOCUS)
    with pytest.raises(sj.SquealjaxError, match="nothing to resume"):
        run_sweep(spec, tmp_path / "nope.h5", resume=True)
    with pytest.raises(ResultFileError, match="does not exist"):
        run_sweep(spec, tmp_path / "no" / "dir" / "x.h5")


def test_file_held_by_another_writer_is_refused(tmp_path):
    spec = parse_spec(SPEC_LOCUS)
    path = tmp_path / "held.h5"
    run_sweep(spec, path)
    holder = subprocess.Popen(
        [sys.executable, "-c",
         "import h5py, sys, time; f = h5py.File(sys.argv[1], 'r+'); print('ready', flush=True); time.sleep(60)",
         str(path)],
        stdout=subprocess.PIPE, text=True,
    )
    try:
        assert holder.stdout.readline().strip() == "ready"
        with pytest.raises(ResultFileError, match="another process"):
            run_sweep(spec, path, force=True)
        with pytest.raises(ResultFileError, match="another process"):
            run_sweep(spec, path, resume=True)
    finally:
        holder.kill()
        holder.wait()


@pytest.mark.parametrize("calibrate", [True, False])
def test_plan_refuses_what_the_sweep_refuses_in_any_chunk(calibrate):
    # the derived value leaves its range only in a late chunk (mu > 0.9)
    from squealjax.sweep.run import plan

    spec = parse_spec("""
model = "vonwagner"
outputs = ["growth_rate"]
chunk_size = 4
[axes]
mu = { start = 0.1, stop = 1.0, num = 40 }
[derived]
N0 = "1800 / (0.9 - mu)"
""")
    with pytest.raises(SpecError, match=r"derived\.N0 .* at the grid point mu = 0\.9"):
        plan(spec, calibrate=calibrate)


def test_derived_value_out_of_range_fails_before_writing(tmp_path):
    spec = parse_spec(SPEC_2D.replace('N0 = "1800 / mu"', 'N0 = "1800 * (mu - 0.5)"'))
    with pytest.raises(SpecError, match="N0"):
        run_sweep(spec, tmp_path / "bad.h5")
    assert not (tmp_path / "bad.h5").exists()


def test_resume_completes_a_partial_file_identically(map_file, tmp_path):
    spec, full = map_file
    partial = tmp_path / "partial.h5"
    run_sweep(spec, partial)
    with h5py.File(partial, "r+") as f:  # forget half of the chunks, as a killed run would
        done = f["_progress/chunk_done"]
        n = len(done)
        done[n // 2 :] = 0
        f.attrs["complete"] = False
        for start, stop in zip(f["_progress/chunk_start"][n // 2 :], f["_progress/chunk_stop"][n // 2 :]):
            sl = tuple(slice(a, b) for a, b in zip(start, stop))
            for name in ("critical", "status"):
                f[name][sl] = f[name].fillvalue
    r = load(partial)
    assert not r.complete and 0 < r.done.mean() < 1
    run_sweep(spec, partial, resume=True)
    a, b = load(partial), load(full)
    assert a.complete
    for name in ("critical", "status", "growth_rate", "frequency", "damping_ratio", "stable", "changes"):
        np.testing.assert_array_equal(a.maps[name], b.maps[name])


def test_root_locus_file_stores_continuous_branches(tmp_path):
    from squealjax.rootlocus import track

    spec = parse_spec(SPEC_LOCUS)
    r = load(run_sweep(spec, tmp_path / "locus.h5"))
    order = r.maps["branch_order"]
    assert order.shape == (23, 4) and order.min() >= 0
    np.testing.assert_array_equal(order, track(r.maps["eigenvalues"], r.axes["Omega"]))
    tracked = np.take_along_axis(r.maps["eigenvalues"], order.astype(int), axis=1)
    jumps = np.abs(np.diff(tracked, axis=0)).max()
    assert jumps < 0.1 * np.abs(tracked).max()


def test_grouped_chunks_write_what_single_chunks_write(map_file, tmp_path, monkeypatch):
    """Consecutive chunks are computed together (sweep.run.GROUP_POINTS); the
    file and the per-chunk progress are those of one chunk at a time."""
    from squealjax.sweep import run as sweep_run

    spec, grouped = map_file
    assert sweep_run.GROUP_POINTS // sweep_run.padded_size(spec) > 1  # this sweep is grouped
    monkeypatch.setattr(sweep_run, "MAX_GROUP", 1)
    seen = []
    single = run_sweep(spec, tmp_path / "single.h5", progress=lambda p: seen.append((p.chunks_done, p.points_done)))
    n_chunks = -(-spec.size // 16)
    assert [c for c, _ in seen] == list(range(1, n_chunks + 1)) and seen[-1][1] == spec.size
    with h5py.File(grouped) as a, h5py.File(single) as b:
        names = []
        a.visititems(lambda name, obj: names.append(name) if isinstance(obj, h5py.Dataset) else None)
        for name in names:
            np.testing.assert_array_equal(a[name][...], b[name][...], err_msg=name)
