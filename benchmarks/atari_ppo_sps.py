"""PPO agent-steps/s of trex_atari.py's train_ppo, unchanged, with the learned reward net and with a stand-in reward
that costs nothing (issue #3: the learned reward should cost <= 15 %), and how ale-py's native vector env compares
with our env stack (the Baselines wrappers of the authors' code).

    python benchmarks/atari_ppo_sps.py --updates 5
"""

import os
import sys
import tempfile
import time
from dataclasses import dataclass

# The frame resize is two small matmuls per step; OpenBLAS threads waking for each made env steps up to
# 20x slower when other jobs share the cores. Set before numpy loads.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402
import tyro  # noqa: E402
from torch.utils.tensorboard import SummaryWriter  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import trex_atari as ta  # noqa: E402


@dataclass
class Args:
    env: str = "BreakoutNoFrameskip-v4"
    """Atari id"""
    updates: int = 5
    """PPO updates per measurement"""
    num_envs: int = 9
    """parallel envs (trex_atari.py's default)"""
    num_steps: int = 128
    """steps per env per update (trex_atari.py's default)"""
    compare_native: bool = True
    """also step ale-py's AtariVectorEnv and compare its frames with our env stack"""


class ZeroReward(torch.nn.Module):
    """Stand-in for the reward net: r_hat = 0 for every stack, at no cost (the masking and sigmoid still run)."""

    def forward(self, x):
        return torch.zeros(len(x), device=x.device)


def ppo_sps(reward_net, args, updates):
    """Agent steps/s of trex_atari.train_ppo over `updates` PPO updates, in a throw-away run folder."""
    steps = updates * args.num_envs * args.num_steps
    run_args = ta.Args(env=args.env, total_timesteps=steps, num_envs=args.num_envs, num_steps=args.num_steps, save_every=10**9)
    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    with tempfile.TemporaryDirectory() as run_dir:
        writer = SummaryWriter(run_dir)
        start = time.time()
        ta.train_ppo(
            reward_net.to(device).eval(), ta.MASKS.get(ta.game_of(args.env), (0, 0)), run_args, device, run_dir, writer
        )
        seconds = time.time() - start
        writer.close()
    return steps / seconds


def compare_native(env_id, steps=300):
    """Mean |difference| of the newest observed frame over one random action sequence (both without
    no-op starts, so that the emulators stay in step), and single-env steps/s of each."""
    import gymnasium as gym
    from ale_py.vector_env import AtariVectorEnv
    from gymnasium.wrappers import FrameStackObservation

    ours = FrameStackObservation(ta.WarpFrame(ta.FireReset(ta.MaxAndSkip(gym.make(env_id)))), 4)
    native = AtariVectorEnv(
        ta.game_of(env_id).lower(), num_envs=1, noop_max=0, reward_clipping=False, repeat_action_probability=0.0
    )
    ours.reset(seed=0)
    native.reset(seed=0)
    rng = np.random.default_rng(0)
    diffs, t_ours, t_native = [], 0.0, 0.0
    for _ in range(steps):
        action = int(rng.integers(ours.action_space.n))
        t = time.time()
        obs_ours, _, term, trunc, _ = ours.step(action)
        t_ours += time.time() - t
        t = time.time()
        obs_native, _, nterm, ntrunc, _ = native.step(np.array([action]))
        t_native += time.time() - t
        diffs.append(np.abs(obs_ours[-1].astype(int) - obs_native[0, -1].astype(int)).mean())
        if term or trunc or nterm[0] or ntrunc[0]:
            break
    ours.close()
    native.close()
    return float(np.mean(diffs)), len(diffs) / t_ours, len(diffs) / t_native


def main():
    args = tyro.cli(Args)
    torch.manual_seed(0)
    ppo_sps(ZeroReward(), args, 1)  # warm-up
    zero_sps = ppo_sps(ZeroReward(), args, args.updates)
    learned_sps = ppo_sps(ta.RewardNet(), args, args.updates)
    print(
        f"{args.env}, {args.updates} PPO updates x {args.num_envs * args.num_steps} agent steps, device "
        f"{'cuda' if torch.cuda.is_available() else 'cpu'}, {os.cpu_count()} CPUs"
    )
    print(f"stand-in reward (r_hat = 0, no net): {zero_sps:7.1f} agent steps/s")
    print(
        f"learned reward sigmoid(r_hat)      : {learned_sps:7.1f} agent steps/s  "
        f"(overhead {100 * (zero_sps / learned_sps - 1):.1f} %)"
    )
    if args.compare_native:
        diff, ours, native = compare_native(args.env)
        print(
            f"ale-py AtariVectorEnv vs our env stack: mean |pixel difference| {diff:.2f} / 255 over one random game; "
            f"single-env steps/s: ours {ours:.0f}, native {native:.0f}"
        )


if __name__ == "__main__":
    main()
