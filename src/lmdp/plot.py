"""Figures in the style of the essay's chapter 5 (matplotlib, an optional extra: ``lmdp[plot]``).

Every function draws on a given ``ax`` (or a new figure) and returns the axes; nothing is
shown here, :func:`save` writes a file. Colours follow Figure 5.1: free cells green, holes red,
obstacles black. matplotlib is imported only when a function draws, so ``import lmdp.plot``
works without it.

Chapter 5's figures: :func:`plot_map` (Figure 5.1), :func:`plot_learning_curves` (Figures
5.2-5.4: one curve with ``raw=True``, or the mean and a confidence band over seeds),
:func:`plot_convergence_traces` (Figure 5.6, with the predicted rate), :func:`plot_throughput`
(Figure 2.4). Paper-style figures (6 x 4.5 in at 150 dpi, or sized to the grid, with labelled
axes, colour bars and legends): :func:`plot_value` (value or desirability heatmap),
:func:`plot_policy` (flow arrows), :func:`plot_trajectories`, :func:`plot_hierarchy`
(subtask states per layer and the edges of the layer above) and :func:`plot_detour` (a walk
through a map that changes on the way: Tolman's detour). The command
``lmdp plot KIND MAP_OR_NAME --out FILE`` draws each of them.

The first generation of the curve figures, ``plot_learning_curve`` and ``plot_convergence``,
are deprecated wrappers of :func:`plot_learning_curves` and :func:`plot_convergence_traces`.
"""

from __future__ import annotations

import warnings
from typing import TYPE_CHECKING, Any, Mapping, Sequence

import numpy as np

if TYPE_CHECKING:  # matplotlib is optional: imported only when a function draws
    from matplotlib.axes import Axes

    import os

    import scipy.sparse as sp

    from .domains.gridworld import GridWorld
    from .experiments.taxi import ThroughputCurves
    from .hierarchy import HierarchicalLMDP, HierarchyRun, LocalHierarchicalLMDP
    from .solve import Solution


def _plt():
    try:
        import matplotlib.pyplot as plt  # the user's backend (the CLI chooses Agg itself)
    except ImportError:  # pragma: no cover - depends on the installation
        raise ImportError("figures need matplotlib: pip install 'lmdp[plot]'") from None
    return plt


def _axes(ax, size=(7.5, 4.2)):
    plt = _plt()
    if ax is None:
        _, ax = plt.subplots(figsize=size, dpi=120)
    return ax


def plot_map(grid: GridWorld, *, path: Sequence[int] | np.ndarray | None = None, ax: Axes | None = None, title: str | None = None,
             subtasks: bool = True, label: str = "path") -> Axes:
    """The grid of Figure 5.1, optionally with a trajectory (a sequence of state indices).

    Parameters
    ----------
    grid : GridWorld
    path : sequence of int, optional
        States of a trajectory, drawn as a line (slightly jittered) with its length in the legend.
    ax : matplotlib.axes.Axes, optional
    title : str, optional
    subtasks : bool
        Letter the subtask cells ``S`` (default True); ``X`` and ``$`` are always lettered.
    label : str
        Legend text of the path.

    Returns
    -------
    matplotlib.axes.Axes
    """
    from matplotlib.colors import ListedColormap

    ax = _axes(ax)
    cells = grid.cells
    code = np.zeros(cells.shape, dtype=int)  # 0 free, 1 obstacle, 2 hole, 3 goal
    code[cells == "#"] = 1
    code[cells == "O"] = 2
    code[cells == "$"] = 3
    cmap = ListedColormap(["#9be29b", "#202020", "#e05050", "#f2d14b"])
    ax.imshow(code, cmap=cmap, vmin=0, vmax=3, interpolation="nearest")
    h, w = cells.shape
    ax.set_xticks(np.arange(-0.5, w, 1), minor=True)
    ax.set_yticks(np.arange(-0.5, h, 1), minor=True)
    ax.grid(which="minor", color="white", linewidth=0.6)
    ax.tick_params(which="both", length=0, labelbottom=False, labelleft=False)
    for (r, c), ch in np.ndenumerate(cells):
        if ch in "X$" or (subtasks and ch == "S"):
            ax.text(c, r, ch, ha="center", va="center", fontsize=10, fontweight="bold",
                    color="#b00000" if ch == "X" else "black")
    if path is not None and len(path) > 1:
        rc = np.array([grid.cell_of(int(s)) for s in path])
        jitter = np.random.default_rng(0).normal(0, 0.06, rc.shape) if len(path) > 2 else 0
        ax.plot(rc[:, 1] + jitter[:, 1] if np.ndim(jitter) else rc[:, 1],
                rc[:, 0] + jitter[:, 0] if np.ndim(jitter) else rc[:, 0],
                color="#1f4fd1", linewidth=2, alpha=0.85, label=f"{label} ({len(path) - 1} steps)")
        ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.02), frameon=False, fontsize=8)
    if title:
        ax.set_title(title, fontsize=10)
    return ax


def plot_learning_curve(values: Sequence[float] | np.ndarray, *, ax: Axes | None = None, xlabel: str = "episode", ylabel: str = "return",
                        title: str | None = None, window: int = 50, x: Sequence[float] | np.ndarray | None = None,
                        label: str | None = None) -> Axes:
    """Deprecated: :func:`plot_learning_curves` with one curve and ``raw=True``.

    Parameters
    ----------
    values : array_like
        Per-episode values.
    ax : matplotlib.axes.Axes, optional
    xlabel, ylabel, title : str
    window : int
        Moving average (none when there are fewer values).
    x : array_like, optional
        The x value of each point.
    label : str, optional
        Legend text (default ``ylabel``).

    Returns
    -------
    matplotlib.axes.Axes
    """
    warnings.warn("plot_learning_curve is deprecated: use plot_learning_curves({label: values}, raw=True, "
                  "window=..., band=None)", DeprecationWarning, stacklevel=2)
    n = np.asarray(values).size
    return plot_learning_curves({label or ylabel: values}, x=x, band=None, raw=True,
                                window=window if n >= window else 1, ax=ax, xlabel=xlabel, ylabel=ylabel, title=title)


def plot_convergence(trace: Sequence[float] | np.ndarray, *, ax: Axes | None = None, title: str | None = "LMDP convergence (Z-iteration)",
                     rate: float | None = None) -> Axes:
    """Deprecated: :func:`plot_convergence_traces` with one trace.

    Parameters
    ----------
    trace : array_like
        The residual of each Z-iteration (``Solution.trace``).
    ax : matplotlib.axes.Axes, optional
    title : str
    rate : float, optional
        The predicted rate ``rho(A1)``, drawn as a dotted line.

    Returns
    -------
    matplotlib.axes.Axes
    """
    warnings.warn("plot_convergence is deprecated: use plot_convergence_traces({label: trace}, rates={label: rate})",
                  DeprecationWarning, stacklevel=2)
    label = r"$\|z_k - z_{k-1}\|_\infty$"
    return plot_convergence_traces({label: trace}, rates=None if rate is None else {label: rate}, ax=ax,
                                   ylabel="residual", title=title)


def save(ax: Axes, path: str | os.PathLike) -> None:
    """Save the figure of ``ax`` to ``path`` atomically (format by extension) and close it.

    Parameters
    ----------
    ax : matplotlib.axes.Axes
    path : str or os.PathLike
        The file: ``.png``, ``.pdf``, ``.svg``, ... (matplotlib's formats).
    """
    from ._files import atomic_savefig

    plt = _plt()
    fig = ax.figure
    fig.tight_layout()
    atomic_savefig(fig, path)
    plt.close(fig)


def plot_throughput(curves: ThroughputCurves, *, ax: Axes | None = None,
                    title: str = "Figure 2.4: MAXQ-Q against flat Q-learning on Taxi") -> Axes:
    """Mean episode return against primitive time steps for MAXQ-Q and flat Q-learning, with the
    optimum as a dashed line.

    Parameters
    ----------
    curves : ThroughputCurves
        From :func:`lmdp.experiments.taxi.throughput_curves`.
    ax : matplotlib.axes.Axes, optional
    title : str

    Returns
    -------
    matplotlib.axes.Axes
    """
    ax = _axes(ax, (6.4, 3.8))
    ax.plot(curves.steps, curves.maxq, color="#1f4fd1", linewidth=1.8, label="MAXQ-Q")
    ax.plot(curves.steps, curves.flat, color="#d04040", linewidth=1.8, label="flat Q-learning")
    ax.axhline(curves.optimal, color="black", linestyle="--", linewidth=0.8, label=f"optimum {curves.optimal:.2f}")
    ax.set_xlabel("primitive time steps")
    ax.set_ylabel("mean return per episode")
    lo = min(float(np.min(curves.maxq)), float(np.min(curves.flat)))
    ax.set_ylim(max(lo, -100.0), curves.optimal + 5)
    ax.legend(frameon=False, fontsize=8, loc="lower right")
    ax.grid(alpha=0.3)
    ax.set_title(title, fontsize=10)
    return ax


# ---------------------------------------------------------------------------- paper-style figures
#: Default size (inches) and resolution of the figures below.
FIGSIZE = (6.0, 4.5)
DPI = 150
#: Colours shared by the grid figures.
OBSTACLE_COLOR = "#202020"
NEG_INF_COLOR = "#e05050"
_MAP_COLORS = ["#d8eed8", OBSTACLE_COLOR, NEG_INF_COLOR, "#f2d14b"]  # free, obstacle, hole, goal
_LINE_COLORS = ["#1f4fd1", "#d04040", "#2a9d4b", "#8e44ad", "#e08a00", "#17a2b8", "#6b4f2a", "#d63384",
                "#555555", "#7a9a01"]
_MARKERS = ["o", "s", "^", "D", "v", "P", "X", "<", ">", "*"]


def _paper_axes(ax, size=FIGSIZE):
    """``ax``, or the axes of a new paper-sized figure."""
    plt = _plt()
    if ax is None:
        _, ax = plt.subplots(figsize=size, dpi=DPI)
    return ax


def _grid_figsize(grid, *, extra_width: float = 0.0, extra_height: float = 0.0) -> tuple[float, float]:
    """A figure size for a grid drawing: 6 in wide (plus ``extra_width``), height from the aspect
    (plus ``extra_height`` for rows of legends under it)."""
    h, w = grid.shape
    width = 6.0 + extra_width
    height = 4.6 * h / w + 1.3 + extra_height
    return width, float(np.clip(height, 1.9 + extra_height, 5.6))


def _state_cells(grid) -> np.ndarray:
    """``(row, col)`` of every state, in state order (the non-obstacle cells, row-major)."""
    return np.argwhere(grid.cells != "#")


def _on_grid(grid, values) -> np.ndarray:
    """Per-state ``values`` (or a ``grid.shape`` array) as a float image, NaN on obstacles."""
    v = np.asarray(values, dtype=float)
    if v.shape == grid.shape:
        img = v.copy()
        img[grid.cells == "#"] = np.nan
        return img
    if v.shape != (grid.n_states,):
        raise ValueError(f"values must have one entry per state ({grid.n_states}) or the grid's shape "
                         f"{grid.shape}, got shape {v.shape}")
    img = np.full(grid.shape, np.nan)
    rc = _state_cells(grid)
    img[rc[:, 0], rc[:, 1]] = v
    return img


def _format_grid_axes(ax, grid, *, lines: str = "white") -> None:
    """Equal aspect, row/column labels with integer ticks, thin lines between the cells."""
    from matplotlib.ticker import MaxNLocator

    h, w = grid.shape
    ax.set_xlim(-0.5, w - 0.5)
    ax.set_ylim(h - 0.5, -0.5)
    ax.set_aspect("equal")
    ax.xaxis.set_major_locator(MaxNLocator(nbins=10, integer=True, min_n_ticks=1))
    ax.yaxis.set_major_locator(MaxNLocator(nbins=8, integer=True, min_n_ticks=1))
    if max(h, w) <= 60:
        ax.set_xticks(np.arange(-0.5, w, 1), minor=True)
        ax.set_yticks(np.arange(-0.5, h, 1), minor=True)
        ax.grid(which="minor", color=lines, linewidth=0.4, alpha=0.6)
    ax.tick_params(which="minor", length=0)
    ax.tick_params(which="major", labelsize=8, length=2)
    ax.set_xlabel("column")
    ax.set_ylabel("row")


def _letters(ax, grid, *, subtasks: bool = True, outline: bool = False) -> None:
    """The start ``X``, goals ``$`` and (optionally) subtask cells ``S`` as letters."""
    if max(grid.shape) > 60:
        return
    effects = None
    if outline:
        from matplotlib import patheffects

        effects = [patheffects.withStroke(linewidth=2, foreground="black")]
    size = 9 if max(grid.shape) <= 25 else 6
    for ch in ("X", "$", "S") if subtasks else ("X", "$"):
        for r, c in np.argwhere(grid.cells == ch):
            ax.text(c, r, ch, ha="center", va="center", fontsize=size, fontweight="bold",
                    color="white" if outline else ("#b00000" if ch == "X" else "black"), path_effects=effects,
                    zorder=6)


def _draw_map(ax, grid, *, alpha: float = 1.0, subtasks: bool = True) -> None:
    """The map in the colours of Figure 5.1 (lighter free cells), with labelled axes."""
    from matplotlib.colors import ListedColormap

    cells = grid.cells
    code = np.zeros(cells.shape, dtype=int)
    code[cells == "#"] = 1
    code[cells == "O"] = 2
    code[cells == "$"] = 3
    ax.imshow(code, cmap=ListedColormap(_MAP_COLORS), vmin=0, vmax=3, interpolation="nearest", alpha=alpha,
              zorder=0)
    _format_grid_axes(ax, grid)
    _letters(ax, grid, subtasks=subtasks)


def _map_handles(grid, alpha: float = 1.0) -> list:
    """Legend patches for the map colours that occur in ``grid``."""
    from matplotlib.patches import Patch

    cells = grid.cells
    out = []
    for ch, colour, text in (("#", OBSTACLE_COLOR, "obstacle"), ("O", NEG_INF_COLOR, "hole"),
                             ("$", _MAP_COLORS[3], "goal")):
        if np.any(cells == ch):
            out.append(Patch(facecolor=colour, edgecolor="none", alpha=alpha, label=text))
    return out


def _colorbar(ax, mappable, label: str):
    """A colour bar as tall as the (equal-aspect) axes, labelled."""
    from mpl_toolkits.axes_grid1 import make_axes_locatable

    cax = make_axes_locatable(ax).append_axes("right", size="3.5%", pad=0.08)
    cb = ax.figure.colorbar(mappable, cax=cax)
    cb.set_label(label)
    cb.ax.tick_params(labelsize=8)
    return cb


def _values_of(solution_or_values, kind: str, log: bool | None):
    """``(per-state data, colour-bar label, use a log colour scale, -inf mask)`` for :func:`plot_value`."""
    if kind not in ("value", "desirability"):
        raise ValueError(f"kind must be 'value' or 'desirability', got {kind!r}")
    sol = solution_or_values if hasattr(solution_or_values, "V") and hasattr(solution_or_values, "z") else None
    if sol is not None:
        V = np.asarray(sol.V, dtype=float)
        neg = np.isneginf(V)
        if kind == "value":
            return V, r"value $V(s)$", False, neg
        z = np.asarray(sol.z, dtype=float)
        tau = float(sol.model.temperature)
        lost = np.isfinite(V) & ~(np.isfinite(z) & (z > 0))
        if lost.any():  # z under- or overflows: its logarithm is still exact
            return V / tau, r"$\log z(s) = V(s)/\tau$  (z underflows)", False, neg
        data = z
    else:
        data = np.asarray(solution_or_values, dtype=float)
        if kind == "value":
            return data, r"value $V(s)$", False, np.isneginf(data)
        neg = data <= 0
    pos = data[(data > 0) & np.isfinite(data)]
    if log is None:
        log = bool(pos.size and np.log10(pos.max()) - np.log10(pos.min()) > 3)
    label = r"desirability $z(s)$" + ("  (log scale)" if log else "")
    return data, label, bool(log), neg


def plot_value(grid: GridWorld, solution_or_values: Solution | np.ndarray, *, kind: str = "value", ax: Axes | None = None, title: str | None = None,
               cmap: str = "viridis", log: bool | None = None, colorbar: bool = True, legend: bool = True,
               letters: bool = True) -> Axes:
    """Heatmap of the value ``V`` or the desirability ``z`` over the grid.

    Obstacles are black; states whose value is ``-inf`` (holes, and regions from which no
    goal can be reached) are drawn in a separate colour and named in the legend, so they are
    never confused with low finite values.

    Parameters
    ----------
    grid : GridWorld
        The map the values belong to.
    solution_or_values : Solution or array_like
        A :class:`~lmdp.Solution` of ``grid.to_lmdp()``, or one number per state (or an array of
        ``grid.shape``): values for ``kind="value"``, desirabilities for ``"desirability"``
        (0 there meaning ``V = -inf``).
    kind : {"value", "desirability"}
        What to draw. With a Solution whose ``z`` underflows (or overflows) somewhere its value is
        finite, ``"desirability"`` draws the exact ``log z = V / temperature`` instead of a blank,
        and the colour bar says so.
    ax : matplotlib.axes.Axes, optional
        Where to draw; default a new 6-inch-wide figure at 150 dpi sized to the grid.
    title : str, optional
        Default: the quantity and the map's title.
    cmap : str
        Colour map of the finite values (default ``"viridis"``).
    log : bool, optional
        Desirability only: log colour scale. Default: when ``max z / min z > 1000``.
    colorbar, legend, letters : bool
        Draw the labelled colour bar, the legend of obstacles and ``-inf`` cells, and the letters
        ``X``, ``$`` and ``S`` (default all True).

    Returns
    -------
    matplotlib.axes.Axes
        The axes; the heatmap is ``ax.images[-1]`` and its colour bar ``ax.images[-1].colorbar``.

    Examples
    --------
    >>> import lmdp
    >>> from lmdp import plot
    >>> grid = lmdp.GridWorld.named("tiny")
    >>> ax = plot.plot_value(grid, lmdp.solve(grid.to_lmdp()), kind="desirability")
    >>> ax.images[-1].colorbar is not None, ax.get_xlabel(), ax.get_ylabel()
    (True, 'column', 'row')
    >>> plot.close(ax)
    """
    from matplotlib.colors import ListedColormap, LogNorm, Normalize

    data, label, use_log, neg = _values_of(solution_or_values, kind, log)
    ax = _paper_axes(ax, _grid_figsize(grid, extra_width=0.6))
    img = _on_grid(grid, np.where(neg, np.nan, data))
    neg_img = _on_grid(grid, neg.astype(float))
    walls = grid.cells == "#"
    back = np.zeros(grid.shape)
    back[walls] = 1
    back[neg_img == 1] = 2
    ax.imshow(back, cmap=ListedColormap(["white", OBSTACLE_COLOR, NEG_INF_COLOR]), vmin=0, vmax=2,
              interpolation="nearest", zorder=0)
    _hatch_holes(ax, grid, neg_img == 1)
    finite = img[np.isfinite(img)]
    if use_log:
        finite = finite[finite > 0]
        norm = LogNorm(vmin=finite.min(), vmax=finite.max()) if finite.size else LogNorm(1e-300, 1.0)
        img = np.where(img > 0, img, np.nan)
    else:
        lo, hi = (float(finite.min()), float(finite.max())) if finite.size else (0.0, 1.0)
        norm = Normalize(vmin=lo, vmax=hi if hi > lo else lo + 1.0)
    cm = _plt().get_cmap(cmap).with_extremes(bad=(0.0, 0.0, 0.0, 0.0))
    im = ax.imshow(np.ma.masked_invalid(img), cmap=cm, norm=norm, interpolation="nearest", zorder=1)
    _format_grid_axes(ax, grid)
    if letters:
        _letters(ax, grid, outline=True)
    if colorbar:
        _colorbar(ax, im, label)
    if legend:
        handles = _value_handles(grid, ax)
        if handles:
            ax.legend(handles=handles, loc="upper center", bbox_to_anchor=(0.5, 0.0), bbox_transform=_below(ax),
                      ncol=len(handles), frameon=False, fontsize=8)
    name = "value $V$" if kind == "value" else ("desirability $z$" if "underflows" not in label else r"$\log z$")
    ax.set_title(title if title is not None else f"Optimal {name}" + (f": {grid.title.split(':')[0]}"
                                                                      if grid.title else ""), fontsize=10)
    return ax


#: Length, in cells, of the arrow of an expected move of one cell in :func:`plot_policy`.
_ARROW = 0.8


def _below(ax, points: float = 30.0):
    """Axes coordinates shifted ``points`` down: the row under the x label, whatever the axes' height."""
    from matplotlib.transforms import offset_copy

    return offset_copy(ax.transAxes, fig=ax.figure, x=0.0, y=-points, units="points")


def _arrow_key(ax, *, shaft: float, label: str) -> None:
    """The key of the quiver, centred under the legend row: an arrow of one cell's expected move."""
    from matplotlib.offsetbox import AnchoredOffsetbox, AuxTransformBox, HPacker, TextArea
    from matplotlib.patches import FancyArrow

    arrow = AuxTransformBox(ax.transData)
    arrow.add_artist(FancyArrow(0.0, 0.0, _ARROW, 0.0, width=shaft, head_width=3.5 * shaft, head_length=4 * shaft,
                                length_includes_head=True, facecolor="black", edgecolor="black", linewidth=0))
    box = HPacker(children=[arrow, TextArea(label, textprops=dict(size=8))], align="center", pad=0, sep=6)
    ax.add_artist(AnchoredOffsetbox(loc="upper center", child=box, pad=0.0, borderpad=0.0, frameon=False,
                                    bbox_to_anchor=(0.5, 0.0), bbox_transform=_below(ax, 50.0)))


_HATCH = dict(hatch="////", edgecolor="#7a1f1f")


def _hatch_holes(ax, grid, neg_cells: np.ndarray) -> None:
    """Hatch the hole cells among the ``-inf`` cells (the others: no way to a goal)."""
    from matplotlib.collections import PatchCollection
    from matplotlib.patches import Rectangle

    holes = np.argwhere((grid.cells == "O") & neg_cells)
    if holes.size and max(grid.shape) <= 200:
        ax.add_collection(PatchCollection([Rectangle((c - 0.5, r - 0.5), 1, 1) for r, c in holes],
                                          facecolor="none", linewidth=0, zorder=0.5, **_HATCH))


def _value_handles(grid, ax) -> list:
    """Legend patches of :func:`plot_value`: obstacles, holes and other ``-inf`` cells, where present."""
    from matplotlib.patches import Patch

    back = np.asarray(ax.images[0].get_array())
    handles = []
    if np.any(back == 1):
        handles.append(Patch(facecolor=OBSTACLE_COLOR, label="obstacle"))
    neg = back == 2
    hole = neg & (grid.cells == "O")
    if hole.any():
        handles.append(Patch(facecolor=NEG_INF_COLOR, linewidth=0, label=r"hole ($V = -\infty$)", **_HATCH))
    if np.any(neg & ~hole):
        handles.append(Patch(facecolor=NEG_INF_COLOR, label=r"no way to a goal ($V = -\infty$)"))
    return handles


def _corner_letters(ax, grid, *, dark: bool) -> None:
    """``X``, ``S`` small in the upper-left corner of their cells (an arrow fills the centre), ``$`` centred."""
    if max(grid.shape) > 60:
        return
    from matplotlib import patheffects

    effects = None if dark else [patheffects.withStroke(linewidth=1.6, foreground="black")]
    colour = "black" if dark else "white"
    for ch in ("X", "S", "$"):
        for r, c in np.argwhere(grid.cells == ch):
            x, y, ha, va = (c, r, "center", "center") if ch == "$" else (c - 0.44, r - 0.42, "left", "top")
            ax.text(x, y, ch, ha=ha, va=va, fontsize=9 if ch == "$" else 6, fontweight="bold", color=colour,
                    path_effects=effects, zorder=6)


def expected_displacement(grid: GridWorld, policy: Solution | sp.spmatrix) -> np.ndarray:
    """Expected move ``E[cell(s') - cell(s)]`` of each state under a transition matrix.

    Parameters
    ----------
    grid : GridWorld
    policy : scipy.sparse matrix or Solution
        Row-stochastic transitions over the grid's states (e.g. ``Solution.policy``).

    Returns
    -------
    ndarray, shape (n_states, 2)
        ``(d_row, d_col)`` per state, in cells (0 on absorbing states).

    Examples
    --------
    >>> import lmdp
    >>> grid = lmdp.GridWorld.from_text("X.$")
    >>> expected_displacement(grid, lmdp.solve(grid.to_lmdp())).round(2).tolist()
    [[0.0, 0.82], [0.0, 0.82], [0.0, 0.0]]
    """
    pi = policy.policy if hasattr(policy, "policy") else policy
    rc = _state_cells(grid).astype(float)
    if pi.shape != (grid.n_states, grid.n_states):
        raise ValueError(f"policy must be {grid.n_states} x {grid.n_states}, got {pi.shape}")
    return np.asarray(pi @ rc) - rc


def plot_policy(grid: GridWorld, solution: Solution | sp.spmatrix, *, background: str | None = "value", ax: Axes | None = None, title: str | None = None,
                cmap: str = "viridis", color: str | None = None) -> Axes:
    """Flow arrows of the optimal controlled policy: the expected move from every cell.

    Parameters
    ----------
    grid : GridWorld
    solution : Solution or scipy.sparse matrix
        A :class:`~lmdp.Solution` of ``grid.to_lmdp()`` (its :meth:`~lmdp.Solution.policy`), or a
        row-stochastic matrix over the grid's states.
    background : {"value", "desirability", None}
        Heatmap under the arrows (:func:`plot_value`, needs a Solution), or None for the map.
    ax : matplotlib.axes.Axes, optional
    title : str, optional
    cmap : str
        Colour map of the background heatmap.
    color : str, optional
        Arrow colour; default white (black edges) over a heatmap, dark blue over the map.

    Returns
    -------
    matplotlib.axes.Axes
        The quiver is the axes' last :class:`~matplotlib.quiver.Quiver` collection; an arrow of
        one cell's length is shown as the key.

    Notes
    -----
    Each arrow starts at a non-terminal cell with a finite value and points along
    ``sum_j pi_ij (cell_j - cell_i)`` (:func:`expected_displacement`); its length is that
    expectation in cells (staying and moves that cancel shorten it). States with ``V = -inf``
    keep the passive dynamics and get no arrow.

    Examples
    --------
    >>> import lmdp
    >>> from lmdp import plot
    >>> grid = lmdp.GridWorld.named("tiny")
    >>> ax = plot.plot_policy(grid, lmdp.solve(grid.to_lmdp()))
    >>> len(ax.collections) >= 1 and ax.images[-1].colorbar is not None
    True
    >>> plot.close(ax)
    """
    has_values = hasattr(solution, "V")
    if background is not None and not has_values:
        raise ValueError("a background heatmap needs a Solution; pass background=None with a policy matrix")
    if background is not None:
        ax = plot_value(grid, solution, kind=background,
                        ax=_paper_axes(ax, _grid_figsize(grid, extra_width=0.6, extra_height=0.25)),
                        cmap=cmap, title="", letters=False, legend=False)
        handles = _value_handles(grid, ax)
    else:
        ax = _paper_axes(ax, _grid_figsize(grid, extra_height=0.25))
        from matplotlib.colors import ListedColormap

        cells = grid.cells
        code = np.zeros(cells.shape, dtype=int)
        code[cells == "#"] = 1
        code[cells == "O"] = 2
        code[cells == "$"] = 3
        ax.imshow(code, cmap=ListedColormap(_MAP_COLORS), vmin=0, vmax=3, interpolation="nearest", zorder=0)
        _format_grid_axes(ax, grid)
        handles = _map_handles(grid)
    _corner_letters(ax, grid, dark=background is None)
    if handles:
        ax.legend(handles=handles, loc="upper center", bbox_to_anchor=(0.5, 0.0), bbox_transform=_below(ax),
                  ncol=len(handles), frameon=False, fontsize=8)
    d = expected_displacement(grid, solution)
    rc = _state_cells(grid)
    model = solution.model if has_values else None
    show = ~np.asarray(model.terminal) if model is not None else np.asarray(np.abs(d).sum(axis=1) > 0)
    if has_values:
        show &= np.isfinite(solution.V)
    fill = color or ("white" if background is not None else "#1f4fd1")
    edge = "black" if fill == "white" else fill
    width = 0.0045  # shaft width, a fraction of the axes width
    ax.quiver(rc[show, 1], rc[show, 0], d[show, 1], d[show, 0], angles="xy", scale_units="xy", scale=1 / _ARROW,
              pivot="mid", color=fill, edgecolor=edge, linewidth=0.4, width=width, headwidth=3.5, headlength=4,
              zorder=5)
    _arrow_key(ax, shaft=width * grid.shape[1], label="expected move of 1 cell")
    ax.set_title(title if title is not None else "Optimal controlled policy: expected move per cell", fontsize=10)
    return ax


def plot_trajectories(grid: GridWorld, paths: Sequence[Sequence[int]], *, labels: Sequence[str] | None = None,
                      ax: Axes | None = None, title: str | None = None, spread: float = 0.3,
                      max_legend: int = 10) -> Axes:
    """Several trajectories drawn over the map, each in its own colour, with a legend.

    Parameters
    ----------
    grid : GridWorld
    paths : sequence of sequences of int, or dict
        State trajectories (e.g. from :meth:`lmdp.Solution.sample`); a dict maps labels to
        trajectories.
    labels : sequence of str, optional
        One per trajectory; default ``"sample 1"``, ``"sample 2"``, ... Each legend entry adds
        the number of steps.
    ax : matplotlib.axes.Axes, optional
    title : str, optional
    spread : float
        Trajectory ``k`` of ``K`` is shifted by up to ``spread / 2`` of a cell (the same for all
        its points) so that overlapping trajectories stay visible (default 0.3; 0: none).
    max_legend : int
        Legend entries beyond this many are summarised as "... (k more)".

    Returns
    -------
    matplotlib.axes.Axes
        One line per trajectory (plus start and end markers) and the legend.

    Examples
    --------
    >>> import lmdp
    >>> from lmdp import plot
    >>> grid = lmdp.GridWorld.named("tiny")
    >>> sol = lmdp.solve(grid.to_lmdp())
    >>> ax = plot.plot_trajectories(grid, [sol.sample(grid.start, rng=k) for k in range(3)])
    >>> [t.get_text().split(":")[0] for t in ax.get_legend().get_texts()][:3]
    ['sample 1', 'sample 2', 'sample 3']
    >>> plot.close(ax)
    """
    from matplotlib.lines import Line2D

    if isinstance(paths, dict):
        labels = list(paths) if labels is None else list(labels)
        paths = list(paths.values())
    paths = [np.asarray(p, dtype=np.int64).ravel() for p in paths]
    if not paths:
        raise ValueError("paths must hold at least one trajectory")
    labels = [f"sample {k + 1}" for k in range(len(paths))] if labels is None else list(labels)
    if len(labels) != len(paths):
        raise ValueError(f"{len(labels)} labels for {len(paths)} trajectories")
    ax = _paper_axes(ax, _grid_figsize(grid, extra_width=1.4))
    _draw_map(ax, grid)
    rc_all = _state_cells(grid)
    K = len(paths)
    offsets = (np.linspace(-spread / 2, spread / 2, K) if K > 1 else np.zeros(1))
    handles = []
    for k, (p, lab) in enumerate(zip(paths, labels)):
        if p.size and (p.min() < 0 or p.max() >= grid.n_states):
            raise ValueError(f"trajectory {k}: states must be in [0, {grid.n_states})")
        rc = rc_all[p].astype(float) + offsets[k]
        colour = _LINE_COLORS[k % len(_LINE_COLORS)]
        (line,) = ax.plot(rc[:, 1], rc[:, 0], color=colour, linewidth=1.6, alpha=0.9, zorder=3,
                          label=f"{lab}: {p.size - 1} steps", solid_capstyle="round")
        if p.size:
            ax.plot(rc[-1, 1], rc[-1, 0], marker="o", markersize=4.5, color=colour, markeredgecolor="white",
                    markeredgewidth=0.6, zorder=4)
        if k < max_legend:
            handles.append(line)
    if K > max_legend:
        handles.append(Line2D([], [], color="none", label=f"... ({K - max_legend} more)"))
    handles.append(Line2D([], [], color="#444444", marker="o", linestyle="none", markersize=4.5,
                          markeredgecolor="white", label="end of trajectory"))
    handles += _map_handles(grid)
    ax.legend(handles=handles, loc="center left", bbox_to_anchor=(1.02, 0.5), frameon=False, fontsize=8)
    ax.set_title(title if title is not None else f"{K} sampled trajector{'y' if K == 1 else 'ies'}", fontsize=10)
    return ax


def plot_detour(segments: Sequence[tuple[GridWorld, Sequence[int]]], *, ax: Axes | None = None,
                title: str | None = None, labels: Sequence[str] | None = None, spread: float = 0.3) -> Axes:
    """A walk through a changing map (Tolman's detour): each stretch between two changes in its
    own colour, over the map as it is at the end, the changed cells marked.

    Parameters
    ----------
    segments : sequence of (GridWorld, sequence of int)
        The map of each stretch and the states visited on it, in that map's own numbering
        (a change renumbers the states, :meth:`lmdp.GridWorld.state_map`); the first state
        of a stretch is the last of the one before. ``lmdp run MAP --out FILE`` draws its
        walk with this.
    ax : matplotlib.axes.Axes, optional
    title : str, optional
    labels : sequence of str, optional
        One per stretch; default ``"before the change"`` / ``"after change k"``. Each legend
        entry adds the number of steps.
    spread : float
        Stretch ``k`` of ``K`` is shifted by up to ``spread / 2`` of a cell so that a stretch
        that walks back along the one before stays visible (default 0.3; 0: none).

    Returns
    -------
    matplotlib.axes.Axes
        The final map, one line per stretch, a star where the agent re-planned, the cells
        that changed outlined in red, and the legend.

    Raises
    ------
    ValueError
        For no stretches, maps of different shapes, a state out of range or a wrong number
        of labels.

    Examples
    --------
    >>> import lmdp
    >>> from lmdp import plot
    >>> g = lmdp.GridWorld.named("detour")
    >>> g2 = g.at_step(5)
    >>> before = [g.state_of(7 - k, 3) for k in range(6)]
    >>> after = [g2.state_of(*cell) for cell in [(2, 3), (3, 3), (4, 3)]]
    >>> ax = plot.plot_detour([(g, before), (g2, after)])
    >>> [t.get_text() for t in ax.get_legend().get_texts()][:2]
    ['before the change: 5 steps', 'after the change at step 5: 2 steps']
    >>> plot.close(ax)
    """
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch, Rectangle

    from .domains.maps import GridChange

    segments = [(g, np.asarray(p, dtype=np.int64).ravel()) for g, p in segments]
    if not segments:
        raise ValueError("segments must hold at least one stretch of the walk")
    shape = segments[0][0].shape
    if any(g.shape != shape for g, _ in segments):
        raise ValueError("the maps of a walk must all have one shape")
    for k, (g, p) in enumerate(segments):
        if p.size and (p.min() < 0 or p.max() >= g.n_states):
            raise ValueError(f"stretch {k}: states must be in [0, {g.n_states})")
    steps_at = np.cumsum([0] + [max(p.size - 1, 0) for _, p in segments])
    if labels is None:
        labels = ["before the change" if len(segments) == 2 else "before any change"] if len(segments) > 1 else ["walk"]
        labels += [f"after the change at step {steps_at[k]}" if len(segments) == 2 else
                   f"after change {k} (step {steps_at[k]})" for k in range(1, len(segments))]
    labels = list(labels)
    if len(labels) != len(segments):
        raise ValueError(f"{len(labels)} labels for {len(segments)} stretches")
    final = segments[-1][0]
    width, height = _grid_figsize(final)
    ax = _paper_axes(ax, (width, height + 1.2))  # room for the legend under the map
    _draw_map(ax, final)
    handles = []
    K = len(segments)
    offsets = np.linspace(-spread / 2, spread / 2, K) if K > 1 else np.zeros(1)
    for k, ((g, p), lab) in enumerate(zip(segments, labels)):
        rc = _state_cells(g)[p].astype(float) + offsets[k]
        colour = _LINE_COLORS[k % len(_LINE_COLORS)]
        (line,) = ax.plot(rc[:, 1], rc[:, 0], color=colour, linewidth=2.0, alpha=0.85, zorder=3 + k * 0.01,
                          solid_capstyle="round", label=f"{lab}: {max(p.size - 1, 0)} steps")
        handles.append(line)
        if k and p.size:
            ax.plot(rc[0, 1], rc[0, 0], marker="*", markersize=13, color=colour, markeredgecolor="black",
                    markeredgewidth=0.6, zorder=5)
    for (a, _), (b, _) in zip(segments, segments[1:]):
        for r, c in GridChange.between(a, b).cells:
            ax.add_patch(Rectangle((c - 0.5, r - 0.5), 1, 1, fill=False, edgecolor="#e00000", linewidth=2.2, zorder=4))
    if len(segments) > 1:
        handles.append(Line2D([], [], color="#444444", marker="*", linestyle="none", markersize=11,
                              markeredgecolor="black", label="re-planned here"))
        handles.append(Patch(facecolor="none", edgecolor="#e00000", linewidth=2.0, label="changed cell"))
    handles += _map_handles(final)
    ax.legend(handles=handles, loc="upper center", bbox_to_anchor=(0.5, -0.14), frameon=False, fontsize=8, ncol=2)
    total = int(steps_at[-1])
    ax.set_title(title if title is not None else f"A walk of {total} steps through a changing map", fontsize=10)
    return ax


def _as_runs(curves) -> np.ndarray:
    """A (seeds, points) float array: ragged runs are cut to the shortest."""
    if isinstance(curves, np.ndarray) and curves.ndim == 2:
        return curves.astype(float)
    if np.isscalar(curves) or not hasattr(curves, "__len__") or len(curves) == 0:
        raise ValueError("a learning curve must be a sequence of values, or one sequence per seed")
    runs = [np.asarray(c, dtype=float).ravel() for c in (curves if np.ndim(curves[0]) else [curves])]
    n = min(r.size for r in runs)
    if n == 0:
        raise ValueError("a learning curve has no points")
    return np.vstack([r[:n] for r in runs])


BANDS = ("ci95", "percentile", "std", None)


def _band(runs: np.ndarray, band, percentiles) -> tuple[np.ndarray, np.ndarray, str]:
    m = runs.mean(axis=0)
    k = runs.shape[0]
    if band == "ci95":
        half = 1.96 * runs.std(axis=0, ddof=1) / np.sqrt(k) if k > 1 else np.zeros_like(m)
        return m - half, m + half, "95% CI"
    if band == "std":
        s = runs.std(axis=0, ddof=1) if k > 1 else np.zeros_like(m)
        return m - s, m + s, "± 1 s.d."
    if band == "percentile":
        lo, hi = np.percentile(runs, percentiles, axis=0)
        return lo, hi, f"{percentiles[0]:g}-{percentiles[1]:g} percentile"
    raise ValueError(f"band must be one of {BANDS}, got {band!r}")


def plot_learning_curves(curves_by_label: Mapping[Any, Any], *, x: Sequence[float] | np.ndarray | None = None,
                         band: str | None = "ci95",
                         percentiles: tuple[float, float] = (2.5, 97.5), window: int = 1, raw: bool = False,
                         reference: float | Mapping[str, float] | None = None, reference_label: str = "optimum",
                         ax: Axes | None = None, xlabel: str = "episode", ylabel: str = "return per episode",
                         title: str | None = None, ylim: tuple[float, float] | None = None,
                         legend_loc: str = "best") -> Axes:
    """Learning curves over several seeds: the mean with a confidence band, one per label.

    Parameters
    ----------
    curves_by_label : dict
        ``{label: runs}``; ``runs`` is an array of shape ``(seeds, points)`` or a list of 1-D
        per-seed curves (cut to the shortest). One seed draws the curve without a band.
    x : array_like, optional
        The x value of each point (default 1, 2, ...).
    band : {"ci95", "percentile", "std", None}
        ``"ci95"`` (default): ``mean +- 1.96 * sem`` with ``sem = s / sqrt(seeds)`` and the
        sample standard deviation ``s`` (ddof 1), the normal-approximation 95 % confidence
        interval of the mean; ``"percentile"``: the ``percentiles`` of the seeds (spread, not
        uncertainty of the mean); ``"std"``: ``mean +- s``; None: no band.
    percentiles : (float, float)
        For ``band="percentile"`` (default 2.5 and 97.5).
    window : int
        Moving average over ``window`` points of each seed's curve before the statistics
        (default 1: none); the smoothed point is plotted at the window's last x.
    raw : bool
        Also draw the unsmoothed mean of each label, thin and pale, under the smoothed one
        (Figures 5.2-5.4: every episode and its moving average). Default False.
    reference : float or dict, optional
        A horizontal dashed line (e.g. the optimal return), or ``{label: value}`` for several.
    reference_label : str
        Legend text of a single reference line.
    ax : matplotlib.axes.Axes, optional
    xlabel, ylabel, title : str
    ylim : (float, float), optional
    legend_loc : str
        Where the legend goes (matplotlib's ``loc``; default ``"best"``).

    Returns
    -------
    matplotlib.axes.Axes
        One line per label (plus reference lines), a shaded band per label with several seeds,
        and a legend whose title describes the band.

    Examples
    --------
    >>> import numpy as np
    >>> from lmdp import plot
    >>> rng = np.random.default_rng(0)
    >>> ax = plot.plot_learning_curves({"A": rng.normal(size=(5, 50)), "B": rng.normal(1, 1, (5, 50))})
    >>> [t.get_text() for t in ax.get_legend().get_texts()], len(ax.collections)
    (['A', 'B'], 2)
    >>> plot.close(ax)
    """
    if not curves_by_label:
        raise ValueError("curves_by_label must hold at least one curve")
    window = int(window)
    if window < 1:
        raise ValueError(f"window must be >= 1, got {window}")
    ax = _paper_axes(ax)
    seeds = set()
    what = None
    for k, (label, curves) in enumerate(curves_by_label.items()):
        runs = _as_runs(curves)
        colour = _LINE_COLORS[k % len(_LINE_COLORS)]
        if raw:
            xr = np.arange(1, runs.shape[1] + 1) if x is None else np.asarray(x, dtype=float)[: runs.shape[1]]
            ax.plot(xr, runs.mean(axis=0)[: xr.size], color=colour, alpha=0.4, linewidth=0.6, zorder=2.5)
        if window > 1:
            if runs.shape[1] < window:
                raise ValueError(f"{label}: {runs.shape[1]} points is fewer than the window {window}")
            c = np.cumsum(np.pad(runs, ((0, 0), (1, 0))), axis=1)
            runs = (c[:, window:] - c[:, :-window]) / window
        xs = (np.arange(1, runs.shape[1] + window) if x is None else np.asarray(x, dtype=float))[window - 1:]
        xs = xs[: runs.shape[1]]
        runs = runs[:, : xs.size]
        ax.plot(xs, runs.mean(axis=0), color=colour, linewidth=1.6, label=str(label), zorder=3)
        seeds.add(runs.shape[0])
        if band is not None and runs.shape[0] > 1:
            lo, hi, what = _band(runs, band, percentiles)
            ax.fill_between(xs, lo, hi, color=colour, alpha=0.22, linewidth=0, zorder=2)
        elif band not in BANDS:
            raise ValueError(f"band must be one of {BANDS}, got {band!r}")
    refs = {} if reference is None else (dict(reference) if isinstance(reference, dict)
                                         else {reference_label: float(reference)})
    for j, (lab, val) in enumerate(refs.items()):
        ax.axhline(val, color="black", linestyle=(0, (4, 2 + 2 * j)), linewidth=0.9, label=f"{lab} ({val:.4g})",
                   zorder=1)
    n_seeds = ", ".join(str(s) for s in sorted(seeds))
    smooth = f", moving average {window}" if window > 1 else ""
    plural = "s" if seeds != {1} else ""
    head = f"mean ± {what}, {n_seeds} seed{plural}{smooth}" if what else f"mean, {n_seeds} seed{plural}{smooth}"
    ax.legend(frameon=False, fontsize=8, title=head, title_fontsize=8, loc=legend_loc)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    if ylim is not None:
        ax.set_ylim(*ylim)
    if title:
        ax.set_title(title, fontsize=10)
    return ax


def plot_convergence_traces(traces_by_label: Mapping[Any, Any], *, ax: Axes | None = None, tol: float | None = None,
                            rates: Mapping[Any, float] | None = None, xlabel: str = "iteration",
                            ylabel: str = "residual (log scale)",
                            title: str | None = "Convergence of the solvers") -> Axes:
    """Residual against iteration on a log y axis, one line per method.

    Parameters
    ----------
    traces_by_label : dict
        ``{label: trace}``, e.g. ``{"power": solve(m, method="power").trace, ...}``. Values that
        are not positive and finite cannot be drawn on a log axis and are left out; a trace
        with none left is named in the legend with "(no iterations)".
    ax : matplotlib.axes.Axes, optional
    tol : float, optional
        A dashed horizontal line at the tolerance.
    rates : dict, optional
        ``{label: rho}``: a dotted line ``trace[0] * rho ** (k - 1)`` in the label's colour, the
        predicted linear rate (e.g. :func:`lmdp.convergence_rate` for Z-iteration).
    xlabel, ylabel, title : str

    Returns
    -------
    matplotlib.axes.Axes
        One line per trace (plus rate and tolerance lines), ``yscale == "log"``, a legend.

    Examples
    --------
    >>> import lmdp
    >>> from lmdp import plot
    >>> m = lmdp.GridWorld.named("tiny").to_lmdp()
    >>> traces = {k: lmdp.solve(m, method=k).trace for k in ("power", "newton")}
    >>> ax = plot.plot_convergence_traces(traces, tol=1e-10)
    >>> ax.get_yscale(), [t.get_text().split(" ")[0] for t in ax.get_legend().get_texts()]
    ('log', ['power', 'newton', 'tolerance'])
    >>> plot.close(ax)
    """
    from matplotlib.lines import Line2D

    if not traces_by_label:
        raise ValueError("traces_by_label must hold at least one trace")
    ax = _paper_axes(ax)
    rates = rates or {}
    extra = []
    for k, (label, trace) in enumerate(traces_by_label.items()):
        t = np.asarray(trace, dtype=float).ravel()
        it = np.arange(1, t.size + 1)
        ok = np.isfinite(t) & (t > 0)
        colour = _LINE_COLORS[k % len(_LINE_COLORS)]
        if not ok.any():
            extra.append(Line2D([], [], color=colour, label=f"{label} (no iterations)"))
            continue
        ax.plot(it[ok], t[ok], color=colour, marker=_MARKERS[k % len(_MARKERS)], markersize=3.5, linewidth=1.3,
                label=f"{label} ({t.size} iterations)", zorder=3)
        if label in rates:
            rho = float(rates[label])
            first = int(np.flatnonzero(ok)[0])
            ax.plot(it[first:], t[first] * rho ** (it[first:] - it[first]), linestyle=":", color=colour,
                    linewidth=1.2, label=rf"predicted rate $\rho^k$, $\rho$ = {rho:.3g}", zorder=2)
    if tol is not None:
        ax.axhline(float(tol), color="black", linestyle="--", linewidth=0.8, label=f"tolerance {tol:.0e}", zorder=1)
    ax.set_yscale("log")
    handles, _ = ax.get_legend_handles_labels()
    ax.legend(handles=handles + extra, frameon=False, fontsize=8, loc="best")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3, which="both")
    if title:
        ax.set_title(title, fontsize=10)
    return ax


def _hierarchy_layers(h):
    """``[(base states of the subtask sites, H)]`` per layer of a (local) hierarchy, with ``H``
    the (K, K + |T|) passive dynamics of the layer above (4.2.1, 4.2.2) as a dense array."""
    from .hierarchy import higher_layer

    if hasattr(h, "layers"):
        out, below = [], None
        for layer in h.layers:
            sites = np.asarray(layer.sites, dtype=np.int64)
            base_sites = sites if below is None else below[sites]
            _, H = higher_layer(layer.model, layer.n_base, sites, step_reward=getattr(h, "higher_step_reward", -1.0))
            out.append((base_sites, H.toarray()))
            below = base_sites
        return out
    sites = np.asarray(h.sites, dtype=np.int64)
    _, H = higher_layer(h.aug, h.base.n_states, sites)
    return [(sites, H.toarray())]


def plot_hierarchy(hlmdp_or_grid: HierarchicalLMDP | LocalHierarchicalLMDP | GridWorld, *,
                   grid: GridWorld | None = None, layers: int = 2, edges: bool = True, min_probability: float = 1e-3,
                   probabilities: bool | None = None, run: HierarchyRun | None = None, ax: Axes | None = None,
                   title: str | None = None) -> Axes:
    """The layers of a hierarchical LMDP on its grid: subtask states per layer and the edges of
    the layer above between them.

    Parameters
    ----------
    hlmdp_or_grid : HierarchicalLMDP, LocalHierarchicalLMDP or GridWorld
        A hierarchy built on a grid (``from_grid`` remembers it), or a grid, for which
        ``HierarchicalLMDP.from_grid(grid, layers=layers)`` is built.
    grid : GridWorld, optional
        The grid of a hierarchy that was not built by ``from_grid``.
    layers : int
        Layers to build when a grid is given (default 2).
    edges : bool
        Draw the passive dynamics of the layer above each layer (4.2.1, 4.2.2): an arrow from
        subtask state ``i`` to subtask state ``j`` (or to a goal) where the walk of the layer
        below, started at ``i``'s site, leaves through ``j`` with probability at least
        ``min_probability``; the arrow's width grows with the square root of that probability.
        Exits into holes are left out.
    min_probability : float
        Smallest probability drawn (default 0.001).
    probabilities : bool, optional
        Print each edge's probability on it; default when there are at most 12 edges.
    run : HierarchyRun or sequence of int, optional
        A trajectory to draw as well (e.g. ``hlmdp.run(rng=0)``).
    ax : matplotlib.axes.Axes, optional
    title : str, optional

    Returns
    -------
    matplotlib.axes.Axes
        The map, one marker set per layer (legend "layer 1 subtask states (K)", ...), the edge
        arrows as patches and the optional trajectory.

    Notes
    -----
    Layer ``l + 1``'s subtask sites are states of layer ``l``'s layer above, i.e. subtasks of
    layer ``l``; they are drawn at the cell of the base site they stand for, with a larger
    marker.

    Examples
    --------
    >>> import lmdp
    >>> from lmdp import plot
    >>> ax = plot.plot_hierarchy(lmdp.GridWorld.named("paper"))
    >>> [t.get_text() for t in ax.get_legend().get_texts()][:2]
    ['layer 1 subtask states (3)', 'layer 2 subtask states (1)']
    >>> len(ax.patches) > 0  # the edges of the layers above
    True
    >>> plot.close(ax)
    """
    from matplotlib.lines import Line2D

    from .domains import GridWorld

    if isinstance(hlmdp_or_grid, GridWorld):
        from .hierarchy import HierarchicalLMDP

        grid = hlmdp_or_grid
        h = HierarchicalLMDP.from_grid(grid, layers=layers)
    else:
        h = hlmdp_or_grid
        grid = grid if grid is not None else getattr(h, "grid", None)
        if grid is None:
            raise ValueError("the hierarchy has no grid: build it with from_grid or pass grid=")
    stack = _hierarchy_layers(h)
    ax = _paper_axes(ax, _grid_figsize(grid, extra_width=2.4))
    _draw_map(ax, grid, alpha=0.6, subtasks=False)
    rc_all = _state_cells(grid)
    goals = [(m, int(t)) for m, t in enumerate(np.flatnonzero(grid.to_lmdp().terminal))
             if grid.cells[tuple(rc_all[t])] == "$"]
    styles = [("o", 9, "#ff7f0e"), ("s", 15, "#8e44ad"), ("D", 19, "#17a2b8"), ("h", 22, "#d63384")]
    # columns of each H: the layer's K subtask states, then the terminal states in order
    found = [[(i, t, float(H[i, j])) for i in range(sites.size)
              for j, t in [(j, int(sites[j])) for j in range(sites.size)] + [(sites.size + m, t) for m, t in goals]
              if j != i and H[i, j] >= min_probability] if edges else [] for sites, H in stack]
    n_edges = sum(map(len, found))
    numbers = n_edges <= 12 if probabilities is None else bool(probabilities)
    edge_handles = []
    for l, (sites, H) in enumerate(stack):
        marker, size, colour = styles[l % len(styles)]
        K = sites.size
        for i, t, p in found[l]:
            _edge(ax, rc_all[sites[i]], rc_all[t], p, colour, rad=0.18 if l % 2 == 0 else -0.3, shrink=6 + 3 * l,
                  zorder=3 + l, label=numbers)
        if found[l]:
            edge_handles.append(Line2D([], [], color=colour, linewidth=1.5, alpha=0.75,
                                       label=f"layer {l + 2} passive edges (width ~ $\\sqrt{{p}}$)"))
        rc = rc_all[sites]
        ax.plot(rc[:, 1], rc[:, 0], linestyle="none", marker=marker, markersize=size,
                markerfacecolor=colour if l == 0 else "none", markeredgecolor=colour, markeredgewidth=1.8,
                zorder=8 + l, label=f"layer {l + 1} subtask states ({K})")
        if l == 0:
            for k, (r, c) in enumerate(rc):
                ax.text(c, r, str(k), fontsize=6.5, ha="center", va="center", color="white", fontweight="bold",
                        zorder=12)
    marks, _ = ax.get_legend_handles_labels()
    if run is not None:
        traj = np.asarray(getattr(run, "trajectory", run), dtype=np.int64).ravel()
        if traj.size == 0 or traj.min() < 0 or traj.max() >= rc_all.shape[0]:
            raise ValueError(f"run: states must be in [0, {rc_all.shape[0]}) and there must be at least one")
        n_events = len(getattr(run, "events", ()))
        rc = rc_all[traj]
        (line,) = ax.plot(rc[:, 1], rc[:, 0], color="#1f4fd1", linewidth=1.4, alpha=0.8, zorder=2,
                          label=f"run: {traj.size - 1} steps" + (f", {n_events} subtask events"
                                                                 if hasattr(run, "events") else ""))
        marks.append(line)
    ax.legend(handles=marks + edge_handles + _map_handles(grid, alpha=0.6), loc="center left",
              bbox_to_anchor=(1.02, 0.5), frameon=False, fontsize=8, markerscale=0.6)
    n = len(stack)
    ax.set_title(title if title is not None else f"Hierarchical LMDP: {n} layer{'s' if n > 1 else ''} of subtask states",
                 fontsize=10)
    return ax


def _edge(ax, start, end, p: float, colour: str, *, rad: float, shrink: float, zorder: float,
          label: bool = True) -> None:
    """A curved arrow from cell ``start`` to cell ``end`` (``(row, col)``), its probability on it."""
    from matplotlib.patches import FancyArrowPatch

    (r0, c0), (r1, c1) = start, end
    ax.add_patch(FancyArrowPatch((c0, r0), (c1, r1), connectionstyle=f"arc3,rad={rad}",
                                 arrowstyle="-|>,head_length=4,head_width=2.2", mutation_scale=1,
                                 linewidth=0.6 + 3.0 * np.sqrt(p), color=colour, alpha=0.75, shrinkA=shrink,
                                 shrinkB=shrink, zorder=zorder))
    # the control point of arc3 lies rad * |d| off the midpoint, perpendicular; the curve passes half way
    if not label:
        return
    mx, my = (c0 + c1) / 2 - rad / 2 * (r1 - r0), (r0 + r1) / 2 + rad / 2 * (c1 - c0)  # rows point down
    text = "1" if p >= 0.9995 else f"{p:.3f}".rstrip("0").rstrip(".")
    ax.text(mx, my, text, fontsize=6.5, ha="center", va="center", color=colour, zorder=zorder + 4,
            bbox=dict(boxstyle="round,pad=0.12", facecolor="white", edgecolor="none", alpha=0.85))


def close(ax: Axes) -> None:
    """Close the figure of ``ax`` (free its memory without saving it).

    Parameters
    ----------
    ax : matplotlib.axes.Axes
    """
    _plt().close(ax.figure)
