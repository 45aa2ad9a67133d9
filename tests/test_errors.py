"""lmdp.errors: every error and warning type of the library is defined there, once, and exported.

A guard scans ``src/lmdp`` for exception classes defined anywhere else, so a new error type
cannot be added beside the module that raises it.
"""

from __future__ import annotations

import ast
import importlib
import sys
from pathlib import Path

import pytest

import lmdp
import lmdp.errors as errors

SRC = Path(lmdp.__file__).resolve().parent

#: where each type was defined before lmdp.errors: the old import paths keep working
OLD_HOMES = {
    "FormatError": "lmdp.io",
    "MapError": "lmdp.domains.gridworld",
    "PresolveError": "lmdp.distributed",
    "SweepError": "lmdp.experiments.sweep",
    "BlendWarning": "lmdp.multitask",
    "EmbeddingWarning": "lmdp.embed",
}
BASES = {
    "FormatError": ValueError, "MapError": ValueError, "PresolveError": RuntimeError, "SweepError": RuntimeError,
    "BlendWarning": UserWarning, "EmbeddingWarning": UserWarning,
}
#: exception classes allowed outside lmdp.errors: private control flow that never reaches the
#: user, and the gymnasium action error (it subclasses a gymnasium class; lmdp.errors re-exports it)
ELSEWHERE = {
    ("distributed.py", "_CallbackError"),
    ("_files.py", "Terminated"),
    ("envs/gridworld.py", "InvalidActionError"),
}


def test_the_module_lists_every_type_it_defines():
    defined = sorted(name for name, obj in vars(errors).items()
                     if isinstance(obj, type) and issubclass(obj, BaseException) and obj.__module__ == "lmdp.errors")
    assert defined == sorted(errors.__all__) == sorted(OLD_HOMES)


@pytest.mark.parametrize("name", sorted(OLD_HOMES))
def test_each_type_is_exported_documented_and_keeps_its_old_path(name):
    cls = getattr(errors, name)
    assert cls.__module__ == "lmdp.errors"
    assert issubclass(cls, BASES[name])
    assert cls.__doc__ and len(cls.__doc__.strip()) > 20
    assert getattr(lmdp, name) is cls and name in lmdp.__all__
    assert getattr(importlib.import_module(OLD_HOMES[name]), name) is cls


def test_no_exception_class_is_defined_outside_the_errors_module():
    found = set()
    for path in SRC.rglob("*.py"):
        rel = path.relative_to(SRC).as_posix()
        if rel == "errors.py":
            continue
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.ClassDef):
                bases = [ast.unparse(b) for b in node.bases]
                if any(b.endswith(("Error", "Exception", "Warning", "Interrupt", "InvalidAction")) for b in bases):
                    found.add((rel, node.name))
    assert found <= ELSEWHERE, f"define these in lmdp.errors: {sorted(found - ELSEWHERE)}"


def test_the_gymnasium_action_error_is_reachable_from_errors():
    pytest.importorskip("gymnasium")
    import lmdp.envs

    assert errors.InvalidActionError is lmdp.envs.InvalidActionError
    assert issubclass(errors.InvalidActionError, ValueError)


def test_unknown_names_are_attribute_errors():
    with pytest.raises(AttributeError, match="NoSuchError"):
        errors.NoSuchError  # noqa: B018


def test_importing_errors_imports_nothing_heavy():
    """lmdp.errors is imported by every module that raises: it must stay free of imports."""
    tree = ast.parse((SRC / "errors.py").read_text(encoding="utf-8"))
    top = [n for n in tree.body if isinstance(n, (ast.Import, ast.ImportFrom))]
    assert all(isinstance(n, ast.ImportFrom) and n.module == "__future__" for n in top)


def test_the_errors_are_raised_where_documented(tmp_path):
    with pytest.raises(lmdp.MapError):
        lmdp.GridWorld.from_text("X.q$")
    bad = tmp_path / "not.npz"
    bad.write_bytes(b"not a zip file")
    with pytest.raises(lmdp.FormatError):
        lmdp.load(bad)


def test_wrong_types_are_type_errors_and_wrong_values_value_errors(tmp_path):
    m = lmdp.GridWorld.named("tiny").to_lmdp()
    with pytest.raises(TypeError, match="lmdp.LMDP"):
        lmdp.solve("tiny")
    with pytest.raises(TypeError, match="temperature"):
        lmdp.LMDP(m.P, m.rewards, m.terminal, temperature=None)
    with pytest.raises(ValueError, match="temperature"):
        lmdp.LMDP(m.P, m.rewards, m.terminal, temperature=-1.0)
    with pytest.raises(TypeError, match="max_iter"):
        lmdp.value_iteration(lmdp.GridWorld.named("tiny").to_mdp(), max_iter=10.0)
    with pytest.raises(ValueError, match="max_iter"):
        lmdp.value_iteration(lmdp.GridWorld.named("tiny").to_mdp(), max_iter=0)
    with pytest.raises(TypeError, match="save"):
        lmdp.save(tmp_path / "x.npz", object())
    assert "lmdp.errors" in sys.modules
