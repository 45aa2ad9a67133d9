"""Tests of the chapter-5 grid worlds (essay Figure 5.1): parsing, errors, dynamics, built-in maps."""

from __future__ import annotations

import time
from collections import deque
from fractions import Fraction

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import lmdp
from lmdp.domains import GridWorld, MapError
from lmdp.domains.gridworld import LEGEND

# ---------------------------------------------------------------------------- helpers
MOVES = ((-1, 0), (1, 0), (0, -1), (0, 1))


def rows_of(grid: GridWorld) -> list[str]:
    return ["".join(row) for row in grid.cells.tolist()]


def reference_P(rows: list[str], stay_weight: float) -> np.ndarray:
    """Passive dynamics written cell by cell from the spec (dense, states in row-major order)."""
    states = [(r, c) for r, row in enumerate(rows) for c, ch in enumerate(row) if ch != "#"]
    index = {cell: i for i, cell in enumerate(states)}
    P = np.zeros((len(states), len(states)))
    for (r, c), i in index.items():
        if rows[r][c] in "O$":
            P[i, i] = 1.0
            continue
        moves = [index[(r + dr, c + dc)] for dr, dc in MOVES if (r + dr, c + dc) in index]
        stay = stay_weight if moves else 1.0
        total = stay + len(moves)
        P[i, i] += stay / total
        for j in moves:
            P[i, j] += 1.0 / total
    return P


def bfs_reaches_goal(rows: list[str]) -> bool:
    """Whether a '$' can be reached from 'X' through non-obstacle, non-hole cells (4-neighbour)."""
    h, w = len(rows), len(rows[0])
    (start,) = [(r, c) for r in range(h) for c in range(w) if rows[r][c] == "X"]
    seen, todo = {start}, deque([start])
    while todo:
        r, c = todo.popleft()
        if rows[r][c] == "$":
            return True
        for dr, dc in MOVES:
            nr, nc = r + dr, c + dc
            if 0 <= nr < h and 0 <= nc < w and (nr, nc) not in seen and rows[nr][nc] not in "#O":
                seen.add((nr, nc))
                todo.append((nr, nc))
    return False


def bfs_distance(rows: list[str]) -> int:
    """Fewest moves from 'X' to '$' avoiding obstacles and holes."""
    h, w = len(rows), len(rows[0])
    (start,) = [(r, c) for r in range(h) for c in range(w) if rows[r][c] == "X"]
    dist, todo = {start: 0}, deque([start])
    while todo:
        r, c = todo.popleft()
        if rows[r][c] == "$":
            return dist[(r, c)]
        for dr, dc in MOVES:
            nr, nc = r + dr, c + dc
            if 0 <= nr < h and 0 <= nc < w and (nr, nc) not in dist and rows[nr][nc] not in "#O":
                dist[(nr, nc)] = dist[(r, c)] + 1
                todo.append((nr, nc))
    raise AssertionError("goal unreachable")


@st.composite
def map_rows(draw, max_side: int = 6) -> list[str]:
    """A valid map: random cells from '.#OS', one '$', optionally one 'X'."""
    h = draw(st.integers(1, max_side))
    w = draw(st.integers(1, max_side))
    cells = [[draw(st.sampled_from(".#OS.")) for _ in range(w)] for _ in range(h)]
    spots = draw(st.permutations([(r, c) for r in range(h) for c in range(w)]))
    cells[spots[0][0]][spots[0][1]] = "$"
    if len(spots) > 1 and draw(st.booleans()):
        cells[spots[1][0]][spots[1][1]] = "X"
    return ["".join(row) for row in cells]


# ---------------------------------------------------------------------------- passive dynamics
SMALL = "X.#\n.O.\n..$"  # states: 0 X, 1 (0,1), 2 (1,0), 3 hole, 4 (1,2), 5 (2,0), 6 (2,1), 7 goal
F = Fraction


def expected_small(stay: Fraction) -> np.ndarray:
    def row(stay_at: int, moves: list[int]) -> dict[int, Fraction]:
        total = stay + len(moves)
        out = {j: F(1) / total for j in moves}
        out[stay_at] = stay / total
        return out

    rows = {
        0: row(0, [1, 2]),  # corner: right and down
        1: row(1, [0, 3]),  # right is an obstacle: dropped; down into the hole is admissible
        2: row(2, [0, 3, 5]),
        3: {3: F(1)},  # hole: absorbing
        4: row(4, [3, 7]),  # up is an obstacle, right is the border
        5: row(5, [2, 6]),
        6: row(6, [3, 5, 7]),
        7: {7: F(1)},  # goal: absorbing
    }
    P = np.zeros((8, 8))
    for i, entries in rows.items():
        for j, p in entries.items():
            P[i, j] = float(p)
    return P


@pytest.mark.parametrize("stay", [F(1), F(2), F(1, 2)])
def test_small_grid_rows_by_hand(stay):
    g = GridWorld.from_text(SMALL, stay_weight=float(stay))
    P = g.to_lmdp().P.toarray()
    np.testing.assert_allclose(P, expected_small(stay), rtol=0, atol=1e-15)


def test_corner_cell_thirds_and_obstacle_drops_the_move():
    P = GridWorld.from_text(SMALL).to_lmdp().P
    assert P[0, 0] == pytest.approx(1 / 3) and P[0, 1] == pytest.approx(1 / 3) and P[0, 2] == pytest.approx(1 / 3)
    # (0, 1): stay, left and down (hole): the blocked move to the right is dropped, not a stay
    assert P[1].toarray().ravel().tolist() == pytest.approx([1 / 3, 1 / 3, 0, 1 / 3, 0, 0, 0, 0])


def test_stay_weight_zero_removes_the_self_loop():
    P = GridWorld.from_text(SMALL, stay_weight=0).to_lmdp().P
    assert P[0, 0] == 0 and 0 not in P[0].indices  # not even stored
    assert P[0, 1] == 0.5 and P[0, 2] == 0.5
    assert P[7, 7] == 1.0  # terminal rows stay absorbing


@pytest.mark.parametrize("stay_weight", [0.0, 1.0])
def test_cell_without_admissible_move_stays(stay_weight):
    g = GridWorld.from_text("X#\n#$", stay_weight=stay_weight)
    P = g.to_lmdp().P.toarray()
    np.testing.assert_array_equal(P, np.eye(2))
    assert g.n_states == 2


def test_rewards_terminals_and_parameters():
    g = GridWorld.from_text(SMALL)
    m = g.to_lmdp()
    assert m.rewards.tolist() == [-1, -1, -1, -np.inf, -1, -1, -1, 10]
    assert m.terminal.tolist() == [False, False, False, True, False, False, False, True]
    g2 = GridWorld.from_text(SMALL, step_reward=-0.5, goal_reward=3, hole_reward=-7, temperature=2.5)
    m2 = g2.to_lmdp()
    assert m2.rewards.tolist() == [-0.5, -0.5, -0.5, -7, -0.5, -0.5, -0.5, 3]
    assert m2.temperature == 2.5
    assert (g2.step_reward, g2.goal_reward, g2.hole_reward, g2.stay_weight, g2.temperature) == (-0.5, 3, -7, 1, 2.5)


def test_subtask_and_start_cells_are_free_cells():
    g = GridWorld.from_text("XS\nS$")
    m = g.to_lmdp()
    assert m.rewards.tolist() == [-1, -1, -1, 10]
    assert m.terminal.tolist() == [False, False, False, True]
    assert g.subtasks == [(0, 1), (1, 0)]
    np.testing.assert_allclose(m.P.toarray(), reference_P(["XS", "S$"], 1.0))


@given(rows=map_rows(), stay_weight=st.sampled_from([0.0, 0.5, 1.0, 3.0]))
def test_dynamics_match_cell_by_cell_reference(rows, stay_weight):
    g = GridWorld.from_text("\n".join(rows), stay_weight=stay_weight)
    m = g.to_lmdp()
    P = m.P.toarray()
    np.testing.assert_allclose(P, reference_P(rows, stay_weight), rtol=0, atol=1e-15)
    np.testing.assert_allclose(P.sum(axis=1), 1.0, rtol=0, atol=1e-12)
    term = m.terminal
    np.testing.assert_array_equal(P[term], np.eye(m.n_states)[term])  # absorbing
    assert g.n_states == m.n_states == sum(ch != "#" for row in rows for ch in row)


@pytest.mark.parametrize(
    "name", ["paper", "corridor", "detour", "rooms4", "tiny"],
)
def test_builtin_rows_sum_to_one_and_terminals_absorb(name):
    g = GridWorld.named(name)
    m = g.to_lmdp()
    np.testing.assert_allclose(np.asarray(m.P.sum(axis=1)).ravel(), 1.0, rtol=0, atol=1e-12)
    for t in np.flatnonzero(m.terminal):
        assert m.P[t].indices.tolist() == [t] and m.P[t, t] == 1.0
    np.testing.assert_allclose(m.P.toarray(), reference_P(rows_of(g), 1.0), rtol=0, atol=1e-15)


# ---------------------------------------------------------------------------- states and cells
def test_obstacles_are_not_states_and_numbering_is_row_major():
    g = GridWorld.from_text(SMALL)
    assert g.n_states == 8 and g.shape == (3, 3)
    assert [g.cell_of(s) for s in range(8)] == [(0, 0), (0, 1), (1, 0), (1, 1), (1, 2), (2, 0), (2, 1), (2, 2)]
    with pytest.raises(ValueError, match=r"\(0, 2\) is an obstacle"):
        g.state_of(0, 2)
    assert g.start == 0 and g.goals.tolist() == [7] and g.holes.tolist() == [3]


@pytest.mark.parametrize("cell", [(-1, 0), (0, -1), (3, 0), (0, 3)])
def test_state_of_out_of_range(cell):
    with pytest.raises(ValueError, match="outside the 3 x 3 grid"):
        GridWorld.from_text(SMALL).state_of(*cell)


@pytest.mark.parametrize("state", [-1, 8])
def test_cell_of_out_of_range(state):
    with pytest.raises(ValueError, match=r"out of range \[0, 8\)"):
        GridWorld.from_text(SMALL).cell_of(state)


@given(rows=map_rows())
def test_state_of_cell_of_round_trip(rows):
    g = GridWorld.from_text("\n".join(rows))
    for s in range(g.n_states):
        assert g.state_of(*g.cell_of(s)) == s
    for r, row in enumerate(rows):
        for c, ch in enumerate(row):
            if ch == "#":
                with pytest.raises(ValueError):
                    g.state_of(r, c)
            else:
                assert g.cell_of(g.state_of(r, c)) == (r, c)
                assert g.cells[r, c] == ch


def test_cells_are_read_only():
    g = GridWorld.from_text(SMALL)
    with pytest.raises(ValueError):
        g.cells[0, 0] = "."


# ---------------------------------------------------------------------------- text format
def test_comments_title_crlf_and_blank_lines():
    g = GridWorld.from_text("; My map\r\n;second\r\n\r\nX.$\r\n.O.\r\n\r\n  \r\n")
    assert g.title == "My map"
    assert g.comments == ("My map", "second")
    assert rows_of(g) == ["X.$", ".O."]
    assert GridWorld.from_text("X$").title is None


def test_error_message_format_and_location():
    text = "; foo\nX.....$\n......q\n"
    with pytest.raises(MapError) as info:
        GridWorld.from_text(text, source="maps/foo.txt")
    e = info.value
    assert str(e) == "maps/foo.txt:3:7: unknown character 'q' (allowed: . # O $ X S)"
    assert (e.source, e.line, e.column, e.char) == ("maps/foo.txt", 3, 7, "q")
    assert isinstance(e, ValueError)


def test_comment_after_the_map_is_an_unknown_character():
    with pytest.raises(MapError) as info:
        GridWorld.from_text("X$\n;c")  # as long as a row, so not a ragged row
    assert (info.value.line, info.value.column, info.value.char) == (2, 1, ";")


@pytest.mark.parametrize(
    "text, line, column, char",
    [
        ("; t\nX..\n..\n..$", 3, 3, None),  # short row ends at column 3
        ("; t\n; u\nX..\n...\n..$.", 5, 4, "."),  # long row: first extra cell at column 4
        ("X..\n\n..$", 2, 1, None),  # a blank line inside the map
        ("X..\r\n..\r\n..$\r\n", 2, 3, None),  # CRLF does not count as a cell
    ],
)
def test_ragged_rows(text, line, column, char):
    with pytest.raises(MapError, match="ragged row") as info:
        GridWorld.from_text(text, source="m.txt")
    e = info.value
    assert (e.line, e.column, e.char) == (line, column, char)
    assert str(e).startswith(f"m.txt:{line}:{column}: ragged row")


def test_several_agents_point_at_the_second():
    with pytest.raises(MapError, match=r"several agents 'X': another one is at 2:2") as info:
        GridWorld.from_text("; t\n.X.\n...\n..X\n$..")
    assert (info.value.line, info.value.column, info.value.char) == (4, 3, "X")


def test_no_goal():
    with pytest.raises(MapError, match=r"^<text>: no goal '\$' in the map$") as info:
        GridWorld.from_text("X..\n...")
    assert (info.value.line, info.value.column) == (None, None)


@pytest.mark.parametrize("text", ["", "\n\n", "; only a comment\n", "; c\n   \n\n"])
def test_empty_map(text):
    with pytest.raises(MapError, match="empty map") as info:
        GridWorld.from_text(text)
    assert info.value.line is None


def test_from_text_rejects_bytes():
    with pytest.raises(TypeError, match="from_file"):
        GridWorld.from_text(b"X$")


def test_from_file(tmp_path):
    path = tmp_path / "m.txt"
    path.write_bytes(b"; file map\r\nX.O\r\n..$\r\n")
    g = GridWorld.from_file(path)
    assert rows_of(g) == ["X.O", "..$"] and g.title == "file map" and g.source == str(path)
    g2 = GridWorld.from_file(str(path), goal_reward=5)
    assert g2.goal_reward == 5


@pytest.mark.parametrize(
    "data, line, column, offset",
    [
        (b"; t\nX..\n.\xff$\n", 3, 2, 9),
        (b"X\xc3\xa9\xfe$\n", 1, 3, 3),  # column counts characters: the two-byte one counts once
        (b"\xef\xbb\xbfX\x80$", 1, 2, 4),  # a UTF-8 byte-order mark is not a column
    ],
)
def test_from_file_non_utf8(tmp_path, data, line, column, offset):
    path = tmp_path / "bad.txt"
    path.write_bytes(data)
    with pytest.raises(MapError, match=f"invalid UTF-8 byte 0x{data[offset]:02x} at byte offset {offset}") as info:
        GridWorld.from_file(path)
    e = info.value
    assert (e.source, e.line, e.column) == (str(path), line, column)
    assert str(e).startswith(f"{path}:{line}:{column}: ")


def test_from_file_errors_name_the_file(tmp_path):
    path = tmp_path / "rag.txt"
    path.write_text("; t\nX.\n...$\n", encoding="utf-8")
    with pytest.raises(MapError) as info:
        GridWorld.from_file(path)
    assert str(info.value).startswith(f"{path}:3:3: ragged row")


def test_from_file_not_found(tmp_path):
    missing = tmp_path / "nope.txt"
    with pytest.raises(FileNotFoundError, match="map file not found") as info:
        GridWorld.from_file(missing)
    assert info.value.filename == str(missing)


def test_utf8_bom_is_ignored():
    assert rows_of(GridWorld.from_text("\ufeffX$")) == ["X$"]


# Whitespace, control characters and other bytes that are not map characters are named where they are
# (file:line:column and the character shown with repr), never blamed on the next line as a ragged row.
@pytest.mark.parametrize(
    "data, line, column, char, reason",
    [
        (b"X.. \n...\n..$\n", 1, 4, " ", "trailing whitespace ' ' (a space) after the last cell"),
        (b"X..\n... \n..$\n", 2, 4, " ", "trailing whitespace ' ' (a space) after the last cell"),
        (b"X..  \n...  \n..$  \n", 1, 4, " ", "trailing whitespace ' ' (a space) after the last cell"),
        (b"X..\t\n...\n..$\n", 1, 4, "\t", r"trailing whitespace '\t' (a tab) after the last cell"),
        (b"X..\xc2\xa0\n...\n..$\n", 1, 4, "\xa0", r"trailing whitespace '\xa0' (U+00A0 NO-BREAK SPACE) after"),
        (b"X..\r\r\n...\r\n..$\r\n", 1, 4, "\r", r"trailing whitespace '\r' (a carriage return not followed by"),
        (b"X. .\n....\n...$\n", 1, 3, " ", r"unknown character ' ' (a space; allowed: . # O $ X S)"),
        (b"X\t.\n...\n..$\n", 1, 2, "\t", r"unknown character '\t' (a tab; allowed"),
        (b"X..\x00\n...\n..$\n", 1, 4, "\x00", r"unknown character '\x00' (a NUL byte; allowed"),
        (b"; t\nX..\n.\x00.\n..$\n", 3, 2, "\x00", r"unknown character '\x00' (a NUL byte; allowed"),
        (b"X..\n...\x1b\n..$\n", 2, 4, "\x1b", r"unknown character '\x1b' (control character U+001B; allowed"),
        (b"X..\n..\x7f\n..$\n", 2, 3, "\x7f", r"unknown character '\x7f' (control character U+007F; allowed"),
        (b"X..\r...\r..$\r", 1, 4, "\r", r"unknown character '\r' (a carriage return not followed by a line feed"),
        (b"X..\n\xef\xbb\xbf...\n..$\n", 2, 1, "\ufeff", r"unknown character '\ufeff' (a byte-order mark"),
        ("X..\u2028...\n..$\n".encode(), 1, 4, "\u2028", r"unknown character '\u2028' (U+2028 LINE SEPARATOR"),
        (b"X..\n   \n..$\n", 2, 1, " ", "blank line inside the map: only whitespace, first ' ' (a space)"),
        (b"X..\n\x0b\n..$\n", 2, 1, "\x0b", r"blank line inside the map: only whitespace, first '\x0b'"),
        (b"X.q\n..\n..$\n", 1, 3, "q", "unknown character 'q' (allowed"),  # before the ragged row below it
    ],
)
def test_bad_characters_are_reported_where_they_are(tmp_path, data, line, column, char, reason):
    path = tmp_path / "m.txt"
    path.write_bytes(data)
    for read, source in ((lambda: GridWorld.from_file(path), str(path)),
                         (lambda: GridWorld.from_text(data.decode("utf-8")), "<text>")):
        with pytest.raises(MapError) as info:
            read()
        e = info.value
        assert (e.source, e.line, e.column, e.char) == (source, line, column, char)
        assert str(e).startswith(f"{source}:{line}:{column}: {reason}")
        assert "ragged" not in str(e) and "\n" not in str(e)


def test_earliest_problem_wins_over_a_later_bad_character():
    with pytest.raises(MapError, match="ragged row") as info:
        GridWorld.from_text("X..\n..\n..q\n")
    assert (info.value.line, info.value.column) == (2, 3)


@given(rows=map_rows(), data=st.data())
def test_an_inserted_non_map_character_is_named_at_its_place(rows, data):
    """Any character that is not a map character, put anywhere in a valid map, is the error reported."""
    r = data.draw(st.integers(0, len(rows) - 1), label="row")
    c = data.draw(st.integers(0, len(rows[r])), label="column")
    # '\n' splits the row, ';' at a row's start makes a comment line, '\r' at its end is a CRLF ending
    ch = data.draw(st.characters(blacklist_characters="".join(LEGEND) + "\n;\r"), label="char")
    bad = rows.copy()
    bad[r] = rows[r][:c] + ch + rows[r][c:]
    text = "; title\n" + "\n".join(bad) + "\n"
    with pytest.raises(MapError) as info:
        GridWorld.from_text(text, source="m.txt")
    e = info.value
    assert (e.line, e.column, e.char) == (r + 2, c + 1, ch)
    assert str(e).startswith(f"m.txt:{r + 2}:{c + 1}: ") and "ragged" not in str(e)
    assert repr(ch) in str(e)


@pytest.mark.parametrize(
    "data, reason",
    [
        (b"", "empty map: no rows of cells (the text is empty)"),
        (b"  \n\t\n \r\n", "empty map: no rows of cells (only whitespace)"),
        (b"\xef\xbb\xbf", "empty map: no rows of cells (the text is empty)"),
        (b"; a title\n\n", "empty map: no rows of cells (only comments and blank lines)"),
    ],
)
def test_empty_and_whitespace_files(tmp_path, data, reason):
    path = tmp_path / "e.txt"
    path.write_bytes(data)
    with pytest.raises(MapError) as info:
        GridWorld.from_file(path)
    assert str(info.value) == f"{path}: {reason}"
    assert (info.value.line, info.value.column, info.value.char) == (None, None, None)


def test_crlf_bom_and_surrounding_whitespace_lines_are_read(tmp_path):
    path = tmp_path / "ok.txt"
    path.write_bytes(b"\xef\xbb\xbf; t\r\n \t\r\nX.O\r\n..$\r\n\r\n  \r\n")
    g = GridWorld.from_file(path)
    assert rows_of(g) == ["X.O", "..$"] and g.title == "t"
    path.write_bytes(b"X.O\r\n..$\n")  # mixed line endings
    assert rows_of(GridWorld.from_file(path)) == ["X.O", "..$"]


def test_utf16_file_is_named_as_utf16(tmp_path):
    path = tmp_path / "u16.txt"
    path.write_bytes("X.$\n".encode("utf-16"))
    with pytest.raises(MapError, match=r"^.*:1:1: invalid UTF-8 byte 0xff at byte offset 0 \(the file starts "
                                       r"with a UTF-16 byte-order mark; maps are UTF-8\)$"):
        GridWorld.from_file(path)


def test_array_cells_name_bad_characters_readably():
    with pytest.raises(MapError, match=r"^<array>:1:2: unknown character '\\x00' \(a NUL byte; allowed") as info:
        GridWorld(np.array([["X", "\x00", "$"]]))
    assert info.value.char == "\x00"


@given(rows=map_rows(), comments=st.lists(st.text(st.characters(blacklist_categories=("Cs", "Cc", "Zl", "Zp")),
                                                    max_size=8), max_size=2))
def test_to_text_round_trip(rows, comments):
    g = GridWorld(np.array([list(r) for r in rows]), comments=comments)
    back = GridWorld.from_text(g.to_text())
    assert rows_of(back) == rows
    assert back.comments == g.comments
    assert back.to_text() == g.to_text()


def test_str_and_render_without_path():
    g = GridWorld.named("tiny")
    assert str(g) == g.render() == "X..\n.O.\n..$"
    assert g.to_text() == "; tiny: a 3 x 3 world with an agent X, a goal $ and one hole O\nX..\n.O.\n..$\n"


def test_render_marks_the_path_and_keeps_landmarks():
    g = GridWorld.from_text("X..S\n.#..\n...$")
    path = [g.state_of(*c) for c in [(0, 0), (0, 1), (0, 2), (0, 3), (1, 3), (2, 3)]]
    assert g.render(path) == "X**S\n.#.*\n...$"
    assert g.render(np.array(path), mark="o") == "XooS\n.#.o\n...$"
    assert str(g) == "X..S\n.#..\n...$"  # the map itself is unchanged


def test_render_rejects_bad_paths():
    g = GridWorld.named("tiny")
    with pytest.raises(ValueError, match="out of range"):
        g.render([0, 9])
    with pytest.raises(TypeError, match="integers"):
        g.render([0.5])
    with pytest.raises(ValueError, match="one character"):
        g.render([0], mark="**")


# ---------------------------------------------------------------------------- constructors
def test_constructor_from_array_and_its_errors():
    g = GridWorld([["X", "."], ["O", "$"]])
    assert g.source == "<array>" and g.n_states == 4
    with pytest.raises(ValueError, match="single characters"):
        GridWorld(np.array([["X", ".."], ["O", "$"]]))
    with pytest.raises(ValueError, match="2-D array of characters"):
        GridWorld(np.zeros((2, 2)))
    with pytest.raises(MapError, match="unknown character 'q'") as info:
        GridWorld([["X", "."], ["q", "$"]])
    assert (info.value.line, info.value.column) == (2, 1)


@pytest.mark.parametrize(
    "params, message",
    [
        ({"stay_weight": -0.1}, "stay_weight must be >= 0"),
        ({"stay_weight": np.inf}, "stay_weight must be a finite number"),
        ({"temperature": 0}, "temperature must be positive"),
        ({"step_reward": np.nan}, "step_reward must be a finite number"),
        ({"goal_reward": -np.inf}, "goal_reward must be a finite number"),
        ({"hole_reward": np.inf}, "hole_reward must be a finite number or -inf"),
        ({"step_reward": "a"}, "step_reward must be a number"),
        ({"temperature": True}, "temperature must be a number"),
    ],
)
def test_parameter_validation(params, message):
    wrong_type = any(isinstance(v, bool) for v in params.values())  # a bool is not a number: TypeError
    with pytest.raises(TypeError if wrong_type else ValueError, match=message):
        GridWorld.from_text(SMALL, **params)


def test_unknown_parameter():
    with pytest.raises(TypeError):
        GridWorld.named("tiny", discount=0.9)


def test_named_unknown_lists_the_maps():
    with pytest.raises(ValueError, match="corridor, detour, paper, rooms4, tiny"):
        GridWorld.named("nope")


def test_names():
    assert GridWorld.names() == ["corridor", "detour", "paper", "rooms4", "tiny"]


def test_open_grid():
    g = GridWorld.open(3, 4, goal=(2, 3), start=(0, 0))
    assert rows_of(g) == ["X...", "....", "...$"]
    assert g.start == 0 and g.goals.tolist() == [11] and g.holes.size == 0
    assert rows_of(GridWorld.open(2, 2)) == ["$.", ".."]
    with pytest.raises(ValueError, match="must be different"):
        GridWorld.open(2, 2, goal=(1, 1), start=(1, 1))
    with pytest.raises(ValueError, match="outside the 2 x 2 grid"):
        GridWorld.open(2, 2, goal=(2, 0))
    with pytest.raises(ValueError, match="positive"):
        GridWorld.open(0, 5)


@pytest.mark.slow
def test_open_1000_by_1000_is_vectorised():
    t0 = time.perf_counter()
    g = GridWorld.open(1000, 1000, goal=(0, 0))
    built = time.perf_counter() - t0
    m = g.to_lmdp()
    assert built < 1.0
    assert g.n_states == m.n_states == 1_000_000
    # stays + the directed edges of the 4-neighbour grid, minus the goal's two outgoing moves
    assert m.P.nnz == 1_000_000 + 2 * 2 * 1000 * 999 - 2
    assert m.T.tolist() == [0]
    t0 = time.perf_counter()
    g.to_lmdp()
    assert time.perf_counter() - t0 < 3.0  # a per-cell Python loop would take far longer


# ---------------------------------------------------------------------------- random maps
def test_random_same_seed_same_map():
    a = GridWorld.random(12, 17, rng=42)
    b = GridWorld.random(12, 17, rng=42)
    assert rows_of(a) == rows_of(b) and a.to_text() == b.to_text()
    others = [rows_of(GridWorld.random(12, 17, rng=s)) for s in range(3)]
    assert any(o != rows_of(a) for o in others)
    assert a.title == "random 12 x 17 map, p_obstacle=0.2, p_hole=0.05, seed=42"


@settings(max_examples=40)
@given(height=st.integers(1, 12), width=st.integers(1, 12), seed=st.integers(0, 2**32 - 1),
       p_obstacle=st.sampled_from([0.0, 0.2, 0.4]), p_hole=st.sampled_from([0.0, 0.05, 0.2]))
def test_random_goal_reachable(height, width, seed, p_obstacle, p_hole):
    if height * width < 2:
        with pytest.raises(ValueError, match="at least 2 cells"):
            GridWorld.random(height, width, rng=seed)
        return
    g = GridWorld.random(height, width, p_obstacle=p_obstacle, p_hole=p_hole, rng=seed)
    rows = rows_of(g)
    assert g.shape == (height, width)
    assert sum(r.count("X") for r in rows) == 1 and sum(r.count("$") for r in rows) == 1
    assert bfs_reaches_goal(rows)
    assert rows == rows_of(GridWorld.random(height, width, p_obstacle=p_obstacle, p_hole=p_hole, rng=seed))
    sol = lmdp.solve(g.to_lmdp())
    assert np.isfinite(sol.V[g.start])


def test_random_gives_up_with_a_clear_error():
    with pytest.raises(ValueError, match="no 3 x 3 map with the goal reachable from the start in 5 attempts"):
        GridWorld.random(3, 3, p_obstacle=0.9999, p_hole=0.0, rng=0, max_attempts=5)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"p_obstacle": 0.6, "p_hole": 0.4}, "must be < 1"),
        ({"p_obstacle": -0.1}, "p_obstacle must be >= 0"),
        ({"max_attempts": 0}, "max_attempts must be >= 1"),
    ],
)
def test_random_validation(kwargs, message):
    with pytest.raises(ValueError, match=message):
        GridWorld.random(4, 4, rng=0, **kwargs)


def test_random_accepts_a_generator():
    a = GridWorld.random(6, 6, rng=np.random.default_rng(7))
    b = GridWorld.random(6, 6, rng=np.random.default_rng(7))
    assert rows_of(a) == rows_of(b)


def test_random_and_rooms_seed_is_a_deprecated_name_of_rng():
    with pytest.warns(DeprecationWarning, match="GridWorld.random: seed= is deprecated, use rng="):
        old = GridWorld.random(12, 17, seed=42)
    assert old.to_text() == GridWorld.random(12, 17, rng=42).to_text()  # same map, same title
    with pytest.warns(DeprecationWarning, match="GridWorld.rooms: seed= is deprecated"):
        assert GridWorld.rooms(3, 4, seed=1).to_text() == GridWorld.rooms(3, 4, rng=1).to_text()
    with pytest.raises(TypeError, match="give rng= only"):
        GridWorld.random(4, 4, rng=1, seed=1)
    with pytest.raises(TypeError, match="rng must be"):
        GridWorld.random(4, 4, rng="one")
    with pytest.raises(ValueError, match="a seed must be >= 0"):
        GridWorld.rooms(2, 3, rng=-1)


def test_a_generator_is_advanced_in_place():
    gen = np.random.default_rng(3)
    first, second = GridWorld.random(6, 6, rng=gen), GridWorld.random(6, 6, rng=gen)
    gen = np.random.default_rng(3)
    assert rows_of(GridWorld.random(6, 6, rng=gen)) == rows_of(first)
    assert rows_of(GridWorld.random(6, 6, rng=gen)) == rows_of(second)
    assert "seed=" not in first.title  # only an integer seed is named in the title


def test_generators_build_the_maps_of_the_classmethods():
    from lmdp.domains.generators import open_map, random_map, rooms_map

    assert GridWorld.random(9, 7, rng=5).map.to_text() == random_map(9, 7, rng=5).to_text()
    assert GridWorld.rooms(3, 4, rng=2).to_text() == rooms_map(3, 4, rng=2).to_text()
    m = open_map(2, 3, goal=(0, 2), start=(1, 0))
    assert (m.source, m.title) == ("<open>", "open 2 x 3 grid")
    g = GridWorld(m, temperature=2.0)
    assert g.map is m and g.source == "<open>" and g.temperature == 2.0


# ---------------------------------------------------------------------------- built-in maps
def test_paper_map_like_figure_5_1():
    g = GridWorld.named("paper")
    rows = rows_of(g)
    text = "".join(rows)
    assert g.shape == (10, 19)
    assert text.count("X") == 1 and text.count("$") == 1 and text.count("S") == 3
    assert text.count("O") >= 3 and text.count("#") >= 10
    assert len(g.subtasks) == 3 and all(rows[r][c] == "S" for r, c in g.subtasks)
    assert g.title and "Figure 5.1" in g.title
    # far apart, and the obstacles force a detour
    (xr, xc), (gr, gc) = g.cell_of(g.start), g.cell_of(int(g.goals[0]))
    manhattan = abs(xr - gr) + abs(xc - gc)
    assert manhattan >= 20 and bfs_distance(rows) >= manhattan + 10


def test_paper_map_solves_and_reaches_the_goal():
    g = GridWorld.named("paper")
    sol = lmdp.solve(g.to_lmdp())
    assert np.isfinite(sol.V[g.start])
    path = sol.sample(g.start, rng=0)
    assert path[0] == g.start and path[-1] in g.goals.tolist()
    assert not set(path.tolist()) & set(g.holes.tolist())
    drawing = g.render(path)
    assert "*" in drawing and drawing.count("X") == 1 and drawing.count("$") == 1
    for s in path:
        r, c = g.cell_of(int(s))
        assert drawing.splitlines()[r][c] in "*XS$"


def test_other_builtin_maps():
    corridor = rows_of(GridWorld.named("corridor"))
    assert corridor == ["X" + "." * 28 + "$"]
    tiny = GridWorld.named("tiny")
    assert tiny.shape == (3, 3) and len(tiny.holes) == 1 and len(tiny.goals) == 1 and tiny.start is not None
    rooms = GridWorld.named("rooms4")
    h, w = rooms.shape
    assert 18 <= h <= 22 and 18 <= w <= 22
    # four rooms: removing the doorways leaves four components of free cells
    from scipy import ndimage

    walls_closed = np.isin(rooms.cells, [".", "X", "$", "O"])
    assert ndimage.label(walls_closed)[1] == 4
    for name in GridWorld.names():
        g = GridWorld.named(name)
        assert g.title and g.title.startswith(name)
        assert bfs_reaches_goal(rows_of(g))
        assert rows_of(GridWorld.from_text(g.to_text())) == rows_of(g)
