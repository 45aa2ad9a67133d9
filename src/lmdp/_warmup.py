"""Compile and cache the kernels the ``lmdp`` command's first calls need (``python -m lmdp._warmup``).

numba compiles a kernel on its first call and keeps the machine code in its cache (``cache=True``:
the package's ``__pycache__``, or ``NUMBA_CACHE_DIR``). A fresh install has an empty cache, so its
first ``lmdp solve`` would spend seconds compiling; ``make run`` and ``make test`` run this module
once after installing, which solves tiny models through every method, samples, learns and embeds,
so that later processes load the machine code instead (about 0.3 s for ``lmdp solve paper``).
"""

from __future__ import annotations

import time


def warm() -> float:
    """Run every compiled path once on tiny models; returns the seconds it took."""
    import numpy as np

    from .domains import GridWorld
    from .embed import decode, embed
    from .learning import q_learning, z_learning
    from .planning import policy_iteration, value_iteration
    from .solve import solve

    t0 = time.perf_counter()
    grid = GridWorld.named("tiny")
    model = grid.to_lmdp()
    for method in ("auto", "stable", "newton", "direct"):
        sol = solve(model, method=method)
    solve(model, discount=0.9)
    sol.expected_steps()
    goals = np.zeros(model.n_states, bool)
    goals[grid.goals] = True
    sol.absorption_probability(goals)
    sol.sample(grid.start, rng=0)
    mdp = grid.to_mdp(discount=0.95)
    value_iteration(mdp)
    policy_iteration(mdp)
    q_learning(grid, episodes=2, rng=0)
    z_learning(model, samples=10, start=grid.start, rng=0)
    emb = embed(mdp, temperature=0.3)
    decode(solve(emb, discount=mdp.discount), mdp, check=False)
    embed(mdp)  # the default temperature search: solves, decodes and evaluates policies
    return time.perf_counter() - t0


if __name__ == "__main__":  # pragma: no cover - run by the Makefile
    print(f"lmdp: compiled kernels cached in {warm():.1f} s")
