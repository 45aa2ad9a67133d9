"""How fast each agent recovers its return after the world changes (the essay's chapter 6).

On Tolman's detour (the built-in ``detour`` map, ``lmdp/DynamicGridWorld-v0``): each agent first
works on the open map (the learners for ``--train`` episodes, the planners plan once), then the
short corridor closes (``env.unwrapped.apply``, the map's own scheduled change) and the agent goes
on working, episode by episode. After every episode on the changed map (and once right after the
change, before any) its return is measured greedily (``explore=False``, no learning; the
hierarchical agent's return is the mean of ``--evals`` sampled episodes, its policy being a
sampled one). The agent has recovered when that return is within ``--within`` percent of the
optimal path's cost of its target: the new optimum (the return of value iteration on the changed
MDP) for a learner, and for a planner its own return when it plans on the changed map from the
start (the hierarchical agent's sampled policy stays below the optimum wherever it starts).

An LMDP agent re-plans at once (episodes to recover: 0); a Q-learner or a Z-learner has to
relearn. Seeds fixed (``--seeds``): medians over them.

Run: ``.venv/bin/python benchmarks/bench_recovery.py [--seeds 5] [--train 300] [--within 10]``
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

import lmdp
from lmdp.envs import DynamicGridWorldEnv
from lmdp.envs.agents import LMDPAgent, QLearningAgent, ZLearningAgent, run_episode
from lmdp.planning import value_iteration

AGENTS = ("lmdp", "hlmdp", "q", "z")


def make_agent(name: str, n_cells: int, seed: int):
    if name == "lmdp":
        return LMDPAgent(rng=seed)
    if name == "hlmdp":
        return LMDPAgent(hierarchical=True, rng=seed)
    if name == "q":
        return QLearningAgent(n_cells, rng=seed)
    return ZLearningAgent(n_cells, rng=seed)


def greedy_return(env, agent, name: str, evals: int, seed: int) -> float:
    k = evals if name == "hlmdp" else 1  # the others are deterministic when greedy on a deterministic map
    return float(np.mean([run_episode(env, agent, learn=False, explore=False, seed=seed + i, max_steps=200).total_reward
                          for i in range(k)]))


def one(name: str, seed: int, args) -> dict:
    grid = lmdp.GridWorld.named("detour")
    (_, change), = grid.schedule
    env = DynamicGridWorldEnv(grid, schedule=())  # the change comes from apply(), between episodes
    agent = make_agent(name, env.observation_space.n, seed)
    learner = name in ("q", "z")
    for e in range(args.train if learner else 1):
        run_episode(env, agent, seed=seed * 100_003 + e)
    before = greedy_return(env, agent, name, args.evals, seed)
    new = env.apply(change)
    opt = float(value_iteration(new.to_mdp()).V[new.start])
    opt_steps = (new.goal_reward - opt) / -new.step_reward
    target = opt
    if not learner:  # a planner's own best on the new map: a fresh agent that plans on it from the start
        target = greedy_return(env, make_agent(name, env.observation_space.n, seed + 1), name, args.evals, seed + 1)
    threshold = target - args.within / 100.0 * opt_steps * -new.step_reward
    t0 = time.perf_counter()
    episodes = steps = 0
    right_after = ret = greedy_return(env, agent, name, args.evals, seed)  # a planner re-plans in here
    while ret < threshold and episodes < args.max_episodes:
        steps += run_episode(env, agent, seed=seed * 100_003 + 10**6 + episodes).steps
        episodes += 1
        ret = greedy_return(env, agent, name, args.evals, seed)
    seconds = time.perf_counter() - t0
    return {"agent": name, "before": before, "optimum": opt, "target": target, "right_after": right_after, "recovered": ret >= threshold,
            "episodes": episodes, "steps": steps, "seconds": seconds}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--train", type=int, default=300, help="episodes of the learners before the change")
    p.add_argument("--within", type=float, default=10.0, help="percent of the new optimal path's cost")
    p.add_argument("--evals", type=int, default=20, help="sampled evaluation episodes of the hlmdp agent")
    p.add_argument("--max-episodes", type=int, default=2000)
    p.add_argument("--agents", default=",".join(AGENTS))
    args = p.parse_args()
    rows = []
    for name in args.agents.split(","):
        runs = [one(name, s, args) for s in range(args.seeds)]
        med = {k: statistics.median(r[k] for r in runs) for k in ("before", "optimum", "target", "right_after", "episodes",
                                                                  "steps", "seconds")}
        rows.append((name, med, sum(r["recovered"] for r in runs)))
    print(f"detour map: the short corridor (7 steps) closes; the new optimum is the 13-step detour. "
          f"Medians over {args.seeds} seeds; recovered = greedy return within {args.within:g}% of the new "
          f"optimal path's cost; learners trained {args.train} episodes before the change.\n")
    print("| agent | return before | new optimum | target | return right after | episodes to recover "
          "| steps to recover | recovered (seeds) | seconds |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for name, m, ok in rows:
        print(f"| {name} | {m['before']:.3g} | {m['optimum']:.3g} | {m['target']:.3g} | {m['right_after']:.3g} | "
              f"{m['episodes']:g} | "
              f"{m['steps']:g} | {ok}/{args.seeds} | {m['seconds']:.3g} |")
    print("\ntarget: the new optimum for the learners (their greedy return converges to it); for a planner its own "
          "return when it plans on the changed map from the start (hlmdp's policy is sampled: the mean of --evals "
          "episodes, below the optimum by the cost of sampling). lmdp and hlmdp re-plan at the change (seconds: "
          "the re-plan and the evaluations); q and z relearn from their tables (cell-indexed: no remapping).")


if __name__ == "__main__":
    main()
