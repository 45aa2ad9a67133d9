"""Embedding MDPs in LMDPs (Todorov 2009): embed time, exactness, decoded policy against the optimum.

For each domain and temperature ``tau``: embed the MDP (``lmdp.embed``), solve the LMDP
(``discount=`` the MDP's when below 1), decode one action per state (``rule="kl"``, argmin
``KL(p_a || u*)``, and ``rule="greedy"``), evaluate that deterministic policy exactly on the
MDP and compare it with value iteration's optimum, at the start state (the mean over
gymnasium's start distribution for Taxi). ``V_LMDP`` is the LMDP's own optimal value in the
MDP's convention (terminal states 0): the relaxation's bound where every state is exact.
``tau = auto`` is ``embed``'s default: it searches a ladder of temperatures from the reward
range down (``start=`` the start distribution) and keeps the best decoded one; its row shows
the temperature chosen, how many it tried, and its time includes the search. ``warn`` says
whether ``decode(..., start=...)`` (rule ``"kl"``) raised ``lmdp.EmbeddingWarning`` (decoded
value more than 5 % short of the optimum); the counts per temperature follow the table.

Domains: FrozenLake 4x4 and 8x8 (slippery; reward 1 at the goal, none per step), CliffWalking
and Taxi, imported from gymnasium with ``lmdp.from_gymnasium``; the ``paper`` grid of
chapter 5 (``GridWorld.to_mdp``, step -1, goal +10, holes -1000), deterministic and with
slip 0.1. Undiscounted (``gamma = 1``) rows are first-exit problems; FrozenLake has no step
cost, so its first-exit embedding is unbounded (``embed`` refuses it) and only the
discounted rows exist. Then the speed row: a 118 x 118 open grid (13,924 states, slip 0.1,
stochastic actions), in a child process for its peak memory, and the one-off compile of the
embedding kernel in a child with an empty numba cache.

Run: ``.venv/bin/python benchmarks/bench_embed.py [--discount 0.99] [--temperatures auto,1,0.1,0.03]``
(needs gymnasium: ``pip install -e '.[gym]'``).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
import warnings

import numpy as np

sys.path.insert(0, os.path.dirname(__file__))
from _common import median_time, peak_rss_mib, run_child  # noqa: E402

import lmdp  # noqa: E402
from lmdp.embed import EmbeddingWarning, decode, embed  # noqa: E402
from lmdp.planning import evaluate_policy  # noqa: E402
from lmdp.interop import from_gymnasium, start_distribution  # noqa: E402

BIG = 118  # 118 x 118 = 13,924 states, the size quoted for the thesis code
THESIS_SECONDS = 2400.0  # quoted in the issue for the published thesis code on 13,924 states, not measured here


def domains(gamma: float):
    """(name, MDP, start distribution) for every domain at discount ``gamma``."""
    import gymnasium as gym

    out = []
    for label, spec, kw in [("FrozenLake 4x4", "FrozenLake-v1", {}), ("FrozenLake 8x8", "FrozenLake-v1", {"map_name": "8x8"}),
                            ("CliffWalking", "CliffWalking-v1", {}), ("Taxi", "Taxi-v4", {})]:
        env = gym.make(spec, **kw)
        try:
            mdp = from_gymnasium(env, discount=gamma)
        except ValueError as exc:
            out.append((label, exc, None))
            continue
        out.append((label, mdp, start_distribution(env)))
    g = lmdp.GridWorld.named("paper")
    for slip in (0.0, 0.1):
        mdp = g.to_mdp(slip=slip, discount=gamma)
        d0 = np.zeros(mdp.n_states)
        d0[g.start] = 1.0
        out.append((f"paper, slip {slip:g}", mdp, d0))
    return out


def row(label, mdp, d0, opt, tau, warned: dict) -> str:
    """One table row; ``tau`` a number or "auto"; counts the decode warnings in ``warned[tau]``."""
    name = "auto" if tau == "auto" else f"{tau:g}"
    head = f"{label:<17}{mdp.n_states:>5}{mdp.n_actions:>3}{mdp.discount:>6g}{name:>6}"
    try:
        secs, (model, rep) = median_time(lambda: embed(mdp, temperature=tau, start=d0, return_report=True), repeat=5)
    except ValueError as exc:
        why = "first-exit LMDP unbounded" if "unbounded" in str(exc) else str(exc)[:40]
        return f"{head}   n/a: {why}"
    sol = lmdp.solve(model, discount=rep.discount)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", EmbeddingWarning)
        pol = decode(sol, mdp, start=d0)
    warn = any(issubclass(w.category, EmbeddingWarning) for w in caught)
    n, k = warned.get(name, (0, 0))
    warned[name] = (n + warn, k + 1)
    v_kl = float(d0 @ evaluate_policy(mdp, pol))
    v_gr = float(d0 @ evaluate_policy(mdp, decode(sol, mdp, rule="greedy", check=False)))
    v_lmdp = float(d0 @ rep.value(sol))
    gap = opt - v_kl
    rel = gap / abs(opt) if opt != 0 else np.inf
    opt, v_kl, v_gr, gap, rel, v_lmdp = (_clean(x) for x in (opt, v_kl, v_gr, gap, rel, v_lmdp))
    used = f"{rep.temperature:.4g}" + (f" ({len(rep.search)})" if rep.search else "")
    return (f"{head}{used:>13}{secs * 1e3:>9.2f}{rep.inexact.size:>6}{int(rep.dominated.sum()):>5}{opt:>10.4f}"
            f"{v_kl:>10.4f}{v_gr:>10.4f}{gap:>10.4f}{rel:>8.1%}{v_lmdp:>12.4f}{'yes' if warn else '-':>6}")


def _clean(x: float) -> float:
    """``x`` with round-off below the printed precision shown as 0 (not -0.0000)."""
    return 0.0 if abs(x) < 5e-7 else x


def child_speed(gamma: float, tau: float) -> None:
    base = peak_rss_mib()
    embed(lmdp.GridWorld.open(4, 4).to_mdp(slip=0.1, discount=gamma))  # load the compiled kernels
    mdp = lmdp.GridWorld.open(BIG, BIG, goal=(0, 0)).to_mdp(slip=0.1, discount=gamma)
    before = peak_rss_mib()
    t = time.perf_counter()
    model, rep = embed(mdp, temperature=tau, return_report=True)
    first = time.perf_counter() - t
    secs, (model, rep) = median_time(lambda: embed(mdp, temperature=tau, return_report=True), repeat=7, warmup=0)
    peak = peak_rss_mib()
    t = time.perf_counter()
    sol = lmdp.solve(model, discount=rep.discount)
    t_solve = time.perf_counter() - t
    t = time.perf_counter()
    pol = decode(sol, mdp, check=False)
    t_decode = time.perf_counter() - t
    t = time.perf_counter()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", EmbeddingWarning)
        decode(sol, mdp)
    t_check = time.perf_counter() - t - t_decode
    far = mdp.n_states - 1  # the corner opposite the goal
    V = evaluate_policy(mdp, pol)
    opt = lmdp.value_iteration(mdp, tol=1e-12).V
    print(json.dumps({"states": mdp.n_states, "actions": mdp.n_actions, "first": first, "median": secs,
                      "solve": t_solve, "decode": t_decode, "check": t_check, "warned": len(caught),
                      "inexact": int(rep.inexact.size),
                      "max_residual": rep.max_residual, "v_kl": float(V[far]), "opt": float(opt[far]),
                      "peak_mib": peak, "before_mib": before, "base_mib": base}))


def child_compile() -> None:
    # the solver kernels first (they compile into the empty cache too), then time the embedding's
    mdp = lmdp.GridWorld.open(4, 4).to_mdp(slip=0.1, discount=0.9)
    lmdp.solve(lmdp.GridWorld.open(4, 4).to_lmdp(), discount=0.9)
    t = time.perf_counter()
    model = embed(mdp, temperature=1.0)
    t_embed = time.perf_counter() - t
    sol = lmdp.solve(model, discount=0.9)
    t = time.perf_counter()
    decode(sol, mdp, check=False)
    t_decode = time.perf_counter() - t
    print(json.dumps({"embed_compile": t_embed, "decode_compile": t_decode}))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--discount", type=float, default=0.99)
    ap.add_argument("--temperatures", default="auto,1,0.1,0.03",
                    help="comma-separated; 'auto' is embed's default search")
    ap.add_argument("--child", choices=["speed", "compile"])
    a = ap.parse_args()
    taus = [x.strip() if x.strip() == "auto" else float(x) for x in a.temperatures.split(",")]
    fixed = [t for t in taus if t != "auto"] or [0.03]
    if a.child == "speed":
        child_speed(a.discount, fixed[-1])
        return
    if a.child == "compile":
        child_compile()
        return
    t_all = time.perf_counter()
    embed(lmdp.GridWorld.open(4, 4).to_mdp(slip=0.1, discount=0.9))  # load the compiled kernels
    print("# embed -> solve -> decode -> exact evaluation of the decoded policy on the MDP; values at the start")
    print(f"{'domain':<17}{'S':>5}{'A':>3}{'gamma':>6}{'tau':>6}{'tau used':>13}{'embed ms':>9}{'inex':>6}{'dom':>5}"
          f"{'V*':>10}{'V kl':>10}{'V greedy':>10}{'gap kl':>10}{'gap %':>8}{'V_LMDP':>12}{'warn':>6}")
    warned: dict = {}
    for gamma in (a.discount, 1.0):
        for label, mdp, d0 in domains(gamma):
            if isinstance(mdp, Exception):
                print(f"{label:<17}  n/a: {str(mdp)[:80]}")
                continue
            opt = float(d0 @ lmdp.value_iteration(mdp, tol=1e-12).V)
            for tau in taus:
                print(row(label, mdp, d0, opt, tau, warned))
    print("columns: tau used = the temperature embedded at (auto: chosen, (temperatures tried));")
    print("  inex = inexact states, dom = dominated actions left out (same transition as a cheaper one);")
    print("  V* = value iteration; V kl / V greedy = decoded policies (rule='kl', 'greedy'); gap = V* - V kl;")
    print("  warn = decode(rule='kl', start=...) raised EmbeddingWarning (more than 5 % short of V*)")
    print("EmbeddingWarning, rows that warned / rows: "
          + ", ".join(f"tau {k}: {n}/{m}" for k, (n, m) in warned.items()))
    with tempfile.TemporaryDirectory() as cache:
        os.environ["NUMBA_CACHE_DIR"] = cache
        comp = run_child(__file__, "--child", "compile")
    del os.environ["NUMBA_CACHE_DIR"]
    sp_ = run_child(__file__, "--child", "speed", "--discount", str(a.discount), "--temperatures", str(fixed[-1]))
    print()
    print(f"# speed: {BIG} x {BIG} open grid, {sp_['states']:,} states x {sp_['actions']} actions, slip 0.1, "
          f"gamma {a.discount:g}, tau {fixed[-1]:g} (given: no search)")
    print(f"embed, median of 7          {sp_['median'] * 1e3:9.1f} ms   (target <= 1000 ms: "
          f"{'OK' if sp_['median'] <= 1.0 else 'MISSED'}; first call in the process {sp_['first'] * 1e3:.1f} ms)")
    print(f"  quoted thesis code        {THESIS_SECONDS:9.0f} s    for 13,924 states (not measured here): "
          f"{THESIS_SECONDS / sp_['median']:,.0f}x")
    print(f"  compile (empty cache)     {comp['embed_compile']:9.2f} s    once; numba caches it on disk "
          f"(decode kernel {comp['decode_compile']:.2f} s)")
    print(f"solve (newton) / decode     {sp_['solve'] * 1e3:9.1f} ms / {sp_['decode'] * 1e3:.1f} ms   (decode's "
          f"check against the optimum: +{sp_['check'] * 1e3:.1f} ms, {sp_['warned']} warning(s))")
    print(f"inexact states              {sp_['inexact']:9d}      (max residual {sp_['max_residual']:.1e})")
    print(f"decoded V at far corner     {sp_['v_kl']:9.4f}      optimum {sp_['opt']:.4f}")
    print(f"peak RSS                    {sp_['peak_mib']:9.0f} MiB  (after imports {sp_['base_mib']:.0f} MiB, "
          f"with the MDP built {sp_['before_mib']:.0f} MiB)")
    print(f"# total {time.perf_counter() - t_all:.1f} s")


if __name__ == "__main__":
    main()
