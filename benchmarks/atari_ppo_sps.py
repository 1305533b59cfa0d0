"""PPO agent-steps/s of trex_atari.py with the true reward and with the learned reward (issue #3: the
learned reward should cost <= 15 %), and how ale-py's native vector env compares with the SPEC §3 stack.

    python benchmarks/atari_ppo_sps.py --updates 5
"""
import os
import sys
import tempfile
import time
from dataclasses import dataclass

# The frame resize is two small matmuls per step; OpenBLAS threads waking for each made env steps
# 20x slower on a busy 2-core machine. Set before numpy loads.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np
import torch
import tyro
from torch.utils.tensorboard import SummaryWriter

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import trex_atari as ta  # noqa: E402


@dataclass
class Args:
    env: str = "BreakoutNoFrameskip-v4"
    """Atari id"""
    updates: int = 5
    """PPO updates per measurement (9 envs x 128 steps each)"""
    compare_native: bool = True
    """also step ale-py's AtariVectorEnv and compare its frames with the SPEC §3 stack"""


def ppo_sps(reward_net, args, updates):
    run_args = ta.Args(env=args.env, total_timesteps=updates * 9 * 128, save_every=10**9)
    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    with tempfile.TemporaryDirectory() as run_dir:
        writer = SummaryWriter(run_dir)
        start = time.time()
        ta.train_ppo(reward_net.to(device) if reward_net else None, ta.MASKS.get(ta.game_of(args.env), (0, 0)),
                     run_args, device, run_dir, writer)
        writer.close()
    return updates * 9 * 128 / (time.time() - start)


def compare_native(env_id, steps=300):
    """Mean |difference| of the newest observed frame over one random action sequence (both without
    no-op starts, so that the emulators stay in step), and single-env steps/s of each."""
    import gymnasium as gym
    from ale_py.vector_env import AtariVectorEnv
    from gymnasium.wrappers import FrameStackObservation

    ours = FrameStackObservation(ta.WarpFrame(ta.FireReset(ta.MaxAndSkip(gym.make(env_id)))), 4)
    native = AtariVectorEnv(ta.game_of(env_id).lower(), num_envs=1, noop_max=0, reward_clipping=False,
                            repeat_action_probability=0.0)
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
    ppo_sps(None, args, 1)  # warm-up
    true_sps = ppo_sps(None, args, args.updates)
    learned_sps = ppo_sps(ta.RewardNet(), args, args.updates)
    print(f"{args.env}, {args.updates} PPO updates x 1152 agent steps, device "
          f"{'cuda' if torch.cuda.is_available() else 'cpu'}, {os.cpu_count()} CPUs")
    print(f"true reward    : {true_sps:7.1f} agent steps/s")
    print(f"learned reward : {learned_sps:7.1f} agent steps/s  (overhead {100 * (true_sps / learned_sps - 1):.1f} %)")
    if args.compare_native:
        diff, ours, native = compare_native(args.env)
        print(f"ale-py AtariVectorEnv vs the SPEC §3 stack: mean |pixel difference| {diff:.2f} / 255 over one random "
              f"game; single-env steps/s: ours {ours:.0f}, native {native:.0f}")


if __name__ == "__main__":
    main()
