"""Learning agents: Q-learning, Z-learning, MAXQ-Q (with its Taxi task graph and the flat
baseline) and SMDP Q-learning over options; pure update rules apart from their loops.

The experiments that compare them (Figure 2.4, Z- against Q-learning) are in
:mod:`lmdp.experiments`; their old names here still work, with a DeprecationWarning.
"""

from .flatq import FlatQResult, flat_greedy_returns, flat_q_learning
from .maxq import (
    MaxQResult,
    MaxQTables,
    maxq_dynamic_programming,
    maxq_greedy_returns,
    maxq_q_learning,
    maxq_value,
)
from .options import Option, SMDPResult, build_options, smdp_q_learning
from .qlearning import QLearningResult, q_learning, q_learning_returns, q_update
from .taskgraph import TAXI_NODES, Hierarchy, taxi_hierarchy
from .zlearning import LearningCurve, ZLearningResult, log_z_update, z_learning, z_update
from ._moved import module_getattr

__all__ = [
    "FlatQResult",
    "Hierarchy",
    "LearningCurve",
    "MaxQResult",
    "MaxQTables",
    "Option",
    "SMDPResult",
    "TAXI_NODES",
    "build_options",
    "flat_greedy_returns",
    "flat_q_learning",
    "maxq_dynamic_programming",
    "maxq_greedy_returns",
    "maxq_q_learning",
    "maxq_value",
    "smdp_q_learning",
    "taxi_hierarchy",
    "QLearningResult",
    "ZLearningResult",
    "log_z_update",
    "q_learning",
    "q_learning_returns",
    "q_update",
    "z_learning",
    "z_update",
]

#: Names that moved to lmdp.experiments (importable here with a DeprecationWarning).
__getattr__ = module_getattr(__name__, {
    "QLearningComparison": "lmdp.experiments.z_vs_q",
    "compare_with_q_learning": "lmdp.experiments.z_vs_q",
    "ThroughputCurves": "lmdp.experiments.taxi",
    "throughput_curves": "lmdp.experiments.taxi",
})
