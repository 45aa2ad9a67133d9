"""Distributed presolves on a real LocalCluster (2 worker processes on loopback)."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from lmdp.basis import Exact, OnDask, Truncated, presolve
from lmdp.domains import GridWorld
from lmdp.hierarchy import HierarchicalLMDP, LocalHierarchicalLMDP
from lmdp.multitask import MultitaskLMDP

distributed = pytest.importorskip("distributed")
from lmdp.distributed import PresolveError, cluster  # noqa: E402

from toy_models import goals_grid

pytestmark = pytest.mark.slow  # every test here starts a cluster or a fresh interpreter



@pytest.fixture(scope="module")
def client():
    with cluster(workers=2) as c:
        yield c


def test_the_cluster_has_two_worker_processes(client):
    assert list(client.nthreads().values()) == [1, 1]
    pids = set(client.run(os.getpid).values())
    assert len(pids) == 2 and os.getpid() not in pids


@pytest.mark.parametrize("cut", [None, Truncated(margin=20.0), Truncated(radius=15)], ids=repr)
def test_distributed_basis_equals_the_serial_one(client, cut):
    m = goals_grid(40, 16, seed=1).to_lmdp()
    serial = MultitaskLMDP(presolve(m, Exact("stable") if cut is None else cut))
    dist = MultitaskLMDP(presolve(m, OnDask(client, blocks=5, truncation=cut)))
    assert "2 Dask workers" in dist.info.method and dist.info.converged
    assert dist.basis.dask_workers == 2 and dist.basis.strategy == serial.basis.strategy
    assert type(dist.basis.log_Z_N) is type(serial.basis.log_Z_N)  # a truncated basis comes back as entries
    F, D = serial.log_Z_N, dist.log_Z_N
    np.testing.assert_array_equal(np.isfinite(F), np.isfinite(D))
    fin = np.isfinite(F)
    np.testing.assert_allclose(D[fin], F[fin], rtol=1e-12, atol=0)


def test_a_basis_kept_on_the_cluster_blends_there(client):
    m = goals_grid(30, 9, seed=2).to_lmdp()
    serial = MultitaskLMDP(presolve(m, Exact("stable")))
    kept = MultitaskLMDP(presolve(m, OnDask(client, keep="dask")))
    import dask.array as da

    assert kept.on_cluster and isinstance(kept.log_Z_N, da.Array) and kept.log_Z_N.shape == serial.log_Z_N.shape
    r_T = np.random.default_rng(0).uniform(-3, 3, m.T.size)
    np.testing.assert_allclose(kept.solve_task(r_T).V, serial.solve_task(r_T).V, rtol=1e-12)
    on_cluster = kept.basis
    np.testing.assert_array_equal(kept.gather().log_Z_N, serial.log_Z_N)
    assert not kept.on_cluster and on_cluster.on_cluster  # the object holds the gathered basis, a new value
    assert not on_cluster.gather().on_cluster
    with pytest.raises(ValueError, match="keep"):
        OnDask(client, keep="disk")
    with pytest.raises(ValueError, match="workers"):
        presolve(m, OnDask(client), workers=2)


def test_hierarchies_presolve_on_the_cluster(client):
    g = GridWorld.rooms(3, 5, rng=1)
    a = LocalHierarchicalLMDP.from_grid(g).presolve()
    b = LocalHierarchicalLMDP.from_grid(g).presolve(client=client)
    assert (a.log_Z != b.log_Z).nnz == 0 and b.presolve_converged
    h1 = HierarchicalLMDP.from_grid(GridWorld.named("paper")).presolve()
    h2 = HierarchicalLMDP.from_grid(GridWorld.named("paper")).presolve(client=client)
    for l1, l2 in zip(h1.layers, h2.layers):
        np.testing.assert_allclose(l2.multitask.log_Z_N, l1.multitask.log_Z_N, rtol=1e-12)
    assert h2.run(rng=0).reached_goal


def test_a_worker_killed_mid_presolve_is_replaced_and_the_basis_is_complete(client):
    m = goals_grid(120, 24, seed=3).to_lmdp()
    serial = presolve(m, Exact("stable"))
    pids = client.run(os.getpid)
    killed = []

    def kill_one(progress):
        done = progress.done
        if not killed:  # a worker with blocks of this presolve assigned: they must be run again
            busy = [w for w, keys in client.processing().items() if any("lmdp-basis" in str(k) for k in keys)]
            assert busy, "every block finished before the kill: make the problem larger"
            os.kill(pids[busy[0]], signal.SIGKILL)
            killed.append(done)

    dist = presolve(m, OnDask(client, blocks=12), callback=kill_one)
    assert killed and killed[0] < 12
    np.testing.assert_allclose(dist.log_Z_N, serial.log_Z_N, rtol=1e-12)
    client.wait_for_workers(2, timeout=60)


def test_a_basis_kept_on_the_cluster_survives_the_loss_of_a_worker(client):
    m = goals_grid(40, 12, seed=4).to_lmdp()
    serial = MultitaskLMDP(presolve(m, Exact("stable")))
    kept = MultitaskLMDP(presolve(m, OnDask(client, keep="dask", blocks=6)))
    victim = sorted(client.nthreads())[0]
    os.kill(client.run(os.getpid, workers=[victim])[victim], signal.SIGKILL)
    deadline = time.monotonic() + 30
    while victim in client.nthreads() and time.monotonic() < deadline:  # the scheduler notices the loss
        time.sleep(0.05)
    r_T = np.random.default_rng(2).uniform(-3, 3, m.T.size)
    try:  # the lost blocks are recomputed from the inputs the basis holds ...
        got = kept.solve_task(r_T).V
    except PresolveError as e:  # ... or, if the cluster is still reshuffling, a clear error (never wrong values)
        assert "presolve again" in str(e)
    else:
        np.testing.assert_allclose(got, serial.solve_task(r_T).V, rtol=1e-12)
    client.wait_for_workers(2, timeout=60)


def test_a_presolve_that_loses_its_workers_stores_nothing():
    import dask

    m = goals_grid(60, 24, seed=3).to_lmdp()
    with dask.config.set({"distributed.scheduler.allowed-failures": 0}), cluster(workers=2) as c:
        mt = MultitaskLMDP(m)

        pids = list(c.run(os.getpid).values())

        def kill_all(done, total):
            for pid in pids:
                with contextlib.suppress(ProcessLookupError):
                    os.kill(pid, signal.SIGKILL)

        with pytest.raises(PresolveError, match="no basis was stored"), pytest.warns(DeprecationWarning):
            mt.presolve(client=c, blocks=12, callback=kill_all)  # the older in-place form: left as it was
    assert mt.info is None
    with pytest.raises(ValueError, match="call presolve"):
        mt.log_Z_N  # noqa: B018


def test_the_deprecated_presolve_on_a_client_warns_and_equals_the_new_one(client):
    m = goals_grid(20, 6, seed=5).to_lmdp()
    with pytest.warns(DeprecationWarning, match="lmdp.OnDask"):
        old = MultitaskLMDP(m).presolve(client=client, margin=15.0, blocks=3)
    new = presolve(m, OnDask(client, blocks=3, truncation=Truncated(margin=15.0)))
    assert old.basis.strategy == new.strategy and old.info.method == "stable (margin 15) on 2 Dask workers"
    np.testing.assert_array_equal(old.log_Z_N, new.toarray())


def test_cluster_arguments_are_checked():
    with pytest.raises(ValueError, match="not both"):
        with cluster(workers=2, scheduler="tcp://127.0.0.1:1"):
            pass
    with pytest.raises(ValueError, match="workers must be an integer >= 1"):
        with cluster(workers=0):
            pass
    with pytest.raises(TypeError, match="workers must be an integer >= 1"):
        with cluster(workers=1.5):
            pass
    with pytest.raises(PresolveError, match="cannot reach"):
        with cluster(scheduler="tcp://127.0.0.1:1", timeout=1):
            pass
    with cluster() as none:
        assert none is None


def test_serial_presolve_imports_nothing_of_dask():
    code = ("import sys, lmdp\n"
            "m = lmdp.GridWorld.named('paper').to_lmdp()\n"
            "lmdp.MultitaskLMDP(lmdp.presolve(m, lmdp.Exact('stable')))\n"
            "lmdp.HierarchicalLMDP.from_grid(lmdp.GridWorld.named('paper')).presolve()\n"
            "bad = [k for k in sys.modules if k.split('.')[0] in ('dask', 'distributed')]\n"
            "assert not bad, bad\n")
    subprocess.run([sys.executable, "-c", code], check=True)
