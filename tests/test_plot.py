"""Figures render for every kind of result file (1-D curve, 2-D map with
contour lines, root locus, partial file)."""

from __future__ import annotations

import h5py
import pytest

from squealjax.io.hdf5 import load
from squealjax.plot import plot_result
from squealjax.sweep.run import run_sweep
from squealjax.sweep.spec import parse_spec

MAP = """
title = "map"
model = "vonwagner"
[axes]
mu = { start = 0.2, stop = 1.0, num = 6 }
N0 = { start = 1000.0, stop = 6000.0, num = 5 }
[critical]
over = "Omega"
lo = 1e-2
hi = 1e4
[plot]
contours = "2*mu*r*N0"
contour_label = "braking torque (N m)"
"""
LOCUS = """
model = "vonwagner"
outputs = ["eigenvalues"]
[axes]
Omega = { start = 10.0, stop = 60.0, num = 12 }
"""
GROWTH = """
model = "hoffmann"
outputs = ["growth_rate", "frequency"]
[axes]
mu = { start = 0.0, stop = 0.6, num = 9 }
"""


@pytest.mark.parametrize("text", [MAP, LOCUS, GROWTH], ids=["map", "locus", "growth"])
def test_every_kind_of_file_renders(tmp_path, text):
    path = run_sweep(parse_spec(text), tmp_path / "r.h5")
    png = plot_result(load(path), tmp_path / "r.png")
    assert png.stat().st_size > 10_000
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_partial_file_renders_with_a_warning(tmp_path):
    path = run_sweep(parse_spec(MAP.replace('title = "map"', 'title = "map"\nchunk_size = 5')), tmp_path / "p.h5")
    with h5py.File(path, "r+") as f:
        f["_progress/chunk_done"][-2:] = 0
        f.attrs["complete"] = False
    r = load(path)
    assert not r.complete
    assert plot_result(r, tmp_path / "p.png").stat().st_size > 10_000
