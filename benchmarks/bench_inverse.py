"""Inverse optimal control on a 100 x 100 grid: ``lmdp.infer_rewards`` (OptV) against maximum-entropy IRL.

The truth: ``GridWorld.random(100, 100, p_obstacle=0.1, p_hole=0, rng=0)`` (step reward -1, goal +10,
temperature 1) solved with ``lmdp.solve``; the data: complete trajectories of its optimal policy
from start states drawn uniformly over the non-terminal states that reach the goal, until ``m`` transitions
(``--samples``, default 10^5 and 10^6) are collected (seeded).

The two estimators see the same trajectories:

- **OptV** (Dvijotham & Todorov 2010): ``lmdp.infer_rewards(model, pairs)``, one concave
  maximisation over ``V`` (inexact Newton, sparse Hessian, each system solved by compiled
  conjugate gradients with a two-level preconditioner: Gauss-Seidel sweeps and a coarse level on
  aggregates of states; stopped by the statistical rule of ``lmdp.inverse``: optimisation error
  at most 1% of the sampling error), counting and checking of the pairs included. Median of
  ``--repeat`` runs; the printout also gives the largest ``|V - V_tight|``
  against a tight solve (``tol=1e-12``, not timed), which is what the rule leaves.
- **Maximum-entropy IRL** (Ziebart et al. 2008) on the equivalent MDP: one deterministic action
  per passive successor, the passive probability its prior (so the MaxEnt trajectory
  distribution is exactly the LMDP's optimal policy, ``pi(s'|s) ~ p(s'|s) exp(v(s'))``),
  linear state-reward features, one-hot per state (``theta``, in nats; non-terminal
  ``theta <= 0`` so that every soft value iteration has a fixed point). The trajectory
  log-likelihood ``(f . theta - d0 . log z) / trajectories`` is maximised; its gradient is the
  empirical state-visit counts ``f`` minus the expected ones: each evaluation needs a *forward*
  pass, the soft value iteration ``z_N = exp(theta_N) (P_NN z_N + P_NT z_T)``, and the expected
  state visitation from the empirical start states under the soft policy. Both are solved here
  exactly, by one sparse LU factorisation per evaluation (SuperLU in symmetric mode with a
  minimum-degree ordering of ``A + A^T``, as ``infer_rewards`` uses: the matrix is diagonally
  dominant; the visitation system is the transpose of the value system up to a diagonal
  similarity): a *stronger* baseline than iterating either to convergence. Two optimisers
  (``--maxent-optimizers``): ``adam``, gradient ascent with Adam steps (learning rate ``--lr``,
  default 0.05), and ``lbfgs``, scipy's L-BFGS-B with the bounds ``theta_N <= 0`` and
  ``theta >= -30`` (no learning rate to tune; the floor keeps ``z`` from underflowing on the
  states the data never visit, where the likelihood drives ``theta`` to ``-inf``). Each is capped at ``--maxent-seconds`` (default 40 s)
  or ``--maxent-iter`` forward passes; reported as capped. The policy error is checked every
  10 Adam steps and at every L-BFGS-B evaluation, and the time spent checking is *not* counted.

Measures, on the states the data visit (weights: departures in the data): the RMS error of
``v = V / T`` after removing the best constant (the invariance), and the visit-weighted
``KL(pi_true(.|s) || pi_est(.|s))``. Prints seconds (OptV: median; MaxEnt: the capped run, and
the time it first reached OptV's policy error, if it did), errors, the speed ratio, and peak
traced memory (tracemalloc: numpy's arrays; SuperLU's factors are C allocations outside it).

By default the true reward is the same step cost on every non-terminal state: an optimiser whose
first steps move every ``theta`` alike (Adam normalises each coordinate's step, so from
``theta = 0`` all of ``theta_N`` fall by about ``lr`` per step) passes close to the truth early,
so that Adam's time to OptV's error depends strongly on ``--lr`` (on the 10^5 sample: 720 steps
at 0.05, 30 at 0.1, 10 at 0.2, 1600 at 0.02). L-BFGS-B has no such parameter; it too passes
OptV's error early (38 passes at 10^5) and then ends worse, the unpenalised likelihood
overfitting the rarely visited states: "first reached" is the criterion, not the final error.
``--random-costs X`` draws each state's step reward from ``-1 - X U(0, 1)`` instead (seeded),
a landscape that no uniform move finds.

Run: ``.venv/bin/python benchmarks/bench_inverse.py [--samples 100000,1000000] [--maxent-seconds 40]``
(the default keeps a 2-core machine under about 4 minutes). BLAS runs single-threaded unless
``OPENBLAS_NUM_THREADS`` is set.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
import tracemalloc

# single-threaded BLAS (before numpy loads it): SuperLU's supernodes call BLAS, and on a small shared machine
# OpenBLAS's threads, once woken (L-BFGS-B wakes them), made each MaxEnt forward pass about 2x slower (25 -> 50 ms)
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import scipy.sparse as sp  # noqa: E402
import scipy.sparse.linalg as spla  # noqa: E402
from scipy.optimize import Bounds, minimize  # noqa: E402  (imported here: not on MaxEnt's clock)

sys.path.insert(0, os.path.dirname(__file__))
from _common import peak_rss_mib  # noqa: E402


def sample_trajectories(policy: sp.csr_matrix, terminal: np.ndarray, sources: np.ndarray, m: int, rng):
    """Complete trajectories (vectorised walkers, seeded) until ``m`` transitions: ``(pairs, starts)``."""
    gen = np.random.default_rng(rng)
    cs = np.cumsum(policy.data)
    start = np.concatenate([[0.0], cs])[policy.indptr[:-1]]
    end = cs[policy.indptr[1:] - 1]
    pairs, starts, total, length = [], [], 0, None
    while total < m:
        batch = 64 if length is None else max(16, int((m - total) / length))
        before = total
        s = gen.choice(sources, size=batch)
        starts.append(s.copy())
        alive = np.ones(batch, dtype=bool)
        while alive.any():
            cur = s[alive]
            u = start[cur] + gen.random(cur.size) * (end[cur] - start[cur])
            j = np.clip(np.searchsorted(cs, u, side="right"), policy.indptr[cur], policy.indptr[cur + 1] - 1)
            nxt = policy.indices[j]
            pairs.append(np.stack([cur, nxt], axis=1))
            total += cur.size
            s[alive] = nxt
            alive[alive] = ~terminal[nxt]
        length = max(1.0, (total - before) / batch)  # the mean trajectory length so far
    return np.concatenate(pairs), np.concatenate(starts)


def value_error(log_z, true_log_z, w) -> float:
    ok = np.isfinite(true_log_z) & (w > 0)
    ww = w[ok] / w[ok].sum()
    d = log_z[ok] - true_log_z[ok]
    d = d - ww @ d
    return float(np.sqrt(ww @ d**2))


def policy_kl(true_pi, est_data, w) -> float:
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(true_pi.data > 0, true_pi.data * (np.log(true_pi.data) - np.log(est_data)), 0.0)
    rows = np.repeat(np.arange(true_pi.shape[0]), np.diff(true_pi.indptr))
    kl = np.bincount(rows, weights=t, minlength=true_pi.shape[0])
    return float(w @ kl / w.sum())


#: L-BFGS-B's lower bound on theta (nats per step), see MaxEntIRL._lbfgs.
THETA_FLOOR = 30.0


class MaxEntIRL:
    """Ziebart et al. (2008) with one-hot state features on the LMDP-equivalent MDP (see the module notes)."""

    def __init__(self, model, pairs, starts):
        P = model.P
        n = model.n_states
        # the states with a path to the goal (the others: reward -inf, never entered, as in the truth)
        live = model.reaches_terminal
        self.model, self.N, self.T = model, model.N[live[model.N]], model.T
        self.P_NN = P[self.N][:, self.N].tocsr()
        self.P_NT = P[self.N][:, self.T].tocsr()
        self.dead = np.flatnonzero(~live)
        # empirical visit counts: every state a trajectory occupies (sources on N, the final terminal state)
        self.f = np.bincount(pairs[:, 0], minlength=n).astype(float)
        self.f[self.T] = np.bincount(pairs[:, 1], minlength=n)[self.T]
        self.d0 = np.bincount(starts, minlength=n).astype(float)
        self.n_traj = starts.size
        self.P = P

    def forward(self, theta):
        """Soft values ``log z`` and expected visits under ``theta`` (one sparse LU)."""
        N, T = self.N, self.T
        qN = np.exp(theta[N])
        zT = np.exp(theta[T])
        A = (sp.identity(N.size, format="csc") - sp.diags(qN) @ self.P_NN).tocsc()
        # diagonally dominant: diagonal pivots (a threshold of 1 would swap rows where theta_s = 0 meets a large p(s|s))
        lu = spla.splu(A, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=1e-3, options={"SymmetricMode": True})
        zN = lu.solve(qN * (self.P_NT @ zT))
        z = np.zeros(theta.size)
        z[N], z[T] = zN, zT
        # visitation: D_N = d0_N + Pi_NN^T D_N with Pi_NN = Z^-1 Q P_NN Z, so (I - Pi_NN^T) = Z^-1 A^T Z... solved by lu
        # (d0 / z only on the start states: elsewhere d0 = 0, and z may underflow to 0 where theta is very low)
        DN = zN * lu.solve(np.divide(self.d0[N], zN, out=np.zeros(N.size), where=self.d0[N] > 0), trans="T")
        D = np.zeros(theta.size)
        D[N] = DN
        # arrivals in T: d0_T + sum_s D_s pi(t|s), pi(t|s) = q_s p_st z_t / z_s
        D[T] = self.d0[T] + (self.P_NT.T @ (DN * qN / zN)) * zT
        with np.errstate(divide="ignore"):
            return np.log(z), D

    def policy_data(self, log_z):
        P = self.P
        x = np.log(P.data) + log_z[P.indices]
        rows = np.repeat(np.arange(P.shape[0]), np.diff(P.indptr))
        x = np.where(np.isin(rows, self.dead), np.log(P.data), x)  # no value: passive (as lmdp does)
        starts = P.indptr[:-1]
        mx = np.maximum.reduceat(x, starts)
        e = np.exp(x - np.repeat(mx, np.diff(P.indptr)))
        s = np.add.reduceat(e, starts)
        return e / np.repeat(s, np.diff(P.indptr))

    def objective(self, theta, log_z):
        """The trajectory log-likelihood per trajectory, ``log p(s'|s)`` terms left out."""
        return float(self.f @ theta - self.d0[self.d0 > 0] @ log_z[self.d0 > 0]) / self.n_traj

    def fit(self, *, optimizer, lr, max_iter, seconds, monitor=None, every=10):
        """``(theta, log z, forward passes, seconds, reached)``; ``reached`` = (passes, seconds) at the first
        check where ``monitor(log z)`` held, None if none did. The monitor's own time is not counted."""
        clock = {"t0": time.perf_counter(), "excluded": 0.0, "k": 0, "reached": None}

        def elapsed():
            return time.perf_counter() - clock["t0"] - clock["excluded"]

        def check(log_z):
            if monitor is None or clock["reached"] is not None:
                return
            t = time.perf_counter()
            hit = monitor(log_z)
            clock["excluded"] += time.perf_counter() - t
            if hit:
                clock["reached"] = (clock["k"], elapsed())

        if optimizer == "adam":
            theta = self._adam(lr, max_iter, seconds, clock, elapsed, check, every)
        elif optimizer == "lbfgs":
            theta = self._lbfgs(max_iter, seconds, clock, elapsed, check)
        else:
            raise ValueError(f"unknown MaxEnt optimizer {optimizer!r}")
        t_end = elapsed()
        log_z, _ = self.forward(theta)
        return theta, log_z, clock["k"], t_end, clock["reached"]

    def _adam(self, lr, max_iter, seconds, clock, elapsed, check, every):
        theta = np.zeros(self.P.shape[0])
        mom, sq = np.zeros_like(theta), np.zeros_like(theta)
        b1, b2, eps = 0.9, 0.999, 1e-8
        while clock["k"] < max_iter and elapsed() < seconds:
            log_z, D = self.forward(theta)
            if clock["k"] % every == 0:
                check(log_z)
            g = (self.f - D) / self.n_traj
            clock["k"] += 1
            k = clock["k"]
            mom = b1 * mom + (1 - b1) * g
            sq = b2 * sq + (1 - b2) * g * g
            theta = theta + lr * (mom / (1 - b1**k)) / (np.sqrt(sq / (1 - b2**k)) + eps)
            theta[self.N] = np.minimum(theta[self.N], 0.0)
        check(self.forward(theta)[0])
        return theta

    def _lbfgs(self, max_iter, seconds, clock, elapsed, check):
        n = self.P.shape[0]
        best = {"theta": np.zeros(n), "f": -np.inf}

        def fun(theta):
            if clock["k"] >= max_iter or elapsed() >= seconds:
                raise StopIteration
            log_z, D = self.forward(theta)
            clock["k"] += 1
            f = self.objective(theta, log_z)
            if f > best["f"]:
                best["theta"], best["f"] = theta.copy(), f
            check(log_z)
            return -f, -(self.f - D) / self.n_traj

        upper = np.full(n, np.inf)
        upper[self.N] = 0.0
        # below: the likelihood drives theta to -inf on the states the data never visit, where z underflows and
        # the visitation's d0 / z overflows; a reward of -THETA_FLOOR nats per step is "never" at any sample size
        bounds = Bounds(np.full(n, -THETA_FLOOR), upper)
        try:
            res = minimize(fun, np.zeros(n), jac=True, method="L-BFGS-B", bounds=bounds,
                           options={"maxiter": max_iter, "maxfun": max_iter, "maxcor": 20, "ftol": 1e-15,
                                    "gtol": 1e-10})
            return res.x
        except StopIteration:
            return best["theta"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=100)
    ap.add_argument("--samples", default="100000,1000000")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--maxent-seconds", type=float, default=40.0)
    ap.add_argument("--maxent-iter", type=int, default=100_000)
    ap.add_argument("--lr", type=float, default=0.05, help="Adam's learning rate")
    ap.add_argument("--maxent-optimizers", default="adam,lbfgs", help="comma-separated: adam, lbfgs")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--random-costs", type=float, default=0.0,
                    help="non-terminal step reward -1 - X u(s), u ~ U(0, 1) per state (seeded); 0: the grid's -1")
    args = ap.parse_args()

    import lmdp

    grid = lmdp.GridWorld.random(args.size, args.size, p_obstacle=0.1, p_hole=0.0, rng=args.seed)
    model = grid.to_lmdp()
    if args.random_costs:
        r = model.rewards.copy()
        r[model.N] = -1.0 - args.random_costs * np.random.default_rng(args.seed + 2).random(model.N.size)
        model = lmdp.LMDP(model.P, r, model.terminal, temperature=model.temperature)
    truth = lmdp.solve(model)
    pi = truth.policy
    print(f"grid {args.size} x {args.size}: {model.n_states} states, {model.T.size} terminal, nnz(P) = {model.P.nnz}; "
          f"truth V in [{truth.V[np.isfinite(truth.V)].min():.1f}, {truth.V.max():.1f}]")
    lmdp.infer_rewards(model, np.array([[int(model.N[0]), int(model.N[0])]]))  # warm-up (imports)
    for m in (int(float(s)) for s in args.samples.split(",")):
        valued = model.N[np.isfinite(truth.V[model.N])]  # starts that can reach the goal
        pairs, starts = sample_trajectories(pi, model.terminal, valued, m, rng=args.seed + 1)
        m_real = pairs.shape[0]
        w = np.bincount(pairs[:, 0], minlength=model.n_states).astype(float)
        # OptV
        times = []
        for _ in range(args.repeat):
            t = time.perf_counter()
            res = lmdp.infer_rewards(model, pairs)
            times.append(time.perf_counter() - t)
        tracemalloc.start()
        lmdp.infer_rewards(model, pairs)
        optv_peak = tracemalloc.get_traced_memory()[1] / 2**20
        tracemalloc.stop()
        optv_t = statistics.median(times)
        optv_err = value_error(res.log_z, truth.log_z, w)
        optv_kl = policy_kl(pi, res.policy.data, w)
        # forward check: the recovered rewards, solved with lmdp.solve, give the same policy
        fwd = lmdp.solve(res.to_lmdp())
        fwd_kl = policy_kl(pi, fwd.policy.data, w)
        tight = lmdp.infer_rewards(model, pairs, tol=1e-12)  # the maximum to rounding, for the rule's error
        ok = np.isfinite(tight.V)
        rule_err = float(np.max(np.abs(res.V[ok] - tight.V[ok])))
        tight_kl = policy_kl(pi, tight.policy.data, w)
        print(f"\nm = {m_real:,} transitions ({starts.size:,} trajectories), {res.counts.n_sources:,} states visited")
        print(f"  OptV (lmdp.infer_rewards): {optv_t:8.3f} s (median of {args.repeat}), {res.n_iter} Newton steps, "
              f"converged={res.converged}; V error {optv_err:.4f} nats, policy KL {optv_kl:.3e} "
              f"(forward lmdp.solve of its rewards: KL {fwd_kl:.3e}); peak traced {optv_peak:.1f} MiB")
        print(f"    against a tight solve (tol=1e-12, {tight.n_iter} steps): max |V - V_tight| {rule_err:.1e} nats, "
              f"policy KL {tight_kl:.3e}")
        # MaxEnt IRL
        me = MaxEntIRL(model, pairs, starts)
        monitor = lambda log_z: policy_kl(pi, me.policy_data(log_z), w) <= optv_kl  # noqa: E731
        for opt in args.maxent_optimizers.split(","):
            label = {"adam": f"Adam, lr {args.lr:g}", "lbfgs": "L-BFGS-B"}.get(opt, opt)
            tracemalloc.start()
            theta, me_log_z, me_iter, me_t, reached = me.fit(optimizer=opt, lr=args.lr, max_iter=args.maxent_iter,
                                                             seconds=args.maxent_seconds, monitor=monitor)
            me_peak = tracemalloc.get_traced_memory()[1] / 2**20
            tracemalloc.stop()
            me_err = value_error(me_log_z, truth.log_z, w)
            me_kl = policy_kl(pi, me.policy_data(me_log_z), w)
            capped = me_iter >= args.maxent_iter or me_t >= args.maxent_seconds
            print(f"  MaxEnt IRL (Ziebart 2008; {label}): {me_t:8.3f} s, {me_iter} forward passes"
                  f"{' (CAPPED)' if capped else ''}; V error {me_err:.4f} nats, policy KL {me_kl:.3e}; "
                  f"peak traced {me_peak:.1f} MiB")
            if reached is None:
                print(f"    never reached OptV's policy error within its cap: ratio > {me_t / optv_t:,.0f}x "
                      f"(time of the capped run / OptV), at a policy KL {me_kl / optv_kl:.1f}x OptV's")
            else:
                print(f"    first reached OptV's policy error after {reached[0]} forward passes, {reached[1]:.2f} s: "
                      f"ratio {reached[1] / optv_t:,.0f}x")
    print(f"\npeak RSS of the process: {peak_rss_mib():.0f} MiB")


if __name__ == "__main__":
    main()
