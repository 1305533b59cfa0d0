"""MuJoCo speed: PPO steps/s with the true reward (gen_demos_ppo.py) and with the learned reward (trex_mujoco.py), and
the time per Adam step of stage-1 reward learning (5 stacked nets) on 1 thread and on every core.

    python benchmarks/mujoco_ppo_sps.py --env HalfCheetah-v5 --iterations 10

Measure with the cores otherwise idle: two compute-bound processes side by side each run at about half speed.
"""

import contextlib
import io
import os
import re
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from typing import Optional

import numpy as np
import torch
import tyro
from torch.utils.tensorboard import SummaryWriter

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, REPO)
import trex_mujoco as tm  # noqa: E402


@dataclass
class Args:
    env: str = "HalfCheetah-v5"
    """MuJoCo env id with shipped demos"""
    iterations: int = 10
    """PPO iterations (2,048 steps each) per measurement"""
    reward_steps: int = 100
    """Adam steps of reward learning per measurement"""
    cleanrl: Optional[str] = None
    """path to CleanRL's ppo_continuous_action.py (ported to Gymnasium 1.x), to measure its SPS in the same run,
    before and after ours; None: skip"""


def learned_reward_sps(args):
    """trex_mujoco.train_ppo on a 5-net ensemble (its weights do not change the cost): steps/s over the whole call
    (env and agent set-up included), and the last SPS line it prints (from the first step on, as CleanRL's)."""
    with tm.make_env(args.env)() as env:
        obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    ensemble = tm.RewardEnsemble(obs_dim, 5, seed=1)
    run_args = tm.Args(env=args.env, total_timesteps=args.iterations * 2048, save_every=10**9)
    printed = io.StringIO()
    with tempfile.TemporaryDirectory() as run_dir, contextlib.redirect_stdout(printed):
        writer = SummaryWriter(run_dir)
        start = time.time()
        torch.set_num_threads(1)  # as trex_mujoco.py runs PPO
        tm.train_ppo(ensemble, None, obs_dim, act_dim, run_args, run_dir, writer)
        writer.close()
    return args.iterations * 2048 / (time.time() - start), float(re.findall(r"SPS\s+(\d+)", printed.getvalue())[-1])


def true_reward_sps(args):
    """gen_demos_ppo.py's PPO, as its own process; the SPS it prints at its one checkpoint (before the demo rollout)."""
    with tempfile.TemporaryDirectory() as workdir:
        out = subprocess.run(
            [sys.executable, os.path.join(REPO, "gen_demos_ppo.py"), "--env", args.env, "--checkpoint-every",
             str(args.iterations), "--num-checkpoints", "1", "--min-demo-steps", "1", "--out", "demo.npz"],
            cwd=workdir, capture_output=True, text=True, check=True,
        )  # fmt: skip
    return float(re.findall(r"SPS\s+(\d+)", out.stdout)[-1])


def cleanrl_sps(args):
    """CleanRL's PPO as its own process, the same number of steps; the last SPS it prints."""
    command = [sys.executable, os.path.abspath(args.cleanrl), "--env-id", args.env]
    with tempfile.TemporaryDirectory() as workdir:
        out = subprocess.run(
            command + ["--total-timesteps", str(args.iterations * 2048)],
            cwd=workdir,
            capture_output=True,
            text=True,
            check=True,
        )
    return float(re.findall(r"SPS:\s+(\d+)", out.stdout)[-1])


def reward_learning_step_time(args, threads):
    """Seconds per Adam step of stage-1 reward learning, all 5 nets together, and the GFLOP/s that gives."""
    torch.set_num_threads(threads)
    torch.set_flush_denormal(True)
    demos = tm.load_demos(os.path.join(REPO, "demos", f"{args.env}.npz"), args.env)
    train = demos[: tm.STAGES[args.env][0]]
    # few validation pairs: the validation pass at the last step then costs next to nothing
    run_args = tm.Args(env=args.env, reward_steps=args.reward_steps, num_pairs=5000)

    class NullWriter:
        def add_scalar(self, *a, **k):
            pass

    start = time.time()
    a = run_args
    obs_flat, lengths, offsets, episodes = tm.flatten_demos(train)
    sample = (lengths, offsets, episodes, np.arange(len(train)))
    val_pairs = tm.sample_pairs(*sample, 10, 40, "episode", np.random.default_rng(0))
    rngs = [np.random.default_rng([a.seed, k]) for k in range(a.ensemble_size)]
    train_pairs = [tm.sample_pairs(*sample, a.num_pairs, a.snippet_len, a.snippet_mode, rng) for rng in rngs]
    tm.learn_reward(
        obs_flat, train_pairs, val_pairs, NullWriter(), a.seed, a.snippet_len, a.reward_steps, a.reward_batch_size,
        a.reward_lr, a.reward_l2,
    )  # fmt: skip
    seconds = (time.time() - start) / args.reward_steps
    obs_dim = train[0].obs.shape[1]
    macs_per_state = obs_dim * 256 + 256 * 256 + 256
    states = 5 * run_args.reward_batch_size * 2 * run_args.snippet_len
    # forward + backward ~ 3 forward passes, counting every snippet state (the script evaluates shared states once)
    gflops = 3 * 2 * macs_per_state * states / seconds / 1e9
    return seconds, gflops


def main():
    args = tyro.cli(Args)
    tm.silence_settotalmass_warning()
    print(f"{args.env}, {args.iterations} PPO iterations of 2,048 steps, torch {torch.__version__}, {os.cpu_count()} cores")
    if args.cleanrl:
        print(f"PPO, CleanRL ppo_continuous_action.py:  {cleanrl_sps(args):7.0f} steps/s")
    print(f"PPO, true reward (gen_demos_ppo.py):    {true_reward_sps(args):7.0f} steps/s")
    whole, sps_line = learned_reward_sps(args)
    print(f"PPO, learned reward (trex_mujoco.py):   {whole:7.0f} steps/s over the whole call, its SPS line {sps_line:.0f}")
    if args.cleanrl:
        print(f"PPO, CleanRL ppo_continuous_action.py:  {cleanrl_sps(args):7.0f} steps/s")
    for threads in sorted({1, os.cpu_count() or 1}):
        seconds, gflops = reward_learning_step_time(args, threads)
        print(
            f"reward learning, 5 stacked nets, {threads} thread(s): {seconds * 1000:6.1f} ms per Adam step "
            f"({gflops:5.1f} GFLOP/s), so 10,000 steps take {seconds * 10000 / 60:5.1f} min"
        )


if __name__ == "__main__":
    main()
