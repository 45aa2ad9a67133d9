"""End-to-end experiments: the essay's chapter 5 (:mod:`.paper`), sweeps over maps,
temperatures, seeds and agents (:mod:`.sweep`: ``lmdp.experiments.sweep.sweep(...)``), the
essay's Figure 2.4, MAXQ-Q against flat Q-learning on Taxi (:mod:`.taxi`), and Z-learning
against Q-learning on one map (:mod:`.z_vs_q`), and both hierarchies on random maps
(:mod:`.random_maps`)."""

from .paper import PaperResult, run_paper
from .sweep import AGENTS, COLUMNS, Run, SweepError, plan, run_one, write_table
from .taxi import ThroughputCurves, throughput_curves
from .z_vs_q import QLearningComparison, compare_with_q_learning

__all__ = ["AGENTS", "COLUMNS", "PaperResult", "QLearningComparison", "Run", "SweepError", "ThroughputCurves",
           "compare_with_q_learning", "plan", "run_one", "run_paper", "throughput_curves", "write_table"]
