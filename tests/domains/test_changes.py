"""Changes of a map as values (GridChange), edits of a grid world, the state map, and the schedule
section of the map format."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lmdp.domains import GridChange, GridWorld, Map, MapError

from .test_gridworld import map_rows

ROOM = "X...\n.#..\n...$"


# ---------------------------------------------------------------------------- the value
def test_a_change_is_a_canonical_frozen_value():
    a = GridChange(block=[(2, 1), (0, 3)], goal=[(1, 1)])
    b = GridChange(goal=((1, 1),), block=((0, 3), (2, 1)))
    assert a == b and hash(a) == hash(b)
    assert a.block == ((0, 3), (2, 1)) and a.edits == ((0, 3, "#"), (1, 1, "$"), (2, 1, "#"))
    assert a.cells == ((0, 3), (1, 1), (2, 1)) and bool(a) and not GridChange()
    with pytest.raises(Exception):
        a.block = ()  # frozen
    assert GridChange.from_edits(a.edits) == a
    assert GridChange.from_edits([(0, 0, "X"), (1, 2, "O"), (3, 3, "S"), (4, 4, ".")]) == GridChange(
        start=(0, 0), hole=[(1, 2)], subtask=[(3, 3)], free=[(4, 4)])


@pytest.mark.parametrize("kwargs, error, match", [
    (dict(block=[(0, 0)], free=[(0, 0)]), ValueError, r"\(0, 0\) is named in both block and free"),
    (dict(goal=[(1, 2), (1, 2)]), ValueError, "twice in goal"),
    (dict(hole=[(1, 1)], start=(1, 1)), ValueError, "new start"),
    (dict(block=[(-1, 0)]), ValueError, "negative index"),
    (dict(block=(3, 7)), TypeError, r"one cell \(3, 7\): write \[\(3, 7\)\]"),
    (dict(block="ab"), TypeError, "sequence of"),
    (dict(block=[(1.5, 2)]), TypeError, "pair of integers"),
    (dict(block=[(True, 2)]), TypeError, "pair of integers"),
    (dict(start=(1, 2, 3)), TypeError, "pair of integers"),
])
def test_bad_changes_fail_at_construction(kwargs, error, match):
    with pytest.raises(error, match=match):
        GridChange(**kwargs)


def test_from_edits_errors():
    with pytest.raises(ValueError, match="unknown character 'q'"):
        GridChange.from_edits([(0, 0, "q")])
    with pytest.raises(ValueError, match="two starts"):
        GridChange.from_edits([(0, 0, "X"), (1, 1, "X")])
    with pytest.raises(TypeError, match="triple"):
        GridChange.from_edits([(0, 0)])


# ---------------------------------------------------------------------------- applying it
def test_edit_returns_a_new_grid_and_keeps_the_parameters():
    g = GridWorld.from_text(ROOM, temperature=2.0, goal_reward=5.0)
    before = g.to_text()
    g2 = g.edit(block=[(0, 1)], free=[(1, 1)], hole=[(2, 0)], goal=[(0, 3)])
    assert g.to_text() == before  # the original is unchanged
    assert str(g2) == "X#.$\n....\nO..$"
    assert (g2.temperature, g2.goal_reward, g2.source) == (2.0, 5.0, g.source)
    assert g2.apply(GridChange()).to_text() == g2.to_text()
    assert g.apply(GridChange(block=[(0, 1)])).to_text() == g.edit(block=[(0, 1)]).to_text()


def test_what_a_cell_already_is_it_stays():
    g = GridWorld.from_text(ROOM)
    same = g.edit(block=[(1, 1)], free=[(0, 1), (0, 0)], goal=[(2, 3)])  # (0, 0) is the start: a free cell
    assert same.to_text() == g.to_text() and same.start == g.start


def test_moving_the_start():
    g = GridWorld.from_text(ROOM)
    g2 = g.edit(start=(1, 1))  # onto a wall: it becomes a free cell with the start
    assert str(g2) == "....\n.X..\n...$" and g2.start == g2.state_of(1, 1)
    g3 = g.edit(start=(2, 0), block=[(0, 0)])  # the old start may change when the start moves
    assert str(g3) == "#...\n.#..\nX..$"
    no_start = GridWorld.from_text("...$")
    assert no_start.edit(start=(0, 0)).start == 0


@pytest.mark.parametrize("kwargs, match", [
    (dict(block=[(3, 0)]), r"cell \(3, 0\) is outside the 3 x 4 grid"),
    (dict(goal=[(0, 4)]), "outside"),
    (dict(block=[(0, 0)]), r"is the start 'X': it cannot become '#' unless the start moves"),
    (dict(hole=[(0, 0)]), "start 'X'"),
    (dict(free=[(2, 3)]), r"leaves no goal '\$' \(it removes the last one, at \(2, 3\)\)"),
    (dict(block=[(2, 3)], goal=[(1, 1)], hole=[(1, 1)]), "named in both"),
])
def test_changes_that_cannot_be_made_are_clear_errors(kwargs, match):
    g = GridWorld.from_text(ROOM)
    with pytest.raises(ValueError, match=match):
        g.edit(**kwargs)
    with pytest.raises(TypeError, match="expected a GridChange"):
        g.apply({"block": [(0, 1)]})


def test_between_inverts_apply():
    g = GridWorld.from_text(ROOM)
    ch = GridChange(block=[(0, 1)], free=[(1, 1)], start=(2, 0))
    g2 = g.apply(ch)
    assert GridChange.between(g, g2) == ch
    assert GridChange.between(g, g) == GridChange()
    with pytest.raises(ValueError, match="cannot remove it"):
        GridChange.between(g, GridWorld.from_text("....\n.#..\n...$"))
    with pytest.raises(ValueError, match="different shapes"):
        GridChange.between(g, GridWorld.from_text("X$"))


# ---------------------------------------------------------------------------- state numbering
def test_state_map_blocking_removes_a_state_freeing_adds_one():
    g = GridWorld.from_text(ROOM)  # 11 states: the wall at (1, 1) is none
    blocked = g.edit(block=[(0, 2)])
    m = g.state_map(blocked)
    assert m.dtype == np.int64 and m.shape == (11,)
    assert m.tolist() == [0, 1, -1, 2, 3, 4, 5, 6, 7, 8, 9]
    freed = g.edit(free=[(1, 1)])
    assert g.state_map(freed).tolist() == [0, 1, 2, 3, 4, 6, 7, 8, 9, 10, 11]  # state 5 is new
    assert freed.state_of(1, 1) == 5 and freed.cell_of(5) == (1, 1)
    goal = g.edit(goal=[(0, 3)])
    np.testing.assert_array_equal(g.state_map(goal), np.arange(11))  # same cells, same states
    with pytest.raises(ValueError, match="different shapes"):
        g.state_map(GridWorld.from_text("X$"))
    with pytest.raises(TypeError, match="GridWorld"):
        g.state_map(g.to_lmdp())


@st.composite
def grids_and_changes(draw):
    rows = draw(map_rows())
    g = GridWorld(np.array([list(r) for r in rows]))
    h, w = g.shape
    cells = [(r, c) for r in range(h) for c in range(w)]
    picked = draw(st.lists(st.sampled_from(cells), unique=True, max_size=len(cells)))
    fields = {"block": [], "free": [], "goal": [], "hole": [], "subtask": []}
    for cell in picked:
        fields[draw(st.sampled_from(sorted(fields)))].append(cell)
    return g, GridChange(**fields)


@settings(max_examples=200, deadline=None)
@given(grids_and_changes())
def test_random_edits_keep_the_state_map_consistent_with_cell_of(case):
    g, change = case
    try:
        g2 = g.apply(change)
    except ValueError as exc:  # no goal left, or the start walled in: both named
        assert "no goal" in str(exc) or "start 'X'" in str(exc)
        return
    m = g.state_map(g2)
    assert m.shape == (g.n_states,)
    for i in range(g.n_states):
        cell = g.cell_of(i)
        if g2.cells[cell] == "#":
            assert m[i] == -1
        else:
            assert m[i] == g2.state_of(*cell) and g2.cell_of(int(m[i])) == cell
    kept = m[m >= 0]
    assert np.all(np.diff(kept) > 0)  # row-major order is kept
    new = np.setdiff1d(np.arange(g2.n_states), kept)
    assert all(g.cells[g2.cell_of(int(s))] == "#" for s in new)  # states no old one maps to: freed walls
    assert g2.n_states == g.n_states - np.sum(m < 0) + new.size
    assert GridChange.between(g, g2) == GridChange.between(g, g.apply(GridChange.between(g, g2)))
    assert g.apply(GridChange.between(g, g2)).to_text() == g2.to_text()


# ---------------------------------------------------------------------------- the schedule section
DETOURISH = "; t\nX..\n.#.\n..$\n\n@ 3: 0,1 -> #  ; a wall\n; a comment\n@ 3: 1,1 -> .\n@ 7: 2,0 -> $\n"


def test_schedule_reads_merges_steps_and_round_trips():
    m = Map.from_text(DETOURISH, source="d.txt")
    assert m.shape == (3, 3) and m.title == "t"
    assert m.schedule == ((3, GridChange(block=[(0, 1)], free=[(1, 1)])), (7, GridChange(goal=[(2, 0)])))
    text = m.to_text()
    assert text == "; t\nX..\n.#.\n..$\n\n@ 3: 0,1 -> #\n@ 3: 1,1 -> .\n@ 7: 2,0 -> $\n"
    assert Map.from_text(text).schedule == m.schedule
    g = GridWorld.from_text(DETOURISH)
    assert g.schedule == m.schedule and GridWorld.from_text(g.to_text()).schedule == g.schedule
    assert str(g.at_step(2)) == str(g) and str(g.at_step(3)) == "X#.\n...\n..$"
    assert str(g.at_step(100)) == "X#.\n...\n$.$" and g.at_step(100).schedule == ()
    assert g.apply(GridChange()).schedule == ()  # a changed grid is where the world is, not a plan
    assert Map.from_text("X.$\n@ 2: 0,0 0,1 -> X\n".replace("0,0 ", "")).schedule[0][1].start == (0, 1)


def test_schedule_several_cells_a_line_crlf_and_blanks():
    m = Map.from_text("X...$\r\n\r\n@2:0,1 0,2->#\r\n  \r\n@ 4 : 0,1   ->   .\t; reopened\r\n")
    assert m.schedule == ((2, GridChange(block=[(0, 1), (0, 2)])), (4, GridChange(free=[(0, 1)])))


def test_programmatic_schedules_are_checked():
    cells = np.array([list("X..$")])
    m = Map(cells, schedule={4: GridChange(block=[(0, 1)])})
    assert m.schedule == ((4, GridChange(block=[(0, 1)])),)
    with pytest.raises(ValueError, match="steps must increase"):
        Map(cells, schedule=[(4, GridChange()), (4, GridChange())])
    with pytest.raises(ValueError, match="steps start at 1"):
        Map(cells, schedule=[(0, GridChange())])
    with pytest.raises(ValueError, match=r"schedule step 2: the change leaves no goal"):
        Map(cells, schedule=[(2, GridChange(free=[(0, 3)]))])
    with pytest.raises(TypeError, match="expected a GridChange"):
        Map(cells, schedule=[(2, "0,1 -> #")])
    with pytest.raises(TypeError, match="pairs"):
        Map(cells, schedule=[2])
    with pytest.raises(TypeError, match="integer"):
        Map(cells, schedule=[(2.5, GridChange())])


@pytest.mark.parametrize("schedule, line, column, char, reason", [
    ("@ 0: 0,1 -> #", 4, 3, "0", "step 0: a change happens after a step of the agent, so steps count from 1"),
    ("@ 5: 0,1 -> #\n@ 4: 0,2 -> #", 5, 3, "4", "step 4 comes after step 5 (line 4): list the changes in step order"),
    ("@ 2: 3,0 -> #", 4, 6, "3", r"at step 2: cell (3, 0) is outside the 3 x 3 grid"),
    ("@ 2: 0,0 -> #", 4, 6, "0", "at step 2: cell (0, 0) is the start 'X': it cannot become '#' unless the start "
                                 "moves in the same change (start=...)"),
    ("@ 2: 2,2 -> O", 4, 6, "2", "at step 2: the change leaves no goal '$' (it removes the last one, at (2, 2))"),
    ("@ 2: 0,1 -> #\n@ 2: 0,1 -> O", 5, 6, "0", "cell (0, 1) is changed twice at step 2 (also at line 4)"),
    ("@ 2: 0,1 -> X\n@ 2: 0,2 -> X", 5, 6, "0", "two starts 'X' at step 2 (the other at line 4)"),
    ("@ x", 4, 3, "x", "expected the step of the change (a whole number) after '@', found 'x'"),
    ("@ 2 0,1 -> #", 4, 5, "0", "expected ':' after the step 2, found '0'"),
    ("@ 2: -> #", 4, 6, "-", "expected a cell ROW,COL, found '-'"),
    ("@ 2: 0;1 -> #", 4, 7, ";", "expected ',' between the row and the column of a cell, found ';'"),
    ("@ 2: 0, 1 -> #", 4, 8, " ", "expected the column of the cell after ',', found ' '"),
    ("@ 2: 0,1,2 -> #", 4, 9, ",", "expected a space, another cell or '->' after the cell, found ','"),
    ("@ 2: 0,1 #", 4, 10, "#", "expected another cell ROW,COL or '->', found '#'"),
    ("@ 2: 0,1 ->", 4, 12, None, "expected the character the cells become (one of . # O $ X S) after '->', "
                                 "found the end of the line"),
    ("@ 2: 0,1 -> q", 4, 13, "q", "unknown character 'q' (allowed: . # O $ X S)"),
    ("@ 2: 0,1 -> # .", 4, 15, ".", "unexpected '.' after the change: one character per change (a comment "
                                    "starts with ';')"),
    ("@ 2: 0,1 -> #\nX..", 5, 1, "X", "a row of cells after the schedule began (line 4): the rows all come "
                                      "before the first '@' line"),
    ("@ 2: 0,1 -> #\nhello", 5, 1, "h", "expected a scheduled change '@ STEP: ROW,COL -> CHAR', a comment ';' "
                                        "or a blank line after the rows, found 'h'"),
    ("@...", 4, 1, "@", "'@' is not a map character: a line that starts with it is a scheduled change, "
                        "'@ STEP: ROW,COL -> CHAR', and the rows of cells all come before the first one"),
])
def test_schedule_errors_name_file_line_column_and_character(schedule, line, column, char, reason):
    with pytest.raises(MapError) as info:
        Map.from_text("X..\n.#.\n..$\n" + schedule + "\n", source="s.txt")
    e = info.value
    assert (e.line, e.column, e.char, e.reason) == (line, column, char, reason)
    assert str(e) == f"s.txt:{line}:{column}: {reason}"


def test_grid_errors_come_before_schedule_errors_and_a_schedule_alone_is_no_map():
    with pytest.raises(MapError, match=r"s.txt:1:2: unknown character 'q'"):
        Map.from_text("Xq$\n@ x\n", source="s.txt")
    with pytest.raises(MapError, match=r"empty map: no rows of cells \(only a schedule\)"):
        Map.from_text("; c\n@ 2: 0,0 -> #\n")
    with pytest.raises(MapError, match=r":2:3: expected the step"):  # its syntax first
        Map.from_text("; c\n@ x\n")


def test_the_detour_map():
    g = GridWorld.named("detour")
    (step, change), = g.schedule
    assert step == 5 and change == GridChange(block=[(1, 3)])
    assert g.title.startswith("detour") and g.start == g.state_of(7, 3)
    import lmdp

    from lmdp.planning import value_iteration

    before = value_iteration(g.to_mdp()).V[g.start]
    after_grid = g.at_step(step)
    after = value_iteration(after_grid.to_mdp()).V[after_grid.start]
    assert before == pytest.approx(-7 + 10) and after == pytest.approx(-13 + 10)  # 7 steps, then 13
    assert np.isfinite(lmdp.solve(after_grid.to_lmdp()).V[after_grid.start])
