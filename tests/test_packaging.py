"""Packaging metadata: one version, an SPDX license, the PEP 561 marker shipped, the slow marker."""

from __future__ import annotations

import ast
import re
import sys
from pathlib import Path

import pytest

import lmdp
from lmdp import _version

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - requires-python is 3.11
    tomllib = pytest.importorskip("tomli")

ROOT = Path(__file__).resolve().parents[1]
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))
SRC = ROOT / "src" / "lmdp"


def test_the_version_is_in_one_place():
    project = PYPROJECT["project"]
    assert "version" not in project and "version" in project["dynamic"]
    assert PYPROJECT["tool"]["setuptools"]["dynamic"]["version"] == {"attr": "lmdp._version.__version__"}
    assert lmdp.__version__ == _version.__version__
    # nothing else spells it: every other module imports it from lmdp._version
    for path in SRC.rglob("*.py"):
        if path.name == "_version.py":
            continue
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Assign) and any(getattr(t, "id", None) == "__version__" for t in node.targets):
                pytest.fail(f"{path.relative_to(ROOT)} assigns __version__")
            if isinstance(node, ast.ImportFrom) and node.level == 1 and node.module is None:
                assert "__version__" not in [a.name for a in node.names], \
                    f"{path.relative_to(ROOT)} imports __version__ from the package root (an import cycle)"


def test_saved_files_and_the_command_report_that_version(tmp_path, capsys):
    import json
    import zipfile

    path = lmdp.save(tmp_path / "m.npz", lmdp.GridWorld.named("tiny").to_lmdp())
    with zipfile.ZipFile(path) as z, z.open("__meta__.npy") as f:
        import numpy as np

        meta = json.loads(str(np.lib.format.read_array(f, allow_pickle=False)))
    assert meta["lmdp_version"] == _version.__version__
    from lmdp.cli import build_parser

    with pytest.raises(SystemExit):
        build_parser().parse_args(["--version"])
    assert capsys.readouterr().out == f"lmdp {_version.__version__}\n"


def test_the_license_is_an_spdx_expression_and_setuptools_supports_it():
    assert PYPROJECT["project"]["license"] == "MIT"
    requires = [r.replace(" ", "") for r in PYPROJECT["build-system"]["requires"]]
    lows = [re.fullmatch(r"setuptools>=([\d.]+)", r) for r in requires]
    low = [tuple(int(x) for x in m.group(1).split(".")) for m in lows if m]
    assert low and low[0] >= (77,)  # PEP 639 license expressions need setuptools 77


def test_py_typed_is_shipped():
    assert (SRC / "py.typed").is_file()
    assert "py.typed" in PYPROJECT["tool"]["setuptools"]["package-data"]["lmdp"]


def test_the_slow_marker_is_registered_and_markers_are_strict():
    ini = PYPROJECT["tool"]["pytest"]["ini_options"]
    assert any(m.startswith("slow:") for m in ini["markers"])
    assert "--strict-markers" in ini["addopts"]
