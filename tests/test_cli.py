"""The command line: output formats, and one-line errors with exit status 1."""

from __future__ import annotations

import json
import os
import shutil
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

import squealjax as sj
from squealjax.cli import app

runner = CliRunner()


def invoke(*args):
    return runner.invoke(app, list(args))


def test_models_lists_every_model_with_units_and_defaults():
    res = invoke("models")
    assert res.exit_code == 0
    for m in sj.models():
        assert m.name in res.output
    assert "rad/s" in res.output and "2*Theta" in res.output
    data = json.loads(invoke("models", "--json").output)
    assert {p["name"] for p in data["hoffmann"]["parameters"]} == set(sj.model("hoffmann").parameter_names)


def test_eig_json_matches_api():
    res = invoke("eig", "vonwagner", "--set", "Omega=40", "--set", "k=5e6", "--json")
    assert res.exit_code == 0, res.output
    data = json.loads(res.output)
    lam = np.array([complex(a, b) for a, b in data["eigenvalues"]])
    np.testing.assert_array_equal(lam, sj.eigenvalues("vonwagner", Omega=40.0, k=5e6))
    assert data["stable"] is bool(sj.is_stable("vonwagner", Omega=40.0, k=5e6))


def test_critical_json_crossing_and_stable():
    data = json.loads(invoke("critical", "vonwagner", "--over", "Omega", "--lo", "0.01", "--hi", "1e4", "--json").output)
    assert data["status"] == "crossing"
    # the command prints the Hopf record (its own bisection): equal to the
    # critical search to the search's resolution
    np.testing.assert_allclose(data["critical"], float(sj.critical("vonwagner", "Omega", 1e-2, 1e4)), rtol=1e-10)
    data = json.loads(invoke("critical", "vonwagner", "--over", "Omega", "--lo", "0.01", "--hi", "1e4",
                             "--set", "k=1e5", "--json").output)
    assert data["status"] == "stable" and data["critical"] is None
    text = invoke("critical", "hoffmann", "--over", "mu", "--lo", "0", "--hi", "2").output
    assert text.startswith("mu_crit = ")


@pytest.mark.parametrize(
    "args, message",
    [
        (("eig", "nosuch"), "unknown model 'nosuch'; valid models: hoffmann"),
        (("eig", "vonwagner", "--set", "m=3"), "has no parameter 'm'; valid names: h, r"),
        (("eig", "vonwagner", "--set", "Omega"), "--set expects NAME=VALUE"),
        (("eig", "vonwagner", "--set", "Omega=fast"), "'fast' is not a number"),
        (("eig", "vonwagner", "--set", "Omega=-1"), "Omega.*outside its physical range"),
        (("critical", "vonwagner", "--over", "Omega", "--lo", "10", "--hi", "1"), "lo must be less than hi"),
        (("critical", "vonwagner", "--over", "Omega", "--lo", "0", "--hi", "1"), "lo of the search over 'Omega'"),
    ],
)
def test_bad_input_is_one_line_and_exit_1(args, message):
    res = invoke(*args)
    assert res.exit_code == 1
    assert "Traceback" not in res.output
    assert res.output.startswith("error: ")
    assert len(res.output.strip().splitlines()) == 1
    import re

    assert re.search(message, res.output), res.output


def test_sweep_plan_info_plot(tmp_path):
    spec = tmp_path / "s.toml"
    spec.write_text(
        'model = "vonwagner"\n[axes]\nk = { start = 2e6, stop = 2e7, num = 30, scale = "log" }\n'
        '[critical]\nover = "Omega"\nlo = 1e-2\nhi = 1e4\n'
    )
    out = tmp_path / "s.h5"
    res = invoke("plan", str(spec), "--json")
    assert res.exit_code == 0, res.output
    plan = json.loads(res.output)
    assert plan["points"] == 30 and plan["chunks"] == 1 and plan["estimated_seconds"] > 0
    res = invoke("sweep", str(spec), "-o", str(out))
    assert res.exit_code == 0, res.output
    res = invoke("sweep", str(spec), "-o", str(out))
    assert res.exit_code == 1 and "already exists" in res.output
    info = json.loads(invoke("info", str(out), "--json").output)
    assert info["complete"] and info["points_done"] == 30
    assert info["outputs"]["status"]["crossing"] + info["outputs"]["status"]["stable"] == 30
    res = invoke("plot", str(out), "-o", str(tmp_path / "s.png"))
    assert res.exit_code == 0 and (tmp_path / "s.png").stat().st_size > 10_000


def test_malformed_sweep_file_names_the_key(tmp_path):
    spec = tmp_path / "bad.toml"
    spec.write_text('model = "vonwagner"\n[axes]\nk = { start = 1e5, stop = 2e7, num = "many" }\n')
    res = invoke("sweep", str(spec), "-o", str(tmp_path / "x.h5"))
    assert res.exit_code == 1 and "axes.k.num" in res.output
    assert not (tmp_path / "x.h5").exists()


def test_verify_command(tmp_path):
    res = invoke("verify", "shin", "--json")
    assert res.exit_code == 0, res.output
    data = json.loads(res.output)
    assert data["agrees"] and data["simulated"]["growth_rate"] < 0
    assert abs(data["simulated"]["growth_rate"] / data["predicted"]["growth_rate"] - 1) < 1e-2
    res = invoke("verify", "shin", "--set", "alpha=0.0025", "-o", str(tmp_path / "v.png"))
    assert res.exit_code == 0 and "grows: unstable" in res.output
    assert (tmp_path / "v.png").stat().st_size > 10_000
    res = invoke("verify", "shin", "--over", "alpha")
    assert res.exit_code == 1 and "--over and --at go together" in res.output


def test_optimize_command(tmp_path):
    out = tmp_path / "path.h5"
    problem = str(Path(__file__).resolve().parents[1] / "sweeps" / "optimize_fig12.toml")
    res = invoke("optimize", problem, "-o", str(out), "--json")
    assert res.exit_code == 0, res.output
    data = json.loads(res.output)
    assert 0.05 < data["optimum"]["r"] < 0.3
    assert out.exists()
    res = invoke("optimize", problem, "-o", str(out))
    assert res.exit_code == 1 and "exists" in res.output


def test_bench_command_writes_every_row(tmp_path):
    # a tiny run: the rows exist, accuracy is checked against LAPACK, nothing about speed
    out, md = tmp_path / "bench.json", tmp_path / "bench.md"
    res = invoke("bench", "--points", "4096", "--critical-points", "256", "--sweep-points", "1024",
                 "--reps", "1", "--min-time", "0", "--no-experiments", "--out", str(out), "--markdown", str(md))
    assert res.exit_code == 0, res.output
    data = json.loads(out.read_text())
    rows = {r["row"]: r for r in data["rows"]}
    # the Markdown tables are the JSON's numbers: one line a row, its rate first
    table = {cells[0]: cells[1] for cells in (line.strip("| ").split(" | ") for line in md.read_text().splitlines())
             if len(cells) > 1}
    assert all(table[name] == format(r["points_per_s"], ".3g") for name, r in rows.items())
    assert data["machine"]["cores"] >= 1
    for name in ("numpy.linalg.eigvals (stacked 4x4)", "jax.jit(jax.vmap(jnp.linalg.eigvals))",
                 "squealjax critical Omega (auto)", "numpy bisection baseline (critical Omega)"):
        assert rows[name]["points_per_s"] > 0
    assert rows["squealjax eigenvalues (auto: pair roots)"]["accuracy"]["max_rel_err"] < 1e-10
    assert rows["squealjax is_stable (auto: tier 1, 1b, tiered)"]["accuracy"]["disagreements"] == 0
    crit = rows["squealjax critical Omega (auto)"]["accuracy"]
    assert crit["status_disagreements"] == 0 and crit["max_rel_diff_vs_eigenvalues"] < 1e-9
    for name in ("squealjax critical N (auto), shin", "squealjax critical mu (auto), popp"):  # the other models
        other = rows[name]["accuracy"]
        assert other["status_disagreements"] == 0 and other["changes_disagreements"] == 0
        assert other["max_rel_diff_vs_eigenvalues"] < 1e-9
        assert other["compared_points"] > 0
    assert any(r["row"].startswith("sweep end-to-end") for r in data["rows"])
    # the API rows' steady calls with their CPU clocks: the calling thread's is part of the process's
    timed = [r for r in data["rows"] if "cpu" in r]
    assert {r["kind"] for r in timed} == {"eigenvalues", "stability", "critical"}
    assert all(0 <= r["cpu"]["caller_cpu_s"] <= r["cpu"]["process_cpu_s"] and r["cpu"]["wall_s"] > 0 for r in timed)


def test_bench_worker_measures_the_api_and_the_kernels_alone(monkeypatch):
    # the cores experiment's worker (here in this process, unpinned): the public
    # calls, and in the one-core configuration the compiled kernels alone, whose
    # rates times the cores are the ceiling the closing table compares with
    from squealjax import benchmark

    monkeypatch.setattr(benchmark, "MIN_STEADY_S", 0.0)  # one steady call each (as --min-time 0)

    out = benchmark.worker("one-core", 2048, 256, reps=1)
    for call in ("is_stable", "eigenvalues", "critical"):
        assert out[call]["points_per_s"] > 0
        # the CPU a call costs, all threads, and so a point
        c = out[call]
        assert c["wall_s"] > 0 and c["process_cpu_s"] > 0
        points = 256 if call == "critical" else 2048
        assert c["cpu_ns_per_point"] == pytest.approx(1e9 * c["process_cpu_s"] / points)
    assert set(out["kernels_alone"]) == set(benchmark.KERNELS_ALONE)
    assert all(rate > 0 for rate in out["kernels_alone"].values())
    alone = benchmark.kernel_alone("critical", benchmark.make_points(300, omega=False), 1)
    assert alone["points"] == alone["chunk"] == 300 and alone["points_per_s"] > 0


def test_bench_side_by_side_workers_meet_at_barriers_and_sum_their_rates(tmp_path, monkeypatch):
    # process-per-core: one one-core worker a core, their steady calls started
    # together at a barrier of files, their rates summed (the machine's
    # throughput); here one rank in this process, and a barrier nobody else reaches
    from squealjax import benchmark

    monkeypatch.setattr(benchmark, "MIN_STEADY_S", 0.0)
    out = benchmark.worker("process-per-core", 2048, 256, reps=1, sync=(str(tmp_path), 0, 1))
    assert all(out[call]["points_per_s"] > 0 for call in benchmark.WORKER_CALLS)
    # each call's barrier before its steady calls and after them
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(f"{c}{done}.0" for c in benchmark.WORKER_CALLS
                                                                for done in ("", ".done"))
    with pytest.raises(RuntimeError, match=r"workers \[1\] did not reach 'critical' within 0.05 s"):
        benchmark.barrier(tmp_path, "critical", 0, 2, timeout=0.05)

    def result(rate, cpu):
        return {"devices": 1, **{call: {"points_per_s": rate, "compile_s": 1.0, "wall_s": 1.0 / rate,
                                        "process_cpu_s": cpu, "cpu_ns_per_point": 10.0 * cpu}
                                 for call in benchmark.WORKER_CALLS}}

    both = benchmark.side_by_side("process-per-core", [result(100.0, 1.0), result(300.0, 3.0)])
    assert both["devices"] == both["processes"] == 2
    for call in benchmark.WORKER_CALLS:
        assert both[call]["points_per_s"] == 400.0 and both[call]["per_process"] == [100.0, 300.0]
        assert both[call]["process_cpu_s"] == 2.0 and both[call]["cpu_ns_per_point"] == 20.0
    # its row among the configurations, with the CPU table, in the Markdown
    one = {"config": "one-core", **result(200.0, 1.0)}
    text = benchmark.markdown({"machine": {"cpu": "x", "cores": 2, "jax": "j", "numpy": "n"},
                               "args": {"points": 1, "critical_points": 1}, "rows": [],
                               "cores_experiment": [one, both]})
    assert "| process-per-core | 2 | 400 (2.00x) | 400 (2.00x) | 400 (2.00x) |" in text
    assert "| process-per-core | 20 (2.00x) | 20 (2.00x) | 20 (2.00x) |" in text


# Stands in for the benchmark's worker module in process-per-core runs: rank 1
# fails at once where FAIL is set, every other rank waits at a barrier and
# prints a worker result.
FAKE_WORKER = """
import json, os, sys
from squealjax import benchmark
args = sys.argv[1:]
sync, rank, ranks = args[args.index("--sync") + 1], int(args[args.index("--rank") + 1]), int(args[args.index("--ranks") + 1])
if os.environ.get("FAIL") and rank == 1:
    sys.exit("boom: rank 1 could not start")
benchmark.barrier(sync, "start", rank, ranks, timeout=600)
print(json.dumps({"config": "process-per-core", "devices": 1, **{c: {"points_per_s": 10.0 + rank}
                                                                   for c in benchmark.WORKER_CALLS}}))
"""


@pytest.mark.skipif(shutil.which("taskset") is None or not hasattr(os, "sched_getaffinity")
                    or len(os.sched_getaffinity(0)) < 2, reason="needs taskset and 2 cores")
def test_bench_side_by_side_launcher_collects_the_ranks_and_reports_the_one_that_failed(tmp_path, monkeypatch):
    from squealjax import benchmark

    script = tmp_path / "fake_worker.py"
    script.write_text(FAKE_WORKER)
    monkeypatch.setattr(benchmark, "_SELF", [sys.executable, str(script)])
    out = benchmark.run_worker("process-per-core", 1024, 256)
    assert "error" not in out, out
    ranks = len(out["is_stable"]["per_process"])
    assert out["processes"] == ranks >= 2 and out["is_stable"]["points_per_s"] == sum(10.0 + r for r in range(ranks))
    # a rank that dies stops the others, which would wait for it at the barrier, and is the one reported
    monkeypatch.setenv("FAIL", "1")
    t0 = time.perf_counter()
    out = benchmark.run_worker("process-per-core", 1024, 256)
    assert out["error"] == ["rank 1: boom: rank 1 could not start"]
    # a hang guard: rank 0 was stopped, not left to its barrier's 600 s
    assert time.perf_counter() - t0 < 300


def test_bench_timing_repeats_fast_calls_up_to_its_minimum_time(monkeypatch):
    # every row is the best of its steady calls: at least --reps of them, and
    # as many more as --min-time asks for (at most MAX_REPS); reps 0: the first
    from squealjax import benchmark

    def counter(seconds=0.0):
        calls = []

        def fn():
            calls.append(1)
            if seconds:
                time.sleep(seconds)
            return len(calls)

        return fn, calls

    fn, calls = counter()
    out, first, best = benchmark.timed(fn, 3, min_time=0.0)
    assert len(calls) == 4 and out == 4 and 0 <= best <= first + 1.0
    fn, calls = counter()
    benchmark.timed(fn, 3, min_time=1e9)  # a fast call and a long minimum: capped
    assert len(calls) == 1 + benchmark.MAX_REPS
    fn, calls = counter()
    _, first, best = benchmark.timed(fn, 0, min_time=1e9)
    assert len(calls) == 1 and best == first
    # the medians of the steady calls' clocks: a sleeping call takes its wall time, not CPU time
    fn, calls = counter(0.02)
    cpu = {}
    benchmark.timed(fn, 1, min_time=0.05, cpu=cpu)
    assert cpu["wall_s"] >= 0.02 and 0 <= cpu["caller_cpu_s"] <= cpu["process_cpu_s"]
    assert cpu["caller_cpu_s"] < 0.5 * cpu["wall_s"]
    # one microsecond-short call at a time: the caller's CPU must never read
    # above the process's (with the two clocks read side by side it did in
    # 2997 of 3000 such calls, and CI failed on it once)
    fn, calls = counter()
    for _ in range(3000):
        benchmark.timed(fn, 1, min_time=0.0, cpu=cpu)
        assert 0 <= cpu["caller_cpu_s"] <= cpu["process_cpu_s"], cpu

    # where it stops, on a clock that only the calls move: at the first
    # steady call that brings them to min_time (0.25 s calls, exact in binary,
    # and 1 s: the 4th, which reaches it exactly; a `<=` would take a 5th)
    class Clock:
        now = 0.0

        def perf_counter(self):
            return self.now

        def thread_time(self):
            return 0.0

        def process_time(self):
            return 0.0

    clock = Clock()
    monkeypatch.setattr(benchmark, "time", clock)
    calls = []

    def tick():
        calls.append(1)
        clock.now += 0.25

    _, first, best = benchmark.timed(tick, 1, min_time=1.0, cpu=cpu)
    assert len(calls) == 1 + 4 and first == best == cpu["wall_s"] == 0.25


def test_bench_renders_a_result_file_and_rejects_what_is_not_one(tmp_path, capsys):
    from squealjax import benchmark

    latest = Path(__file__).resolve().parents[1] / "benchmarks" / "results" / "latest.json"
    assert benchmark.main(["--render", str(latest)]) == 0  # the committed results, every table
    text = capsys.readouterr().out
    assert "| configuration |" in text and "ceiling" in text and "cache warm" in text
    bad = tmp_path / "bad.json"
    bad.write_text('{"rows": []}')
    with pytest.raises(SystemExit) as exc:
        benchmark.main(["--render", str(bad)])
    assert exc.value.code == 2 and "not a benchmark result file" in capsys.readouterr().err


def test_bench_times_the_symbolic_derivation_and_its_cache(tmp_path, capsys):
    # the derivation's budget (a minute, a second cached) is the benchmark's to
    # measure, not a test's: here only that it runs, and how it is reported
    pytest.importorskip("sympy")
    from squealjax import benchmark

    out = benchmark.symbolic_derivation()
    assert out["from_cache"] == [False, True] and out["derive_s"] > 0 and out["cached_s"] >= 0
    latest = Path(__file__).resolve().parents[1] / "benchmarks" / "results" / "latest.json"
    result = {**json.loads(latest.read_text()), "symbolic": {**out, "derive_s": 1.25, "cached_s": 0.0042}}
    path = tmp_path / "with_symbolic.json"
    path.write_text(json.dumps(result))
    assert benchmark.main(["--render", str(path)]) == 0
    line = "Symbolic derivation of the wobbling disk model from its Lagrangian: 1.25 s, 4.2 ms from the cache"
    assert line in capsys.readouterr().out
    assert "skipped (no sympy)" in benchmark.symbolic_text({"skipped": "no sympy"})
    assert benchmark.symbolic_text(None) == ""


def test_bench_rejects_sizes_below_its_minimum():
    res = invoke("bench", "--points", "10")
    assert res.exit_code == 2
    assert "--points" in res.output and "1024" in res.output


def test_bench_rejects_a_negative_minimum_time(capsys):
    # the CLI's option and benchmarks/bench.py's, each naming the option and the bound
    res = invoke("bench", "--min-time", "-1")
    assert res.exit_code == 2 and "--min-time" in res.output
    from squealjax import benchmark

    with pytest.raises(SystemExit) as exc:
        benchmark.main(["--min-time", "-0.5"])
    assert exc.value.code == 2
    assert "--min-time must be >= 0 seconds, got -0.5" in capsys.readouterr().err


def _help_texts():
    """``(where, text)`` of every help text the CLI shows: each command's
    docstring (or ``help=``) and each of its parameters' ``help``."""
    import typer.main

    group = typer.main.get_command(app)
    yield "squealjax", group.help or ""
    for name, cmd in group.commands.items():
        yield name, cmd.help or ""
        for param in cmd.params:
            yield f"{name} {param.name}", getattr(param, "help", None) or ""


def test_help_shows_every_text_as_written():
    # typer renders help through Rich markup, where "[lo, hi]" or
    # "squealjax[distributed]" is a style tag and vanishes from the screen:
    # the only markup our texts may hold is an escaped bracket, "\\[".
    from rich.text import Text

    lost = [(where, text) for where, text in _help_texts()
            if Text.from_markup(text).plain != text.replace("\\[", "[")]
    assert not lost, f"Rich markup eats part of these help texts (escape '[' as '\\\\['): {lost}"


def test_command_summaries_are_one_line():
    # the command list shows a docstring's first paragraph with its line
    # breaks kept, so a summary wrapped in the source is wrapped mid-sentence there
    import inspect

    wrapped = [where for where, text in _help_texts()
               if " " not in where and "\n" in inspect.cleandoc(text).split("\n\n")[0]]
    assert not wrapped, f"first paragraph of the help spans several lines: {wrapped}"


def test_bench_command_defaults_are_the_benchmark_scripts():
    # `squealjax bench` and benchmarks/bench.py are documented as the same run
    import inspect

    from squealjax import benchmark
    from squealjax.cli import bench_command

    cli = {name: p.default for name, p in inspect.signature(bench_command).parameters.items()}
    script = vars(benchmark.argument_parser().parse_args([]))
    for name in ("points", "critical_points", "sweep_points", "reps", "min_time"):
        assert cli[name] == script[name], (name, cli[name], script[name])


def test_progress_bar_shows_the_file_name_as_written():
    # the label is the output's file name, which may hold brackets
    from squealjax.cli import _ProgressBar

    from rich.progress import BarColumn, MofNCompleteColumn, TimeRemainingColumn

    bar = _ProgressBar(10, "map[v2].h5", quiet=True)._bar
    task = bar.tasks[0]
    assert bar.columns[0].render(task).plain == "map[v2].h5"
    # and the rest of the bar: points done of all, rate, elapsed time and ETA
    kinds = [type(c) for c in bar.columns]
    assert kinds[1:3] == [BarColumn, MofNCompleteColumn] and kinds[-1] is TimeRemainingColumn
