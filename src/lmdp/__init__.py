"""lmdp: linearly-solvable Markov decision processes.

The public names live here; implementations are in their own modules.
"""

from .convergence import convergence_rate
from .domains import GridWorld, MapError, Taxi
from .embed import EmbeddingReport, EmbeddingWarning, decode, embed
from .hierarchy import HierarchicalLMDP, LocalHierarchicalLMDP
from .horizon import FiniteHorizonSolution, solve_finite_horizon
from .interop import from_gymnasium
from .io import FormatError, load, save
from .learning import QLearningResult, ZLearningResult, q_learning, z_learning
from .markov import MarkovChain
from .mdp import MDP
from .model import LMDP
from .multitask import BlendWarning, MultitaskLMDP
from .planning import PlanningResult, policy_iteration, value_iteration
from .policy import controlled_policy, most_likely_path
from .solve import METHODS, Solution, solve

__all__ = [
    "BlendWarning",
    "LMDP",
    "LocalHierarchicalLMDP",
    "MDP",
    "METHODS",
    "EmbeddingReport",
    "EmbeddingWarning",
    "FiniteHorizonSolution",
    "FormatError",
    "GridWorld",
    "HierarchicalLMDP",
    "MapError",
    "MarkovChain",
    "MultitaskLMDP",
    "PlanningResult",
    "QLearningResult",
    "ZLearningResult",
    "Solution",
    "Taxi",
    "controlled_policy",
    "decode",
    "embed",
    "from_gymnasium",
    "load",
    "convergence_rate",
    "most_likely_path",
    "policy_iteration",
    "q_learning",
    "save",
    "solve",
    "solve_finite_horizon",
    "value_iteration",
    "z_learning",
]
__version__ = "0.1.0"
