"""`lmdp paper --runs 3` writes the table and every figure of chapter 5."""

from __future__ import annotations

import json

import pytest

from lmdp import GridWorld

from lmdp.cli import main
from lmdp.experiments import paper
from lmdp.experiments.paper import ESSAY_SECONDS, FIGURES, NEW_TASK_MAPS


@pytest.fixture(autouse=True)
def _new_tasks_on_paper_only(request, monkeypatch):
    """The new-task table on `paper` alone (the rooms map's presolve takes seconds), but in the slow test."""
    if "slow" not in request.keywords:
        monkeypatch.setattr(paper, "NEW_TASK_MAPS", {"paper": NEW_TASK_MAPS["paper"]})


@pytest.mark.slow
def test_paper_writes_every_file(tmp_path, capsys):
    out = tmp_path / "results"
    assert main(["paper", "--out", str(out), "--runs", "3", "--quiet"]) == 0
    printed = capsys.readouterr().out
    for name in list(FIGURES.values()) + ["paper.md", "paper.json"]:
        f = out / name
        assert f.is_file() and f.stat().st_size > 0, name
    for name in FIGURES.values():
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    table = json.loads((out / "paper.json").read_text())["table"]
    assert set(table) == set(ESSAY_SECONDS)
    for method, row in table.items():
        assert row["essay_seconds"] == ESSAY_SECONDS[method]
        assert row["success_rate"] == 1.0  # every method reaches the goal on paper
        assert row["mean_return"] == 10 - row["mean_length"]
    md = (out / "paper.md").read_text()
    assert "| HLMDP |" in md and "1.3540" in md and md in printed
    new = json.loads((out / "paper.json").read_text())["new_tasks"]
    assert set(new) == set(NEW_TASK_MAPS) and "The cost of a new task after one presolve" in md
    for costs in new.values():
        assert set(costs["tasks"]) == {"new goal reward", "new subtask-layer task"}
        for row in costs["tasks"].values():
            assert row["max_relative_error"] < 1e-9 and row["composition_seconds"] > 0
            assert row["composition_seconds"] < row["q_learning_seconds"]
    assert not list(out.glob(".*"))  # no temporary files left behind


def test_run_command_draws_an_episode(capsys):
    for agent in ("lmdp", "hlmdp", "q"):
        assert main(["run", "paper", "--agent", agent, "--seed", "1"]) == 0
        out = capsys.readouterr().out
        assert "reaches the goal" in out and "does not" not in out and "*" in out


def _snapshot(folder):
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


def _interrupt_after_one_figure(out, *args):
    (out / FIGURES["5.1"]).write_bytes(b"a new figure")
    raise KeyboardInterrupt


def test_an_interrupted_paper_run_leaves_the_previous_results_whole(tmp_path, capsys, monkeypatch):
    out = tmp_path / "results"
    out.mkdir()
    for name in list(FIGURES.values()) + ["paper.md", "paper.json", "notes.txt"]:
        (out / name).write_bytes(f"previous {name}".encode())
    before = _snapshot(out)
    monkeypatch.setattr(paper, "_figures", _interrupt_after_one_figure)
    assert main(["paper", "--out", str(out), "--runs", "1", "--quiet"]) == 130
    assert _snapshot(out) == before  # not a new paper.md beside the old figures
    assert [p.name for p in tmp_path.iterdir()] == ["results"]  # no temporary folder left


def test_an_interrupted_first_paper_run_leaves_no_folder(tmp_path, monkeypatch):
    monkeypatch.setattr(paper, "_figures", _interrupt_after_one_figure)
    with pytest.raises(KeyboardInterrupt):
        paper.run_paper(tmp_path / "results", runs=1, episodes=10)
    assert list(tmp_path.iterdir()) == []


def test_a_paper_run_into_a_file_fails_before_the_runs(tmp_path, monkeypatch):
    (tmp_path / "results").write_text("x")
    monkeypatch.setattr(paper, "q_learning", lambda *a, **k: pytest.fail("ran the experiment"))
    with pytest.raises(NotADirectoryError, match="results"):
        paper.run_paper(tmp_path / "results", runs=1)


def test_the_callback_reports_every_run_and_progress_is_deprecated(tmp_path, monkeypatch):
    monkeypatch.setattr(paper, "_figures", lambda *a: [])
    calls = []
    res = paper.run_paper(tmp_path / "a", runs=2, episodes=10, rng=3, callback=calls.append)
    assert [(p.stage, p.done, p.total, p.detail) for p in calls] == [
        ("paper", 1, 6, "Q-learning"), ("paper", 2, 6, "Q-learning"), ("paper", 3, 6, "LMDP"),
        ("paper", 4, 6, "LMDP"), ("paper", 5, 6, "HLMDP"), ("paper", 6, 6, "HLMDP")]
    assert json.loads((tmp_path / "a" / "paper.json").read_text())["seed"] == 3 and res.runs == 2
    old = []
    with pytest.warns(DeprecationWarning, match="progress=.* is deprecated, use callback="):
        paper.run_paper(tmp_path / "b", runs=1, episodes=10, progress=lambda *a: old.append(a))
    assert old == [("Q-learning", 1, 1), ("LMDP", 1, 1), ("HLMDP", 1, 1)]
    with pytest.warns(DeprecationWarning, match="run_paper: seed= is deprecated"):
        paper.run_paper(tmp_path / "c", runs=1, episodes=10, seed=4)
    assert json.loads((tmp_path / "c" / "paper.json").read_text())["seed"] == 4
    with pytest.raises(TypeError, match="callback= only"):
        paper.run_paper(tmp_path / "d", runs=1, callback=print, progress=print)


def test_the_new_task_table_composes_accurately(tmp_path, monkeypatch):
    costs = paper.new_task_costs(GridWorld.named("paper"), tasks=3, q_runs=1, episodes=20, rng=1)
    assert costs["subtasks"] == 3 and costs["presolve_seconds"] > 0
    for row in costs["tasks"].values():
        assert row["max_relative_error"] < 1e-9
        assert 0 < row["composition_seconds"] and 0 < row["flat_seconds"] and 0 < row["q_learning_seconds"]
        assert row["break_even"] is None or row["break_even"] >= 1
    md = paper._new_task_markdown({"paper": costs})
    assert md.count("| paper (10 x 19, 3 subtasks) |") == 2
    monkeypatch.setattr(paper, "_figures", lambda *a: [])
    res = paper.run_paper(tmp_path / "r", runs=1, episodes=10)
    assert set(res.new_tasks) == {"paper"} and "new subtask-layer task" in res.markdown
    assert json.loads((tmp_path / "r" / "paper.json").read_text())["new_tasks"]["paper"]["subtasks"] == 3
    with pytest.raises(ValueError, match="tasks"):
        paper.new_task_costs(GridWorld.named("paper"), tasks=0)
