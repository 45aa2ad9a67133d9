"""The documentation: every snippet runs, every API directive names something importable.

- The README's tutorial (from a map to a policy to a figure) is under 20 lines, is the first
  block of ``docs/tutorial.md``, and runs in a fresh interpreter, writing its figure.
- Every ``python`` block of every page under ``docs/`` runs (the blocks of one page in order,
  in one interpreter, in a temporary directory, matplotlib on the Agg backend).
- Every ``::: lmdp.xxx`` directive of a built page resolves by import; pages listed under
  ``exclude_docs`` in ``mkdocs.yml`` (modules still being written) are checked once their
  module exists.
- Every page in the ``nav`` of ``mkdocs.yml`` exists, and the essay map names every numbered
  equation of chapters 2-4.

The strict site build itself (``mkdocs build --strict``) is run by ``make test`` / ``make docs``.
"""

from __future__ import annotations

import importlib
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
README = ROOT / "README.md"
MKDOCS = ROOT / "mkdocs.yml"

CODE = re.compile(r"^```python\n(.*?)^```", re.S | re.M)
DIRECTIVE = re.compile(r"^:::\s+([\w.]+)\s*$", re.M)

# The numbered equations of the essay's chapters 2-4 (chapter 5 has none).
EQUATIONS = (
    [f"2.1.{i}" for i in range(1, 4)] + ["2.2.1"] + [f"2.3.{i}" for i in range(1, 8)]
    + ["2.4.1", "2.4.2"] + [f"3.1.{i}" for i in range(1, 24)] + [f"3.2.{i}" for i in range(1, 11)]
    + ["4.1.1", "4.1.2", "4.2.1", "4.2.2"]
)
SECTIONS = ["2.1", "2.2", "2.3", "2.4", "3.1", "3.2", "4.1", "4.2", "4.3", "Chapter 5"]


def _pages() -> list[Path]:
    return sorted(DOCS.rglob("*.md"))


def _excluded() -> set[str]:
    """Pages listed under ``exclude_docs`` (one plain path a line) in mkdocs.yml."""
    out, inside = set(), False
    for line in MKDOCS.read_text(encoding="utf-8").splitlines():
        if line.startswith("exclude_docs:"):
            inside = True
        elif inside and line.startswith((" ", "\t")):
            entry = line.strip()
            if entry and not entry.startswith("#"):
                out.add(entry.lstrip("/"))
        else:
            inside = False
    return out


def _run(code: str, cwd: Path) -> subprocess.CompletedProcess:
    env = dict(os.environ, MPLBACKEND="Agg", PYTHONPATH=str(ROOT / "src"))
    return subprocess.run([sys.executable, "-c", code], cwd=cwd, env=env, capture_output=True, text=True,
                          timeout=600)


def _readme_tutorial() -> str:
    text = README.read_text(encoding="utf-8")
    match = re.search(r"^## Tutorial\n(.*?)^## ", text, re.S | re.M)
    assert match, "README.md has no '## Tutorial' section"
    blocks = CODE.findall(match.group(1))
    assert len(blocks) == 1, "the README tutorial is one python block"
    return blocks[0]


def test_readme_quick_start_is_unchanged():
    text = README.read_text(encoding="utf-8")
    quick = re.search(r"^## Quick start\n\n```\n(.*?)```", text, re.S | re.M)
    assert quick and quick.group(1) == "make run\nmake test\n"
    assert text.index("## Quick start") < text.index("## Tutorial") < text.index("## Use")


def test_readme_tutorial_is_short_and_is_the_first_tutorial_step():
    code = _readme_tutorial()
    assert len(code.strip().splitlines()) < 20
    assert CODE.findall((DOCS / "tutorial.md").read_text(encoding="utf-8"))[0] == code


@pytest.mark.slow
def test_readme_tutorial_runs(tmp_path):
    pytest.importorskip("matplotlib")
    done = _run(_readme_tutorial(), tmp_path)
    assert done.returncode == 0, done.stderr
    assert "converged=True" in done.stdout
    figure = tmp_path / "tutorial.png"
    assert figure.stat().st_size > 1000
    assert figure.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.slow
@pytest.mark.parametrize("page", [p for p in _pages() if CODE.search(p.read_text(encoding="utf-8"))],
                         ids=lambda p: p.relative_to(DOCS).as_posix())
def test_page_snippets_run(page, tmp_path):
    pytest.importorskip("matplotlib")
    code = "\n".join(CODE.findall(page.read_text(encoding="utf-8")))
    done = _run(code, tmp_path)
    assert done.returncode == 0, f"{page.name}:\n{done.stderr}"


def _resolve(identifier: str):
    """Import the longest importable module prefix of ``identifier``, then getattr the rest."""
    parts = identifier.split(".")
    for k in range(len(parts), 0, -1):
        name = ".".join(parts[:k])
        try:
            obj = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name is not None and not name.startswith(exc.name):
                raise  # the module exists but one of its own imports is missing
            continue
        for attr in parts[k:]:
            obj = getattr(obj, attr)
        return obj
    raise ModuleNotFoundError(identifier)


def _directives():
    skip = _excluded()
    out = []
    for page in _pages():
        rel = page.relative_to(DOCS).as_posix()
        for ident in DIRECTIVE.findall(page.read_text(encoding="utf-8")):
            out.append(pytest.param(rel, ident, rel in skip, id=f"{rel}:{ident}"))
    return out


@pytest.mark.parametrize(("page", "identifier", "pending"), _directives())
def test_api_directive_resolves(page, identifier, pending):
    if identifier.startswith("lmdp.envs"):
        pytest.importorskip("gymnasium")
    if pending:
        module = identifier.split(".")[:2]
        try:
            importlib.import_module(".".join(module))
        except ModuleNotFoundError:
            pytest.skip(f"{page}: {'.'.join(module)} is not written yet (the page is excluded from the build)")
    assert identifier.startswith("lmdp")
    assert _resolve(identifier) is not None


def test_every_api_module_has_a_page():
    """Each public module of the package appears in some ``:::`` directive (or is listed as pending)."""
    named = set()
    for page in _pages():
        named.update(DIRECTIVE.findall(page.read_text(encoding="utf-8")))
    expected = ["lmdp.model", "lmdp.solve", "lmdp.policy", "lmdp.horizon", "lmdp.convergence", "lmdp.multitask",
                "lmdp.hierarchy", "lmdp.mdp", "lmdp.planning", "lmdp.markov", "lmdp.domains.gridworld",
                "lmdp.domains.maps", "lmdp.domains.generators", "lmdp.domains.taxi", "lmdp.learning.qlearning",
                "lmdp.learning.zlearning", "lmdp.learning.taskgraph", "lmdp.learning.maxq", "lmdp.learning.flatq",
                "lmdp.learning.options", "lmdp.experiments.paper", "lmdp.experiments.taxi",
                "lmdp.experiments.z_vs_q", "lmdp.experiments.sweep", "lmdp.plot"]
    assert [m for m in expected if m not in named] == []


def test_nav_pages_exist():
    nav = re.findall(r"^\s*- (?:[^:\n]+: )?([\w/.-]+\.md)\s*$", MKDOCS.read_text(encoding="utf-8"), re.M)
    assert "index.md" in nav and "essay.md" in nav and "tutorial.md" in nav
    assert [p for p in nav if not (DOCS / p).exists()] == []
    assert not set(nav) & _excluded()


def test_essay_map_covers_every_section_and_equation():
    text = (DOCS / "essay.md").read_text(encoding="utf-8")
    missing = [eq for eq in EQUATIONS if f"({eq})" not in text]
    assert missing == []
    headings = re.findall(r"^#{2,3} (.+)$", text, re.M)
    assert [s for s in SECTIONS if not any(h.startswith(s) for h in headings)] == []
    for n in range(1, 6):
        assert f"Definition 2.1.{n}" in text
    for n in (1, 2, 3):
        assert f"Algorithm {n}" in text
    for fig in ["2.1", "2.2", "2.3", "2.4", "4.1"] + [f"5.{i}" for i in range(1, 9)]:
        assert re.search(rf"Figures? (?:[\d.]+(?:,| and) )*{re.escape(fig)}\b", text), fig


# ---------------------------------------------------------------------------- docs/griffe_rst.py
def _extension():
    pytest.importorskip("griffe")
    import importlib.util

    spec = importlib.util.spec_from_file_location("griffe_rst", DOCS / "griffe_rst.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_rst_blocks_become_markdown():
    ext = _extension()
    text = """Intro.

======  =====
char    meaning
======  =====
``.``   free
``#``   wall
======  =====

``a``
    The first term,
    on two lines.
``b``
    The second.

.. math::  x = y \\tag{E1}

Parameters
----------
x : int
    Left alone.
"""
    out = "\n".join(line for free, head, body in ext._segments(text.split("\n"))
                    for line in head + (ext._blocks(body) if free else body))
    assert "| char | meaning |" in out and "| ``#`` | wall |" in out
    assert "``a``\n:   The first term,\n    on two lines." in out
    assert "``b``\n:   The second." in out
    assert "```text\nx = y \\tag{E1}\n```" in out
    assert out.endswith("Parameters\n----------\nx : int\n    Left alone.\n")


def test_rst_roles_become_links_or_code():
    ext = _extension()
    griffe = pytest.importorskip("griffe")
    loader = griffe.GriffeLoader(search_paths=[str(ROOT / "src")])
    pkg = loader.load("lmdp")
    loader.resolve_aliases(implicit=False, external=False)
    rst = ext.RstInline()
    context = pkg["horizon"]
    text = "See :func:`lmdp.solve`, :class:`~lmdp.LMDP`, :func:`_private` and the literal::"
    out = rst._rewrite(text, context, loader)
    assert "[`lmdp.solve`][lmdp.solve.solve]" in out
    assert "[`LMDP`][lmdp.model.LMDP]" in out
    assert "`_private`" in out and out.endswith("literal:")


@pytest.mark.slow
def test_every_readme_example_runs(tmp_path):
    """Every python block of the README, in order, in one fresh interpreter."""
    pytest.importorskip("matplotlib")
    blocks = CODE.findall((ROOT / "README.md").read_text(encoding="utf-8"))
    assert len(blocks) >= 3
    done = _run("\n".join(blocks), tmp_path)
    assert done.returncode == 0, done.stderr
