"""Basis presolves on a Dask cluster: blocks of basis columns solved by the workers.

A basis of ``K`` tasks over ``n`` states is ``K`` independent solves against one matrix
(Algorithm 2). :func:`solve_basis_on` sends the log system to every worker once, splits the
tasks into blocks of columns, solves each block on some worker with the same compiled kernel
as the serial presolve (:func:`lmdp._positive.solve_basis`) and gathers the blocks, or leaves
them on the cluster as one :mod:`dask.array`. :func:`cluster` opens a ``LocalCluster`` or
connects to a running scheduler.

This module is imported only when a client is given: ``import lmdp`` never imports Dask.

Faults
------
A worker that dies during a presolve loses its blocks; the scheduler runs them again on the
others (up to ``distributed.scheduler.allowed-failures`` times per block). Beyond that, or if
the cluster goes away, :class:`PresolveError` ends the presolve and nothing is stored: a
partial basis is never kept as if it were complete.
"""

from __future__ import annotations

import contextlib
import uuid
from collections.abc import Iterator
from concurrent.futures import CancelledError
from typing import TYPE_CHECKING, Callable

import numpy as np

from ._positive import BasisSolution, solve_basis

if TYPE_CHECKING:  # annotations only: importing lmdp.distributed does not import Dask
    from distributed import Client

    from .model import LogSystem

__all__ = ["PresolveError", "cluster", "solve_basis_on"]


from .errors import PresolveError  # noqa: E402,F401  (defined in lmdp.errors)
from ._validate import check_count


def _import_distributed():
    try:
        import dask.array  # noqa: F401  (presence check)
        import distributed
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ImportError("distributed presolves need Dask: pip install 'lmdp[dask]'") from e
    return distributed


@contextlib.contextmanager
def cluster(workers: int | None = None, scheduler: str | None = None, *, threads_per_worker: int = 1,
            timeout: float = 10.0) -> Iterator[Client | None]:
    """A Dask client: a new ``LocalCluster`` of ``workers`` processes on loopback, or the
    scheduler at ``scheduler`` (an address such as ``tcp://10.0.0.5:8786``, reached within
    ``timeout`` seconds); closed on exit.

    Parameters
    ----------
    workers : int, optional
        Worker processes of a new ``LocalCluster`` on loopback (one thread each by default).
    scheduler : str, optional
        Address of a running scheduler to connect to instead. Give ``workers`` or
        ``scheduler``, not both.
    threads_per_worker : int, optional
        Threads of each worker of a new ``LocalCluster``. Default 1.
    timeout : float, optional
        Seconds to reach ``scheduler`` within. Default 10.

    Yields
    ------
    distributed.Client or None
        The client, or None when neither ``workers`` nor ``scheduler`` is given (run serially).
    """
    if workers is not None and scheduler is not None:
        raise ValueError("give either workers (a local cluster) or scheduler (an existing one), not both")
    if workers is None and scheduler is None:
        yield None
        return
    distributed = _import_distributed()
    if scheduler is not None:
        try:
            client = distributed.Client(scheduler, timeout=timeout)
        except (OSError, TimeoutError) as e:
            raise PresolveError(f"cannot reach the Dask scheduler at {scheduler}: {e}") from e
        with client:
            yield client
        return
    workers = check_count("workers", workers, 1)
    with distributed.LocalCluster(n_workers=int(workers), threads_per_worker=threads_per_worker, processes=True,
                                  host="127.0.0.1", dashboard_address=":0") as lc, distributed.Client(lc) as client:
        yield client


class _CallbackError(Exception):
    """Carries an exception raised by the caller's callback past the cluster error handlers."""


class _System:
    """The arrays of a log system a worker needs (picklable, no model attached)."""

    def __init__(self, s, transpose):
        self.indptr, self.indices, self.logdata, self.logb = s.indptr, s.indices, s.logdata, s.logb
        self.transpose = transpose


def _solve_block(system: _System, ptr, rows, logb, floor, tol, max_hops, dense) -> BasisSolution:
    return solve_basis(system, ptr, rows, logb, tol=tol, max_hops=max_hops, floor=floor, dense=dense, workers=1,
                       transpose=system.transpose)


def _block_stats(res: BasisSolution) -> tuple[int, int, int]:
    return res.sweeps, res.unconverged, res.entries


def _block_array(res: BasisSolution) -> np.ndarray:
    return res.log_X


def solve_basis_on(client: Client, s: LogSystem, src_ptr: np.ndarray, src_rows: np.ndarray, src_logb: np.ndarray,
                   *, tol: float, max_hops: int | None = None,
                   floor: np.ndarray | None = None, dense: bool = True, blocks: int | None = None,
                   keep: str = "gather", callback: Callable[[int, int], None] | None = None) -> BasisSolution:
    """:func:`lmdp._positive.solve_basis` with the basis columns split over a Dask cluster.

    Parameters
    ----------
    client : distributed.Client
    s : LogSystem
        The system shared by every task; sent to each worker once.
    src_ptr, src_rows, src_logb : ndarray
        The tasks' right-hand sides by support, CSR by task.
    tol, max_hops, floor, dense
        As for :func:`lmdp._positive.solve_basis`.
    blocks : int, optional
        Blocks of columns (default: four per worker thread, at most ``K``): more blocks balance
        the load and lose less work to a dead worker.
    keep : {"gather", "dask"}
        ``gather``: bring every block back (a NumPy array, or the CSC structure when
        ``dense=False``). ``dask``: leave the blocks in the workers' memory and return ``log_X``
        as a :class:`dask.array.Array` of shape ``(n, K)`` chunked by block.
    callback : callable, optional
        ``callback(done, total)`` as blocks finish.

    Raises
    ------
    PresolveError
        When a block cannot be solved (its workers died too often, or the cluster is gone).
    """
    distributed = _import_distributed()
    if keep not in ("gather", "dask"):
        raise ValueError(f"keep must be 'gather' or 'dask', got {keep!r}")
    if keep == "dask" and not dense:
        raise ValueError("keep='dask' needs dense blocks")
    n = s.indptr.size - 1
    K = src_ptr.size - 1
    if blocks is not None and (int(blocks) != blocks or not 1 <= blocks <= max(K, 1)):
        raise ValueError(f"blocks must be an integer between 1 and the number of tasks ({K}), got {blocks!r}")
    from . import _kernels

    token = uuid.uuid4().hex[:12]
    futures: list = []
    try:
        threads = max(1, sum(client.nthreads().values()))
        blocks = min(K, 4 * threads) if blocks is None else int(blocks)
        edges = np.linspace(0, K, blocks + 1).astype(np.int64)
        # hash=False: a fresh key per presolve, never one a previous presolve is still releasing
        system = client.scatter(_System(s, _kernels.transpose_structure(s.indptr, s.indices)), broadcast=True,
                                hash=False)
        floor_f = None if floor is None else client.scatter(np.asarray(floor, dtype=np.float64), broadcast=True,
                                                             hash=False)
        for b, (lo, hi) in enumerate(zip(edges[:-1], edges[1:])):
            a, z = src_ptr[lo], src_ptr[hi]
            futures.append(client.submit(_solve_block, system, src_ptr[lo:hi + 1] - a, src_rows[a:z], src_logb[a:z],
                                         floor_f, tol, max_hops, dense, key=f"lmdp-basis-{token}-{b}", pure=False))
        index = {f.key: b for b, f in enumerate(futures)}
        parts: list = [None] * blocks
        done = 0
        for fut in distributed.as_completed(futures):
            if keep == "gather":
                parts[index[fut.key]] = fut.result()
            else:  # only the counts travel; the block stays where it was solved
                parts[index[fut.key]] = client.submit(_block_stats, fut, pure=False).result()
            done += 1
            if callback is not None:
                try:
                    callback(done, blocks)
                except Exception as e:  # the caller's error, not the cluster's
                    raise _CallbackError() from e
        if keep == "dask":
            import dask.array as da

            arrays = [client.submit(_block_array, f, pure=False) for f in futures]
            log_X = da.concatenate([da.from_delayed(arr, shape=(n, int(hi - lo)), dtype=np.float64)
                                    for arr, lo, hi in zip(arrays, edges[:-1], edges[1:])], axis=1)
            log_X = client.persist(log_X)
            # the inputs stay referenced with the array, so that a lost block can be recomputed
            res = BasisSolution(log_X, max(p[0] for p in parts), sum(p[1] for p in parts), sum(p[2] for p in parts))
            res.inputs = (system, floor_f, futures, arrays)
            futures = []  # handed over: not to be cancelled below
            return res
    except _CallbackError as e:
        raise e.__cause__ from None
    except (distributed.KilledWorker, CancelledError) as e:
        raise PresolveError(f"the presolve lost its workers too often and stopped; no basis was stored ({e})") from e
    except (OSError, TimeoutError, distributed.comm.CommClosedError) as e:  # the cluster went away
        raise PresolveError(f"the presolve lost its Dask cluster; no basis was stored ({e})") from e
    finally:
        if futures:  # whatever is still pending after an error (or gathered) is no longer needed
            with contextlib.suppress(Exception):
                client.cancel(futures)
    sweeps = max(p.sweeps for p in parts)
    unconverged = sum(p.unconverged for p in parts)
    entries = sum(p.entries for p in parts)
    if dense:
        return BasisSolution(np.concatenate([p.log_X for p in parts], axis=1), sweeps, unconverged, entries)
    col_ptr = np.zeros(K + 1, np.int64)
    np.cumsum(np.concatenate([np.diff(p.log_X[0]) for p in parts]), out=col_ptr[1:])
    rows = np.concatenate([p.log_X[1] for p in parts])
    vals = np.concatenate([p.log_X[2] for p in parts])
    return BasisSolution((col_ptr, rows, vals), sweeps, unconverged, entries)
