"""lmdp's value and policy iteration against the MDP solvers a user would pick instead.

Peers: mdpsolver (C++; every algorithm x update it offers, parallel on), mdptoolbox-hiive
(``hiive.mdptoolbox``) and pymdptoolbox (``mdptoolbox``), every solver class of theirs that fits
a first-exit / discounted problem; they come with the ``bench`` extra. Each configuration runs
in a fresh process: identical models (written once to an ``.npz``), a cold start of its own
state (mdpsolver keeps a model's last values as the start of its next solve, so every
configuration gets a fresh model), and a time cap (reported as "> cap"). The solve alone is
timed; building a peer's own input format is reported beside it (for lmdp's value iteration: the
``MDP`` and its layout in sweep order, made once and kept with the model), and the ratio of solve
plus build is printed too. Every V is checked against
lmdp's policy iteration (its value iteration where that hit the cap) to 1e-6. The toolboxes'
input check turns sparse input into a dense S x S array, so hiive runs with its own
``skip_check=True`` and pymdptoolbox with the same check done sparsely (:func:`_sparse_check`).

Run: ``.venv/bin/python -m pip install -e '.[bench]' && .venv/bin/python benchmarks/bench_peers.py
[--cap 60] [--cases det1000,slip300] [--peers lmdp,mdpsolver]``
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

import numpy as np


#: name -> (grid side, slip, discount)
CASES = {
    "det1000": (1000, 0.0, 0.99),   # deterministic 1000 x 1000 grid MDP, 5 actions
    "slip300": (300, 0.2, 0.99),    # slip 0.2: every action spreads over the five
    "exit300": (300, 0.2, 1.0),     # first exit, gamma = 1 (total reward until the goal)
    "slip1000": (1000, 0.2, 0.99),
    "det150": (150, 0.0, 0.99),     # small cases, for a quick look
    "slip100": (100, 0.2, 0.99),
}
DEFAULT = "det1000,slip300,exit300,slip1000"
TOL = 1e-8


def build(case: str, path: str) -> None:
    import lmdp

    side, slip, discount = CASES[case]
    mdp = lmdp.GridWorld.open(side, side, goal=(0, 0)).to_mdp(slip=slip, discount=discount)
    st = mdp.P_stack
    np.savez(path, indptr=st.indptr, indices=st.indices, data=st.data, R=mdp.R, terminal=mdp.terminal,
             A=mdp.n_actions, discount=discount)


def load(path: str):
    z = np.load(path)
    import scipy.sparse as sp

    S, A = z["R"].shape
    st = sp.csr_matrix((z["data"], z["indices"], z["indptr"]), shape=(S * int(z["A"]), S))
    return st, z["R"], z["terminal"], int(z["A"]), float(z["discount"])


def _per_action(st, A):
    return [st[a::A].tocsr() for a in range(A)]


def _sparse_check(P, R) -> None:
    """pymdptoolbox's ``util.check`` (square, row-stochastic P per action; R of shape (S, A)), sparsely,
    by lmdp's own check of a stochastic matrix."""
    from lmdp._validate import check_stochastic

    S = P[0].shape[0]
    for a, Pa in enumerate(P):
        if Pa.shape != (S, S):
            raise ValueError(f"P[{a}] must be square ({S} x {S}), got {Pa.shape}")
        check_stochastic(Pa.tocsr(), name=f"P[{a}]")
    if np.shape(R) != (S, len(P)):
        raise ValueError("R must have shape (S, A)")


def child(peer: str, config: str, path: str, out: str) -> None:
    """One peer configuration on the model in ``path``: writes V and the seconds to ``out``."""
    st, R, terminal, A, g = load(path)
    S = R.shape[0]
    t_build = 0.0
    if peer == "lmdp":
        import lmdp

        from lmdp.planning import _layout

        lmdp.value_iteration(lmdp.GridWorld.named("tiny").to_mdp(discount=min(g, 0.99)))  # load compiled code
        tb = time.perf_counter()
        mdp = lmdp.MDP(_per_action(st, A), R, terminal, discount=g)
        if config == "vi":
            _layout(mdp)  # the model laid out in sweep order, once (value_iteration's first call does it)
        t_build = time.perf_counter() - tb
        t = time.perf_counter()
        res = lmdp.value_iteration(mdp, tol=TOL) if config == "vi" else lmdp.policy_iteration(mdp)
        V = res.V
    elif peer == "mdpsolver":
        import mdpsolver

        algorithm, update = config.split("-")
        tb = time.perf_counter()
        probs, cols = [], []
        for s in range(S):
            ps, cs = [], []
            for a in range(A):
                lo, hi = st.indptr[s * A + a], st.indptr[s * A + a + 1]
                ps.append(st.data[lo:hi].tolist())
                cs.append(st.indices[lo:hi].tolist())
            probs.append(ps)
            cols.append(cs)
        mdl = mdpsolver.model()
        mdl.mdp(discount=g, rewards=R.tolist(), tranMatProbs=probs, tranMatColumns=cols)
        t_build = time.perf_counter() - tb
        t = time.perf_counter()
        mdl.solve(algorithm=algorithm, update=update, tolerance=TOL, parallel=True, verbose=False)
        V = np.asarray(mdl.getValueVector(), dtype=np.float64)
    else:  # the two toolboxes: the same classes in two packages
        import importlib

        tb_mdp = importlib.import_module("hiive.mdptoolbox.mdp" if peer == "hiive" else "mdptoolbox.mdp")

        Ps = _per_action(st, A)
        cls = getattr(tb_mdp, config)
        kw = {"epsilon": TOL, "max_iter": 100_000} if "ValueIteration" in config else {"max_iter": 100_000}
        if peer == "hiive":
            kw["skip_check"] = True  # its input check goes dense on sparse input (below); it offers this switch
        else:
            # pymdptoolbox's input check subtracts a vector from the (S, 1) numpy matrix of a sparse row
            # sum, which broadcasts to a dense S x S array (60 GiB at 90,000 states) and fails before
            # any solving. It offers no switch, so the same check is done sparsely in its place.
            tb_mdp._util.check = _sparse_check
        tb = time.perf_counter()
        solver = cls(Ps, R, g, **kw)  # checks and converts its input
        t_build = time.perf_counter() - tb
        t = time.perf_counter()
        solver.run()
        V = np.asarray(solver.V, dtype=np.float64)
    seconds = time.perf_counter() - t
    np.save(out, V)
    print(json.dumps({"seconds": seconds, "build": t_build}))


def configs():
    yield "lmdp", "vi", None
    yield "lmdp", "pi", None
    for alg in ("vi", "pi", "mpi"):
        for upd in ("standard", "gs", "sor"):
            yield "mdpsolver", f"{alg}-{upd}", None
    for name in ("hiive", "pymdptoolbox"):
        for cls in ("ValueIteration", "ValueIterationGS", "PolicyIteration", "PolicyIterationModified"):
            yield name, cls, None


def run_one(peer, config, extra_path, model, cap, tmp):
    out = os.path.join(tmp, f"{peer}-{config}.npy")
    env = dict(os.environ)
    try:
        done = subprocess.run([sys.executable, __file__, "--child", peer, config, model, out], env=env,
                              capture_output=True, text=True, timeout=cap)
    except subprocess.TimeoutExpired:
        return None, f"> {cap:g} s"
    if done.returncode != 0:
        return None, "failed: " + (done.stderr.strip().splitlines() or ["?"])[-1][:60]
    return {**json.loads(done.stdout.strip().splitlines()[-1]), "V": np.load(out)}, ""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", default=DEFAULT, help=f"comma-separated from {', '.join(CASES)} (default: {DEFAULT})")
    ap.add_argument("--cap", type=float, default=60.0, help="seconds per peer configuration")
    ap.add_argument("--peers", default="", help="comma-separated subset of lmdp, mdpsolver, hiive, pymdptoolbox")
    ap.add_argument("--child", nargs=4, metavar=("PEER", "CONFIG", "MODEL", "OUT"), help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.child:
        child(*a.child)
        return
    for case in a.cases.split(","):
        side, slip, g = CASES[case]
        with tempfile.TemporaryDirectory() as tmp:
            model = os.path.join(tmp, "model.npz")
            build(case, model)
            rows, ref = [], None
            for peer, config, path in configs():
                if a.peers and peer not in a.peers.split(","):
                    continue
                if g >= 1.0 and peer == "mdpsolver":
                    rows.append((peer, config, None, "gamma = 1: not supported"))
                    continue
                res, why = run_one(peer, config, path, model, a.cap, tmp)
                if res is not None and peer == "lmdp" and (config == "pi" or ref is None):
                    ref = res["V"]  # policy iteration's V, else value iteration's
                rows.append((peer, config, res, why))
        best_peer = min((r[2]["seconds"] for r in rows if r[2] is not None and r[0] != "lmdp"), default=np.inf)
        best_lmdp = min((r[2]["seconds"] for r in rows if r[2] is not None and r[0] == "lmdp"), default=np.inf)
        print(f"\n# {case}: {side} x {side} grid MDP, {side * side:,} states x 5 actions, slip {slip}, "
              f"gamma {g}, tol {TOL:g}, cap {a.cap:g} s")
        print(f"{'peer':14s}{'configuration':26s}{'solve s':>10s}{'build s':>10s}{'max |V - V_ref|':>16s}")
        for peer, config, res, why in rows:
            if res is None:
                print(f"{peer:14s}{config:26s}{why:>36s}")
                continue
            err = float(np.max(np.abs(res["V"] - ref))) if ref is not None and res["V"].shape == ref.shape else np.nan
            flag = "" if err <= 1e-6 else "  (V differs)"
            print(f"{peer:14s}{config:26s}{res['seconds']:10.3f}{res['build']:10.3f}{err:16.2e}{flag}")
        ratio = best_peer / best_lmdp
        whole = lambda p: min((r[2]["seconds"] + r[2]["build"] for r in rows if r[2] is not None and p(r[0])),  # noqa: E731
                              default=np.inf)
        print(f"fastest lmdp {best_lmdp:.3f} s; fastest peer {best_peer:.3f} s"
              + (" (every peer hit the cap or failed)" if not np.isfinite(best_peer) else "")
              + f"; ratio {ratio:.1f}x (target >= 3x: {'met' if ratio >= 3 else 'MISSED'}); solve + build: "
              f"{whole(lambda p: p != 'lmdp') / whole(lambda p: p == 'lmdp'):.1f}x")


if __name__ == "__main__":
    main()
