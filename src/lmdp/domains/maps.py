"""The map format of the grid worlds: reading, checking and writing ASCII maps.

A map is text, one character per cell::

    ; tiny: a 3 x 3 world
    X..
    .O.
    ..$

======  ===================================================================
``.``   free cell
``#``   obstacle: not a state at all, blocks moves
``O``   hole: terminal
``$``   goal: terminal
``X``   the agent's start, a free cell (at most one)
``S``   a subtask state of the hierarchical method; a free cell for flat methods
======  ===================================================================

Leading lines starting with ``;`` are comments (the first one is the title). Map files are
UTF-8; lines end with ``\\n`` or ``\\r\\n``, a leading byte-order mark is skipped and blank
lines around the map are ignored. A row holds map characters only and nothing is stripped
from it: trailing whitespace, a space or tab inside a row, a control character (``'\\x00'``)
or any other character is an error at its line and column (:class:`MapError`,
``file:line:col: reason``).

A map file can end with a **schedule**: changes of the map during an episode, one line each,
after the rows (blank lines between are ignored)::

    ; detour: the short corridor closes
    ...$......
    .##.#####.
    ...X......

    @ 5: 1,3 -> #         ; after the agent's 5th step, cell row 1, column 3 becomes a wall
    @ 9: 1,3 0,0 -> .     ; several cells, one character; ';' starts a comment

``@ STEP: ROW,COL [ROW,COL ...] -> CHAR``: after the agent's ``STEP``-th step (``STEP >= 1``)
the cells (``(row, col)`` from ``(0, 0)`` at the top left, as :meth:`lmdp.GridWorld.state_of`
counts them) become ``CHAR``: ``#`` a wall, ``.`` free (a goal or hole removed, a wall
opened), ``$`` a goal, ``O`` a hole, ``S`` a subtask state, ``X`` the start moves there.
Steps are listed in order; the lines of one step make one :class:`GridChange`. Spaces and
tabs between the parts are free; ``;`` comment lines and blank lines may come between
``@`` lines (they are not kept: :meth:`Map.to_text` writes the schedule back as one line per
step and character). Errors are :class:`MapError` at the line and column of the step or the
cell: a line that does not read, steps out of order or below 1, a cell outside the grid or
named twice in one step, and a change that does not apply to the map as it then is (the last
goal removed, the start walled in without moving it). Rows of cells all come before the first
``@`` line. A cell that already is what it becomes is left as it is.

A :class:`Map` is the checked text: its cells, comments, source and schedule. What the cells mean as a
decision problem (rewards, dynamics) is :class:`lmdp.domains.gridworld.GridWorld`'s; maps made
by a program (random, rooms, open) are :mod:`lmdp.domains.generators`'.
"""

from __future__ import annotations

import errno
import operator
import unicodedata
from dataclasses import InitVar, dataclass, field
from importlib import resources
from os import PathLike, fsdecode
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

__all__ = ["COMMENT", "GridChange", "LEGEND", "Map", "MapError", "SCHEDULE", "names"]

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
#: The first character of a comment line.
COMMENT = ";"

_CODES = np.array([ord(c) for c in LEGEND], dtype=np.uint32)
CHARS = np.dtype("<U1")  # one UCS-4 code unit per cell: views as uint32 codes and back
_BOM = "\ufeff"


from ..errors import MapError  # noqa: E402,F401  (defined in lmdp.errors)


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


def _parse(text: str, source: str) -> tuple[np.ndarray, tuple[str, ...], int, list]:
    """The cells of a map text, its comment lines, the line number of its first row and the
    syntax of its schedule section (:func:`_schedule_lines`).

    The first problem in reading order is reported: a character that is not a map character
    (trailing whitespace, a blank line of whitespace inside the map, anything else) where it
    is, a row whose length differs from the first row's, or a schedule line that does not read.
    """
    body = text.removeprefix(_BOM)
    lines = [line.removesuffix("\r") for line in body.split("\n")]
    comments = []
    first = 0
    while first < len(lines) and (lines[first].startswith(COMMENT) or not lines[first].strip()):
        if lines[first].startswith(COMMENT):
            comments.append(lines[first][1:].removeprefix(" "))
        first += 1
    scheduled = next((k for k in range(first, len(lines)) if lines[k].startswith(SCHEDULE)), len(lines))
    end = scheduled
    while end > first and not lines[end - 1].strip():
        end -= 1
    rows = lines[first:end]
    if not rows:
        schedule = _schedule_lines(lines[scheduled:], scheduled + 1, source)  # its errors come first
        why = ("the text is empty" if not body else "only a schedule" if schedule else
               "only comments and blank lines" if comments else "only whitespace")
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
    schedule = _schedule_lines(lines[scheduled:], scheduled + 1, source)
    return codes.reshape(len(rows), width).view(CHARS), tuple(comments), first + 1, schedule


def _checked(cells, source: str, first_line: int) -> np.ndarray:
    """A read-only ``<U1`` copy of ``cells``, or the MapError (ValueError) of the first problem."""
    a = np.asarray(cells)
    if a.ndim != 2 or a.dtype.kind != "U":
        raise ValueError(f"cells must be a 2-D array of characters, got {a.dtype} of shape {a.shape}")
    if a.size == 0:
        raise MapError("empty map: no cells", source=source)
    if a.dtype.itemsize != CHARS.itemsize:
        wrong = np.flatnonzero(np.char.str_len(a).ravel() != 1)
        if wrong.size:
            r, c = divmod(int(wrong[0]), a.shape[1])
            raise ValueError(f"cells must be single characters, got {a[r, c]!r} at row {r}, column {c}")
    a = np.array(a, dtype=CHARS, order="C")  # our own copy, made read-only below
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


# ---------------------------------------------------------------------------- changes
Cell = tuple[int, int]

#: The character each field of a :class:`GridChange` makes its cells, in the order ``to_text`` writes them.
_FIELD_CHARS = (("block", OBSTACLE), ("free", FREE), ("hole", HOLE), ("goal", GOAL), ("subtask", SUBTASK))
_CHAR_FIELDS = {ch: name for name, ch in _FIELD_CHARS}


def _cell_error(reason: str, cell: Cell | None = None) -> ValueError:
    """A ValueError for a change that cannot be made at one cell, the cell in its ``cell``
    attribute (the parser places the error at that cell's text)."""
    exc = ValueError(reason)
    exc.cell = cell
    return exc


def _cell(value, what: str) -> Cell:
    """``value`` as a ``(row, col)`` pair of non-negative ints, else TypeError / ValueError."""
    try:
        r, c = value
        if isinstance(r, (bool, np.bool_)) or isinstance(c, (bool, np.bool_)):
            raise TypeError
        r, c = operator.index(r), operator.index(c)
    except (TypeError, ValueError):
        raise TypeError(f"{what}: a cell is a (row, col) pair of integers, got {value!r}") from None
    if r < 0 or c < 0:
        raise ValueError(f"{what}: cell {(r, c)} has a negative index (cells count from (0, 0), top left)")
    return int(r), int(c)


@dataclass(frozen=True)
class GridChange:
    """A change of a map, as a value: the cells that become walls, free cells, goals, holes or
    subtask states, and where the start moves.

    Apply it with :meth:`Map.apply` or :meth:`lmdp.GridWorld.apply` (or build and apply one
    in a call: :meth:`lmdp.GridWorld.edit`); map files carry a schedule of them (see the
    module notes). Cells are ``(row, col)``, counted from ``(0, 0)`` at the top left, as
    :meth:`lmdp.GridWorld.state_of` counts them.

    Attributes
    ----------
    block : tuple of (int, int)
        Cells that become obstacles ``#`` (no longer states).
    free : tuple of (int, int)
        Cells that become free ``.``: a freed obstacle is a new state, a freed goal or hole a
        goal or hole removed. The start cell ``X`` is a free cell already and stays ``X``.
    goal : tuple of (int, int)
        Cells that become goals ``$``.
    hole : tuple of (int, int)
        Cells that become holes ``O``.
    subtask : tuple of (int, int)
        Cells that become subtask states ``S``.
    start : (int, int) or None
        The cell the start ``X`` moves to (it becomes a free cell whatever it was; the old
        ``X`` becomes ``.`` unless the change says otherwise); None: the start stays.

    Raises
    ------
    ValueError
        For a cell named twice (in one field or in two, ``start`` included) or with a
        negative index.
    TypeError
        For a cell that is not a pair of integers.

    Notes
    -----
    Each field is kept as a tuple of cells in row-major order, so two changes that make the
    same cells the same characters are equal (and hash alike). A change says what its cells
    *become*: a cell that already is that is left as it is, so blocking a wall or freeing a
    free cell is allowed and changes nothing. Applying a change raises ValueError for a cell
    outside the grid, for a change that would leave no goal, and for a change that makes the
    start cell a wall, a goal, a hole or a subtask state without moving the start (``start=``)
    in the same change.

    Examples
    --------
    >>> ch = GridChange(block=[(0, 2)], goal=[(1, 0)])
    >>> ch.edits
    ((0, 2, '#'), (1, 0, '$'))
    >>> print(Map.from_text("X.#.\\n...$").apply(GridChange(block=[(0, 1)], free=[(0, 2)])).render())
    X#..
    ...$
    """

    block: tuple[Cell, ...] = ()
    free: tuple[Cell, ...] = ()
    goal: tuple[Cell, ...] = ()
    hole: tuple[Cell, ...] = ()
    subtask: tuple[Cell, ...] = ()
    start: Cell | None = None

    def __post_init__(self):
        seen: dict[Cell, str] = {}
        for name, _ in _FIELD_CHARS:
            value = getattr(self, name)
            if isinstance(value, (str, bytes)) or not hasattr(value, "__iter__"):
                raise TypeError(f"GridChange.{name} must be a sequence of (row, col) cells, got {value!r}")
            if np.ndim(value) == 1 and len(value) == 2 and not isinstance(value[0], (tuple, list, np.ndarray)):
                raise TypeError(f"GridChange.{name} must be a sequence of (row, col) cells, got one cell "
                                f"{tuple(value)!r}: write [{tuple(value)!r}]")
            cells = []
            for v in value:
                cell = _cell(v, f"GridChange.{name}")
                if cell in seen:
                    where = "twice in " + name if seen[cell] == name else f"in both {seen[cell]} and {name}"
                    raise ValueError(f"GridChange: cell {cell} is named {where}")
                seen[cell] = name
                cells.append(cell)
            object.__setattr__(self, name, tuple(sorted(cells)))
        if self.start is not None:
            cell = _cell(self.start, "GridChange.start")
            if cell in seen:
                raise ValueError(f"GridChange: the new start {cell} is also in {seen[cell]}")
            object.__setattr__(self, "start", cell)

    @classmethod
    def from_edits(cls, edits: Iterable[tuple[int, int, str]]) -> GridChange:
        """A change from ``(row, col, char)`` triples, one per cell (``char`` from the legend).

        Parameters
        ----------
        edits : iterable of (int, int, str)
            What each cell becomes; ``"X"`` moves the start there.

        Returns
        -------
        GridChange

        Raises
        ------
        ValueError
            For a character that is not a map character, a cell named twice or two ``X``.

        Examples
        --------
        >>> GridChange.from_edits([(3, 7, "#"), (0, 0, "X")])
        GridChange(block=((3, 7),), free=(), goal=(), hole=(), subtask=(), start=(0, 0))
        """
        fields: dict[str, list] = {name: [] for name, _ in _FIELD_CHARS}
        start = None
        for edit in edits:
            try:
                r, c, ch = edit
            except (TypeError, ValueError):
                raise TypeError(f"an edit is a (row, col, char) triple, got {edit!r}") from None
            if ch == START:
                if start is not None:
                    raise ValueError(f"two starts 'X' in one change: {start} and {(r, c)}")
                start = (r, c)
            elif ch in _CHAR_FIELDS:
                fields[_CHAR_FIELDS[ch]].append((r, c))
            else:
                raise ValueError(_unknown(ch) if isinstance(ch, str) and len(ch) == 1
                                 else f"an edit's char must be one map character, got {ch!r}")
        return cls(**fields, start=start)

    @classmethod
    def between(cls, before: Map | Any, after: Map | Any) -> GridChange:
        """The change that turns one map into another of the same shape.

        Parameters
        ----------
        before, after : Map or GridWorld
            Anything with ``cells`` of one shape.

        Returns
        -------
        GridChange
            ``before.apply(change)`` has the cells of ``after``.

        Raises
        ------
        ValueError
            For maps of different shapes, or an ``after`` without the start ``X`` of ``before``
            (a change moves the start; it does not remove it).

        Examples
        --------
        >>> a, b = Map.from_text("X.#$"), Map.from_text(".X.$")
        >>> GridChange.between(a, b)
        GridChange(block=(), free=((0, 2),), goal=(), hole=(), subtask=(), start=(0, 1))
        """
        a, b = np.asarray(before.cells), np.asarray(after.cells)
        if a.shape != b.shape:
            raise ValueError(f"maps of different shapes: {a.shape} and {b.shape}")
        xa, xb = np.argwhere(a == START), np.argwhere(b == START)
        if xa.size and not xb.size:
            raise ValueError("the second map has no start 'X': a change moves the start but cannot remove it")
        edits = [(int(r), int(c), str(b[r, c])) for r, c in np.argwhere(a != b)]
        if xa.size:  # the old start's cell becoming '.' goes without saying when the start moves
            old = (int(xa[0][0]), int(xa[0][1]), FREE)
            edits = [e for e in edits if e != old]
        return cls.from_edits(edits)

    @property
    def edits(self) -> tuple[tuple[int, int, str], ...]:
        """``(row, col, char)`` of every cell the change names, in row-major order."""
        out = [(r, c, ch) for name, ch in _FIELD_CHARS for r, c in getattr(self, name)]
        if self.start is not None:
            out.append((*self.start, START))
        return tuple(sorted(out))

    @property
    def cells(self) -> tuple[Cell, ...]:
        """Every cell the change names, in row-major order."""
        return tuple((r, c) for r, c, _ in self.edits)

    def __bool__(self) -> bool:
        return bool(self.edits)


def _apply(cells: np.ndarray, change: GridChange) -> np.ndarray:
    """A new ``<U1`` array: ``cells`` with ``change`` made (checked: range, the start, a goal left)."""
    if not isinstance(change, GridChange):
        raise TypeError(f"expected a GridChange, got {type(change).__name__}")
    h, w = cells.shape
    out = np.array(cells, dtype=CHARS)
    for r, c, _ in change.edits:
        if r >= h or c >= w:
            raise _cell_error(f"cell {(r, c)} is outside the {h} x {w} grid", (r, c))
    xs = np.argwhere(out == START)
    old_start = (int(xs[0][0]), int(xs[0][1])) if xs.size else None
    for name, ch in _FIELD_CHARS:
        for r, c in getattr(change, name):
            if (r, c) == old_start and change.start is None and ch != FREE:
                raise _cell_error(f"cell {(r, c)} is the start 'X': it cannot become {ch!r} unless the start "
                                 "moves in the same change (start=...)", (r, c))
            if (r, c) == old_start and ch == FREE and change.start is None:
                continue  # the start is a free cell already
            out[r, c] = ch
    if change.start is not None:
        if old_start is not None and old_start not in change.cells:
            out[old_start] = FREE
        out[change.start] = START
    if not np.any(out == GOAL):
        removed = [cell for cell in change.cells if cells[cell] == GOAL]
        raise _cell_error(f"the change leaves no goal {GOAL!r} (it removes the last one, at {removed[-1]})",
                         removed[-1] if removed else None)
    return out


# ---------------------------------------------------------------------------- the schedule section
#: The first character of a scheduled change (``@ STEP: ROW,COL -> CHAR``).
SCHEDULE = "@"
_DIGITS = "0123456789"
_BLANKS = " \t"


def _schedule_syntax(line: str, lineno: int, source: str) -> tuple[int, int, list[tuple[int, int, str, int]]]:
    """``(step, column of the step, [(row, col, char, column), ...])`` of one ``@`` line (columns
    0-based), or the MapError of its first problem."""
    n = len(line)

    def fail(reason: str, k: int):
        raise MapError(reason, source=source, line=lineno, column=k + 1, char=line[k] if k < n else None)

    def blanks(k: int) -> int:
        while k < n and line[k] in _BLANKS:
            k += 1
        return k

    def number(k: int) -> int:
        j = k
        while j < n and line[j] in _DIGITS:
            j += 1
        return j

    def found(k: int) -> str:
        return "the end of the line" if k >= n else repr(line[k])

    rest = line[1:]
    if not rest or all(ch in LEGEND for ch in rest):
        fail(f"{SCHEDULE!r} is not a map character: a line that starts with it is a scheduled change, "
             f"'{SCHEDULE} STEP: ROW,COL -> CHAR', and the rows of cells all come before the first one", 0)
    k = blanks(1)
    j = number(k)
    if j == k:
        fail(f"expected the step of the change (a whole number) after {SCHEDULE!r}, found {found(k)}", k)
    step, step_col = int(line[k:j]), k
    k = blanks(j)
    if k >= n or line[k] != ":":
        fail(f"expected ':' after the step {step}, found {found(k)}", k)
    k = blanks(k + 1)
    edits: list[list] = []
    while True:
        j = number(k)
        if j == k:
            what = "a cell ROW,COL" if not edits else "another cell ROW,COL or '->'"
            fail(f"expected {what}, found {found(k)}", k)
        if j >= n or line[j] != ",":
            fail(f"expected ',' between the row and the column of a cell, found {found(j)}", j)
        j2 = number(j + 1)
        if j2 == j + 1:
            fail(f"expected the column of the cell after ',', found {found(j + 1)}", j + 1)
        edits.append([int(line[k:j]), int(line[j + 1:j2]), None, k])
        k = blanks(j2)
        if line.startswith("->", k):
            break
        if k == j2 and k < n:  # a cell must be followed by a blank or by '->'
            fail(f"expected a space, another cell or '->' after the cell, found {found(k)}", k)
    k = blanks(k + 2)
    if k >= n or line[k] == ";":
        fail(f"expected the character the cells become (one of {' '.join(LEGEND)}) after '->', "
             f"found {found(k)}", k)
    ch = line[k]
    if ch not in LEGEND:
        fail(_unknown(ch), k)
    k2 = blanks(k + 1)
    if k2 < n and line[k2] != ";":
        fail(f"unexpected {line[k2]!r} after the change: one character per change (a comment starts with "
             f"{COMMENT!r})", k2)
    return step, step_col, [(r, c, ch, col) for r, c, _, col in edits]


def _schedule_lines(lines: list[str], first: int, source: str) -> list:
    """The syntax of the schedule section ``lines`` (the first at line ``first``): per ``@`` line,
    ``(line, step, step column, edits)``; blank and comment lines skipped."""
    out = []
    for k, line in enumerate(lines):
        lineno = first + k
        if not line.strip() or line.startswith(COMMENT):
            continue
        if line.startswith(SCHEDULE):
            out.append((lineno, *_schedule_syntax(line, lineno, source)))
            continue
        if all(ch in LEGEND for ch in line):
            reason = (f"a row of cells after the schedule began (line {out[0][0] if out else first}): the rows "
                      f"all come before the first {SCHEDULE!r} line")
        else:
            reason = (f"expected a scheduled change '{SCHEDULE} STEP: ROW,COL -> CHAR', a comment {COMMENT!r} or "
                      f"a blank line after the rows, found {line[0]!r}")
        raise MapError(reason, source=source, line=lineno, column=1, char=line[0])
    return out


def _located_schedule(cells: np.ndarray, parsed: list, source: str) -> tuple[tuple[int, GridChange], ...]:
    """The schedule of a map's text, checked against its (checked) cells: steps in order and at
    least 1, no cell twice in a step, every change applicable; errors at the line and column."""
    steps: list[tuple[int, dict]] = []  # (step, {cell: (char, line, column)})
    prev = None
    for lineno, step, step_col, edits in parsed:
        if step < 1:
            raise MapError(f"step {step}: a change happens after a step of the agent, so steps count from 1",
                           source=source, line=lineno, column=step_col + 1, char=str(step)[0])
        if prev is not None and step < prev[0]:
            raise MapError(f"step {step} comes after step {prev[0]} (line {prev[1]}): list the changes in step "
                           "order", source=source, line=lineno, column=step_col + 1, char=str(step)[0])
        if not steps or steps[-1][0] != step:
            steps.append((step, {}))
        here = steps[-1][1]
        for r, c, ch, col in edits:
            if (r, c) in here:
                raise MapError(f"cell {(r, c)} is changed twice at step {step} (also at line {here[(r, c)][1]})",
                               source=source, line=lineno, column=col + 1, char=str(r)[0])
            if ch == START:
                other = [v for v in here.values() if v[0] == START]
                if other:
                    raise MapError(f"two starts {START!r} at step {step} (the other at line {other[0][1]})",
                                   source=source, line=lineno, column=col + 1, char=str(r)[0])
            here[(r, c)] = (ch, lineno, col)
        prev = (step, lineno)
    out = []
    current = cells
    for step, here in steps:
        change = GridChange.from_edits((r, c, v[0]) for (r, c), v in here.items())
        try:
            current = _apply(current, change)
        except ValueError as exc:
            cell = getattr(exc, "cell", None)
            ch, lineno, col = here.get(cell, next(iter(here.values())))
            raise MapError(f"at step {step}: {exc}", source=source, line=lineno, column=col + 1,
                           char=str(cell[0])[0] if cell else None) from None
        out.append((step, change))
    return tuple(out)


def _checked_schedule(cells: np.ndarray, schedule) -> tuple[tuple[int, GridChange], ...]:
    """A schedule given as ``{step: change}`` or ``(step, change)`` pairs, checked: steps whole
    numbers >= 1 in increasing order, every change a GridChange that applies in turn."""
    items = list(schedule.items()) if isinstance(schedule, dict) else list(schedule)
    out = []
    current = cells
    prev = 0
    for item in items:
        try:
            step, change = item
        except (TypeError, ValueError):
            raise TypeError(f"a schedule holds (step, GridChange) pairs, got {item!r}") from None
        if isinstance(step, (bool, np.bool_)):
            raise TypeError(f"a schedule's step must be an integer, got {step!r}")
        try:
            step = operator.index(step)
        except TypeError:
            raise TypeError(f"a schedule's step must be an integer, got {step!r}") from None
        if step < 1:
            raise ValueError(f"schedule step {step}: steps start at 1 (a change happens after the agent's step)")
        if step <= prev:
            raise ValueError(f"schedule step {step} after step {prev}: steps must increase (merge the changes "
                             "of one step into one GridChange)")
        if not isinstance(change, GridChange):
            raise TypeError(f"schedule step {step}: expected a GridChange, got {type(change).__name__}")
        try:
            current = _apply(current, change)
        except ValueError as exc:
            raise ValueError(f"schedule step {step}: {exc}") from None
        out.append((int(step), change))
        prev = step
    return tuple(out)


def _schedule_text(schedule) -> str:
    """The schedule section of a map's text: one ``@`` line per step and character."""
    lines = []
    for step, change in schedule:
        by_char: dict[str, list] = {}
        for r, c, ch in change.edits:
            by_char.setdefault(ch, []).append(f"{r},{c}")
        for ch in [ch for _, ch in _FIELD_CHARS] + [START]:
            if ch in by_char:
                lines.append(f"{SCHEDULE} {step}: {' '.join(by_char[ch])} -> {ch}\n")
    return "".join(lines)


def _join(cells: np.ndarray) -> str:
    """Rows of a character array joined by newlines (no per-cell Python work)."""
    h = cells.shape[0]
    with_nl = np.concatenate([cells.astype(CHARS), np.full((h, 1), "\n", dtype=CHARS)], axis=1)
    return np.ascontiguousarray(with_nl).tobytes().decode("utf-32-le")[:-1]


def _builtin():
    return resources.files("lmdp.domains").joinpath("maps")


def names() -> list[str]:
    """Names of the built-in maps, sorted.

    Returns
    -------
    list of str

    Examples
    --------
    >>> names()
    ['corridor', 'detour', 'paper', 'rooms4', 'tiny']
    """
    return sorted(f.name.removesuffix(".txt") for f in _builtin().iterdir() if f.name.endswith(".txt"))


@dataclass(frozen=True, eq=False)
class Map:
    """A checked map: its cells, its comment lines and where it came from.

    Parameters
    ----------
    cells : array_like of str, shape (height, width)
        One character per cell from the legend ``. # O $ X S``; kept as a read-only copy.
    comments : sequence of str, optional
        Comment lines (without the leading ``;``); the first one is the title.
    source : str, optional
        Where the map came from, for messages. Default ``"<array>"``.
    first_line : int, optional
        The line of the file that holds the first row, for the line numbers of errors.
        Default 1.
    schedule : dict or sequence of (int, GridChange), optional
        Changes of the map during an episode: ``{step: change}`` or ``(step, change)``
        pairs, steps increasing from 1 (see the module notes). Kept as a tuple of pairs.
        Default none.

    Raises
    ------
    MapError
        For an empty map, an unknown character, several ``X`` or no ``$``, at the line and
        column of the first problem.
    ValueError
        For ``cells`` that are not a 2-D array of single characters, or a schedule whose
        steps do not increase from 1 or whose changes do not apply in turn.
    TypeError
        For a schedule entry that is not a pair of an integer step and a GridChange.

    Examples
    --------
    >>> m = Map.from_text("; a corridor\\nX...$\\n")
    >>> m.title, m.shape, m.source
    ('a corridor', (1, 5), '<text>')
    >>> print(m.to_text(), end="")
    ; a corridor
    X...$
    """

    cells: np.ndarray = field(repr=False)
    comments: tuple[str, ...] = ()
    source: str = "<array>"
    first_line: InitVar[int] = 1
    schedule: tuple[tuple[int, GridChange], ...] = ()

    def __post_init__(self, first_line: int):
        source = str(self.source)
        object.__setattr__(self, "source", source)
        object.__setattr__(self, "comments", tuple(str(c) for c in self.comments))
        object.__setattr__(self, "cells", _checked(self.cells, source, first_line))
        object.__setattr__(self, "schedule", _checked_schedule(self.cells, self.schedule))

    @classmethod
    def from_text(cls, text: str, *, source: str = "<text>") -> Map:
        """Read a map from text.

        Parameters
        ----------
        text : str
            The map: optional leading ``;`` comment lines, then rows of equal length, then
            optionally the schedule (``@ STEP: ROW,COL ... -> CHAR`` lines, see the module
            notes). Blank lines around the map, CRLF line endings and a leading byte-order
            mark are accepted; nothing is stripped from a row (trailing whitespace is an error).
        source : str, optional
            Name used in error messages. Default ``"<text>"``.

        Returns
        -------
        Map

        Raises
        ------
        MapError
            For an empty map, a ragged row (at the line of the first row whose length
            differs, the column where it ends), a character that is not a map character
            (trailing whitespace, a line of whitespace inside the map, a tab, a control
            character or any other; at its line and column, shown with ``repr``), several
            ``X`` or no ``$``, and a schedule line that does not read or a change that does not
            apply (at its line and the column of the step or the cell). The first problem in
            reading order is the one reported.
        TypeError
            If ``text`` is not a string.
        """
        if not isinstance(text, str):
            raise TypeError(f"text must be a str, got {type(text).__name__} (use from_file for files)")
        cells, comments, first_line, parsed = _parse(text, source)
        m = cls(cells, comments, source, first_line)
        if not parsed:
            return m
        return cls(m.cells, comments, source, first_line, _located_schedule(m.cells, parsed, source))

    @classmethod
    def from_file(cls, path: str | PathLike) -> Map:
        """Read a map file (UTF-8).

        Parameters
        ----------
        path : str or os.PathLike
            The file; it is read as bytes and decoded here so that a bad byte can be located.

        Returns
        -------
        Map
            Its source is ``path``.

        Raises
        ------
        FileNotFoundError
            If there is no such file.
        MapError
            For a byte that is not UTF-8 (at its line and column; a UTF-16 file is named as
            such) and every error of :meth:`from_text`.
        """
        name = fsdecode(path)
        try:
            data = Path(name).read_bytes()
        except FileNotFoundError:
            raise FileNotFoundError(errno.ENOENT, "map file not found", name) from None
        return cls.from_text(_decode(data, name), source=name)

    @classmethod
    def named(cls, name: str) -> Map:
        """A built-in map (:func:`names`); its source is ``maps/NAME.txt``.

        Parameters
        ----------
        name : str
            One of :func:`names`.

        Returns
        -------
        Map

        Raises
        ------
        ValueError
            For an unknown name.
        """
        known = names()
        if name not in known:
            raise ValueError(f"unknown built-in map {name!r}; choose one of {', '.join(known)}")
        source = f"maps/{name}.txt"
        return cls.from_text(_decode(_builtin().joinpath(f"{name}.txt").read_bytes(), source), source=source)

    @classmethod
    def from_codes(cls, codes: np.ndarray, *, title: str, source: str) -> Map:
        """A map from an array of character codes (``uint32``, one per cell), as generators build them.

        Parameters
        ----------
        codes : ndarray of uint32, shape (height, width)
            ``ord`` of each cell's character.
        title : str
            The map's one comment line.
        source : str
            Where it came from, e.g. ``"<random>"``.

        Returns
        -------
        Map
        """
        return cls(np.ascontiguousarray(codes, dtype="<u4").view(CHARS), (title,), source)

    @property
    def shape(self) -> tuple[int, int]:
        """``(height, width)``."""
        return self.cells.shape

    @property
    def title(self) -> str | None:
        """The first comment line, stripped, or None."""
        return self.comments[0].strip() if self.comments else None

    def render(self, marked: Sequence[int] | np.ndarray | None = None, *, mark: str = "*") -> str:
        """The rows joined by newlines, with ``mark`` drawn on the free cells among ``marked``.

        Parameters
        ----------
        marked : sequence of int, optional
            Flat (row-major) cell indices, e.g. the cells of a path; ``X``, ``$``, ``O``, ``S``
            and ``#`` cells among them stay as they are.
        mark : str, optional
            One character. Default ``"*"``.

        Returns
        -------
        str
            No comments, no trailing newline.

        Raises
        ------
        ValueError
            For a ``mark`` that is not one character.
        """
        if not (isinstance(mark, str) and len(mark) == 1):
            raise ValueError(f"mark must be one character, got {mark!r}")
        out = self.cells
        if marked is not None:
            on = np.asarray(marked, dtype=np.int64).ravel()
            out = self.cells.copy()
            flat = out.reshape(-1)
            flat[on[flat[on] == FREE]] = mark
        return _join(out)

    def to_text(self) -> str:
        """The map file text: comment lines, the rows, then the schedule; :meth:`from_text` reads it back.

        Returns
        -------
        str
            Ends with a newline. The schedule, if any, follows a blank line: one
            ``@ STEP: ROW,COL ... -> CHAR`` line per step and character.

        Examples
        --------
        >>> m = Map.from_text("X.$\\n...\\n@ 5: 0,1 -> #   ; the door shuts\\n@ 5: 1,1 -> $\\n")
        >>> print(m.to_text(), end="")
        X.$
        ...
        <BLANKLINE>
        @ 5: 0,1 -> #
        @ 5: 1,1 -> $
        """
        head = "".join(f"{COMMENT} {c}\n" if c else f"{COMMENT}\n" for c in self.comments)
        tail = "\n" + _schedule_text(self.schedule) if self.schedule else ""
        return head + self.render() + "\n" + tail

    def apply(self, change: GridChange) -> Map:
        """A new map: this one with ``change`` made (this one is unchanged).

        Parameters
        ----------
        change : GridChange
            What the cells become (see :class:`GridChange`).

        Returns
        -------
        Map
            The same comments and source, and no schedule (the changed map is where the
            world stands, not a new episode's plan).

        Raises
        ------
        ValueError
            For a cell outside the grid, a change that leaves no goal, or one that makes the
            start a wall, goal, hole or subtask state without moving it.
        TypeError
            For a ``change`` that is not a GridChange.

        Examples
        --------
        >>> print(Map.from_text("X..$").apply(GridChange(hole=[(0, 1)])).render())
        XO.$
        """
        return Map(_apply(self.cells, change), self.comments, self.source)

    def at_step(self, step: int) -> Map:
        """The map after its scheduled changes of steps ``<= step`` (without a schedule).

        Parameters
        ----------
        step : int
            Steps taken, ``>= 0``; 0 is the map as drawn.

        Returns
        -------
        Map

        Raises
        ------
        ValueError
            For a negative step.

        Examples
        --------
        >>> m = Map.from_text("X..$\\n@ 3: 0,1 -> O\\n")
        >>> m.at_step(2).render(), m.at_step(3).render()
        ('X..$', 'XO.$')
        """
        step = operator.index(step)
        if step < 0:
            raise ValueError(f"step must be >= 0, got {step}")
        cells = self.cells
        for t, change in self.schedule:
            if t > step:
                break
            cells = _apply(cells, change)
        return Map(cells, self.comments, self.source)
