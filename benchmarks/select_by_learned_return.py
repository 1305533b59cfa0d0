"""Choose among K trex_mujoco.py PPO runs on one reward by their learned return, as a user without the true reward could:
each run's policy.pt rolls out --episodes stochastic episodes (seeds apart from the evaluation's), each scored by the
sum of r_hat per state (mean_k r_k / std_k, the scale of the reward evaluation's predicted returns), and the run with
the highest mean is chosen; --mean-action rolls out each policy's mean action instead of its Gaussian samples. Prints
one JSON line per run and one for the choice, with the runs' evaluated distances from their results.json, which the
choice never reads. A different protocol from the paper's mean over runs: it costs K PPO runs per reported run.

    python benchmarks/select_by_learned_return.py runs/RUN_A runs/RUN_B runs/RUN_C --reward-model runs/REWARD/reward_model.pt
"""

import json
import os
import sys
from dataclasses import dataclass

import numpy as np
import tyro

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from table5_diagnose import load_policy, rollout  # noqa: E402

import trex_mujoco as tm  # noqa: E402

SELECT_SEED_OFFSET = 29  # the rollouts' seeds: seed * 1000 + 29 (+ episode), apart from the evaluation's + 17


@dataclass
class Args:
    runs: tyro.conf.Positional[list[str]]
    """run folders of PPO on the same reward, each with policy.pt and results.json"""
    reward_model: str = "runs/reward_model.pt"
    """the reward they trained on (a reward run's reward_model.pt)"""
    episodes: int = 5
    """rollouts per run"""
    mean_action: bool = False
    """roll out each policy's mean action (what it has learned) instead of sampling its Gaussian (how it explored)"""


def learned_return(ensemble, agent, obs_rms, env_id, episodes, seed, mean_action):
    """Mean over episodes of the summed r_hat per state of a policy's rollouts, and their mean length."""
    episodes = rollout(agent, obs_rms, env_id, episodes, seed * 1000 + SELECT_SEED_OFFSET, mean_action)
    sums = [float(tm.normalised_reward(ensemble, ep["obs"]).sum()) for ep in episodes]
    return float(np.mean(sums)), float(np.mean([len(ep["obs"]) for ep in episodes]))


def main():
    tm.silence_settotalmass_warning()
    args = tyro.cli(Args)
    rows = []
    try:
        for run in args.runs:
            results_path, policy_path = os.path.join(run, "results.json"), os.path.join(run, "policy.pt")
            if not (os.path.isfile(results_path) and os.path.isfile(policy_path)):
                raise tm.UserError(f"{run} has no results.json and policy.pt; pass finished trex_mujoco.py run folders")
            with open(results_path) as f:
                results = json.load(f)
            agent, obs_rms = load_policy(policy_path)
            ensemble = tm.load_reward_model(args.reward_model, results["env"], agent.actor_mean[0].in_features)
            value, length = learned_return(
                ensemble, agent, obs_rms, results["env"], args.episodes, results["seed"], args.mean_action
            )
            row = {"run": run, "seed": results["seed"], "learned_return": value, "mean_episode_length": length,
                   "distance": results["policy"]["mean_distance"],
                   "best_demo_distance": results["demos"]["best_distance"]}  # fmt: skip
            rows.append(row)
            print(json.dumps(row))
    except tm.UserError as e:
        sys.exit(f"error: {e}")
    chosen = max(rows, key=lambda r: r["learned_return"])
    best = max(rows, key=lambda r: r["distance"])
    print(json.dumps({"chosen": chosen["run"], "distance": chosen["distance"], "k": len(rows),
                      "mean_distance_of_runs": float(np.mean([r["distance"] for r in rows])),
                      "chose_the_farthest": chosen is best, "reward_model": args.reward_model, "mean_action": args.mean_action,
                      "command": "python " + " ".join(sys.argv)}))  # fmt: skip


if __name__ == "__main__":
    main()
