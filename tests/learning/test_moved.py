"""Names that moved out of lmdp.learning (experiments, the flat baseline) still import, with a warning."""

from __future__ import annotations

import importlib

import pytest

import lmdp.experiments.taxi
import lmdp.experiments.z_vs_q
import lmdp.learning.flatq

MOVED = [
    ("lmdp.learning", "throughput_curves", lmdp.experiments.taxi),
    ("lmdp.learning", "ThroughputCurves", lmdp.experiments.taxi),
    ("lmdp.learning", "compare_with_q_learning", lmdp.experiments.z_vs_q),
    ("lmdp.learning", "QLearningComparison", lmdp.experiments.z_vs_q),
    ("lmdp.learning.maxq", "throughput_curves", lmdp.experiments.taxi),
    ("lmdp.learning.maxq", "ThroughputCurves", lmdp.experiments.taxi),
    ("lmdp.learning.maxq", "flat_q_learning", lmdp.learning.flatq),
    ("lmdp.learning.maxq", "FlatQResult", lmdp.learning.flatq),
    ("lmdp.learning.zlearning", "compare_with_q_learning", lmdp.experiments.z_vs_q),
    ("lmdp.learning.zlearning", "QLearningComparison", lmdp.experiments.z_vs_q),
]


@pytest.mark.parametrize("old, name, new", MOVED, ids=[f"{o}.{n}" for o, n, _ in MOVED])
def test_a_moved_name_warns_and_is_the_new_object(old, name, new):
    module = importlib.import_module(old)
    with pytest.warns(DeprecationWarning, match=f"{old}.{name} is deprecated: use {new.__name__}.{name}"):
        obj = getattr(module, name)
    assert obj is getattr(new, name)


def test_the_task_graph_is_importable_from_maxq_without_a_warning(recwarn):
    from lmdp.learning.maxq import TAXI_NODES, Hierarchy, taxi_hierarchy
    from lmdp.learning.taskgraph import TAXI_NODES as nodes

    assert TAXI_NODES is nodes and Hierarchy and taxi_hierarchy
    assert not [w for w in recwarn if issubclass(w.category, DeprecationWarning)]


def test_other_names_are_attribute_errors():
    with pytest.raises(AttributeError, match="no attribute 'nothing'"):
        importlib.import_module("lmdp.learning.maxq").nothing  # noqa: B018
