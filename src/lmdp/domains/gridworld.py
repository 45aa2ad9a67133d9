"""Grid worlds as LMDPs: the environment of the essay's chapter 5 (Figure 5.1).

A map is text, one character per cell::

    ; tiny: a 3 x 3 world
    X..
    .O.
    ..$

======  ===================================================================
``.``   free cell (reward ``step_reward``)
``#``   obstacle: not a state at all, blocks moves
``O``   hole: terminal, reward ``hole_reward`` (``-inf``: never entered)
``$``   goal: terminal, reward ``goal_reward``
``X``   the agent's start, a free cell (at most one)
``S``   a subtask state of the hierarchical method; a free cell for flat methods
======  ===================================================================

Leading lines starting with ``;`` are comments (the first one is the title). Map files are
UTF-8; lines end with ``\n`` or ``\r\n``, a leading byte-order mark is skipped and blank
lines around the map are ignored. A row holds map characters only and nothing is stripped
from it: trailing whitespace, a space or tab inside a row, a control character (``'\x00'``)
or any other character is an error at its line and column.

The passive dynamics of a free cell are uniform over staying (weight ``stay_weight``) and
each move up, down, left or right that the border and the obstacles allow (weight 1); a
blocked move is dropped, not turned into a stay. Chapter 5 gives every step (moving or
staying) the reward -1, a hole -inf and the goal +10: these are the defaults.
"""

from __future__ import annotations

import errno
import math
import operator
import unicodedata
from importlib import resources
from os import PathLike, fsdecode
from pathlib import Path

import numpy as np
import scipy.sparse as sp
from scipy import ndimage

from ..mdp import MDP
from ..model import LMDP

__all__ = ["ACTIONS", "GridWorld", "MapError", "LEGEND"]

FREE, OBSTACLE, HOLE, GOAL, START, SUBTASK = ".", "#", "O", "$", "X", "S"

#: What each map character means.
LEGEND = {
    FREE: "free cell",
    OBSTACLE: "obstacle",
    HOLE: "hole (terminal)",
    GOAL: "goal (terminal)",
    START: "agent start (free cell)",
    SUBTASK: "subtask state (free cell)",
}
COMMENT = ";"
#: The MDP actions of :meth:`GridWorld.to_mdp`, in order (essay chapter 5).
ACTIONS = ("up", "down", "left", "right", "stay")

_CODES = np.array([ord(c) for c in LEGEND], dtype=np.uint32)
_CHARS = np.dtype("<U1")  # one UCS-4 code unit per cell: views as uint32 codes and back
_BOM = "\ufeff"


from ..errors import MapError  # noqa: E402,F401  (defined in lmdp.errors)


def _number(name: str, value, *, allow_neg_inf: bool = False, minimum: float | None = None,
            positive: bool = False) -> float:
    """``value`` as a float, finite (or -inf where allowed) and within the stated bound."""
    if isinstance(value, bool):
        raise TypeError(f"{name} must be a number, got {value!r}")
    try:
        x = float(value)
    except TypeError:
        raise TypeError(f"{name} must be a number, got {value!r}") from None
    except ValueError:
        raise ValueError(f"{name} must be a number, got {value!r}") from None
    if math.isnan(x) or x == math.inf or (x == -math.inf and not allow_neg_inf):
        allowed = "a finite number or -inf" if allow_neg_inf else "a finite number"
        raise ValueError(f"{name} must be {allowed}, got {value!r}")
    if minimum is not None and x < minimum:
        raise ValueError(f"{name} must be >= {minimum:g}, got {value!r}")
    if positive and x <= 0:
        raise ValueError(f"{name} must be positive, got {value!r}")
    return x


def _size(height, width) -> tuple[int, int]:
    try:
        h, w = operator.index(height), operator.index(width)
    except TypeError:
        raise TypeError(f"height and width must be integers, got {height!r} and {width!r}") from None
    if h < 1 or w < 1:
        raise ValueError(f"height and width must be positive, got {h} x {w}")
    return h, w


def _cell(name: str, cell, shape: tuple[int, int]) -> tuple[int, int]:
    try:
        r, c = (operator.index(x) for x in cell)
    except TypeError:  # not iterable, or not integers
        raise TypeError(f"{name} must be a (row, col) pair of integers, got {cell!r}") from None
    except ValueError:  # not two of them
        raise ValueError(f"{name} must be a (row, col) pair of integers, got {cell!r}") from None
    if not (0 <= r < shape[0] and 0 <= c < shape[1]):
        raise ValueError(f"{name} {(r, c)} is outside the {shape[0]} x {shape[1]} grid")
    return r, c


_SPECIAL = {
    " ": "a space",
    "\t": "a tab",
    "\r": "a carriage return not followed by a line feed",
    "\x00": "a NUL byte",
    _BOM: "a byte-order mark not at the start of the text",
}


def _describe(ch: str) -> str | None:
    """A few words on a character that does not show itself (``' '``, ``'\\x1b'``), else None."""
    if ch in _SPECIAL:
        return _SPECIAL[ch]
    if unicodedata.category(ch) == "Cc":
        return f"control character U+{ord(ch):04X}"
    if not ch.isprintable() or ch.isspace():
        name = unicodedata.name(ch, "")
        return f"U+{ord(ch):04X} {name}".rstrip()
    return None


def _unknown(ch: str) -> str:
    """The reason of a MapError for a character that is not a map character."""
    what = _describe(ch)
    return f"unknown character {ch!r} ({what + '; ' if what else ''}allowed: {' '.join(LEGEND)})"


def _whitespace(ch: str) -> str:
    """``' ' (a space)``: a whitespace character and what it is."""
    return f"{ch!r} ({_describe(ch) or 'whitespace'})"


def _decode(data: bytes, source: str) -> str:
    """UTF-8 text of ``data``; a bad byte is reported at its line and (character) column."""
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        k = exc.start
        line_start = data.rfind(b"\n", 0, k) + 1
        prefix = data[line_start:k].decode("utf-8").removeprefix(_BOM if line_start == 0 else "")
        hint = ""
        if data.startswith((b"\xff\xfe", b"\xfe\xff")):
            hint = " (the file starts with a UTF-16 byte-order mark; maps are UTF-8)"
        raise MapError(
            f"invalid UTF-8 byte 0x{data[k]:02x} at byte offset {k}{hint}",
            source=source, line=data.count(b"\n", 0, k) + 1, column=len(prefix) + 1,
        ) from None


def _parse(text: str, source: str) -> tuple[np.ndarray, tuple[str, ...], int]:
    """The cells of a map text, its comment lines and the line number of its first row.

    The first problem in reading order is reported: a character that is not a map character
    (trailing whitespace, a blank line of whitespace inside the map, anything else) where it
    is, or a row whose length differs from the first row's.
    """
    body = text.removeprefix(_BOM)
    lines = [line.removesuffix("\r") for line in body.split("\n")]
    comments = []
    first = 0
    while first < len(lines) and (lines[first].startswith(COMMENT) or not lines[first].strip()):
        if lines[first].startswith(COMMENT):
            comments.append(lines[first][1:].removeprefix(" "))
        first += 1
    end = len(lines)
    while end > first and not lines[end - 1].strip():
        end -= 1
    rows = lines[first:end]
    if not rows:
        why = ("the text is empty" if not body else "only comments and blank lines" if comments
               else "only whitespace")
        raise MapError(f"empty map: no rows of cells ({why})", source=source)
    width = len(rows[0])
    lengths = np.fromiter(map(len, rows), dtype=np.int64, count=len(rows))
    codes = np.frombuffer("".join(rows).encode("utf-32-le", "surrogatepass"), dtype="<u4")
    invalid = ~np.isin(codes, _CODES)
    ragged = np.flatnonzero(lengths != width)
    # the first of: a bad character, the first ragged row (at the column where it stops matching)
    bad_at = None
    if invalid.any():
        k = int(invalid.argmax())
        r = int(np.searchsorted(np.cumsum(lengths), k, side="right"))
        bad_at = (r, k - int(lengths[:r].sum()))
    if ragged.size:
        r = int(ragged[0])
        rag_at = (r, min(len(rows[r]), width))
        if bad_at is None or rag_at < bad_at:
            row = rows[r]
            shape = ("a blank line inside the map," if not row else f"{len(row)} cells") + \
                f" where the first row (line {first + 1}) has {width}"
            raise MapError(f"ragged row: {shape}", source=source, line=first + r + 1, column=rag_at[1] + 1,
                           char=row[width] if len(row) > width else None)
    if bad_at is not None:
        r, c = bad_at
        row = rows[r]
        ch = row[c]
        if row[c:].isspace():
            reason = (f"blank line inside the map: only whitespace, first {_whitespace(ch)}" if c == 0
                      else f"trailing whitespace {_whitespace(ch)} after the last cell")
        else:
            reason = _unknown(ch)
        raise MapError(reason, source=source, line=first + r + 1, column=c + 1, char=ch)
    return codes.reshape(len(rows), width).view(_CHARS), tuple(comments), first + 1


def _join(cells: np.ndarray) -> str:
    """Rows of a character array joined by newlines (no per-cell Python work)."""
    h = cells.shape[0]
    with_nl = np.concatenate([cells.astype(_CHARS), np.full((h, 1), "\n", dtype=_CHARS)], axis=1)
    return np.ascontiguousarray(with_nl).tobytes().decode("utf-32-le")[:-1]


def _maps():
    return resources.files("lmdp.domains").joinpath("maps")


class GridWorld:
    """A grid world of the essay's chapter 5 (Figure 5.1), convertible to an :class:`~lmdp.LMDP`.

    Parameters
    ----------
    cells : array_like of str, shape (height, width)
        One character per cell from the legend ``. # O $ X S`` (see the module notes).
        Usually built by :meth:`from_text`, :meth:`from_file`, :meth:`named`,
        :meth:`random` or :meth:`open`.
    step_reward : float, optional
        Reward of every non-terminal cell, paid for each step, moving or staying.
        Default -1 (chapter 5).
    goal_reward : float, optional
        Reward of a goal cell ``$``. Default 10 (chapter 5).
    hole_reward : float, optional
        Reward of a hole ``O``; finite or ``-inf``. Default ``-inf`` (chapter 5).
    stay_weight : float, optional
        Passive weight of staying relative to each admissible move (weight 1), ``>= 0``.
        With 0 a free cell stays only when it has no admissible move. Default 1.
    temperature : float, optional
        Temperature of the LMDP (``q = exp(r / temperature)``), positive. Default 1.
    comments : sequence of str, optional
        Comment lines (without the leading ``;``); the first one is the title.
    source : str, optional
        Where the map came from, for messages. Default ``"<array>"``.

    Raises
    ------
    MapError
        For an empty map, an unknown character, several ``X`` or no ``$``; line and column
        are counted from the first row of ``cells`` (from the file's first line for maps
        read from text).
    ValueError
        For a parameter out of range or ``cells`` that are not a 2-D array of characters.

    Notes
    -----
    States are the non-obstacle cells, numbered in row-major order. The passive dynamics
    of a free cell are uniform over staying (weight ``stay_weight``) and each admissible
    move up, down, left or right (weight 1); the border and obstacles block a move and a
    blocked move is dropped. Moves into holes and goals are admissible; holes and goals are
    absorbing. The chapter-5 agent "can move in the four directions ... or remain still".

    Examples
    --------
    >>> g = GridWorld.from_text("X.#\\n.O.\\n..$")
    >>> g.shape, g.n_states, g.start, g.goals.tolist(), g.holes.tolist()
    ((3, 3), 8, 0, [7], [3])
    >>> g.to_lmdp().P[0].toarray().round(3)
    array([[0.333, 0.333, 0.333, 0.   , 0.   , 0.   , 0.   , 0.   ]])
    """

    def __init__(
        self,
        cells,
        *,
        step_reward: float = -1.0,
        goal_reward: float = 10.0,
        hole_reward: float = -math.inf,
        stay_weight: float = 1.0,
        temperature: float = 1.0,
        comments: tuple[str, ...] | list[str] = (),
        source: str = "<array>",
        _first_line: int = 1,
    ):
        self._source = str(source)
        self._step_reward = _number("step_reward", step_reward)
        self._goal_reward = _number("goal_reward", goal_reward)
        self._hole_reward = _number("hole_reward", hole_reward, allow_neg_inf=True)
        self._stay_weight = _number("stay_weight", stay_weight, minimum=0.0)
        self._temperature = _number("temperature", temperature, positive=True)
        self._comments = tuple(str(c) for c in comments)
        self._cells = self._check_cells(cells, self._source, _first_line)
        codes = self._cells.view("<u4")
        h, w = self._cells.shape
        passable = codes != ord(OBSTACLE)
        self._state_index = np.where(passable, np.cumsum(passable).reshape(h, w) - 1, -1)
        self._cell_index = np.flatnonzero(passable)
        flat_codes = codes.ravel()[self._cell_index]  # the code of every state
        x = np.flatnonzero(flat_codes == ord(START))
        self._start = int(x[0]) if x.size else None
        self._goals = np.flatnonzero(flat_codes == ord(GOAL))
        self._holes = np.flatnonzero(flat_codes == ord(HOLE))
        self._subtasks = [(int(r), int(c)) for r, c in np.argwhere(codes == ord(SUBTASK))]
        for arr in (self._state_index, self._cell_index, self._goals, self._holes):
            arr.setflags(write=False)

    @staticmethod
    def _check_cells(cells, source: str, first_line: int) -> np.ndarray:
        a = np.asarray(cells)
        if a.ndim != 2 or a.dtype.kind != "U":
            raise ValueError(f"cells must be a 2-D array of characters, got {a.dtype} of shape {a.shape}")
        if a.size == 0:
            raise MapError("empty map: no cells", source=source)
        if a.dtype.itemsize != _CHARS.itemsize:
            wrong = np.flatnonzero(np.char.str_len(a).ravel() != 1)
            if wrong.size:
                r, c = divmod(int(wrong[0]), a.shape[1])
                raise ValueError(f"cells must be single characters, got {a[r, c]!r} at row {r}, column {c}")
        a = np.array(a, dtype=_CHARS, order="C")  # our own copy, made read-only below
        codes = a.view("<u4")
        bad = np.flatnonzero(~np.isin(codes, _CODES))
        if bad.size:
            r, c = divmod(int(bad[0]), a.shape[1])
            ch = chr(int(codes[r, c]))
            raise MapError(_unknown(ch), source=source, line=first_line + r, column=c + 1, char=ch)
        xs = np.flatnonzero(codes == ord(START))
        if xs.size > 1:
            (r0, c0), (r1, c1) = divmod(int(xs[0]), a.shape[1]), divmod(int(xs[1]), a.shape[1])
            raise MapError(f"several agents {START!r}: another one is at {first_line + r0}:{c0 + 1}",
                           source=source, line=first_line + r1, column=c1 + 1, char=START)
        if not np.any(codes == ord(GOAL)):
            raise MapError(f"no goal {GOAL!r} in the map", source=source)
        a.setflags(write=False)
        return a

    # ------------------------------------------------------------------ constructors
    @classmethod
    def from_text(cls, text: str, *, source: str = "<text>", **params) -> GridWorld:
        """Read a map from text.

        Parameters
        ----------
        text : str
            The map: optional leading ``;`` comment lines, then rows of equal length.
            Blank lines around the map, CRLF line endings and a leading byte-order mark
            are accepted; nothing is stripped from a row (trailing whitespace is an error).
        source : str, optional
            Name used in error messages. Default ``"<text>"``.
        **params
            Keyword parameters of :class:`GridWorld` (``step_reward``, ``goal_reward``,
            ``hole_reward``, ``stay_weight``, ``temperature``).

        Returns
        -------
        GridWorld

        Raises
        ------
        MapError
            For an empty map, a ragged row (at the line of the first row whose length
            differs, the column where it ends), a character that is not a map character
            (trailing whitespace, a line of whitespace inside the map, a tab, a control
            character or any other; at its line and column, shown with ``repr``), several
            ``X`` or no ``$``. The first problem in reading order is the one reported.
        TypeError
            If ``text`` is not a string.

        Examples
        --------
        >>> g = GridWorld.from_text("; a corridor\\nX...$\\n")
        >>> g.title, g.shape, g.goals.tolist()
        ('a corridor', (1, 5), [4])
        """
        if not isinstance(text, str):
            raise TypeError(f"text must be a str, got {type(text).__name__} (use from_file for files)")
        cells, comments, first_line = _parse(text, source)
        return cls(cells, comments=comments, source=source, _first_line=first_line, **params)

    @classmethod
    def from_file(cls, path: str | PathLike, **params) -> GridWorld:
        """Read a map file (UTF-8).

        Parameters
        ----------
        path : str or os.PathLike
            The file; it is read as bytes and decoded here so that a bad byte can be located.
        **params
            Keyword parameters of :class:`GridWorld`.

        Returns
        -------
        GridWorld

        Raises
        ------
        FileNotFoundError
            If there is no such file.
        MapError
            For a byte that is not UTF-8 (at its line and column; a UTF-16 file is named as
            such) and every error of :meth:`from_text`; the source is ``path``.
        """
        name = fsdecode(path)
        try:
            data = Path(name).read_bytes()
        except FileNotFoundError:
            raise FileNotFoundError(errno.ENOENT, "map file not found", name) from None
        return cls.from_text(_decode(data, name), source=name, **params)

    @staticmethod
    def names() -> list[str]:
        """Names of the built-in maps, sorted.

        Returns
        -------
        list of str

        Examples
        --------
        >>> GridWorld.names()
        ['corridor', 'paper', 'rooms4', 'tiny']
        """
        return sorted(f.name.removesuffix(".txt") for f in _maps().iterdir() if f.name.endswith(".txt"))

    @classmethod
    def named(cls, name: str, **params) -> GridWorld:
        """A built-in map.

        Parameters
        ----------
        name : str
            One of :meth:`names`: ``paper`` (the 10 x 19 world in the spirit of Figure 5.1),
            ``corridor`` (1 x 30), ``rooms4`` (four rooms joined by doorways), ``tiny`` (3 x 3).
        **params
            Keyword parameters of :class:`GridWorld`.

        Returns
        -------
        GridWorld

        Raises
        ------
        ValueError
            For an unknown name.

        Examples
        --------
        >>> g = GridWorld.named("paper")
        >>> g.shape, len(g.subtasks), len(g.goals)
        ((10, 19), 3, 1)
        """
        names = cls.names()
        if name not in names:
            raise ValueError(f"unknown built-in map {name!r}; choose one of {', '.join(names)}")
        data = _maps().joinpath(f"{name}.txt").read_bytes()
        source = f"maps/{name}.txt"
        return cls.from_text(_decode(data, source), source=source, **params)

    @classmethod
    def load(cls, map, **params) -> GridWorld:
        """A grid world from whatever names one: a built-in name, map text, a file or a GridWorld.

        Parameters
        ----------
        map : str, os.PathLike or GridWorld
            A built-in map name (:meth:`names`), map text (anything with a newline, or one
            line of map characters such as ``"X..$"``), a map file path, or a
            :class:`GridWorld` (returned as it is, or rebuilt with ``params``).
        **params
            Keyword parameters of :class:`GridWorld`; None values are left out (the map's own,
            or the defaults).

        Returns
        -------
        GridWorld

        Raises
        ------
        ValueError
            For a string that is neither a map name, a file nor map text (:class:`MapError`
            for text that does not parse).
        FileNotFoundError
            For a map file that does not exist.
        TypeError
            For anything else.

        Examples
        --------
        >>> GridWorld.load("paper").shape, GridWorld.load("X.$").shape
        ((10, 19), (1, 3))
        """
        import os

        params = {k: v for k, v in params.items() if v is not None}
        if isinstance(map, GridWorld):
            if not params:
                return map
            merged = {k: getattr(map, k) for k in ("step_reward", "goal_reward", "hole_reward", "stay_weight",
                                                    "temperature")}
            merged.update(params)
            return cls(map.cells, comments=map.comments, source=map.source, **merged)
        if isinstance(map, PathLike):
            return cls.from_file(map, **params)
        if not isinstance(map, str):
            raise TypeError(f"map must be a map name, map text, a file path or a GridWorld, got {type(map).__name__}")
        if "\n" in map.strip():
            return cls.from_text(map, **params)
        spec = map.strip()
        if spec in cls.names():
            return cls.named(spec, **params)
        if os.path.exists(spec) or os.sep in spec or spec.endswith(".txt"):
            return cls.from_file(spec, **params)
        if spec and set(spec) <= set(LEGEND):
            return cls.from_text(spec, **params)  # a one-row map such as "X..$"
        raise ValueError(f"{map!r} is neither a map file nor a built-in map (built-in: {', '.join(cls.names())}) "
                         f"nor map text")

    @classmethod
    def random(
        cls,
        height: int,
        width: int,
        *,
        p_obstacle: float = 0.2,
        p_hole: float = 0.05,
        seed=None,
        max_attempts: int = 1000,
        **params,
    ) -> GridWorld:
        """A random map whose goal is reachable from the start.

        Every cell is independently an obstacle (probability ``p_obstacle``), a hole
        (``p_hole``) or free; the start ``X`` and the goal ``$`` are two distinct free cells
        drawn uniformly. Maps where the goal cannot be reached from the start through free
        cells are redrawn with the same generator (chapter 5 tests the methods "on any
        randomly created grid-world with specified probabilities").

        Parameters
        ----------
        height, width : int
            Size, at least two cells in all.
        p_obstacle, p_hole : float, optional
            Cell probabilities, ``>= 0`` with ``p_obstacle + p_hole < 1``.
        seed : int, numpy.random.Generator or None, optional
            Randomness (``numpy.random.default_rng(seed)``); the same seed gives the same map.
        max_attempts : int, optional
            Most maps drawn before giving up. Default 1000.
        **params
            Keyword parameters of :class:`GridWorld`.

        Returns
        -------
        GridWorld

        Raises
        ------
        ValueError
            For bad sizes or probabilities, or when ``max_attempts`` maps all failed.

        Examples
        --------
        >>> g = GridWorld.random(8, 12, seed=1)
        >>> g.shape, g.start is not None, g.to_text() == GridWorld.random(8, 12, seed=1).to_text()
        ((8, 12), True, True)
        """
        h, w = _size(height, width)
        if h * w < 2:
            raise ValueError(f"a random map needs at least 2 cells (start and goal), got {h} x {w}")
        po = _number("p_obstacle", p_obstacle, minimum=0.0)
        ph = _number("p_hole", p_hole, minimum=0.0)
        if po + ph >= 1.0:
            raise ValueError(f"p_obstacle + p_hole must be < 1, got {po} + {ph}")
        attempts = operator.index(max_attempts)
        if attempts < 1:
            raise ValueError(f"max_attempts must be >= 1, got {max_attempts!r}")
        rng = np.random.default_rng(seed)
        for _ in range(attempts):
            u = rng.random((h, w))
            codes = np.full((h, w), ord(FREE), dtype="<u4")
            codes[u < po] = ord(OBSTACLE)
            codes[(u >= po) & (u < po + ph)] = ord(HOLE)
            free = np.flatnonzero(codes == ord(FREE))
            if free.size < 2:
                continue
            s, g = rng.choice(free, size=2, replace=False)
            codes.flat[s], codes.flat[g] = ord(START), ord(GOAL)
            labels, _ = ndimage.label((codes != ord(OBSTACLE)) & (codes != ord(HOLE)))
            if labels.flat[s] == labels.flat[g]:
                title = f"random {h} x {w} map, p_obstacle={po:g}, p_hole={ph:g}"
                if isinstance(seed, (int, np.integer)):
                    title += f", seed={seed}"
                return cls(codes.view(_CHARS), comments=(title,), source="<random>", **params)
        raise ValueError(
            f"no {h} x {w} map with the goal reachable from the start in {attempts} attempts "
            f"(p_obstacle={po:g}, p_hole={ph:g}); lower the probabilities or raise max_attempts"
        )

    @classmethod
    def rooms(cls, n: int, room_size: int = 5, *, seed=None, **params) -> GridWorld:
        """An ``n x n`` arrangement of square rooms joined by doorways (Saxe et al. 2017).

        Rooms of ``room_size x room_size`` free cells are separated by one-cell walls; every
        pair of neighbouring rooms shares one doorway, an ``S`` cell (a subtask state for the
        hierarchy), at a random place along their wall. The start ``X`` is the top-left cell
        of the first room, the goal ``$`` the bottom-right cell of the last. Built with array
        operations: ``rooms(100, 9)`` (999 x 999 cells) takes a fraction of a second.

        Parameters
        ----------
        n : int
            Rooms per side, at least 1.
        room_size : int, optional
            Free cells per room side, at least 2.
        seed : int, numpy.random.Generator or None
            Doorway positions (same seed, same map).
        **params
            Keyword parameters of :class:`GridWorld`.

        Returns
        -------
        GridWorld

        Examples
        --------
        >>> g = GridWorld.rooms(2, 3, seed=0)
        >>> g.shape, len(g.subtasks)
        ((7, 7), 4)
        """
        n, k = _size(n, room_size)
        if k < 2:
            raise ValueError(f"room_size must be at least 2, got {room_size}")
        side = n * k + (n - 1)
        codes = np.full((side, side), ord(FREE), dtype="<u4")
        walls = np.arange(k, side, k + 1)  # wall rows and columns
        codes[walls, :] = ord(OBSTACLE)
        codes[:, walls] = ord(OBSTACLE)
        rng = np.random.default_rng(seed)
        start = np.arange(n) * (k + 1)  # first free row/col of each room
        if n > 1:
            # vertical walls (between rooms i, j and i, j + 1): a door at a random row of room i
            rows = start[:, None] + rng.integers(0, k, size=(n, n - 1))
            codes[rows, np.broadcast_to(walls[None, :], rows.shape)] = ord(SUBTASK)
            # horizontal walls (between rooms i, j and i + 1, j): a door at a random column of room j
            cols = start[None, :] + rng.integers(0, k, size=(n - 1, n))
            codes[np.broadcast_to(walls[:, None], cols.shape), cols] = ord(SUBTASK)
        codes[0, 0] = ord(START)
        codes[side - 1, side - 1] = ord(GOAL)
        title = f"rooms: {n} x {n} rooms of {k} x {k}" + (f", seed={seed}" if isinstance(seed, (int, np.integer)) else "")
        return cls(codes.view(_CHARS), comments=(title,), source="<rooms>", **params)

    @classmethod
    def open(cls, height: int, width: int, *, goal=(0, 0), start=None, **params) -> GridWorld:
        """An empty grid: free cells, one goal and optionally a start.

        Built with array operations only (a 1000 x 1000 grid takes milliseconds).

        Parameters
        ----------
        height, width : int
            Size.
        goal : (int, int), optional
            ``(row, col)`` of the goal. Default ``(0, 0)``, a corner.
        start : (int, int) or None, optional
            ``(row, col)`` of the start ``X``, distinct from the goal; None for no start.
        **params
            Keyword parameters of :class:`GridWorld`.

        Returns
        -------
        GridWorld

        Raises
        ------
        ValueError
            For a bad size, or a goal or start outside the grid or on the same cell.

        Examples
        --------
        >>> print(GridWorld.open(2, 3, goal=(0, 2), start=(1, 0)))
        ..$
        X..
        """
        h, w = _size(height, width)
        g = _cell("goal", goal, (h, w))
        codes = np.full((h, w), ord(FREE), dtype="<u4")
        codes[g] = ord(GOAL)
        if start is not None:
            s = _cell("start", start, (h, w))
            if s == g:
                raise ValueError(f"start and goal must be different cells, both are {s}")
            codes[s] = ord(START)
        return cls(codes.view(_CHARS), comments=(f"open {h} x {w} grid",), source="<open>", **params)

    # ------------------------------------------------------------------ properties
    @property
    def cells(self) -> np.ndarray:
        """The map characters, a read-only ``(height, width)`` array of ``str`` (``<U1``)."""
        return self._cells

    @property
    def shape(self) -> tuple[int, int]:
        """``(height, width)``."""
        return self._cells.shape

    @property
    def n_states(self) -> int:
        """Number of LMDP states: the non-obstacle cells."""
        return int(self._cell_index.size)

    @property
    def start(self) -> int | None:
        """State index of the start ``X``, or None."""
        return self._start

    @property
    def goals(self) -> np.ndarray:
        """State indices of the goals ``$``, increasing."""
        return self._goals

    @property
    def holes(self) -> np.ndarray:
        """State indices of the holes ``O``, increasing."""
        return self._holes

    @property
    def subtasks(self) -> list[tuple[int, int]]:
        """``(row, col)`` of the subtask cells ``S``, in row-major order."""
        return list(self._subtasks)

    @property
    def comments(self) -> tuple[str, ...]:
        """The map's comment lines, without the leading ``;``."""
        return self._comments

    @property
    def title(self) -> str | None:
        """The first comment line, stripped, or None."""
        return self._comments[0].strip() if self._comments else None

    @property
    def source(self) -> str:
        """Where the map came from."""
        return self._source

    @property
    def step_reward(self) -> float:
        """Reward of each non-terminal cell."""
        return self._step_reward

    @property
    def goal_reward(self) -> float:
        """Reward of a goal cell."""
        return self._goal_reward

    @property
    def hole_reward(self) -> float:
        """Reward of a hole cell."""
        return self._hole_reward

    @property
    def stay_weight(self) -> float:
        """Passive weight of staying relative to each admissible move."""
        return self._stay_weight

    @property
    def temperature(self) -> float:
        """LMDP temperature."""
        return self._temperature

    # ------------------------------------------------------------------ states and cells
    def state_of(self, row: int, col: int) -> int:
        """State index of a cell.

        Parameters
        ----------
        row, col : int
            The cell (no negative indexing).

        Returns
        -------
        int

        Raises
        ------
        ValueError
            If the cell is outside the grid or an obstacle.

        Examples
        --------
        >>> GridWorld.from_text("X#$").state_of(0, 2)
        1
        """
        r, c = operator.index(row), operator.index(col)
        h, w = self.shape
        if not (0 <= r < h and 0 <= c < w):
            raise ValueError(f"cell ({r}, {c}) is outside the {h} x {w} grid")
        s = int(self._state_index[r, c])
        if s < 0:
            raise ValueError(f"cell ({r}, {c}) is an obstacle, not a state")
        return s

    def cell_of(self, state: int) -> tuple[int, int]:
        """``(row, col)`` of a state.

        Parameters
        ----------
        state : int
            A state index in ``[0, n_states)``.

        Returns
        -------
        (int, int)

        Raises
        ------
        ValueError
            If ``state`` is out of range.

        Examples
        --------
        >>> GridWorld.from_text("X#$").cell_of(1)
        (0, 2)
        """
        s = operator.index(state)
        if not 0 <= s < self.n_states:
            raise ValueError(f"state {s} is out of range [0, {self.n_states})")
        r, c = divmod(int(self._cell_index[s]), self.shape[1])
        return r, c

    # ------------------------------------------------------------------ the LMDP
    def to_lmdp(self) -> LMDP:
        """The LMDP of this grid (passive dynamics, rewards, terminal states; essay chapter 5).

        Returns
        -------
        LMDP
            ``n_states`` states in row-major order of the non-obstacle cells. Rows of ``P``
            of free cells are uniform over staying (weight ``stay_weight``, or 1 when the
            cell has no admissible move) and the admissible moves (weight 1 each); holes and
            goals are absorbing. Rewards: ``step_reward`` on free cells, ``goal_reward`` and
            ``hole_reward`` on goals and holes.

        Raises
        ------
        ValueError
            From :class:`~lmdp.LMDP`, e.g. for ``step_reward=0`` with a region that never
            reaches a terminal cell (a singular system).

        Examples
        --------
        >>> m = GridWorld.named("tiny").to_lmdp()
        >>> m.n_states, m.T.tolist()
        (9, [4, 8])
        """
        codes = self._cells.view("<u4")
        terminal = (codes == ord(HOLE)) | (codes == ord(GOAL))
        free = (codes != ord(OBSTACLE)) & ~terminal
        nb = self._neighbours()
        weight = ((nb >= 0) & free[:, :, None]).astype(np.float64)
        n_moves = weight.sum(axis=2) - free  # the "self" column counted each free cell once
        # stay: absorbing terminals, forced where no move is admissible (obstacles: never gathered)
        weight[:, :, 2] = np.where(terminal | (n_moves == 0), 1.0, self._stay_weight)
        cells = self._cell_index
        W = weight.reshape(-1, 5)[cells]  # (n_states, 5)
        cols = nb.reshape(-1, 5)[cells]
        keep = W > 0
        indptr = np.zeros(cells.size + 1, dtype=np.int64)
        np.cumsum(keep.sum(axis=1), out=indptr[1:])
        data = (W / W.sum(axis=1, keepdims=True))[keep]
        P = sp.csr_matrix((data, cols[keep], indptr), shape=(cells.size, cells.size))
        rewards = np.full(codes.size, self._step_reward)
        flat = codes.ravel()
        rewards[flat == ord(GOAL)] = self._goal_reward
        rewards[flat == ord(HOLE)] = self._hole_reward
        return LMDP(P, rewards[cells], terminal.ravel()[cells], temperature=self._temperature)

    def _neighbours(self) -> np.ndarray:
        """State index (or -1) of each cell's neighbours in CSR column order: up, left, self, right, down."""
        idx = self._state_index
        h, w = idx.shape
        nb = np.full((h, w, 5), -1, dtype=np.int64)
        nb[1:, :, 0] = idx[:-1, :]
        nb[:, 1:, 1] = idx[:, :-1]
        nb[:, :, 2] = idx
        nb[:, :-1, 3] = idx[:, 1:]
        nb[:-1, :, 4] = idx[1:, :]
        return nb

    def to_mdp(self, *, slip: float = 0.0, hole_penalty: float = -1000.0, discount: float = 1.0) -> MDP:
        """The grid as an MDP with the actions of chapter 5: up, down, left, right, stay.

        Parameters
        ----------
        slip : float, optional
            Probability that the chosen action is replaced by one of the five drawn uniformly
            (0: deterministic, the default).
        hole_penalty : float, optional
            Reward for falling into a hole, which ends the episode. The LMDP's ``-inf`` has no
            finite MDP counterpart; the default -1000 outweighs any path shorter than about
            1000 steps, so the optimal policy avoids holes as the LMDP's does. Lower it for
            larger maps.
        discount : float, optional
            Discount factor of the MDP (1: total reward until the episode ends).

        Returns
        -------
        MDP
            States as in :meth:`to_lmdp`; action ``a`` of :data:`ACTIONS`. A move into the
            border or an obstacle leaves the agent where it is. Taking any action in a
            non-terminal cell earns ``step_reward``; entering the goal adds ``goal_reward``
            and entering a hole adds ``hole_penalty``.

        Examples
        --------
        >>> m = GridWorld.named("tiny").to_mdp()
        >>> m.n_states, m.n_actions
        (9, 5)
        """
        slip = _number("slip", slip, minimum=0.0)
        if slip > 1.0:
            raise ValueError(f"slip must be in [0, 1], got {slip}")
        hole_penalty = _number("hole_penalty", hole_penalty)
        codes = self._cells.view("<u4")
        cells = self._cell_index
        terminal = ((codes == ord(HOLE)) | (codes == ord(GOAL))).ravel()[cells]
        nb = self._neighbours().reshape(-1, 5)[cells]  # up, left, self, right, down
        own = nb[:, 2]
        # ACTIONS order: up, down, left, right, stay -> columns 0, 4, 1, 3, 2 of nb
        target = nb[:, [0, 4, 1, 3, 2]]
        target = np.where(target >= 0, target, own[:, None])
        target[terminal] = own[terminal, None]
        n, A = cells.size, len(ACTIONS)
        flat = codes.ravel()[cells]
        bonus = np.where(flat == ord(GOAL), self._goal_reward, np.where(flat == ord(HOLE), hole_penalty, 0.0))
        eye = np.eye(A)
        choice = (1.0 - slip) * eye + slip / A  # choice[a, b]: probability that action a does b
        P, R = [], []
        rows = np.repeat(np.arange(n), A)
        for a in range(A):
            probs = np.where(terminal[:, None], eye[4], choice[a][None, :]).ravel()
            Pa = sp.csr_matrix((probs, (rows, target.ravel())), shape=(n, n))
            Pa.sum_duplicates()
            Pa.eliminate_zeros()
            Ra = Pa.copy()
            src = np.repeat(np.arange(n), np.diff(Ra.indptr))
            Ra.data = np.where(terminal[src], 0.0, self._step_reward + bonus[Ra.indices])
            P.append(Pa)
            R.append(Ra)
        return MDP(P, R, terminal, discount=discount)

    # ------------------------------------------------------------------ text
    def render(self, path=None, *, mark: str = "*") -> str:
        """The map as text, with the cells of a path marked.

        Parameters
        ----------
        path : sequence of int, optional
            State indices (e.g. from :meth:`lmdp.Solution.sample`).
        mark : str, optional
            One character drawn on the free cells ``.`` of the path; ``X``, ``$``, ``O``
            and ``S`` stay visible. Default ``"*"``.

        Returns
        -------
        str
            The rows joined by newlines (no comments, no trailing newline).

        Raises
        ------
        ValueError
            For a state out of range or a ``mark`` that is not one character.
        TypeError
            For a path that is not integers.

        Examples
        --------
        >>> g = GridWorld.from_text("X...$")
        >>> print(g.render([0, 1, 2, 3, 4]))
        X***$
        """
        if not (isinstance(mark, str) and len(mark) == 1):
            raise ValueError(f"mark must be one character, got {mark!r}")
        out = self._cells
        if path is not None:
            states = np.asarray(path).ravel()
            if states.size and states.dtype.kind not in "iu":
                raise TypeError(f"path must be state indices (integers), got dtype {states.dtype}")
            states = states.astype(np.int64)
            bad = states[(states < 0) | (states >= self.n_states)]
            if bad.size:
                raise ValueError(f"path state {int(bad[0])} is out of range [0, {self.n_states})")
            out = self._cells.copy()
            flat = out.reshape(-1)
            on = self._cell_index[states]
            flat[on[flat[on] == FREE]] = mark
        return _join(out)

    def to_text(self) -> str:
        """The map file text: comment lines, then the rows; ``from_text`` reads it back.

        Returns
        -------
        str
            Ends with a newline.

        Examples
        --------
        >>> g = GridWorld.named("tiny")
        >>> GridWorld.from_text(g.to_text()).cells.tolist() == g.cells.tolist()
        True
        """
        head = "".join(f"{COMMENT} {c}\n" if c else f"{COMMENT}\n" for c in self._comments)
        return head + self.render() + "\n"

    def __str__(self) -> str:
        return self.render()

    def __repr__(self) -> str:
        h, w = self.shape
        return (f"GridWorld({h} x {w}, n_states={self.n_states}, goals={self._goals.size}, "
                f"holes={self._holes.size}, source={self._source!r})")
