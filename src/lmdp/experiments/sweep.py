"""Experiment sweeps: a grid of runs (maps x temperatures x seeds x agents) and one tidy table.

A sweep runs every combination of its maps, temperatures, seeds and agents once and returns one
row per run (:data:`COLUMNS`); :func:`write_table` writes the rows as CSV or Parquet, atomically.
A run is measured as in the essay's experiment (:mod:`lmdp.experiments.paper`):

- ``lmdp``: build the grid's LMDP, solve it and sample one trajectory of the optimal policy
  (``Solution.sample(start, rng=seed)``);
- ``hlmdp``: build the hierarchy on the map's ``S`` cells (placed automatically without
  them), presolve it and run Algorithm 3 once (``HierarchicalLMDP.run(seed=seed)``);
- ``q``: ``episodes`` epsilon-greedy Q-learning episodes on the grid's MDP, then the greedy
  path. Q-learning works on the MDP, which has no temperature: its rows differ by seed only.

``reached_goal`` says whether the path ends in a goal ``$``, ``return`` is the sum of the state
rewards along it (-1 per step and +10 at the goal on the built-in maps, ``-inf`` into a hole),
``steps`` its number of moves and ``seconds`` the wall time of the whole run, the grid's
construction included (as in the essay; each process loads the compiled kernels once before
its first timed run). A run that raises is not fatal: its row carries
``error = "ExceptionType: message"`` and no measures (``None``).

Runs go one after the other, or, given a ``distributed.Client``, as tasks on its cluster
(Dask is imported only then).

Faults
------
A worker that dies during a sweep loses its runs; the scheduler runs them again on the others
(up to ``distributed.scheduler.allowed-failures`` times per run). Beyond that, or if the cluster
goes away, :class:`SweepError` ends the sweep, naming the run, and no table is written: a partial
table is never written as if it were complete.
"""

from __future__ import annotations

from concurrent.futures import CancelledError

import contextlib
import csv
import hashlib
import io
import math
import numbers
import os
import time
from dataclasses import dataclass, field
from itertools import product
from pathlib import Path
from typing import TYPE_CHECKING, Iterable

if TYPE_CHECKING:
    import distributed

import numpy as np

from .._callbacks import Callback, notifier
from .._files import atomic_write_binary, atomic_write_text, check_destination
from ..domains import GridWorld
from .paper import _path_return

__all__ = ["AGENTS", "COLUMNS", "Run", "SweepError", "map_label", "plan", "run_one", "sweep", "table_format",
           "write_table"]

#: The agents a sweep can run.
AGENTS = ("lmdp", "hlmdp", "q")

#: The columns of a sweep's table, in order: the run's variables, then its measures.
COLUMNS = ("map", "states", "temperature", "seed", "agent", "reached_goal", "return", "steps", "seconds", "error")

#: Table formats by file suffix.
FORMATS = {".csv": "csv", ".parquet": "parquet"}


from ..errors import SweepError  # noqa: E402,F401  (defined in lmdp.errors)


# ---------------------------------------------------------------------------- checks
def _is_int(value) -> bool:
    return isinstance(value, numbers.Integral) and not isinstance(value, bool)


def _check_temperature(value) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value) or value <= 0:
        raise ValueError(f"temperatures must be positive finite numbers, got {value!r}")
    return float(value)


def _check_seed(value) -> int:
    if not _is_int(value) or value < 0:
        raise ValueError(f"seeds must be non-negative integers, got {value!r}")
    return int(value)


def _check_agent(value) -> str:
    if value not in AGENTS:
        raise ValueError(f"unknown agent {value!r}; choose from {', '.join(AGENTS)}")
    return value


def _check_count(name: str, value) -> int:
    if not _is_int(value) or value < 1:
        raise ValueError(f"{name} must be a positive integer, got {value!r}")
    return int(value)


def _is_text(spec: str) -> bool:
    return "\n" in spec


def map_label(spec: str) -> str:
    """The ``map`` column of a map: the name or path as given; ``text:<hash>`` for map text.

    Parameters
    ----------
    spec : str
        A map name, a file path or map text.

    Returns
    -------
    str

    Examples
    --------
    >>> map_label("paper"), map_label("X.$\\n")
    ('paper', 'text:0ab56f697d75')
    """
    if _is_text(spec):
        return "text:" + hashlib.sha256(spec.encode("utf-8")).hexdigest()[:12]
    return spec


def _load(spec: str, text: str | None, temperature: float) -> GridWorld:
    """The grid of a map given by name, file or text (as ``lmdp run`` reads ``MAP_OR_NAME``)."""
    if not isinstance(spec, str):
        raise TypeError(f"a map must be a str (a built-in name, a file or map text), got {type(spec).__name__}")
    if text is not None:
        return GridWorld.from_text(text, source=spec, temperature=temperature)
    if _is_text(spec):
        return GridWorld.from_text(spec, temperature=temperature)
    return GridWorld.load(spec, temperature=temperature)


# ---------------------------------------------------------------------------- one run
@dataclass(frozen=True)
class Run:
    """One run of a sweep.

    Parameters
    ----------
    map : str
        A built-in map name (``GridWorld.names()``), a map file, or map text (anything with a
        newline, e.g. ``"X.$\\n"``).
    temperature : float
        The LMDP temperature of the grid, positive.
    seed : int
        Non-negative; the same seed gives the same run.
    agent : {"lmdp", "hlmdp", "q"}
    episodes : int
        Q-learning episodes (``q`` only). Default 2,500 (the essay).
    max_steps : int
        Most moves of an ``lmdp`` or ``hlmdp`` episode. Default 10,000.
    text : str, optional
        The map's text, read once on the client by :func:`sweep` so that workers need not see
        its file; ``map`` is then only the name of the map in the table and in messages.

    Raises
    ------
    ValueError
        For a field out of range.

    Examples
    --------
    >>> Run("tiny", 1.0, 0, "lmdp")
    Run(map='tiny', temperature=1.0, seed=0, agent='lmdp', episodes=2500, max_steps=10000)
    """

    map: str
    temperature: float
    seed: int
    agent: str
    episodes: int = 2500
    max_steps: int = 10_000
    text: str | None = field(default=None, repr=False)

    def __post_init__(self):
        if not isinstance(self.map, str):
            raise TypeError(f"map must be a str (a built-in name, a file or map text), got {type(self.map).__name__}")
        object.__setattr__(self, "temperature", _check_temperature(self.temperature))
        object.__setattr__(self, "seed", _check_seed(self.seed))
        _check_agent(self.agent)
        object.__setattr__(self, "episodes", _check_count("episodes", self.episodes))
        object.__setattr__(self, "max_steps", _check_count("max_steps", self.max_steps))

    def describe(self) -> str:
        """``map=..., temperature=..., seed=..., agent=...`` for messages."""
        return f"map={map_label(self.map)!r}, temperature={self.temperature:g}, seed={self.seed}, agent={self.agent!r}"


def _path_of(grid: GridWorld, spec: Run) -> np.ndarray:
    if grid.start is None:
        raise ValueError(f"{map_label(spec.map)}: the map has no start cell 'X'")
    if spec.agent == "lmdp":
        from ..solve import solve

        return solve(grid.to_lmdp()).sample(grid.start, rng=spec.seed, max_steps=spec.max_steps)
    if spec.agent == "hlmdp":
        from ..hierarchy import HierarchicalLMDP

        return HierarchicalLMDP.from_grid(grid).presolve().run(rng=spec.seed, max_steps=spec.max_steps).trajectory
    from ..learning.qlearning import q_learning

    return q_learning(grid, episodes=spec.episodes, rng=spec.seed).greedy_path


_WARM: set = set()


def _warm(agent: str) -> None:
    """Load an agent's compiled kernels once per process, outside the timings (as the essay's
    experiment does), so that a process's first run is not timed with them."""
    if agent in _WARM:
        return
    _WARM.add(agent)
    with contextlib.suppress(Exception):
        _path_of(GridWorld.named("tiny"), Run("tiny", 1.0, 0, agent, episodes=10))


def run_one(spec: Run) -> dict:
    """Run one agent once on one map and measure it: one row of the table.

    Parameters
    ----------
    spec : Run

    Returns
    -------
    dict
        The :data:`COLUMNS`: ``map`` (:func:`map_label`), ``states`` (of the grid),
        ``temperature``, ``seed``, ``agent``, ``reached_goal`` (bool), ``return`` (float),
        ``steps`` (int), ``seconds`` (float) and ``error`` (None). A run that raises gives
        ``error = "ExceptionType: message"``, ``None`` for ``reached_goal``, ``return`` and
        ``steps`` (and for ``states`` if the map did not load) and the seconds until it failed.
        The same spec gives the same row, ``seconds`` aside.

    Examples
    --------
    >>> row = run_one(Run("tiny", 1.0, 0, "lmdp"))
    >>> row["map"], row["states"], row["reached_goal"], row["return"], row["steps"], row["error"]
    ('tiny', 9, True, 4.0, 6, None)
    >>> run_one(Run("X.q$\\n", 1.0, 0, "hlmdp"))["error"]
    "MapError: <text>:1:3: unknown character 'q' (allowed: . # O $ X S)"
    """
    row = {"map": map_label(spec.map), "states": None, "temperature": spec.temperature, "seed": spec.seed,
           "agent": spec.agent, "reached_goal": None, "return": None, "steps": None, "seconds": None, "error": None}
    _warm(spec.agent)
    t0 = time.perf_counter()
    try:
        grid = _load(spec.map, spec.text, spec.temperature)
        row["states"] = int(grid.n_states)
        path = _path_of(grid, spec)
        rewards = grid.to_lmdp().rewards
        goals = grid.goals
        row["seconds"] = time.perf_counter() - t0
        row["reached_goal"] = bool(np.isin(int(path[-1]), goals))
        row["return"] = _path_return(grid, rewards, path)
        row["steps"] = int(len(path) - 1)
    except Exception as e:  # the run failed, not the sweep: record it
        row["seconds"] = time.perf_counter() - t0
        row["error"] = f"{type(e).__name__}: {e}"
    return row


# ---------------------------------------------------------------------------- the grid of runs
def _items(name: str, values, check) -> list:
    if isinstance(values, (str, numbers.Number)):
        values = [values]
    try:
        values = list(values)
    except TypeError:
        raise TypeError(f"{name} must be a list, got {type(values).__name__}") from None
    if not values:
        raise ValueError(f"{name} is empty: a sweep needs at least one")
    out = [check(v) for v in values]
    seen = set()
    for v in out:
        if v in seen:
            raise ValueError(f"{name} lists {v!r} twice")
        seen.add(v)
    return out


def _check_map(spec) -> str:
    if not isinstance(spec, str) or not spec:
        raise ValueError(f"maps must be non-empty strings (a built-in name, a file or map text), got {spec!r}")
    return spec


def plan(maps: str | Iterable[str], temperatures: float | Iterable[float] = (1.0,), seeds: int | Iterable[int] = (0,),
         agents: str | Iterable[str] = AGENTS, *, episodes: int = 2500,
         max_steps: int = 10_000, load: bool = True) -> list[Run]:
    """The runs of a sweep, checked, in the sweep's order.

    The order is that of :func:`itertools.product`: maps outermost, then temperatures, then
    seeds, then agents (the last varies fastest), each in the order given.

    Parameters
    ----------
    maps : str or list of str
        Built-in map names, map files or map texts (see :class:`Run`).
    temperatures : float or list of float
        Positive.
    seeds : int or iterable of int
        Non-negative, e.g. ``range(10)``.
    agents : str or list of str
        From :data:`AGENTS`.
    episodes, max_steps : int
        As for :class:`Run`.
    load : bool
        Load every map once now (default), so that a map that does not load, or has no start
        ``X``, is an input error before any run; the runs then carry the maps' text.

    Returns
    -------
    list of Run

    Raises
    ------
    ValueError
        For an empty or repeated entry, an unknown agent, a temperature that is not positive,
        a seed that is not a non-negative integer, a map that is not valid or has no start.
    OSError
        For a map file that cannot be read.

    Examples
    --------
    >>> [(r.map, r.seed, r.agent) for r in plan("tiny", seeds=[0, 1], agents=["lmdp", "q"])]
    [('tiny', 0, 'lmdp'), ('tiny', 0, 'q'), ('tiny', 1, 'lmdp'), ('tiny', 1, 'q')]
    """
    maps = _items("maps", maps, _check_map)
    temperatures = _items("temperatures", temperatures, _check_temperature)
    seeds = _items("seeds", seeds, _check_seed)
    agents = _items("agents", agents, _check_agent)
    episodes = _check_count("episodes", episodes)
    max_steps = _check_count("max_steps", max_steps)
    texts = {}
    for m in maps:
        if load:
            grid = _load(m, None, 1.0)
            if grid.start is None:
                raise ValueError(f"{map_label(m)}: the map has no start cell 'X'")
            texts[m] = grid.to_text()
        else:
            texts[m] = None
    return [Run(m, t, s, a, episodes=episodes, max_steps=max_steps, text=texts[m])
            for m, t, s, a in product(maps, temperatures, seeds, agents)]


def sweep(maps: str | Iterable[str], temperatures: float | Iterable[float] = (1.0,), seeds: int | Iterable[int] = (0,),
          agents: str | Iterable[str] = AGENTS, *, client: distributed.Client | None = None, episodes: int = 2500,
          max_steps: int = 10_000, out: str | os.PathLike | None = None,
          callback: Callback | None = None) -> list[dict]:
    """Run every combination of maps, temperatures, seeds and agents once: one row per run.

    Parameters
    ----------
    maps, temperatures, seeds, agents, episodes, max_steps
        The grid of runs, as for :func:`plan` (which checks them all before any run starts).
    client : distributed.Client, optional
        Run on its cluster, one task per run (:func:`lmdp.distributed.cluster` opens one);
        default: one after the other in this process, without importing Dask.
    out : path, optional
        Also write the table there (:func:`write_table`) once every run has finished; its
        suffix (and pyarrow, for Parquet) is checked before any run starts.
    callback : callable, optional
        ``callback(progress)`` with an :class:`lmdp.Progress` (stage ``"sweep"``, ``done`` runs
        of ``total``) each time a run finishes; the return value is ignored. The older
        ``callback(done, total)`` still works (DeprecationWarning).

    Returns
    -------
    list of dict
        One row per run (:func:`run_one`), in the order of :func:`plan` whatever order the
        runs finished in.

    Raises
    ------
    SweepError
        On a cluster, when a run's workers died too often or the cluster went away; no table
        is written.
    ValueError, OSError
        For inputs that are not valid (see :func:`plan`, :func:`table_format`).

    Examples
    --------
    >>> rows = sweep(["tiny"], [1.0, 2.0], seeds=[0], agents=["lmdp", "hlmdp"])
    >>> [(r["temperature"], r["agent"], r["reached_goal"], r["steps"]) for r in rows]
    [(1.0, 'lmdp', True, 6), (1.0, 'hlmdp', True, 6), (2.0, 'lmdp', True, 7), (2.0, 'hlmdp', True, 7)]
    """
    notify = notifier(callback, "sweep")
    if out is not None:
        table_format(out)
        check_destination(out)  # a folder or a path under a file fails now, not after every run
    specs = plan(maps, temperatures, seeds, agents, episodes=episodes, max_steps=max_steps)
    total = len(specs)
    if client is None:
        rows = []
        for spec in specs:
            rows.append(run_one(spec))
            notify(len(rows), total)
    else:
        rows = _on_cluster(client, specs, notify)
    if out is not None:
        write_table(rows, out)
    return rows


def _on_cluster(client, specs: list[Run], notify) -> list[dict]:
    from ..distributed import _import_distributed

    distributed = _import_distributed()
    total = len(specs)
    lost_workers = (distributed.KilledWorker, CancelledError)
    lost_cluster = (OSError, distributed.TimeoutError)  # CommClosedError is an OSError

    def failure(e: Exception, i: int | None) -> SweepError:
        if i is None:
            return SweepError(f"the sweep could not submit its runs to the Dask cluster; no table was written "
                              f"({type(e).__name__}: {e})")
        what = f"run {i + 1} of {total} ({specs[i].describe()})"
        if isinstance(e, lost_workers):
            why = "lost its workers too often or was cancelled"
        elif isinstance(e, lost_cluster):
            why = "lost its Dask cluster"
        else:
            why = "could not be run on the cluster"
        return SweepError(f"the sweep stopped: {what} {why}; no table was written ({type(e).__name__}: {e})")

    rows: list = [None] * total
    futures: list = []
    try:
        try:
            futures = client.map(run_one, specs, pure=False)
        except Exception as e:
            raise failure(e, None) from e
        index = {f.key: i for i, f in enumerate(futures)}
        for done, fut in enumerate(distributed.as_completed(futures), start=1):
            i = index[fut.key]
            try:
                rows[i] = fut.result()  # run_one records a run's own errors: this raises only for the cluster
            except Exception as e:
                raise failure(e, i) from e
            notify(done, total)
    finally:
        left = [f for f in futures if not f.done()]
        if left:
            with contextlib.suppress(Exception):
                client.cancel(left)
    return rows


# ---------------------------------------------------------------------------- the table
def table_format(path: str | os.PathLike) -> str:
    """The table format of a file by its suffix: ``"csv"`` or ``"parquet"``.

    Parameters
    ----------
    path : str or os.PathLike

    Returns
    -------
    str

    Raises
    ------
    ValueError
        For another suffix.
    ImportError
        For ``.parquet`` without pyarrow.

    Examples
    --------
    >>> table_format("runs.csv"), table_format("out/runs.CSV")
    ('csv', 'csv')
    """
    suffix = Path(path).suffix.lower()
    if suffix not in FORMATS:
        what = repr(suffix) if suffix else "no suffix"
        raise ValueError(f"{os.fspath(path)}: cannot write a table with {what}; use {' or '.join(FORMATS)}")
    fmt = FORMATS[suffix]
    if fmt == "parquet":
        _pyarrow()
    return fmt


def _pyarrow():
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError as e:
        raise ImportError("Parquet tables need pyarrow: pip install 'lmdp[parquet]'") from e
    return pa, pq


def _check_rows(rows: Iterable[dict]) -> list[dict]:
    rows = list(rows)
    for i, row in enumerate(rows):
        if not isinstance(row, dict) or set(row) != set(COLUMNS):
            got = sorted(row) if isinstance(row, dict) else type(row).__name__
            raise ValueError(f"row {i} is not a sweep row: need the columns {', '.join(COLUMNS)}, got {got}")
    return rows


def _csv_text(rows: list[dict]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(COLUMNS)
    for row in rows:
        w.writerow(["" if row[c] is None else row[c] for c in COLUMNS])
    return buf.getvalue()


def _arrow_table(rows: list[dict]):
    pa, _ = _pyarrow()
    schema = pa.schema([("map", pa.string()), ("states", pa.int64()), ("temperature", pa.float64()),
                        ("seed", pa.int64()), ("agent", pa.string()), ("reached_goal", pa.bool_()),
                        ("return", pa.float64()), ("steps", pa.int64()), ("seconds", pa.float64()),
                        ("error", pa.string())])
    return pa.Table.from_pylist([{c: row[c] for c in COLUMNS} for row in rows], schema=schema)


def write_table(rows: Iterable[dict], path: str | os.PathLike) -> Path:
    """Write sweep rows as one tidy table (a row per run, a column per variable), atomically.

    Parameters
    ----------
    rows : iterable of dict
        Rows of :func:`sweep` or :func:`run_one`.
    path : str or os.PathLike
        ``.csv`` (a header row, then the :data:`COLUMNS` in order; a missing value is an empty
        field, booleans are ``True``/``False``, floats round-trip) or ``.parquet`` (needs
        pyarrow; missing values are nulls). The file is written next to ``path`` and renamed
        over it: an existing file is replaced whole or not at all.

    Returns
    -------
    Path

    Raises
    ------
    ValueError
        For another suffix, or a row without exactly the :data:`COLUMNS`.
    ImportError
        For ``.parquet`` without pyarrow.

    Examples
    --------
    >>> import tempfile, pathlib
    >>> rows = sweep("tiny", agents="lmdp", seeds=[0, 1])
    >>> with tempfile.TemporaryDirectory() as d:
    ...     text = write_table(rows, pathlib.Path(d) / "runs.csv").read_text()
    >>> print(text.splitlines()[0])
    map,states,temperature,seed,agent,reached_goal,return,steps,seconds,error
    """
    fmt = table_format(path)
    rows = _check_rows(rows)
    if fmt == "csv":
        return atomic_write_text(path, _csv_text(rows))
    table = _arrow_table(rows)
    _, pq = _pyarrow()
    return atomic_write_binary(path, lambda f: pq.write_table(table, f))
