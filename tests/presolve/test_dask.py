"""lmdp._presolve.dask: the log-domain solves on a Dask cluster equal the local ones."""

from __future__ import annotations

import numpy as np
import pytest

from lmdp.basis import Exact, OnDask, Truncated, presolve

from toy_models import goals_grid

distributed = pytest.importorskip("distributed")
from lmdp.distributed import cluster  # noqa: E402


@pytest.fixture(scope="module")
def client():
    with cluster(workers=2) as c:
        yield c


@pytest.mark.parametrize("cut", [None, Truncated(margin=15.0), Truncated(radius=5)], ids=repr)
def test_on_dask_equals_the_local_basis(client, cut):
    m = goals_grid(20, 6, seed=2).to_lmdp()
    local = presolve(m, Exact("stable") if cut is None else cut)
    remote = presolve(m, OnDask(client, blocks=3, truncation=cut))
    assert remote.strategy == local.strategy and remote.method == "stable" and remote.dask_workers == 2
    assert remote.entries == local.entries and remote.converged
    np.testing.assert_allclose(remote.toarray(), local.toarray(), rtol=1e-12)


def test_kept_on_the_cluster_and_gathered(client):
    m = goals_grid(15, 4, seed=3).to_lmdp()
    kept = presolve(m, OnDask(client, keep="dask", truncation=Truncated(radius=4)))
    assert kept.on_cluster and kept.truncated and kept._inputs  # what recomputes a lost block
    back = kept.gather()
    assert not back.on_cluster and not back.log_Z_N.flags.writeable and back._inputs == ()
    np.testing.assert_array_equal(back.log_Z_N, presolve(m, Truncated(radius=4)).toarray())


def test_the_parameters_are_checked(client):
    with pytest.raises(ValueError, match="keep"):
        OnDask(client, keep="disk")
    with pytest.raises(ValueError, match="needs a distributed.Client"):
        OnDask(None)
    with pytest.raises(TypeError, match="truncation must be an lmdp.Truncated"):
        OnDask(client, truncation={"margin": 3})
    with pytest.raises(ValueError, match="blocks"):
        presolve(goals_grid(6, 2, seed=0).to_lmdp(), OnDask(client, blocks=99))
