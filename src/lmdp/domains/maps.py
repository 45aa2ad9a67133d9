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

A :class:`Map` is the checked text: its cells, comments and source. What the cells mean as a
decision problem (rewards, dynamics) is :class:`lmdp.domains.gridworld.GridWorld`'s; maps made
by a program (random, rooms, open) are :mod:`lmdp.domains.generators`'.
"""

from __future__ import annotations

import errno
import unicodedata
from dataclasses import InitVar, dataclass, field
from importlib import resources
from os import PathLike, fsdecode
from pathlib import Path
from typing import Sequence

import numpy as np

__all__ = ["COMMENT", "LEGEND", "Map", "MapError", "names"]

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
    return codes.reshape(len(rows), width).view(CHARS), tuple(comments), first + 1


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
    ['corridor', 'paper', 'rooms4', 'tiny']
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

    Raises
    ------
    MapError
        For an empty map, an unknown character, several ``X`` or no ``$``, at the line and
        column of the first problem.
    ValueError
        For ``cells`` that are not a 2-D array of single characters.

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

    def __post_init__(self, first_line: int):
        source = str(self.source)
        object.__setattr__(self, "source", source)
        object.__setattr__(self, "comments", tuple(str(c) for c in self.comments))
        object.__setattr__(self, "cells", _checked(self.cells, source, first_line))

    @classmethod
    def from_text(cls, text: str, *, source: str = "<text>") -> Map:
        """Read a map from text.

        Parameters
        ----------
        text : str
            The map: optional leading ``;`` comment lines, then rows of equal length.
            Blank lines around the map, CRLF line endings and a leading byte-order mark
            are accepted; nothing is stripped from a row (trailing whitespace is an error).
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
            ``X`` or no ``$``. The first problem in reading order is the one reported.
        TypeError
            If ``text`` is not a string.
        """
        if not isinstance(text, str):
            raise TypeError(f"text must be a str, got {type(text).__name__} (use from_file for files)")
        cells, comments, first_line = _parse(text, source)
        return cls(cells, comments, source, first_line)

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
        """The map file text: comment lines, then the rows; :meth:`from_text` reads it back.

        Returns
        -------
        str
            Ends with a newline.
        """
        head = "".join(f"{COMMENT} {c}\n" if c else f"{COMMENT}\n" for c in self.comments)
        return head + self.render() + "\n"
