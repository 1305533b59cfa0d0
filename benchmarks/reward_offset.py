"""The constant in a learned MuJoCo reward that PPO sees: the mean r_hat per state (the mean of the std-normalised
members, without the control penalty) on the states of a uniform-random policy, where PPO starts, beside the worst
and the best training demo. On an env that ends an episode when the robot falls (Hopper, Ant), its sign decides
whether living pays. Eq. 3 leaves r_hat + c free on snippets of equal length; this measures where c landed, and
what trex_mujoco.py's --centre-reward and --fixed-horizon make of it (see offsets()).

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


def policy_states(env_id, steps, seed, policy="random", fixed_horizon=False):
    """States reached by a uniform-random or a zero-action policy, episode after episode, with whether each is healthy
    (the env's is_healthy; always True for an env without it)."""
    env = tm.make_env(env_id, fixed_horizon=fixed_horizon)()
    env.action_space.seed(seed)
    states, healthy, (obs, _) = [], [], env.reset(seed=seed)
    while len(states) < steps:
        action = env.action_space.sample() if policy == "random" else np.zeros(env.action_space.shape)
        obs, _, terminated, truncated, _ = env.step(action)
        states.append(obs)
        healthy.append(getattr(env.unwrapped, "is_healthy", True))
        if terminated or truncated:
            obs, _ = env.reset()
    env.close()
    return np.asarray(states, np.float32), np.asarray(healthy)


def offsets(ensemble, train_demos, env_id, steps, seed):
    """Mean r_hat per state on each state set. With the env's termination, living pays where it is > 0 (the random and
    zero-action rows: where PPO starts, and standing still); --centre-reward pays what is above the policy's own mean;
    with --fixed-horizon every episode is as long, so only differences count: the fallen states (a random policy's past
    the point where the env would have ended the episode) against the upright ones."""
    env_seed = seed * 1000 + tm.EVAL_SEED_OFFSET
    random_states, _ = policy_states(env_id, steps, env_seed)
    still_states, _ = policy_states(env_id, steps, env_seed, policy="zero")
    horizon_states, healthy = policy_states(env_id, steps, env_seed, fixed_horizon=True)
    result = {
        "mean_reward_per_state_random": float(tm.normalised_reward(ensemble, random_states).mean()),
        "mean_reward_per_state_zero_action": float(tm.normalised_reward(ensemble, still_states).mean()),
        "mean_reward_per_state_worst_demo": float(tm.normalised_reward(ensemble, train_demos[0].obs).mean()),
        "mean_reward_per_state_best_demo": float(tm.normalised_reward(ensemble, train_demos[-1].obs).mean()),
        "fallen_share_fixed_horizon_random": float(1 - healthy.mean()),
    }
    if not healthy.all():
        result["mean_reward_per_state_fallen"] = float(tm.normalised_reward(ensemble, horizon_states[~healthy]).mean())
    return result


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
