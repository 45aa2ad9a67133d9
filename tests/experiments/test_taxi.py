"""The essay's Figure 2.4: MAXQ-Q against flat Q-learning on Taxi (lmdp.experiments.taxi)."""

from __future__ import annotations

import numpy as np
import pytest

from lmdp.experiments.taxi import throughput_curves


def test_throughput_curves(taxi):
    cur = throughput_curves(taxi, episodes=1000, seeds=(0, 1, 2))
    G = cur.steps.size
    assert G == 200 and np.all(np.diff(cur.steps) > 0)
    assert cur.maxq.shape == cur.flat.shape == (G,)
    assert cur.maxq_runs.shape == cur.flat_runs.shape == (3, G)
    np.testing.assert_allclose(cur.maxq, cur.maxq_runs.mean(axis=0))
    assert cur.optimal == pytest.approx(7.93)
    assert cur.params["seeds"] == [0, 1, 2] and set(cur.seconds) == {"maxq", "flat"}
    # both start far below the optimum and MAXQ ends near it
    assert cur.maxq[0] < -500 and cur.flat[0] < -500
    assert cur.maxq[-1] > cur.optimal - 1.5
    # MAXQ's area early on beats flat Q's by a wide margin (measured: about -960 against -1980 up to 20,000 steps)
    early = cur.area(upto=20_000)
    assert early["maxq"] > early["flat"] + 500
    # and its curve is above 0 long before flat Q's
    reach = cur.steps_to_reach(0.0)
    assert reach["maxq"] is not None and (reach["flat"] is None or reach["maxq"] + 5000 < reach["flat"])
    again = throughput_curves(taxi, episodes=1000, seeds=(0, 1, 2))
    np.testing.assert_array_equal(again.maxq, cur.maxq)
    np.testing.assert_array_equal(again.flat, cur.flat)


def test_throughput_arguments(taxi):
    cur = throughput_curves(taxi, episodes=50, seeds=2, n_points=10, window=5)
    assert cur.maxq_runs.shape[0] == 2 and cur.steps.size <= 10
    with pytest.raises(ValueError):
        throughput_curves(taxi, episodes=10, seeds=[])
    with pytest.raises(ValueError):
        throughput_curves(taxi, episodes=10, seeds=1, window=0)
