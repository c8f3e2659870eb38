"""Sweep-file parsing and validation: the documented example, every malformed variant, the digest."""

import math

import numpy as np
import pytest

import squealjax as sj
from squealjax.errors import SpecError
from squealjax.sweep.spec import DEFAULT_CHUNK_SIZE, load_spec, parse_spec

EXAMPLE = """\
title = "Fig. 11: mu against N0 at constant braking torque"
description = "von Wagner et al. 2007, Section 4"
model = "vonwagner"
outputs = ["critical", "growth_rate", "frequency", "damping_ratio", "eigenvalues"]
method = "auto"
chunk_size = 65536

[params]
d = 8.0

[axes]
mu = { start = 0.1, stop = 1.0, num = 50 }
k  = { start = 1e5, stop = 2e7, num = 40, scale = "log" }
r  = { values = [0.10, 0.12, 0.13] }

[derived]
N0 = "1800 / mu"

[critical]
over = "Omega"
lo = 1e-2
hi = 1e4
scan_points = 64
rtol = 1e-10
spacing = "auto"

[plot]
contours = "2*mu*r*N0"
contour_label = "braking torque M_A (N m)"
"""

MINIMAL = """\
model = "vonwagner"
[axes]
mu = { start = 0.1, stop = 1.0, num = 5 }
"""


def test_the_documented_example_parses():
    s = parse_spec(EXAMPLE, source="fig11.toml")
    assert s.model == "vonwagner" and s.model_obj is sj.model("vonwagner")
    assert s.title.startswith("Fig. 11") and s.description.startswith("von Wagner")
    assert s.params == {"d": 8.0}
    assert s.axis_names == ("mu", "k", "r")
    assert s.shape == (50, 40, 3) and s.size == 6000
    mu, k, r = s.axes
    np.testing.assert_array_equal(mu.values, np.linspace(0.1, 1.0, 50))
    np.testing.assert_allclose(k.values, np.geomspace(1e5, 2e7, 40), rtol=1e-15)
    assert k.values[0] == 1e5 and k.values[-1] == 2e7
    np.testing.assert_array_equal(r.values, [0.10, 0.12, 0.13])
    assert (mu.scale, k.scale, r.scale) == ("linear", "log", "explicit")
    for a in s.axes:
        assert a.values.dtype == np.float64 and a.values.ndim == 1
        with pytest.raises(ValueError):
            a.values[0] = 1.0  # read-only
    assert [(n, e.text) for n, e in s.derived] == [("N0", "1800 / mu")]
    assert s.critical.over == "Omega" and (s.critical.lo, s.critical.hi) == (1e-2, 1e4)
    assert s.critical.search == sj.Search(scan_points=64, rtol=1e-10, spacing="auto")
    assert s.outputs == ("critical", "status", "changes", "growth_rate", "frequency", "damping_ratio", "eigenvalues")
    assert s.method == "auto" and s.chunk_size == 65536
    assert s.plot.contours.text == "2*mu*r*N0" and s.plot.contour_label.startswith("braking torque")
    assert s.text == EXAMPLE and s.source == "fig11.toml"
    assert s.options.search == s.critical.search and s.options.chunk_size == 65536


def test_defaults():
    s = parse_spec(MINIMAL)
    assert s.outputs == ("growth_rate", "frequency", "damping_ratio")
    assert s.critical is None and s.derived == () and s.params == {}
    assert s.method == "auto" and s.chunk_size == DEFAULT_CHUNK_SIZE == 65536
    assert s.title is None and s.description is None
    assert s.plot.contours is None and s.plot.contour_label is None
    crit = parse_spec(MINIMAL + '[critical]\nover = "Omega"\nlo = 1.0\nhi = 100.0\n')
    assert crit.outputs == ("critical", "status", "changes")
    assert crit.critical.search == sj.Search()
    stable = parse_spec('outputs = ["stable"]\n' + MINIMAL)
    assert stable.outputs == ("stable",)


def test_single_point_axis_and_descending_axis():
    s = parse_spec('model = "vonwagner"\n[axes]\nmu = { start = 0.5, stop = 0.9, num = 1 }\n'
                   'k = { start = 2e6, stop = 1e6, num = 3 }\n')
    np.testing.assert_array_equal(s.axes[0].values, [0.5])
    np.testing.assert_array_equal(s.axes[1].values, [2e6, 1.5e6, 1e6])


def test_standard_table_axes_keep_file_order():
    s = parse_spec('model = "vonwagner"\n[axes.k]\nvalues = [1e6, 2e6]\n[axes.mu]\nstart = 0.1\nstop = 0.2\nnum = 3\n')
    assert s.axis_names == ("k", "mu") and s.shape == (2, 3)


def test_derived_are_sorted_by_dependency_and_may_use_defaults():
    s = parse_spec(
        MINIMAL
        + '[params]\nr = 0.1\n[derived]\nd = "N0 / 100"\nN0 = "1800 / (mu * r) * h / 0.02"\nk_t = "2 * k + d"\n'
    )
    assert [n for n, _ in s.derived] == ["N0", "d", "k_t"]


def replace(old, new):
    assert old in EXAMPLE, old
    return EXAMPLE.replace(old, new, 1)


def add(section, line):
    """EXAMPLE with ``line`` appended to ``[section]`` (or at the top when section is None)."""
    if section is None:
        return line + "\n" + EXAMPLE
    return replace(f"[{section}]\n", f"[{section}]\n{line}\n")


MALFORMED = [
    # TOML and the top level
    ("model = \n" + EXAMPLE, r"invalid TOML: .*line 1"),
    # tomllib's words for two common slips, with the line and what to do
    (replace("mu = { start = 0.1, stop = 1.0, num = 50 }",
             "mu = { start = 0.1, stop = 1.0, num = 50 }\nmu = { start = 0.1, stop = 1.0, num = 60 }"),
     r"invalid TOML: Cannot overwrite a value .* in line \d+: 'mu = \{ start = 0\.1, stop = 1\.0, num = 60 \}'; "
     r"a key or table is given twice"),
    (replace("mu = { start = 0.1, stop = 1.0, num = 50 }", "mu = {\n  start = 0.1, stop = 1.0, num = 50 }"),
     r"invalid TOML: .* in line \d+: 'mu = \{'; an inline table \{ \.\.\. \} must be written on one line"),
    (add(None, 'color = "red"'), r"color: unknown key 'color'; valid keys: title, description, model"),
    (replace('model = "vonwagner"\n', ""), r"model: missing; .*valid: hoffmann, popp"),
    (replace('model = "vonwagner"', 'model = "wagner"'), r"model: unknown model 'wagner'; valid models: hoffmann"),
    (replace('model = "vonwagner"', "model = 3"), r"model: must be a string, got 3 \(an integer\)"),
    (replace('title = "Fig. 11', 'title = ["Fig. 11'), r"invalid TOML|title: must be a string"),
    (replace('method = "auto"', 'method = "fast"'), r"method: unknown method 'fast'; valid: 'auto', 'eigenvalues'"),
    (add(None, 'compression = "zip"'), r"compression: unknown compression 'zip'; valid: 'gzip', 'lzf', 'none'"),
    (add(None, "compression = false"), r"compression: must be a string, got false"),
    (replace("chunk_size = 65536", "chunk_size = 0"), r"chunk_size: must be an integer >= 1, got 0"),
    (replace("chunk_size = 65536", 'chunk_size = "big"'), r"chunk_size: must be an integer .*a string"),
    (replace("chunk_size = 65536", "chunk_size = 1024.0"), r"chunk_size: .*write 1024 without a decimal point"),
    (replace("chunk_size = 65536", "chunk_size = true"), r"chunk_size: .*got true \(a boolean\)"),
    # outputs
    (replace('"eigenvalues"]', '"eigenvalue"]'), r"outputs: unknown output 'eigenvalue'; valid outputs: critical, status"),
    (replace('"eigenvalues"]', '"eigenvalues", "frequency"]'), r"outputs: lists 'frequency' twice"),
    (replace('outputs = ["critical", ', "outputs = ["), r"outputs: a \[critical\] table is given but outputs does not"),
    ('outputs = ["critical"]\n' + MINIMAL, r"outputs: 'critical' needs a \[critical\] table"),
    (replace('outputs = ["critical", "growth_rate", "frequency", "damping_ratio", "eigenvalues"]', "outputs = []"),
     r"outputs: is empty"),
    (replace('outputs = ["critical", "growth_rate", "frequency", "damping_ratio", "eigenvalues"]',
             'outputs = "critical"'), r"outputs: must be an array"),
    (replace('outputs = ["critical", ', "outputs = [1, "), r"outputs\[0\]: must be a string"),
    # params
    (add("params", "dd = 1.0"), r"params\.dd: 'dd' is not a parameter of model 'vonwagner'; valid names: h, r, Theta"),
    (add("params", 'h = "0.02"'), r"params\.h: must be a number, got \"0\.02\" \(a string\); write it without quotes"),
    (add("params", "h = true"), r"params\.h: must be a number, got true \(a boolean\)"),
    (add("params", "h = -0.02"), r"params\.h: .*-0\.02 m is outside its physical range \(0, inf[\])]"),
    (add("params", "h = 0.0"), r"params\.h: h = 0\.0 m is outside .*; use values within that range"),
    (add("params", "h = nan"), r"params\.h: must be finite"),
    (add("params", "h = inf"), r"params\.h: must be finite"),
    (add("params", "h = [0.01, 0.02]"), r"params\.h: is an array; .*move it to \[axes\]"),
    (add("params", "mu = 0.5"), r"axes\.mu: 'mu' is given both in \[params\] and in \[axes\]"),
    (replace("[params]\nd = 8.0\n", "params = 3\n"), r"params: must be a table"),
    # axes
    (replace("mu = { start = 0.1, stop = 1.0, num = 50 }", 'mu = { start = 0.1, stop = 1.0, num = "5" }'),
     r"axes\.mu\.num: must be an integer >= 1, got \"5\" \(a string\); write it without quotes"),
    (replace("num = 50", "num = 2.5"), r"axes\.mu\.num: must be an integer >= 1, got 2\.5 \(a float\)"),
    (replace("num = 50", "num = 0"), r"axes\.mu\.num: must be an integer >= 1, got 0"),
    (replace("num = 50", "num = -3"), r"axes\.mu\.num: must be an integer >= 1, got -3"),
    (replace("num = 50", "num = true"), r"axes\.mu\.num: .*\(a boolean\)"),
    (replace("num = 50", "num = 1_000_000_000"), r"axes\.mu\.num: is 1000000000; at most"),
    # each axis allowed, the grid not: it would not fit in memory
    (replace("num = 40,", "num = 400_000,").replace("num = 50", "num = 400_000"),
     r"axes: the grid has 4\.8e\+11 points \(mu 400000 x k 400000 x r 3\); at most 1e\+11 .*split the study"),
    (replace("num = 50 }", "num = 50, step = 2 }"), r"axes\.mu\.step: unknown key 'step'; valid keys in \[axes\.mu\]: start, stop"),
    (replace("start = 0.1, stop = 1.0, num = 50", "start = 0.1, num = 50"), r"axes\.mu\.stop: missing"),
    (replace("start = 0.1, stop = 1.0", 'start = "a", stop = 1.0'), r"axes\.mu\.start: must be a number"),
    (replace("start = 0.1, stop = 1.0", "start = -0.1, stop = 1.0"),
     r"axes\.mu: mu = -0\.1 - is outside its physical range \[0, inf[\])]"),
    (replace("start = 0.1, stop = 1.0", "start = 0.1, stop = inf"), r"axes\.mu\.stop: must be finite"),
    (replace('scale = "log"', 'scale = "ln"'), r"axes\.k\.scale: unknown scale 'ln'; valid: 'linear', 'log'"),
    (replace("k  = { start = 1e5", "k  = { start = 0.0"), r"axes\.k\.start: a log axis needs start > 0 and stop > 0"),
    (replace("values = [0.10, 0.12, 0.13]", "values = []"), r"axes\.r\.values: is empty"),
    (replace("values = [0.10, 0.12, 0.13]", 'values = [0.10, "x"]'), r"axes\.r\.values\[1\]: must be a number"),
    (replace("values = [0.10, 0.12, 0.13]", "values = [0.10, nan]"), r"axes\.r\.values\[1\]: must be finite"),
    (replace("values = [0.10, 0.12, 0.13]", "values = [0.10, -0.12]"), r"axes\.r: r = -0\.12 m is outside"),
    (replace("values = [0.10, 0.12, 0.13]", "values = 0.1"), r"axes\.r\.values: must be an array of numbers"),
    (replace("values = [0.10, 0.12, 0.13] }", "values = [0.1], num = 3 }"), r"axes\.r\.num: an axis is either"),
    (replace("r  = { values = [0.10, 0.12, 0.13] }", "r = 0.1"), r"axes\.r: must be a table .*belongs in \[params\]"),
    (replace("r  = { values", "q = { values"), r"axes\.q: 'q' is not a parameter of model 'vonwagner'; valid names"),
    (replace("[axes]\nmu = { start = 0.1, stop = 1.0, num = 50 }\nk  = { start = 1e5, stop = 2e7, num = 40, "
             'scale = "log" }\nr  = { values = [0.10, 0.12, 0.13] }\n', "[axes]\n"),
     r"axes: a sweep needs at least one axis"),
    ('model = "vonwagner"\n', r"axes: a sweep needs at least one axis"),
    # derived
    (add("derived", 'Nx = "2"'), r"derived\.Nx: 'Nx' is not a parameter of model 'vonwagner'"),
    (add("derived", 'd = "2 * k"'), r"derived\.d: 'd' is given both in \[params\] and in \[derived\]"),
    (add("derived", 'mu = "2 * k"'), r"derived\.mu: 'mu' is given both in \[axes\] and in \[derived\]"),
    (add("derived", "h = 0.02"), r"derived\.h: must be a string, got 0\.02 \(a float\); put it in quotes"),
    (replace('N0 = "1800 / mu"', 'N0 = "1800 / nu"'), r"derived\.N0: expression '1800 / nu': unknown name 'nu'; allowed names: N0, Omega"),
    (replace('N0 = "1800 / mu"', "N0 = \"__import__('os').system('echo hi')\""), r"derived\.N0: .*attribute access"),
    (replace('N0 = "1800 / mu"', 'N0 = "1800 / "'), r"derived\.N0: expression '1800 / ' is not valid syntax"),
    (replace('N0 = "1800 / mu"', 'N0 = "1800 / N0"'), r"derived\.N0: derived parameters depend on each other in a cycle: N0 -> N0"),
    (replace('N0 = "1800 / mu"', 'N0 = "1800 / h"\nh = "N0 * 1e-5"'), r"derived\.N0: .*cycle: N0 -> h -> N0"),
    (replace('N0 = "1800 / mu"', 'N0 = "1800 / Omega"'), r"derived\.N0: uses 'Omega', which is searched over \(critical\.over\)"),
    (replace('over = "Omega"', 'over = "Theta"').replace('N0 = "1800 / mu"', 'N0 = "1e4 * Phi"'),
     r"derived\.N0: uses 'Phi', whose default follows 'Theta', which is searched over .*give 'Phi' a value"),
    (replace("[derived]\n", "[derived]\nd = 3\n"), r"derived\.d"),
    # critical
    (replace('over = "Omega"\n', ""), r"critical\.over: missing; \[critical\] needs over, lo and hi"),
    (replace("hi = 1e4\n", ""), r"critical\.hi: missing"),
    (replace('over = "Omega"', 'over = "omega"'), r"critical\.over: 'omega' is not a parameter of model 'vonwagner'"),
    (replace('over = "Omega"', 'over = "mu"'), r"critical\.over: 'mu' is given both in \[axes\] and in \[critical\] as over"),
    (replace('over = "Omega"', 'over = "d"'), r"critical\.over: 'd' is given both in \[params\]"),
    (replace('over = "Omega"', 'over = "N0"'), r"critical\.over: 'N0' is given both in \[derived\]"),
    (replace("lo = 1e-2", "lo = 1e5"), r"critical\.lo: must be less than critical\.hi, got lo = 100000\.0 >= hi = 10000\.0"),
    (replace("lo = 1e-2", "lo = 1e4"), r"critical\.lo: must be less than critical\.hi"),
    (replace("lo = 1e-2", "lo = 0.0"), r"critical\.lo: Omega = 0\.0 rad/s is outside its physical range \(0, inf[\])]"),
    (replace("lo = 1e-2", 'lo = "small"'), r"critical\.lo: must be a number"),
    (replace("scan_points = 64", "scan_points = 1"), r"critical\.scan_points: must be an integer >= 2, got 1"),
    (replace("scan_points = 64", "scan_points = 64.5"), r"critical\.scan_points: must be an integer"),
    (replace("rtol = 1e-10", "rtol = 0.5"), r"critical\.rtol: must be in \(0, 1e-2\), got 0\.5"),
    (replace("rtol = 1e-10", "rtol = 0"), r"critical\.rtol: must be in"),
    (replace('spacing = "auto"', 'spacing = "geometric"'), r"critical\.spacing: unknown spacing 'geometric'"),
    (replace("hi = 1e4\n", "hi = 1e4\ntol = 1e-3\n"), r"critical\.tol: unknown key 'tol'; valid keys in \[critical\]: over, lo, hi"),
    (replace("[critical]\n", "critical = 5\n[crit]\n"), r"invalid TOML|critical: must be a table|unknown key 'crit'"),
    # plot
    (replace('contours = "2*mu*r*N0"', 'contours = "2*mu*r*N1"'), r"plot\.contours: expression '2\*mu\*r\*N1': unknown name 'N1'"),
    (replace('contours = "2*mu*r*N0"', 'contours = "Omega * r"'), r"plot\.contours: uses 'Omega', which is searched over"),
    (replace('contours = "2*mu*r*N0"', "contours = 2"), r"plot\.contours: must be a string"),
    (replace("contour_label = ", "colour = 1\ncontour_label = "), r"plot\.colour: unknown key 'colour'; valid keys in \[plot\]: contours, contour_label"),
]


@pytest.mark.parametrize(("text", "match"), MALFORMED)
def test_malformed_files_raise_spec_errors_naming_the_key(text, match):
    with pytest.raises(SpecError, match=match) as info:
        parse_spec(text, source="bad.toml")
    assert str(info.value).startswith("bad.toml: ")


def test_errors_are_squealjax_errors_and_value_errors():
    with pytest.raises(sj.SquealjaxError):
        parse_spec("model = 'nope'\n")
    with pytest.raises(ValueError):
        parse_spec("model = 'nope'\n")


def test_load_spec_reads_files_and_names_bad_paths(tmp_path):
    path = tmp_path / "fig11.toml"
    path.write_text(EXAMPLE, encoding="utf-8")
    s = load_spec(path)
    assert s.source == str(path) and s.text == EXAMPLE
    with pytest.raises(SpecError, match=r"sweep file '.*missing\.toml' does not exist"):
        load_spec(tmp_path / "missing.toml")
    with pytest.raises(SpecError, match=r"is a directory"):
        load_spec(tmp_path)
    binary = tmp_path / "binary.toml"
    binary.write_bytes(b"\xff\xfe\x00model")
    with pytest.raises(SpecError, match=r"binary\.toml' is not UTF-8 text"):
        load_spec(binary)
    bom = tmp_path / "notepad.toml"  # saved with a byte-order mark: the same sweep
    bom.write_bytes(b"\xef\xbb\xbf" + EXAMPLE.encode())
    assert load_spec(bom).text == EXAMPLE and load_spec(bom).digest == s.digest
    bad = tmp_path / "bad.toml"
    bad.write_text(EXAMPLE.replace("num = 50", "num = 0"), encoding="utf-8")
    with pytest.raises(SpecError, match=rf"^{bad}: axes\.mu\.num"):
        load_spec(bad)


def test_digest_ignores_comments_formatting_and_hints():
    base = parse_spec(EXAMPLE).digest
    assert len(base) == 64 and int(base, 16) >= 0
    commented = "# a comment\n" + EXAMPLE.replace("[params]\n", "[params]   # fixed values\n\n")
    respaced = EXAMPLE.replace("1800 / mu", "1800/mu").replace("num = 50 }", "num=50}")
    relabelled = EXAMPLE.replace("Fig. 11", "Figure eleven").replace("braking torque", "torque")
    rewritten = EXAMPLE.replace("values = [0.10, 0.12, 0.13]", "values = [1e-1, 0.12, 13e-2]")
    as_range = EXAMPLE.replace("mu = { start = 0.1, stop = 1.0, num = 50 }",
                               "mu = { values = [" + ", ".join(repr(float(x)) for x in np.linspace(0.1, 1.0, 50)) + "] }")
    for text in (commented, respaced, relabelled, rewritten, as_range):
        assert parse_spec(text, source="elsewhere.toml").digest == base
    assert parse_spec(EXAMPLE).digest == base  # deterministic


@pytest.mark.parametrize(
    ("old", "new"),
    [
        ("d = 8.0", "d = 8.5"),
        ("num = 50", "num = 51"),
        ("stop = 1.0", "stop = 1.1"),
        ('scale = "log"', 'scale = "linear"'),
        ("values = [0.10, 0.12, 0.13]", "values = [0.10, 0.13, 0.12]"),
        ("1800 / mu", "1900 / mu"),
        ("hi = 1e4", "hi = 2e4"),
        ("scan_points = 64", "scan_points = 65"),
        ('method = "auto"', 'method = "eigenvalues"'),
        ("chunk_size = 65536", "chunk_size = 4096"),
        (', "eigenvalues"]', "]"),
    ],
)
def test_digest_changes_when_a_value_changes(old, new):
    base = parse_spec(EXAMPLE).digest
    assert old in EXAMPLE
    assert parse_spec(EXAMPLE.replace(old, new, 1)).digest != base


def test_digest_changes_with_the_model():
    a = parse_spec(MINIMAL).digest
    b = parse_spec(MINIMAL.replace("vonwagner", "hoffmann")).digest
    assert a != b


def test_log_axis_geometric_and_bool_is_not_a_number():
    s = parse_spec('model = "vonwagner"\n[axes]\nk = { start = 1e5, stop = 1e7, num = 3, scale = "log" }\n')
    np.testing.assert_allclose(s.axes[0].values, [1e5, 1e6, 1e7], rtol=1e-15)
    assert math.isclose(s.axes[0].values[1], 1e6, rel_tol=1e-15)
    with pytest.raises(SpecError, match=r"axes\.k\.stop: must be a number, got true \(a boolean\)"):
        parse_spec('model = "vonwagner"\n[axes]\nk = { start = 1e5, stop = true, num = 3 }\n')


def test_spec_pickles_for_workers():
    import pickle

    s = parse_spec(EXAMPLE)
    t = pickle.loads(pickle.dumps(s))
    assert t.digest == s.digest and t.shape == s.shape
    assert not t.axes[0].values.flags.writeable
    np.testing.assert_array_equal(t.derived[0][1].evaluate({"mu": np.array([2.0])}), [900.0])


def test_complete_examples_in_the_user_documentation_parse():
    import pathlib
    import re

    doc = pathlib.Path(__file__).resolve().parents[1] / "docs" / "sweep-files.md"
    if not doc.exists():
        pytest.skip("docs/sweep-files.md not present")
    blocks = re.findall(r"```toml\n(.*?)```", doc.read_text(encoding="utf-8"), flags=re.S)
    complete = [b for b in blocks if re.search(r"^model = ", b, flags=re.M)]
    assert len(complete) >= 4
    from squealjax.sweep.grid import check_grid

    for block in complete:
        check_grid(parse_spec(block, source="docs/sweep-files.md"))
    fragment = next(b for b in blocks if b.startswith("[derived]\nN0 = \"1800 / mu\"  "))
    s = parse_spec(MINIMAL + fragment)
    assert [n for n, _ in s.derived] == ["N0", "d", "k_t"]


def test_compression_is_read_and_leaves_the_digest_alone():
    base = parse_spec(EXAMPLE)
    assert base.compression == "gzip"
    for name in ("gzip", "lzf", "none"):
        spec = parse_spec(f'compression = "{name}"\n' + EXAMPLE)
        assert spec.compression == name
        assert spec.digest == base.digest  # how the numbers are stored, not which
