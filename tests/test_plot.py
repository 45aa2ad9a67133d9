"""Each figure function draws what it promises (colour bars, legends, arrows, lines) and saves a file."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

pytest.importorskip("matplotlib")

import matplotlib  # noqa: E402

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.quiver import Quiver  # noqa: E402

import lmdp  # noqa: E402
from lmdp import plot  # noqa: E402
from lmdp.domains import GridWorld, Taxi  # noqa: E402
from lmdp.experiments.taxi import throughput_curves  # noqa: E402


@pytest.fixture(autouse=True)
def _close_figures():
    yield
    plt.close("all")


@pytest.fixture(scope="module")
def paper():
    g = GridWorld.named("paper")
    return g, lmdp.solve(g.to_lmdp())


def _png(path) -> bool:
    return path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def _legend(ax) -> list[str]:
    leg = ax.get_legend()
    assert leg is not None
    return [t.get_text() for t in leg.get_texts()]


def test_map_curves_convergence_and_throughput(tmp_path):
    g = GridWorld.named("paper")
    ax = plot.plot_map(g, path=[g.start, g.start + 1], title="map")
    assert ax.get_title() == "map" and ax.get_legend() is not None
    plot.save(ax, tmp_path / "map.png")
    with pytest.warns(DeprecationWarning, match="plot_learning_curves"):
        ax = plot.plot_learning_curve(np.arange(100.0), window=10)
    assert len(ax.lines) == 2
    plot.save(ax, tmp_path / "curve.png")
    with pytest.warns(DeprecationWarning, match="plot_convergence_traces"):
        ax = plot.plot_convergence([1.0, 0.1, 0.01], rate=0.1)
    assert ax.get_yscale() == "log"
    plot.save(ax, tmp_path / "conv.png")
    tc = throughput_curves(Taxi(), episodes=60, seeds=(0,), n_points=20)
    ax = plot.plot_throughput(tc)
    assert len(ax.lines) == 3
    plot.save(ax, tmp_path / "tp.png")
    assert all(_png(tmp_path / f) for f in ("map.png", "curve.png", "conv.png", "tp.png"))


@pytest.mark.slow
def test_importing_lmdp_and_plot_does_not_import_matplotlib():
    code = "import sys, lmdp, lmdp.plot, lmdp.cli; assert 'matplotlib' not in sys.modules, 'imported'"
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr


# ---------------------------------------------------------------------------- value heatmap
def test_value_heatmap_has_colour_bar_masked_walls_and_neg_inf_legend(paper, tmp_path):
    g, sol = paper
    ax = plot.plot_value(g, sol)
    im = ax.images[-1]
    assert im.colorbar is not None and "value" in im.colorbar.ax.get_ylabel()
    assert ax.get_xlabel() == "column" and ax.get_ylabel() == "row" and ax.get_aspect() == 1.0
    data = im.get_array()
    walls, holes = g.cells == "#", g.cells == "O"
    assert np.array_equal(np.ma.getmaskarray(data), walls | holes)  # walls and -inf masked, nothing else
    assert im.norm.vmin == pytest.approx(np.min(sol.V[np.isfinite(sol.V)]))
    assert im.norm.vmax == pytest.approx(10.0)
    assert _legend(ax) == ["obstacle", r"hole ($V = -\infty$)"]
    back = np.asarray(ax.images[0].get_array())  # obstacles and -inf cells in their own colours
    assert np.array_equal(back == 1, walls) and np.array_equal(back == 2, holes)
    plot.save(ax, tmp_path / "v.png")
    assert _png(tmp_path / "v.png")


def test_desirability_uses_a_log_scale_over_a_wide_range(paper):
    g, sol = paper
    ax = plot.plot_value(g, sol, kind="desirability")
    im = ax.images[-1]
    assert type(im.norm).__name__ == "LogNorm"
    assert "desirability" in im.colorbar.ax.get_ylabel()
    assert im.norm.vmax == pytest.approx(np.exp(10.0))


def test_underflowing_desirability_shows_log_z_not_a_blank():
    g = GridWorld.open(12, 12, goal=(0, 0), start=(11, 11), step_reward=-60.0)
    sol = lmdp.solve(g.to_lmdp())
    assert np.any((sol.z == 0) & np.isfinite(sol.V))  # the premise: z underflows
    ax = plot.plot_value(g, sol, kind="desirability")
    im = ax.images[-1]
    assert "log z" in im.colorbar.ax.get_ylabel() and "underflows" in im.colorbar.ax.get_ylabel()
    assert not np.ma.getmaskarray(im.get_array()).any()  # every cell has a colour
    assert im.norm.vmin == pytest.approx(float(np.min(sol.log_z)))


def test_unreachable_region_is_named_apart_from_holes():
    g = GridWorld.from_text("X.O#..\n...#.$")
    sol = lmdp.solve(g.to_lmdp())
    ax = plot.plot_value(g, sol)
    assert _legend(ax) == ["obstacle", r"hole ($V = -\infty$)", r"no way to a goal ($V = -\infty$)"]
    ax = plot.plot_policy(g, sol)
    q = next(c for c in ax.collections if isinstance(c, Quiver))
    assert q.N == 3  # only the three free cells that can reach the goal get an arrow


def test_value_from_an_array_and_bad_shapes():
    g = GridWorld.named("tiny")
    v = np.arange(g.n_states, dtype=float)
    ax = plot.plot_value(g, v, title="t")
    assert ax.get_title() == "t" and ax.images[-1].norm.vmax == g.n_states - 1
    ax = plot.plot_value(g, np.full(g.shape, 0.5), kind="desirability")  # a grid-shaped array
    assert type(ax.images[-1].norm).__name__ == "Normalize"
    with pytest.raises(ValueError, match="one entry per state"):
        plot.plot_value(g, np.zeros(3))
    with pytest.raises(ValueError, match="kind"):
        plot.plot_value(g, v, kind="q")


# ---------------------------------------------------------------------------- policy arrows
def test_policy_quiver_follows_the_expected_move(paper, tmp_path):
    g, sol = paper
    ax = plot.plot_policy(g, sol)
    quivers = [c for c in ax.collections if isinstance(c, Quiver)]
    assert len(quivers) == 1
    q = quivers[0]
    model = sol.model
    assert q.N == int(np.sum(~model.terminal & np.isfinite(sol.V)))
    assert ax.images[-1].colorbar is not None  # over the value heatmap
    d = plot.expected_displacement(g, sol)
    s = g.start
    i = int(np.flatnonzero(np.all(q.get_offsets() == [g.cell_of(s)[1], g.cell_of(s)[0]], axis=1))[0])
    assert (q.U[i], q.V[i]) == pytest.approx((d[s, 1], d[s, 0]))
    plot.save(ax, tmp_path / "p.png")
    assert _png(tmp_path / "p.png")


def test_policy_on_a_corridor_points_to_the_goal_and_works_without_background():
    g = GridWorld.from_text("X...$")
    sol = lmdp.solve(g.to_lmdp())
    d = plot.expected_displacement(g, sol)
    assert np.all(d[:4, 1] > 0) and np.all(d[:, 0] == 0) and np.all(d[4] == 0)
    ax = plot.plot_policy(g, sol.policy, background=None)
    assert not ax.images[-1].colorbar and any(isinstance(c, Quiver) for c in ax.collections)
    with pytest.raises(ValueError, match="Solution"):
        plot.plot_policy(g, sol.policy)


# ---------------------------------------------------------------------------- trajectories
def test_trajectories_one_line_each_with_a_legend(paper, tmp_path):
    g, sol = paper
    paths = [sol.sample(g.start, rng=k) for k in range(4)]
    ax = plot.plot_trajectories(g, paths)
    labels = _legend(ax)
    assert labels[:4] == [f"sample {k + 1}: {len(p) - 1} steps" for k, p in enumerate(paths)]
    assert "end of trajectory" in labels and "hole" in labels
    drawn = [line for line in ax.lines if line.get_label().startswith("sample")]
    assert len(drawn) == 4 and all(len(line.get_xdata()) == len(p) for line, p in zip(drawn, paths))
    plot.save(ax, tmp_path / "t.png")
    assert _png(tmp_path / "t.png")
    ax = plot.plot_trajectories(g, {"a": paths[0], "b": paths[1]})
    assert [t.split(":")[0] for t in _legend(ax)[:2]] == ["a", "b"]
    with pytest.raises(ValueError, match="out of|in \\["):
        plot.plot_trajectories(g, [[0, g.n_states]])
    with pytest.raises(ValueError, match="labels"):
        plot.plot_trajectories(g, paths, labels=["x"])


# ---------------------------------------------------------------------------- learning curves
def test_learning_curves_mean_and_95_percent_band(tmp_path):
    rng = np.random.default_rng(1)
    a, b = rng.normal(0, 1, (6, 40)), rng.normal(2, 1, (3, 40))
    ax = plot.plot_learning_curves({"A": a, "B": list(b)}, reference=1.5)
    assert _legend(ax) == ["A", "B", "optimum (1.5)"]
    assert "95% CI" in ax.get_legend().get_title().get_text()
    assert len(ax.collections) == 2  # one band per label
    assert np.allclose(ax.lines[0].get_ydata(), a.mean(axis=0))
    half = 1.96 * a.std(axis=0, ddof=1) / np.sqrt(6)
    ys = ax.collections[0].get_paths()[0].vertices[:, 1]
    assert ys.max() == pytest.approx(np.max(a.mean(axis=0) + half))
    assert ys.min() == pytest.approx(np.min(a.mean(axis=0) - half))
    assert ax.get_xlabel() == "episode" and ax.get_ylabel() == "return per episode"
    plot.save(ax, tmp_path / "l.png")
    assert _png(tmp_path / "l.png")


def test_learning_curve_bands_smoothing_and_ragged_runs():
    runs = [np.arange(10.0), np.arange(12.0) + 1]  # ragged: cut to 10
    ax = plot.plot_learning_curves({"r": runs}, band="percentile", window=3)
    assert np.allclose(ax.lines[0].get_xdata(), np.arange(3, 11))
    assert np.allclose(ax.lines[0].get_ydata(), np.arange(1, 9) + 0.5)
    assert "percentile" in ax.get_legend().get_title().get_text()
    ax = plot.plot_learning_curves({"r": runs}, band="std", x=np.arange(10) * 5.0)
    assert np.allclose(ax.lines[0].get_xdata(), np.arange(10) * 5.0)
    ax = plot.plot_learning_curves({"one": np.arange(5.0)}, band=None)
    assert len(ax.collections) == 0
    with pytest.raises(ValueError, match="band"):
        plot.plot_learning_curves({"r": runs}, band="iqr")
    with pytest.raises(ValueError, match="window"):
        plot.plot_learning_curves({"r": runs}, window=20)


# ---------------------------------------------------------------------------- convergence traces
def test_convergence_traces_log_axis_one_line_per_method(tmp_path):
    m = GridWorld.named("paper").to_lmdp()
    traces = {k: lmdp.solve(m, method=k).trace for k in ("power", "stable", "newton")}
    traces["direct"] = lmdp.solve(m, method="direct").trace  # empty
    ax = plot.plot_convergence_traces(traces, tol=1e-10, rates={"power": lmdp.convergence_rate(m)})
    assert ax.get_yscale() == "log"
    labels = _legend(ax)
    for k in ("power", "stable", "newton"):
        assert sum(t.startswith(f"{k} (") for t in labels) == 1
    assert any("predicted rate" in t for t in labels) and "direct (no iterations)" in labels
    assert any(t.startswith("tolerance") for t in labels)
    assert len(ax.lines) == 3 + 1 + 1  # methods, predicted rate, tolerance
    assert len(ax.lines[0].get_xdata()) == traces["power"].size
    assert ax.get_xlabel() == "iteration"
    plot.save(ax, tmp_path / "c.png")
    assert _png(tmp_path / "c.png")


def test_convergence_traces_drop_non_positive_values():
    ax = plot.plot_convergence_traces({"x": [1.0, 0.0, 0.1, np.inf, 0.01]})
    assert list(ax.lines[0].get_xdata()) == [1, 3, 5]


# ---------------------------------------------------------------------------- hierarchy
def test_hierarchy_layers_subtask_states_and_edges(tmp_path):
    g = GridWorld.named("paper")
    h = lmdp.HierarchicalLMDP.from_grid(g, layers=2)
    ax = plot.plot_hierarchy(h, run=h.presolve().run(rng=0))
    labels = _legend(ax)
    assert labels[:2] == ["layer 1 subtask states (3)", "layer 2 subtask states (1)"]
    assert any(t.startswith("run:") for t in labels) and any("passive edges" in t for t in labels)
    marks = [line for line in ax.lines if line.get_label().startswith("layer 1")]
    cells = sorted(zip(marks[0].get_ydata().tolist(), marks[0].get_xdata().tolist()))
    assert cells == sorted(g.subtasks)
    assert len(ax.patches) > 0  # edge arrows
    plot.save(ax, tmp_path / "h.png")
    assert _png(tmp_path / "h.png")
    ax = plot.plot_hierarchy(g, layers=1, edges=False)
    assert len(ax.patches) == 0 and _legend(ax)[0] == "layer 1 subtask states (3)"
    assert not any("layer 2" in t for t in _legend(ax))


def test_hierarchy_local_form_and_missing_grid():
    g = GridWorld.named("rooms4")
    ax = plot.plot_hierarchy(lmdp.LocalHierarchicalLMDP.from_grid(g), min_probability=0.05)
    assert _legend(ax)[0] == "layer 1 subtask states (4)" and len(ax.patches) > 0
    h = lmdp.HierarchicalLMDP(g.to_lmdp(), [[g.state_of(*g.subtasks[0])]])
    with pytest.raises(ValueError, match="grid"):
        plot.plot_hierarchy(h)
    assert plot.plot_hierarchy(h, grid=g).get_legend() is not None


@pytest.mark.slow
def test_the_library_keeps_the_users_backend():
    import subprocess
    import sys

    code = ("import matplotlib; matplotlib.use('svg'); import lmdp, lmdp.plot; lmdp.plot._plt(); "
            "print(matplotlib.get_backend())")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip().lower() == "svg"


def test_bad_curves_and_runs_are_named_errors():
    from lmdp import GridWorld, plot

    with pytest.raises(ValueError, match="no points"):
        plot.plot_learning_curves({"a": [[]]})
    with pytest.raises(ValueError, match="sequence"):
        plot.plot_learning_curves({"a": 3.0})
    with pytest.raises(ValueError, match="states must be in"):
        plot.plot_hierarchy(GridWorld.named("paper"), run=[0, 9999])


def test_learning_curves_raw_draws_every_point_under_the_average():
    values = np.arange(100.0)
    ax = plot.plot_learning_curves({"returns": values}, raw=True, window=10, band=None)
    raw, smooth = ax.lines
    assert raw.get_xdata().size == 100 and smooth.get_xdata().size == 91
    assert _legend(ax) == ["returns"]
    plot.close(ax)
    ax = plot.plot_learning_curves({"returns": values}, x=np.arange(100) * 3, raw=True, window=1)
    assert ax.lines[0].get_xdata()[-1] == 297
    plot.close(ax)
