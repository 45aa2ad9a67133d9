"""lmdp: linearly-solvable Markov decision processes.

The public names live here; implementations are in their own modules, imported on first use
(PEP 562), so that ``import lmdp`` costs milliseconds and the ``lmdp`` command can set up its
Ctrl-C handling before numpy, scipy and numba load.
"""

from __future__ import annotations

import importlib
import sys
import types
from typing import TYPE_CHECKING

from ._version import __version__

#: public name -> the module that defines it
_EXPORTS = {
    "Basis": "basis", "Exact": "basis", "OnDask": "basis", "Truncated": "basis", "presolve": "basis",
    "convergence_rate": "convergence",
    "GridChange": "domains", "GridWorld": "domains", "Taxi": "domains",
    "EmbeddingReport": "embed", "decode": "embed", "embed": "embed",
    "BlendWarning": "errors", "EmbeddingWarning": "errors", "FormatError": "errors", "MapError": "errors",
    "PresolveError": "errors", "SweepError": "errors",
    "HierarchicalLMDP": "hierarchy", "LocalHierarchicalLMDP": "hierarchy",
    "FiniteHorizonSolution": "horizon", "solve_finite_horizon": "horizon",
    "from_gymnasium": "interop",
    "load": "io", "save": "io",
    "QLearningResult": "learning", "ZLearningResult": "learning", "q_learning": "learning", "z_learning": "learning",
    "MarkovChain": "markov",
    "MDP": "mdp",
    "LMDP": "model",
    "MultitaskLMDP": "multitask",
    "resolve": "resolve",
    "PlanningResult": "planning", "policy_iteration": "planning", "value_iteration": "planning",
    "controlled_policy": "policy", "most_likely_path": "policy",
    "DefaultRepresentation": "representation",
    "Progress": "_callbacks",
    "METHODS": "solve", "Solution": "solve", "solve": "solve",
    # beyond the essay (issue 15): average cost, inverse optimal control, logical composition
    "AverageCostSolution": "average", "solve_average_cost": "average",
    "Task": "logic", "TaskAlgebra": "logic",
    "InverseResult": "inverse", "infer_rewards": "inverse",
}

__all__ = sorted(_EXPORTS)

#: functions named like the module that defines them: the function is the package's attribute
_SHADOWED = frozenset(name for name, module in _EXPORTS.items() if name == module)


class _Package(types.ModuleType):
    """The package module: keeps ``lmdp.solve`` and ``lmdp.embed`` the functions when their
    modules are imported (the import system sets a package attribute for every submodule)."""

    def __setattr__(self, name, value):
        if name in _SHADOWED and isinstance(value, types.ModuleType):
            return  # the module stays reachable as sys.modules["lmdp.<name>"]
        super().__setattr__(name, value)


def __getattr__(name: str):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'lmdp' has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{module}", __name__), name)
    types.ModuleType.__setattr__(sys.modules[__name__], name, value)  # cached: __getattr__ runs once per name
    return value


def __dir__():
    return sorted(set(globals()) | set(__all__))


sys.modules[__name__].__class__ = _Package

if TYPE_CHECKING:  # for type checkers and documentation tools: the same names, imported eagerly
    from .basis import Basis, Exact, OnDask, Truncated, presolve
    from .convergence import convergence_rate
    from .domains import GridChange, GridWorld, Taxi
    from .embed import EmbeddingReport, decode, embed
    from .errors import BlendWarning, EmbeddingWarning, FormatError, MapError, PresolveError, SweepError
    from .hierarchy import HierarchicalLMDP, LocalHierarchicalLMDP
    from .horizon import FiniteHorizonSolution, solve_finite_horizon
    from .interop import from_gymnasium
    from .io import load, save
    from .learning import QLearningResult, ZLearningResult, q_learning, z_learning
    from .markov import MarkovChain
    from .mdp import MDP
    from .model import LMDP
    from .multitask import MultitaskLMDP
    from .resolve import resolve
    from .planning import PlanningResult, policy_iteration, value_iteration
    from .policy import controlled_policy, most_likely_path
    from .representation import DefaultRepresentation
    from ._callbacks import Progress
    from .solve import METHODS, Solution, solve
    from .average import AverageCostSolution, solve_average_cost
    from .logic import Task, TaskAlgebra
    from .inverse import InverseResult, infer_rewards
