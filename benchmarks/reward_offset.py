"""The constant in a learned MuJoCo reward that PPO sees: the mean r_hat per state (the mean of the std-normalised
members, without the control penalty) on the states of a uniform-random policy, where PPO starts, beside the worst
and the best training demo. On an env that ends an episode when the robot falls (Hopper, Ant), its sign decides
whether living pays. Eq. 3 leaves r_hat + c free on snippets of equal length; this measures where c landed.

    python benchmarks/reward_offset.py runs/Hopper-v5__trex__s1__gt__1/reward_model.pt --env Hopper-v5 --seed 1
"""

import json
import os
import sys
from dataclasses import dataclass
from typing import Optional

import numpy as np
import tyro

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import trex_mujoco as tm  # noqa: E402


@dataclass
class Args:
    reward_model: tyro.conf.Positional[str] = "runs/reward_model.pt"
    """a trex_mujoco.py run's reward_model.pt"""
    env: str = "HalfCheetah-v5"
    """the env it was learned for"""
    demos: Optional[str] = None
    """demo file (None: the shipped demos/<env>.npz)"""
    stage: int = 1
    """the paper stage whose training demos give the worst and best demo"""
    num_demos: Optional[int] = None
    """the worst N demos instead of a stage (None: use --stage)"""
    seed: int = 1
    """the run's --seed: the random policy's env seed is seed * 1000 + 17, as the evaluation's"""
    steps: int = 2000
    """random-policy states"""


def random_policy_states(env_id, steps, seed):
    """States reached by a uniform-random policy, episode after episode."""
    env = tm.make_env(env_id)()
    env.action_space.seed(seed)
    states, (obs, _) = [], env.reset(seed=seed)
    while len(states) < steps:
        obs, _, terminated, truncated, _ = env.step(env.action_space.sample())
        states.append(obs)
        if terminated or truncated:
            obs, _ = env.reset()
    env.close()
    return np.asarray(states, np.float32)


def offsets(ensemble, train_demos, env_id, steps, seed):
    random_states = random_policy_states(env_id, steps, seed * 1000 + tm.EVAL_SEED_OFFSET)
    return {
        "mean_reward_per_state_random": float(tm.normalised_reward(ensemble, random_states).mean()),
        "mean_reward_per_state_worst_demo": float(tm.normalised_reward(ensemble, train_demos[0].obs).mean()),
        "mean_reward_per_state_best_demo": float(tm.normalised_reward(ensemble, train_demos[-1].obs).mean()),
    }


def main():
    tm.silence_settotalmass_warning()
    args = tyro.cli(Args)
    try:
        demos = tm.load_demos(args.demos or os.path.join(tm.REPO_DIR, "demos", f"{args.env}.npz"), args.env)
        ensemble = tm.load_reward_model(args.reward_model, args.env, demos[0].obs.shape[1])
    except tm.UserError as e:
        sys.exit(f"error: {e}")
    num_train = args.num_demos or tm.STAGES[args.env][args.stage - 1]
    result = offsets(ensemble, demos[:num_train], args.env, args.steps, args.seed)
    print(
        json.dumps({"env": args.env, "reward_model": args.reward_model, **result, "command": "python " + " ".join(sys.argv)})
    )


if __name__ == "__main__":
    main()
