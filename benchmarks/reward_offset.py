"""The constant in a learned MuJoCo reward that PPO sees: the mean r_hat per state (the mean of the std-normalised
members, without the control penalty) on the states of a uniform-random policy, where PPO starts, beside the worst
and the best training demo. On an env that ends an episode when the robot falls (Hopper, Ant), its sign decides
whether living pays. Eq. 3 leaves r_hat + c free on snippets of equal length; this measures where c landed, and
what trex_mujoco.py's --centre-reward and --fixed-horizon make of it (see offsets()).

    python benchmarks/reward_offset.py runs/Hopper-v5__trex__s1__gt__1/reward_model.pt --env Hopper-v5 --seed 1
    python benchmarks/reward_offset.py runs/RUN/reward_model.pt --env Hopper-v5 --seed 1 --policy runs/RUN/policy.pt
"""

import json
import os
import sys
from dataclasses import dataclass
from typing import Optional

import numpy as np
import torch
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
    """states per state set"""
    policy: Optional[str] = None
    """a PPO run's policy.pt: also r_hat on its states, with and without the env's termination (None: skip)"""


def policy_states(env_id, steps, seed, policy="random", fixed_horizon=False):
    """States reached by a uniform-random or a zero-action policy, or a saved PPO policy's stochastic actions (its
    policy.pt dict), episode after episode, with whether each is healthy (the env's is_healthy; True for an env without
    it) and the lengths of the episodes that ended."""
    env = tm.make_env(env_id, fixed_horizon=fixed_horizon)()
    env.action_space.seed(seed)
    if isinstance(policy, dict):
        agent, obs_rms = tm.Agent(env.observation_space.shape[0], env.action_space.shape[0]), tm.RunningMeanStd()
        agent.load_state_dict(policy["agent"])
        obs_rms.load_state_dict(policy["obs_rms"])
        generator = torch.Generator().manual_seed(seed)
    states, healthy, lengths, t, (obs, _) = [], [], [], 0, env.reset(seed=seed)
    while len(states) < steps:
        if isinstance(policy, dict):
            with torch.inference_mode():
                mean = agent.actor_mean(torch.as_tensor(obs_rms.normalize(obs[None]), dtype=torch.float32))
                action = (mean + agent.actor_logstd.exp() * torch.randn(mean.shape, generator=generator)).numpy()[0]
        else:
            action = env.action_space.sample() if policy == "random" else np.zeros(env.action_space.shape)
        obs, _, terminated, truncated, _ = env.step(np.clip(action, env.action_space.low, env.action_space.high))
        states.append(obs)
        healthy.append(getattr(env.unwrapped, "is_healthy", True))
        t += 1
        if terminated or truncated:
            (obs, _), lengths, t = env.reset(), lengths + [t], 0
    env.close()
    return np.asarray(states, np.float32), np.asarray(healthy), lengths


def random_policy_states(env_id, steps, seed):
    """States reached by a uniform-random policy, episode after episode."""
    return policy_states(env_id, steps, seed)[0]


def offsets(ensemble, train_demos, env_id, steps, seed, policy=None):
    """Mean r_hat per state on each state set. With the env's termination, living pays where it is > 0 (the random and
    zero-action rows: where PPO starts, and standing still); --centre-reward pays what is above the policy's own mean
    (running) or above the training demos' (demos: the train_demos row); with --fixed-horizon every episode is as long,
    so only differences count: the fallen states (a random policy's past the point where the env would have ended the
    episode) against the upright ones. With a policy: r_hat on its states and its mean episode length, in the standard
    env (as evaluated) and the fixed-horizon one (as --fixed-horizon trained it), with the share of fallen states."""
    env_seed = seed * 1000 + tm.EVAL_SEED_OFFSET
    random_states = random_policy_states(env_id, steps, env_seed)
    still_states, _, _ = policy_states(env_id, steps, env_seed, policy="zero")
    horizon_states, healthy, _ = policy_states(env_id, steps, env_seed, fixed_horizon=True)
    result = {
        "mean_reward_per_state_random": float(tm.normalised_reward(ensemble, random_states).mean()),
        "mean_reward_per_state_zero_action": float(tm.normalised_reward(ensemble, still_states).mean()),
        "mean_reward_per_state_worst_demo": float(tm.normalised_reward(ensemble, train_demos[0].obs).mean()),
        "mean_reward_per_state_best_demo": float(tm.normalised_reward(ensemble, train_demos[-1].obs).mean()),
        "mean_reward_per_state_train_demos": float(
            tm.normalised_reward(ensemble, np.concatenate([d.obs for d in train_demos])).mean()
        ),
        "fallen_share_fixed_horizon_random": float(1 - healthy.mean()),
    }
    if not healthy.all():
        result["mean_reward_per_state_fallen"] = float(tm.normalised_reward(ensemble, horizon_states[~healthy]).mean())
    for name, fixed_horizon in [("policy", False), ("policy_fixed_horizon", True)] if policy else []:
        states, healthy, lengths = policy_states(env_id, steps, env_seed, policy, fixed_horizon)
        result[f"mean_reward_per_state_{name}"] = float(tm.normalised_reward(ensemble, states).mean())
        result[f"mean_episode_length_{name}"] = float(np.mean(lengths)) if lengths else None  # None: none ended
        result[f"fallen_share_{name}"] = float(1 - healthy.mean())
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
    policy = None if args.policy is None else torch.load(args.policy, map_location="cpu", weights_only=False)
    result = offsets(ensemble, demos[:num_train], args.env, args.steps, args.seed, policy)
    print(
        json.dumps({"env": args.env, "reward_model": args.reward_model, **result, "command": "python " + " ".join(sys.argv)})
    )


if __name__ == "__main__":
    main()
