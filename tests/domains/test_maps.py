"""The map format on its own (lmdp.domains.maps): a checked Map, its errors, its text."""

from __future__ import annotations

import numpy as np
import pytest

from lmdp.domains import GridWorld, Map, MapError
from lmdp.domains.maps import names


def test_map_reads_and_writes_its_text():
    text = "; a title\n;\nX.O\n.#$\n"
    m = Map.from_text(text, source="m.txt")
    assert m.shape == (2, 3) and m.title == "a title" and m.comments == ("a title", "")
    assert m.source == "m.txt" and m.to_text() == text
    assert not m.cells.flags.writeable
    assert Map.from_text(m.to_text()).cells.tolist() == m.cells.tolist()


def test_map_errors_name_the_line_of_the_file():
    with pytest.raises(MapError) as info:
        Map.from_text("; comment\nX..\n.q$\n", source="f.txt")
    assert str(info.value) == "f.txt:3:2: unknown character 'q' (allowed: . # O $ X S)"
    with pytest.raises(MapError, match="no goal"):
        Map(np.array([["X", "."]]))
    with pytest.raises(MapError, match=r"<array>:2:1: several agents 'X': another one is at 1:1"):
        Map(np.array([["X", "$"], ["X", "."]]))
    with pytest.raises(MapError, match=r"f.txt:6:1: several agents"):  # first_line counts the file's lines
        Map(np.array([["X", "$"], ["X", "."]]), (), "f.txt", 5)


def test_map_render_marks_free_cells_only():
    m = Map.from_text("X..S$")
    assert m.render([0, 1, 2, 3, 4]) == "X**S$"
    assert m.render([1], mark="o") == "Xo.S$"
    with pytest.raises(ValueError, match="one character"):
        m.render(mark="**")


def test_builtin_maps_and_grid_worlds_share_the_map():
    assert names() == GridWorld.names()
    for name in names():
        m = Map.named(name)
        g = GridWorld.named(name)
        assert m.source == g.source == f"maps/{name}.txt" and m.to_text() == g.to_text()
    with pytest.raises(ValueError, match="unknown built-in map"):
        Map.named("nope")


def test_grid_world_of_a_map_keeps_or_replaces_its_comments_and_source():
    m = Map.from_text("; t\nX.$", source="a.txt")
    assert GridWorld(m).title == "t" and GridWorld(m).source == "a.txt"
    g = GridWorld(m, source="b.txt", comments=["u"])
    assert (g.source, g.title) == ("b.txt", "u") and m.source == "a.txt"
    assert GridWorld.load(m, temperature=3.0).temperature == 3.0
