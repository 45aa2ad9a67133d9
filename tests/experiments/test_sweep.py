"""Experiment sweeps: the grid of runs, one row per run, tidy CSV/Parquet tables, and Dask."""

from __future__ import annotations

import csv
import math
import os
import subprocess
import sys

import numpy as np
import pytest

import lmdp.experiments.sweep as sw
from lmdp.domains import GridWorld
from lmdp.experiments.sweep import (AGENTS, COLUMNS, Run, SweepError, map_label, plan, run_one, sweep, table_format,
                                    write_table)
from lmdp.hierarchy import HierarchicalLMDP
from lmdp.learning.qlearning import q_learning
from lmdp.solve import solve

EPISODES = 60  # Q-learning episodes: enough to run, not to learn well; tests are about the plumbing
NO_SUBTASKS = "X$\n"  # the map whose hlmdp runs fail (with the fixture hlmdp_fails)


@pytest.fixture
def hlmdp_fails(monkeypatch):
    """Runs of the hlmdp agent on NO_SUBTASKS raise. That map once did by itself (no state to place
    a subtask on); every map the flat LMDP accepts builds a hierarchy now, so the failure is made here."""
    real = sw._path_of

    def path_of(grid, spec):
        if spec.agent == "hlmdp" and spec.map == NO_SUBTASKS:
            raise ValueError("a layer needs at least one subtask site")
        return real(grid, spec)

    monkeypatch.setattr(sw, "_path_of", path_of)


def without_seconds(rows):
    return [{k: v for k, v in r.items() if k != "seconds"} for r in rows]


@pytest.fixture(scope="module")
def serial_rows():
    return sweep(["tiny", "paper"], [1.0, 2.0], [0, 1, 2], AGENTS, episodes=EPISODES)


# ---------------------------------------------------------------------------- the grid of runs
def test_plan_is_the_product_in_a_stable_order():
    runs = plan(["paper", "tiny"], [1, 2.5], range(3), ["q", "lmdp"], episodes=7, max_steps=99)
    assert len(runs) == 2 * 2 * 3 * 2
    expected = [(m, t, s, a) for m in ("paper", "tiny") for t in (1.0, 2.5) for s in range(3) for a in ("q", "lmdp")]
    assert [(r.map, r.temperature, r.seed, r.agent) for r in runs] == expected
    assert all(r.episodes == 7 and r.max_steps == 99 for r in runs)
    assert all(isinstance(r.temperature, float) and type(r.seed) is int for r in runs)
    assert runs[0].text == GridWorld.named("paper").to_text()  # each map read once, here


def test_serial_sweep_has_one_row_per_run_in_plan_order(serial_rows):
    specs = plan(["tiny", "paper"], [1.0, 2.0], [0, 1, 2], AGENTS)
    assert len(serial_rows) == len(specs) == 2 * 2 * 3 * 3
    assert [(r["map"], r["temperature"], r["seed"], r["agent"]) for r in serial_rows] == \
        [(s.map, s.temperature, s.seed, s.agent) for s in specs]
    for r in serial_rows:
        assert tuple(r) == COLUMNS
        assert r["error"] is None
        assert r["states"] == {"tiny": 9, "paper": 165}[r["map"]]
        assert type(r["reached_goal"]) is bool and type(r["steps"]) is int and type(r["return"]) is float
        assert r["seconds"] > 0
    for r in serial_rows:
        if r["agent"] != "q":  # the optimal LMDP and the hierarchy reach the goal on both maps
            assert r["reached_goal"] and r["return"] == 10 - r["steps"]


def test_the_same_spec_gives_the_same_row(serial_rows):
    again = sweep(["tiny", "paper"], [1.0, 2.0], [0, 1, 2], AGENTS, episodes=EPISODES)
    assert without_seconds(again) == without_seconds(serial_rows)
    lmdp_paper = [r["steps"] for r in serial_rows if r["map"] == "paper" and r["agent"] == "lmdp"]
    assert len(set(lmdp_paper)) > 1  # seeds matter


def test_rows_measure_the_runs_as_the_library_does():
    for t, seed in ((1.0, 3), (2.0, 4)):
        g = GridWorld.named("paper", temperature=t)
        rewards = g.to_lmdp().rewards
        path = solve(g.to_lmdp()).sample(g.start, rng=seed)
        row = run_one(Run("paper", t, seed, "lmdp"))
        assert (row["steps"], row["return"], row["reached_goal"]) == \
            (len(path) - 1, float(rewards[path].sum()), bool(path[-1] in g.goals))
        h = HierarchicalLMDP.from_grid(g).presolve().run(rng=seed)
        row = run_one(Run("paper", t, seed, "hlmdp"))
        assert (row["steps"], row["return"], row["reached_goal"]) == (h.steps, h.total_reward, h.reached_goal)
    g = GridWorld.named("paper")
    q = q_learning(g, episodes=300, rng=5)
    row = run_one(Run("paper", 1.0, 5, "q", episodes=300))
    assert row["steps"] == len(q.greedy_path) - 1
    assert row["return"] == float(g.to_lmdp().rewards[q.greedy_path].sum())
    assert row["reached_goal"] == bool(q.greedy_path[-1] in g.goals)


def test_temperature_reaches_the_lmdp():
    rows = sweep("paper", [0.5, 4.0], seeds=range(5), agents="lmdp")
    cold = np.mean([r["steps"] for r in rows if r["temperature"] == 0.5])
    hot = np.mean([r["steps"] for r in rows if r["temperature"] == 4.0])
    assert cold < hot  # a hotter LMDP wanders more


def test_maps_by_file_and_by_text(tmp_path):
    f = tmp_path / "corner.txt"
    f.write_text("; a corner\nX..\n..$\n")
    text = "X.\n.$\n"
    rows = sweep([str(f), text], seeds=[0], agents=["lmdp"])
    assert [r["map"] for r in rows] == [str(f), map_label(text)]
    assert map_label(text).startswith("text:") and rows[1]["states"] == 4
    assert all(r["reached_goal"] for r in rows)
    runs = plan([str(f)], agents="lmdp")
    f.unlink()  # the runs carry the map's text: workers need not see the file
    assert run_one(runs[0])["error"] is None


# ---------------------------------------------------------------------------- runs that fail
def test_a_failing_run_is_an_error_row_and_the_sweep_goes_on(hlmdp_fails):
    rows = sweep([NO_SUBTASKS, "tiny"], seeds=[0], agents=["hlmdp", "lmdp"])
    bad, ok = rows[0], rows[1:]
    assert bad["agent"] == "hlmdp" and bad["error"] == "ValueError: a layer needs at least one subtask site"
    assert bad["states"] == 2 and bad["reached_goal"] is None and bad["return"] is None and bad["steps"] is None
    assert bad["seconds"] >= 0 and tuple(bad) == COLUMNS
    assert all(r["error"] is None and r["reached_goal"] for r in ok)


def test_any_exception_of_a_run_is_recorded(monkeypatch):
    def boom(grid, spec):
        if spec.seed == 1:
            raise RuntimeError("boom")
        return real(grid, spec)

    real = sw._path_of
    monkeypatch.setattr(sw, "_path_of", boom)
    rows = sweep("tiny", seeds=[0, 1, 2], agents="lmdp")
    assert [r["error"] for r in rows] == [None, "RuntimeError: boom", None]


def test_a_map_that_does_not_load_when_run_is_an_error_row(tmp_path):
    f = tmp_path / "m.txt"
    f.write_text("X?$\n")
    row = run_one(Run(str(f), 1.0, 0, "lmdp"))
    assert row["states"] is None and row["error"].startswith("MapError:") and "'?'" in row["error"]


# ---------------------------------------------------------------------------- inputs
@pytest.mark.parametrize("kwargs, match", [
    (dict(maps=[]), "maps is empty"),
    (dict(temperatures=[]), "temperatures is empty"),
    (dict(seeds=[]), "seeds is empty"),
    (dict(agents=[]), "agents is empty"),
    (dict(agents=["lmdp", "z"]), "unknown agent 'z'"),
    (dict(temperatures=[1.0, 0.0]), "positive"),
    (dict(temperatures=[-1.0]), "positive"),
    (dict(temperatures=[math.inf]), "positive finite"),
    (dict(temperatures=[math.nan]), "positive finite"),
    (dict(temperatures=["1"]), "positive"),
    (dict(seeds=[-1]), "non-negative integers"),
    (dict(seeds=[1.5]), "non-negative integers"),
    (dict(seeds=[True]), "non-negative integers"),
    (dict(seeds=[0, 0]), "lists 0 twice"),
    (dict(maps=["tiny", "tiny"]), "lists 'tiny' twice"),
    (dict(maps=["nowhere"]), "neither a map file nor a built-in map"),
    (dict(maps=["tiny", ""]), "non-empty strings"),
    (dict(maps=[3]), "non-empty strings"),
    (dict(maps=["..$\n"]), "no start cell"),
    (dict(maps=["X..\n"]), "no goal"),
    (dict(episodes=0), "episodes must be a positive integer"),
    (dict(max_steps=2.5), "max_steps must be a positive integer"),
])
def test_inputs_are_checked_before_any_run(monkeypatch, kwargs, match):
    monkeypatch.setattr(sw, "run_one", lambda spec: pytest.fail("a run started"))
    args = dict(maps=["tiny"], temperatures=[1.0], seeds=[0], agents=["lmdp"]) | kwargs
    with pytest.raises(ValueError, match=match):
        sweep(**args)


def test_a_missing_map_file_is_an_input_error(monkeypatch, tmp_path):
    monkeypatch.setattr(sw, "run_one", lambda spec: pytest.fail("a run started"))
    with pytest.raises(FileNotFoundError, match="map file not found"):
        sweep(["tiny", str(tmp_path / "no.txt")])


def test_run_fields_are_checked():
    with pytest.raises(ValueError, match="unknown agent"):
        Run("tiny", 1.0, 0, "maxq")
    with pytest.raises(ValueError, match="positive"):
        Run("tiny", 0, 0, "lmdp")
    with pytest.raises(ValueError, match="non-negative"):
        Run("tiny", 1.0, -2, "lmdp")
    with pytest.raises(TypeError, match="map must be a str"):
        Run(None, 1.0, 0, "lmdp")
    assert Run("tiny", 1, np.int64(3), "q") == Run("tiny", 1.0, 3, "q")
    assert "seed=3" in Run("tiny", 1, 3, "q").describe()


def test_a_bad_output_is_refused_before_any_run(monkeypatch, tmp_path):
    monkeypatch.setattr(sw, "run_one", lambda spec: pytest.fail("a run started"))
    with pytest.raises(ValueError, match=r"runs\.json.*use \.csv or \.parquet"):
        sweep("tiny", out=tmp_path / "runs.json")
    with pytest.raises(ValueError, match="no suffix"):
        sweep("tiny", out=tmp_path / "runs")
    with pytest.raises(TypeError, match="callback"):
        sweep("tiny", callback=3)


def test_the_callback_counts_the_runs():
    calls = []
    sweep("tiny", seeds=[0, 1], agents=["lmdp", "hlmdp"], callback=calls.append)
    assert [(p.stage, p.done, p.total) for p in calls] == [("sweep", d, 4) for d in (1, 2, 3, 4)]
    old = []
    with pytest.warns(DeprecationWarning, match="two arguments is deprecated"):
        sweep("tiny", seeds=[0, 1], agents=["lmdp"], callback=lambda d, t: old.append((d, t)))
    assert old == [(1, 2), (2, 2)]


@pytest.mark.slow
def test_a_serial_sweep_imports_nothing_of_dask(tmp_path):
    code = ("import sys\n"
            "from lmdp.experiments.sweep import sweep\n"
            f"sweep(['tiny'], [1.0], [0], ['lmdp', 'hlmdp', 'q'], episodes=10, out={str(tmp_path / 'r.csv')!r})\n"
            "bad = [k for k in sys.modules if k.split('.')[0] in ('dask', 'distributed')]\n"
            "assert not bad, bad\n")
    subprocess.run([sys.executable, "-c", code], check=True)


# ---------------------------------------------------------------------------- tables
def read_csv(path):
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        assert tuple(reader.fieldnames) == COLUMNS
        rows = list(reader)

    def value(col, text):
        if text == "":
            return None
        if col in ("states", "seed", "steps"):
            return int(text)
        if col in ("temperature", "return", "seconds"):
            return float(text)
        if col == "reached_goal":
            return {"True": True, "False": False}[text]
        return text

    return [{c: value(c, r[c]) for c in COLUMNS} for r in rows]


def test_csv_round_trip(tmp_path, serial_rows, hlmdp_fails):
    rows = serial_rows + sweep([NO_SUBTASKS], agents=["hlmdp"])  # an error row: missing values
    rows[0] = dict(rows[0], **{"return": -math.inf})  # a path into a hole
    path = write_table(rows, tmp_path / "runs.csv")
    assert path == tmp_path / "runs.csv"
    assert read_csv(path) == rows  # floats round-trip exactly
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


def test_sweep_writes_the_table_when_done(tmp_path):
    rows = sweep("tiny", seeds=[0, 1], agents=["lmdp"], out=tmp_path / "sub" / "runs.csv")
    assert read_csv(tmp_path / "sub" / "runs.csv") == rows


def test_parquet_round_trip(tmp_path, serial_rows, hlmdp_fails):
    pq = pytest.importorskip("pyarrow.parquet")
    rows = serial_rows + sweep([NO_SUBTASKS], agents=["hlmdp"])
    write_table(rows, tmp_path / "runs.parquet")
    table = pq.read_table(tmp_path / "runs.parquet")
    assert tuple(table.column_names) == COLUMNS
    assert {f.name: str(f.type) for f in table.schema} == {
        "map": "string", "states": "int64", "temperature": "double", "seed": "int64", "agent": "string",
        "reached_goal": "bool", "return": "double", "steps": "int64", "seconds": "double", "error": "string"}
    assert table.to_pylist() == rows


def test_an_empty_table_has_its_header(tmp_path):
    write_table([], tmp_path / "none.csv")
    assert (tmp_path / "none.csv").read_text() == ",".join(COLUMNS) + "\n"


def test_parquet_without_pyarrow_says_what_to_install(monkeypatch, tmp_path):
    monkeypatch.setitem(sys.modules, "pyarrow", None)
    monkeypatch.setitem(sys.modules, "pyarrow.parquet", None)
    with pytest.raises(ImportError, match=r"pip install 'lmdp\[parquet\]'"):
        table_format(tmp_path / "runs.parquet")
    with pytest.raises(ImportError, match=r"pip install 'lmdp\[parquet\]'"):
        write_table([], tmp_path / "runs.parquet")
    assert not (tmp_path / "runs.parquet").exists()


def test_table_paths_and_rows_are_checked(tmp_path):
    assert table_format("a/b.CSV") == "csv"
    with pytest.raises(ValueError, match=r"runs\.txt: cannot write a table with '\.txt'; use \.csv or \.parquet"):
        write_table([], tmp_path / "runs.txt")
    with pytest.raises(ValueError, match="row 0 is not a sweep row"):
        write_table([{"map": "tiny"}], tmp_path / "runs.csv")
    assert not list(tmp_path.iterdir())


def test_a_failed_write_leaves_the_old_table_whole(monkeypatch, tmp_path, serial_rows):
    path = tmp_path / "runs.csv"
    path.write_text("old table\n")

    def no_rename(src, dst):
        raise OSError("disk gone")

    monkeypatch.setattr(os, "replace", no_rename)
    with pytest.raises(OSError, match="disk gone"):
        write_table(serial_rows, path)
    monkeypatch.undo()
    assert path.read_text() == "old table\n"
    assert [p.name for p in tmp_path.iterdir()] == ["runs.csv"]  # no temporary file left


def test_a_failed_parquet_write_leaves_the_old_table_whole(monkeypatch, tmp_path, serial_rows):
    pq = pytest.importorskip("pyarrow.parquet")
    path = tmp_path / "runs.parquet"
    path.write_bytes(b"old table")

    def half_written(table, f, **kw):
        f.write(b"PAR1 half a table")
        raise RuntimeError("interrupted")

    monkeypatch.setattr(pq, "write_table", half_written)
    with pytest.raises(RuntimeError, match="interrupted"):
        write_table(serial_rows, path)
    assert path.read_bytes() == b"old table"
    assert [p.name for p in tmp_path.iterdir()] == ["runs.parquet"]


# ---------------------------------------------------------------------------- on a Dask cluster
@pytest.fixture(scope="module")
def client():
    pytest.importorskip("distributed")
    from lmdp.distributed import cluster

    with cluster(workers=2) as c:
        yield c


@pytest.mark.slow
def test_a_sweep_on_the_cluster_gives_the_serial_rows(client, serial_rows):
    assert len(client.nthreads()) == 2
    calls = []
    rows = sweep(["tiny", "paper"], [1.0, 2.0], [0, 1, 2], AGENTS, episodes=EPISODES, client=client,
                 callback=calls.append)
    assert without_seconds(rows) == without_seconds(serial_rows)  # in plan order, whatever finished first
    assert [(p.done, p.total) for p in calls] == [(d, len(rows)) for d in range(1, len(rows) + 1)]
    pids = {os.getpid()}
    pids |= set(client.run(os.getpid).values())
    assert len(pids) == 3  # the runs ran in two worker processes, not here


@pytest.mark.slow
def test_error_rows_come_back_from_the_cluster(client, tmp_path):
    # a temperature whose values overflow: the runs fail in the workers (a fixture here cannot reach them)
    rows = sweep(["tiny"], temperatures=[1e308, 1.0], seeds=[0], agents=["hlmdp", "lmdp"], client=client,
                 out=tmp_path / "runs.csv")
    assert rows[0]["error"].startswith("ValueError: the value overflows the double range")
    assert rows[-1]["error"] is None
    assert read_csv(tmp_path / "runs.csv") == rows


@pytest.mark.slow
def test_an_error_of_the_callback_is_its_own(client):
    def stop(progress):
        raise OSError("callback failed")

    with pytest.raises(OSError, match="callback failed"):
        sweep("tiny", seeds=range(4), agents="lmdp", client=client, callback=stop)


@pytest.mark.slow
def test_a_worker_killed_mid_run_is_replaced_and_the_sweep_finishes(client, monkeypatch, tmp_path, serial_rows):
    marker = str(tmp_path / "killed")

    def die_once(spec):  # pickled by value: the worker runs this, the real run_one after one death
        import os

        from lmdp.experiments.sweep import run_one as real

        if spec.seed == 1 and spec.agent == "hlmdp":
            try:
                os.close(os.open(marker, os.O_CREAT | os.O_EXCL))
            except FileExistsError:
                pass
            else:
                os._exit(1)  # the worker process dies in the middle of this run
        return real(spec)

    monkeypatch.setattr(sw, "run_one", die_once)
    rows = sweep(["tiny", "paper"], [1.0, 2.0], [0, 1, 2], AGENTS, episodes=EPISODES, client=client)
    assert os.path.exists(marker)
    assert without_seconds(rows) == without_seconds(serial_rows)
    client.wait_for_workers(2, timeout=60)


@pytest.mark.slow
@pytest.mark.filterwarnings("ignore:Port .* is already in use")
def test_a_sweep_whose_workers_die_too_often_stops_and_writes_nothing(monkeypatch, tmp_path):
    pytest.importorskip("distributed")
    import dask

    from lmdp.distributed import cluster

    def die(spec):
        import os

        os._exit(1)

    monkeypatch.setattr(sw, "run_one", die)
    out = tmp_path / "runs.csv"
    with dask.config.set({"distributed.scheduler.allowed-failures": 0}), cluster(workers=1) as c:
        with pytest.raises(SweepError, match=r"run \d of 3 \(map='tiny', temperature=1, seed=\d, agent='lmdp'\) "
                                             r"lost its workers too often.*no table was written"):
            sweep("tiny", seeds=[0, 1, 2], agents="lmdp", client=c, out=out)
    assert not out.exists()
