"""The `lmdp` command: output, JSON, exit codes, one-line errors."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys

import numpy as np
import pytest

import lmdp
from lmdp.cli import main


def run(capsys, *argv):
    """Run the command in-process: (exit code, stdout, stderr); argparse exits are caught."""
    try:
        code = main(list(argv))
    except SystemExit as exc:
        code = exc.code
    out = capsys.readouterr()
    return code, out.out, out.err


def test_solve_paper_text(capsys):
    code, out, err = run(capsys, "solve", "paper")
    assert code == 0, err
    for label in ("value of start", "expected steps", "P(reach goal)", "iterations", "seconds"):
        assert label in out


def test_solve_json_matches_library(capsys):
    code, out, _ = run(capsys, "solve", "paper", "--json")
    assert code == 0
    rep = json.loads(out)
    grid = lmdp.GridWorld.named("paper")
    sol = lmdp.solve(grid.to_lmdp())
    assert rep["value_of_start"] == pytest.approx(sol.V[grid.start], rel=1e-9)
    assert rep["probability_of_goal"] == pytest.approx(1.0, abs=1e-9)
    assert rep["expected_steps"] > 0 and np.isfinite(rep["expected_steps"])
    assert rep["converged"] is True


@pytest.mark.parametrize("method", ["direct", "stable", "newton"])
def test_solve_methods_agree(capsys, method):
    code, out, _ = run(capsys, "solve", "paper", "--json", "--method", method)
    assert code == 0
    ref = lmdp.solve(lmdp.GridWorld.named("paper").to_lmdp(), method="newton")
    assert json.loads(out)["value_of_start"] == pytest.approx(ref.V[lmdp.GridWorld.named("paper").start], rel=1e-8)


def test_show_draws_path(capsys):
    code, out, _ = run(capsys, "show", "paper")
    assert code == 0
    assert "reaches the goal" in out and "does not" not in out
    assert "*" in out


def test_map_file(tmp_path, capsys):
    f = tmp_path / "m.txt"
    f.write_text("X..\n.#.\n..$\n", encoding="utf-8")
    code, out, _ = run(capsys, "solve", str(f), "--json")
    assert code == 0
    assert json.loads(out)["n_states"] == 8


@pytest.mark.parametrize(
    "argv, needle",
    [
        (["solve", "no-such-map"], "neither a map file nor a built-in map"),
        (["solve", "missing/file.txt"], "missing/file.txt"),
        (["solve", "paper", "--method", "bogus"], "invalid choice"),
        (["solve", "paper", "--tol", "-1"], "tol"),
    ],
)
def test_bad_input_one_line_exit_2(capsys, argv, needle):
    code, _, err = run(capsys, *argv)
    assert code == 2
    assert needle in err
    assert len(err.strip().splitlines()) == 1
    assert "Traceback" not in err


def test_bad_map_names_location(tmp_path, capsys):
    f = tmp_path / "bad.txt"
    f.write_text("X..\n.q.\n..$\n", encoding="utf-8")
    code, _, err = run(capsys, "solve", str(f))
    assert code == 2
    assert f"{f}:2:2" in err and "'q'" in err


@pytest.mark.slow
def test_help_on_every_command():
    for argv in (["--help"], ["solve", "--help"], ["show", "--help"]):
        proc = subprocess.run([sys.executable, "-m", "lmdp.cli", *argv], capture_output=True, text=True)
        assert proc.returncode == 0 and "usage:" in proc.stdout


@pytest.mark.slow
def test_console_script_exit_code():
    proc = subprocess.run([sys.executable, "-m", "lmdp.cli", "solve", "nope"], capture_output=True, text=True)
    assert proc.returncode == 2
    assert proc.stderr.count("\n") == 1 and "Traceback" not in proc.stderr


def test_learn_q_json(capsys):
    code, out, err = run(capsys, "learn", "paper", "--agent", "q", "--episodes", "2500", "--seed", "0", "--json")
    assert code == 0, err
    rep = json.loads(out)
    assert rep["agent"] == "q" and rep["episodes"] == 2500
    assert rep["greedy_value_of_start"] == pytest.approx(rep["optimal_value_of_start"])
    assert rep["reaches_goal"] is True


def test_learn_q_same_seed_same_report(capsys):
    a = run(capsys, "learn", "paper", "--episodes", "200", "--seed", "4", "--json")[1]
    b = run(capsys, "learn", "paper", "--episodes", "200", "--seed", "4", "--json")[1]
    strip = lambda s: {k: v for k, v in json.loads(s).items() if k != "seconds"}  # noqa: E731
    assert strip(a) == strip(b)


@pytest.mark.parametrize(
    "argv, needle",
    [
        (["learn", "paper", "--episodes", "0"], "--episodes"),
        (["learn", "paper", "--agent", "maxq"], "Taxi"),
        (["learn", "paper", "--agent", "sarsa"], "invalid choice"),
    ],
)
def test_learn_bad_input(capsys, argv, needle):
    code, _, err = run(capsys, *argv)
    assert code == 2 and needle in err and len(err.strip().splitlines()) == 1


def test_learn_z_json(capsys):
    code, out, err = run(capsys, "learn", "paper", "--agent", "z", "--samples", "60000", "--seed", "0", "--json")
    assert code == 0, err
    rep = json.loads(out)
    assert rep["agent"] == "z" and rep["samples"] == 60000 and rep["sampling"] == "greedy"
    assert rep["relative_error_at_start"] < 0.05  # greedy Z-learning: under 1% after ~10k samples here


@pytest.mark.parametrize("agent, optimal_share", [("maxq", 0.98), ("q", 0.5)])
def test_learn_taxi(capsys, agent, optimal_share):
    code, out, err = run(capsys, "learn", "taxi", "--agent", agent, "--episodes", "1000", "--seed", "0", "--json")
    assert code == 0, err
    rep = json.loads(out)
    assert rep["optimal_mean_return"] == pytest.approx(7.93, abs=0.01)
    assert rep["starts_where_greedy_is_optimal"] >= optimal_share  # measured: 1.0 (maxq), 0.90 (flat q)
    assert rep["greedy_mean_return"] <= rep["optimal_mean_return"] + 1e-9


def test_json_is_strict_when_the_goal_is_unreachable(tmp_path, capsys):
    f = tmp_path / "walled.txt"
    f.write_text("X#$\n", encoding="utf-8")
    code, out, _ = run(capsys, "solve", str(f), "--json")
    assert code == 0
    rep = json.loads(out, parse_constant=lambda c: pytest.fail(f"non-standard JSON constant {c}"))
    assert rep["value_of_start"] is None and rep["probability_of_goal"] == 0.0


def test_negative_seed_is_named(capsys):
    code, _, err = run(capsys, "learn", "paper", "--seed", "-1")
    assert code == 2 and "--seed" in err and len(err.strip().splitlines()) == 1


# ---------------------------------------------------------------------------- lmdp plot
PLOT_KINDS = ("value", "desirability", "policy", "trajectories", "learning", "convergence", "hierarchy")


@pytest.mark.parametrize("kind", PLOT_KINDS)
def test_plot_every_kind_writes_a_png(tmp_path, capsys, kind):
    pytest.importorskip("matplotlib")
    out = tmp_path / "tmp" / "x.png"
    extra = ["--episodes", "200", "--samples", "3"] if kind == "learning" else []
    code, stdout, err = run(capsys, "plot", kind, "paper", "--out", str(out), *extra)
    assert code == 0, err
    assert stdout.strip() == str(out)
    data = out.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000
    assert [p.name for p in out.parent.iterdir()] == ["x.png"]  # no temporary file left behind


@pytest.mark.parametrize("suffix, magic", [(".pdf", b"%PDF"), (".svg", b"<?xml")])
def test_plot_format_follows_the_suffix(tmp_path, capsys, suffix, magic):
    pytest.importorskip("matplotlib")
    out = tmp_path / f"v{suffix}"
    code, _, err = run(capsys, "plot", "value", "tiny", "--out", str(out))
    assert code == 0, err
    assert out.read_bytes()[: len(magic)] == magic


@pytest.mark.parametrize(
    "argv, needle",
    [
        (["plot", "value", "paper", "--out", "x.jpg"], "unsupported figure format '.jpg'"),
        (["plot", "value", "paper", "--out", "x"], "unsupported figure format"),
        (["plot", "heat", "paper", "--out", "x.png"], "invalid choice"),
        (["plot", "value", "paper"], "--out"),
        (["plot", "trajectories", "paper", "--out", "x.png", "--samples", "0"], "--samples"),
        (["plot", "convergence", "paper", "--out", "x.png", "--method", "direct"], "no iterations"),
        (["plot", "value", "nope", "--out", "x.png"], "neither a map file nor a built-in map"),
    ],
)
def test_plot_bad_input_one_line_exit_2(tmp_path, monkeypatch, capsys, argv, needle):
    pytest.importorskip("matplotlib")
    monkeypatch.chdir(tmp_path)
    code, _, err = run(capsys, *argv)
    assert code == 2 and needle in err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert not any(tmp_path.iterdir())


def test_plot_needs_a_start_for_trajectories(tmp_path, capsys):
    pytest.importorskip("matplotlib")
    f = tmp_path / "nostart.txt"
    f.write_text("...\n.O.\n..$\n", encoding="utf-8")
    code, _, err = run(capsys, "plot", "trajectories", str(f), "--out", str(tmp_path / "t.png"))
    assert code == 2 and "no start cell" in err
    code, _, err = run(capsys, "plot", "hierarchy", str(f), "--out", str(tmp_path / "h.png"))
    assert code == 0, err


def test_plot_without_matplotlib_names_the_extra(tmp_path, monkeypatch, capsys):
    for name in [m for m in sys.modules if m == "matplotlib" or m.startswith("matplotlib.")]:
        monkeypatch.delitem(sys.modules, name)
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # import matplotlib -> ImportError
    code, _, err = run(capsys, "plot", "value", "tiny", "--out", str(tmp_path / "v.png"))
    assert code == 2
    assert "pip install lmdp[plot]" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "v.png").exists()


# ---------------------------------------------------------------- basis, scale-out, progress
def test_basis_presolves_saves_and_reloads(capsys, tmp_path):
    out = tmp_path / "paper_basis.npz"
    code, text, err = run(capsys, "basis", "paper", "--out", str(out), "--json")
    assert code == 0, err
    rep = json.loads(text)
    assert rep["tasks"] == lmdp.GridWorld.named("paper").to_lmdp().T.size and rep["converged"]
    mt = lmdp.load(out)
    ref = lmdp.MultitaskLMDP(lmdp.presolve(lmdp.GridWorld.named("paper").to_lmdp()))
    np.testing.assert_allclose(mt.log_Z_N, ref.log_Z_N, rtol=1e-9)
    assert err == ""  # stderr is not a terminal here: no progress bar


def test_basis_errors_are_one_line(capsys, tmp_path):
    code, _, err = run(capsys, "basis", "paper", "--out", str(tmp_path / "b.txt"))
    assert code == 2 and ".npz" in err and len(err.strip().splitlines()) == 1
    code, _, err = run(capsys, "basis", "paper", "--out", str(tmp_path / "b.npz"), "--workers", "2",
                       "--scheduler", "tcp://127.0.0.1:1")
    assert code == 2 and "not allowed" in err
    code, _, err = run(capsys, "basis", "paper", "--out", str(tmp_path / "b.npz"), "--margin", "-3")
    assert code == 2 and "margin" in err and len(err.strip().splitlines()) == 1


def test_progress_bar_draws_only_on_a_terminal(monkeypatch, capsys):
    from lmdp._progress import progress_bar

    with progress_bar("x") as bar:  # pytest's stderr is not a TTY
        bar(1, 2)
    assert capsys.readouterr().err == ""
    monkeypatch.setattr(sys.stderr, "isatty", lambda: True, raising=False)
    with progress_bar("presolve", quiet=True) as bar:
        bar(1, 2)
    assert capsys.readouterr().err == ""
    with progress_bar("presolve", unit="block") as bar:
        bar(1, 2)
        bar(2, 2)
    assert "presolve" in capsys.readouterr().err
    with progress_bar("paper experiment", unit="run") as bar:  # the library's callback protocol
        for done in (1, 2, 3):
            bar(lmdp.Progress("paper", done, 3, detail="LMDP"))
    err = capsys.readouterr().err
    assert "paper experiment" in err and "LMDP" in err


@pytest.mark.slow
@pytest.mark.skipif(importlib.util.find_spec("distributed") is None, reason="needs lmdp[dask]")
def test_run_hlmdp_on_a_local_cluster(capsys):
    code, out, err = run(capsys, "run", "paper", "--agent", "hlmdp", "--workers", "2")
    assert code == 0, err
    assert "reaches the goal" in out


def test_sweep_writes_a_tidy_csv(capsys, tmp_path):
    import csv

    out = tmp_path / "runs.csv"
    code, text, err = run(capsys, "sweep", "--maps", "paper,tiny", "--temperatures", "1,2", "--seeds", "0-1,5",
                          "--agents", "lmdp,q", "--episodes", "200", "--out", str(out))
    assert code == 0, err
    rows = list(csv.DictReader(out.open()))
    assert len(rows) == 2 * 2 * 3 * 2 and "wrote 24 runs (0 failed)" in text
    assert [r["seed"] for r in rows[:6]] == ["0", "0", "1", "1", "5", "5"]
    assert {r["agent"] for r in rows} == {"lmdp", "q"} and {r["temperature"] for r in rows} == {"1.0", "2.0"}


@pytest.mark.parametrize("argv, needle", [
    (["--seeds", "3-1"], "increasing"),
    (["--seeds", "a"], "0-9"),
    (["--temperatures", "1,x"], "numbers"),
    (["--agents", "foo"], "unknown agent"),
    (["--maps", "nowhere"], "neither a map file"),
])
def test_sweep_bad_input_one_line_exit_2(capsys, tmp_path, argv, needle):
    code, _, err = run(capsys, "sweep", *argv, "--out", str(tmp_path / "x.csv"))
    assert code == 2 and needle in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "x.csv").exists()


def test_run_refuses_a_cluster_it_would_not_use(capsys):
    code, _, err = run(capsys, "run", "paper", "--agent", "lmdp", "--workers", "2")
    assert code == 2 and "--agent hlmdp" in err


@pytest.mark.parametrize("argv", [
    ["sweep", "--agents", "lmdp", "--out", "{d}"],
    ["sweep", "--agents", "lmdp", "--out", "{f}/s.csv"],
    ["basis", "paper", "--out", "{f}/b.npz"],
    ["plot", "value", "paper", "--out", "{f}/v.png"],
])
def test_an_output_that_cannot_be_written_is_refused_before_the_work(capsys, tmp_path, argv):
    (tmp_path / "d.csv").mkdir()
    (tmp_path / "afile").write_text("x")
    argv = [a.format(d=tmp_path / "d.csv", f=tmp_path / "afile") for a in argv]
    code, out, err = run(capsys, *argv)
    assert code == 2 and ("folder" in err) and len(err.strip().splitlines()) == 1 and out == ""


@pytest.mark.parametrize("argv", [
    ["learn", "paper", "--episodes", "1000000000000", "--quiet"],
    ["learn", "paper", "--episodes", "99999999999999999999999", "--quiet"],
    ["run", "paper", "--max-steps", "-1"],
    ["run", "paper", "--agent", "hlmdp", "--max-steps", "-1"],
    ["paper", "--runs", "0", "--out", "never"],
])
def test_bad_counts_are_one_line_errors_before_the_work(capsys, argv):
    code, out, err = run(capsys, *argv)
    assert code == 2 and out == "" and len(err.strip().splitlines()) == 1
    assert "must be an integer from" in err and "dimension" not in err


@pytest.mark.parametrize("value", ["1e308", "inf", "nan", "0", "-1", "x"])
def test_a_temperature_that_loses_the_rewards_is_one_line_error(capsys, value):
    code, out, err = run(capsys, "solve", "paper", "--temperature", value)
    assert code == 2 and out == "" and len(err.strip().splitlines()) == 1
    assert "temperature" in err and "Warning" not in err


def test_huge_counts_are_one_line_errors(capsys):
    code, _, err = run(capsys, "sweep", "--seeds", "0-99999999999999", "--out", "x.csv")
    assert code == 2 and "at most" in err


def _wait_for_library(pid: int, name: str, timeout: float = 60.0) -> None:
    """Wait until the process has mapped a shared library whose path contains ``name``."""
    import time

    end = time.monotonic() + timeout
    while time.monotonic() < end:
        try:
            with open(f"/proc/{pid}/maps") as f:
                if name in f.read():
                    return
        except OSError:
            return
        time.sleep(0.002)


@pytest.mark.slow
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc/PID/maps")
@pytest.mark.parametrize("phase", ["importing numpy", "importing numba", "working"])
def test_ctrl_c_at_any_time_is_one_line_and_exit_130(phase):
    """A SIGINT while numpy, scipy and numba import (the first second or so) or while the work
    runs: always exit code 130 and one line on stderr, never a traceback."""
    import signal
    import time

    # as from a terminal: SIGINT not ignored, even when pytest itself was started with it ignored
    proc = subprocess.Popen([sys.executable, "-m", "lmdp", "learn", "paper", "--episodes", "50000000", "--quiet"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    if phase == "importing numpy":
        _wait_for_library(proc.pid, "_multiarray_umath")
    else:
        _wait_for_library(proc.pid, "numba")
        time.sleep(1.5 if phase == "working" else 0.0)
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, (proc.returncode, err)
    assert err == "lmdp: interrupted\n" and out == ""


@pytest.mark.slow
def test_python_m_lmdp_is_the_command():
    proc = subprocess.run([sys.executable, "-m", "lmdp", "--version"], capture_output=True, text=True)
    assert proc.returncode == 0 and proc.stdout.startswith("lmdp ")


def test_a_type_error_of_the_library_is_a_one_line_error(capsys, monkeypatch):
    """The library raises TypeError for an argument of the wrong type: the command reports it
    as it reports a ValueError, in one line with exit code 2."""
    import importlib

    solve_module = importlib.import_module("lmdp.solve")

    def wrong(model, **kw):
        raise TypeError("model must be an lmdp.LMDP, got str")

    monkeypatch.setattr(solve_module, "solve", wrong)
    code, out, err = run(capsys, "solve", "paper")
    assert code == 2 and out == ""
    assert err == "lmdp: error: model must be an lmdp.LMDP, got str\n"


def test_solve_warns_when_the_solver_did_not_converge(capsys, monkeypatch):
    import importlib

    solve_module = importlib.import_module("lmdp.solve")
    real = solve_module.solve
    monkeypatch.setattr(solve_module, "solve", lambda model, **kw: real(model, max_iter=3, **kw))
    code, out, err = run(capsys, "solve", "X" + "." * 300 + "$", "--temperature", "1e4", "--method", "stable")
    assert code == 0 and "value of start" in out
    assert err.startswith("lmdp: warning: the stable solver did not converge") and len(err.splitlines()) == 1


def test_solve_keeps_the_values_when_a_secondary_statistic_fails(capsys, monkeypatch):
    from lmdp.solve import Solution

    def fail(self):
        raise ValueError("the absorbing-chain system is singular")

    monkeypatch.setattr(Solution, "expected_steps", fail)
    code, out, err = run(capsys, "solve", "paper")
    assert code == 0 and "value of start" in out and "expected steps    nan" in out
    assert "expected steps and P(reach goal) not computed" in err


def test_solve_at_a_temperature_where_the_walk_mixes_slowly(capsys, tmp_path):
    f = tmp_path / "corr.txt"
    f.write_text("X" + "." * 4998 + "$\n")
    code, out, err = run(capsys, "solve", str(f), "--temperature", "10000", "--json")
    assert code == 0 and err == "", err
    rep = json.loads(out)
    assert rep["converged"] and rep["value_of_start"] == pytest.approx(-858950.3756, rel=1e-9)
    assert rep["expected_steps"] > 1e5 and rep["probability_of_goal"] == pytest.approx(1.0)


@pytest.mark.skipif(not __import__("os").path.isdir("/sys"), reason="Linux /sys")
def test_an_unwritable_output_is_named_as_given(capsys):
    code, out, err = run(capsys, "basis", "tiny", "--out", "/sys/x.npz", "--quiet")
    assert code == 2 and out == "" and len(err.strip().splitlines()) == 1
    assert "/sys" in err and ".tmp" not in err and ".x.npz" not in err


def test_shared_options_are_defined_once():
    """--seed, --quiet, --json and --temperature mean the same in every subcommand (one parent parser each)."""
    from lmdp.cli import build_parser

    parser = build_parser()
    commands = parser._subparsers._group_actions[0].choices
    seen: dict[str, set] = {}
    for name, sub in commands.items():
        for action in sub._actions:
            for flag in set(action.option_strings) & {"--seed", "--quiet", "--json", "--temperature"}:
                seen.setdefault(flag, set()).add((action.help, action.default, action.type))
                seen.setdefault(flag + " commands", set()).add(name)
    for flag in ("--seed", "--quiet", "--json", "--temperature"):
        assert len(seen[flag]) == 1, flag
    assert seen["--seed commands"] == {"learn", "paper", "run", "plot"}
    assert seen["--quiet commands"] == {"learn", "paper", "basis", "sweep"}
    args = parser.parse_args(["plot", "value", "tiny", "--out", "x.png", "--seed", "3", "--temperature", "2"])
    assert (args.kind, args.map, args.seed, args.temperature) == ("value", "tiny", 3, 2.0)


# ---------------------------------------------------------------------------- run on a changing map
@pytest.mark.parametrize("agent", ["lmdp", "hlmdp", "q"])
def test_run_replans_at_each_scheduled_change(capsys, agent):
    code, out, err = run(capsys, "run", "detour", "--agent", agent, "--episodes", "300")
    assert code == 0, err
    lines = out.splitlines()
    assert lines[0] == "[the map as drawn]" and "[after the change at step 5: 1,3 -> #]" in lines
    after = lines[lines.index("[after the change at step 5: 1,3 -> #]") + 1:][:8]
    assert after[1] == ".########." or after[1] == "*########."  # the wall is drawn on the second map
    summary = lines[-1]
    assert summary.startswith(f"{agent}: ") and "reaches the goal" in summary and "1 change of the map" in summary
    assert "re-planned 1 time" in summary


def test_run_draws_the_detour_figure(capsys, tmp_path):
    pytest.importorskip("matplotlib")
    out_file = tmp_path / "detour.png"
    code, out, err = run(capsys, "run", "detour", "--out", str(out_file))
    assert code == 0, err
    assert out_file.stat().st_size > 0 and out.splitlines()[-1] == str(out_file)
    code, out, err = run(capsys, "run", "detour", "--out", str(tmp_path / "detour.txt"))
    assert code == 2 and "unsupported figure format '.txt'" in err


def test_run_without_a_schedule_is_unchanged(capsys):
    code, out, err = run(capsys, "run", "tiny")
    assert code == 0 and "change" not in out and out.splitlines()[-1].startswith("lmdp: ")


def test_run_uses_the_replan_function(capsys, monkeypatch):
    """Every re-plan of `lmdp run` goes through lmdp._replan.replan (lmdp.resolve after the first plan)."""
    import lmdp._replan as rp

    calls = []
    real = rp.replan

    def spy(previous, before, after, **kw):
        calls.append((previous is None, None if before is None else before.n_states, after.n_states))
        return real(previous, before, after, **kw)

    monkeypatch.setattr(rp, "replan", spy)
    code, out, err = run(capsys, "run", "detour")
    assert code == 0 and calls == [(True, None, 38), (False, 38, 37)]
