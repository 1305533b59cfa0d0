"""PPO agent-steps/s of trex_atari.py's train_ppo, unchanged, with the learned reward net and with a stand-in reward
that costs nothing (issue #3: the learned reward should cost <= 15 %), and how ale-py's native vector env
(benchmarks/atari_ale_vector_env.py) compares with our env stack (the Baselines wrappers of the authors' code).

    python benchmarks/atari_ppo_sps.py --updates 5
"""

import json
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

REPO_DIR = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, REPO_DIR)
import trex_atari as ta  # noqa: E402
from benchmarks.atari_ale_vector_env import AleVectorGames, AtariVectorEnv, rom_name  # noqa: E402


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
    """also measure PPO on ale-py's AtariVectorEnv (benchmarks/atari_ale_vector_env.py), and compare its frames and the
    reward's ranking of 12 games with our env stack's"""
    reward_model: str = os.path.join(REPO_DIR, "reference", "icml2019_trex", "breakout_progress_masking.params")
    """the reward net that ranks the games on both stacks (the authors' Breakout net)"""


class ZeroReward(torch.nn.Module):
    """Stand-in for the reward net: r_hat = 0 for every stack, at no cost (the masking and sigmoid still run)."""

    def forward(self, x):
        return torch.zeros(len(x), device=x.device)


def ppo_sps(reward_net, args, updates, make_envs=ta.make_vector_env):
    """Agent steps/s of trex_atari.train_ppo over `updates` PPO updates, in a throw-away run folder."""
    steps = updates * args.num_envs * args.num_steps
    run_args = ta.Args(
        env=args.env,
        total_timesteps=steps,
        num_envs=args.num_envs,
        num_steps=args.num_steps,
        save_every=10**9,
    )
    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    with tempfile.TemporaryDirectory() as run_dir:
        writer = SummaryWriter(run_dir)
        start = time.time()
        ta.train_ppo(
            reward_net.to(device).eval(),
            ta.MASKS.get(ta.game_of(args.env), (0, 0)),
            run_args,
            device,
            run_dir,
            writer,
            make_envs,
        )
        seconds = time.time() - start
        writer.close()
    return steps / seconds


def lockstep_games(env_id, epsilons, max_steps):
    """Games played in step on our env stack and on ale-py's AtariVectorEnv, both without no-op and FIRE starts so
    that the emulators stay in step. Breakout's paddle follows the ball (read from RAM), with a random action at rate
    epsilon, for games of different quality (other games: random actions). Returns each game's true score and frame
    stacks on both, and the single-env steps/s of each."""
    import gymnasium as gym
    from gymnasium.wrappers import FrameStackObservation

    games, t_ours, t_native, steps = [], 0.0, 0.0, 0
    for g, epsilon in enumerate(epsilons):
        ours = FrameStackObservation(ta.WarpFrame(ta.MaxAndSkip(gym.make(env_id))), 4)
        native = AtariVectorEnv(rom_name(env_id), 1, noop_max=0, use_fire_reset=False, reward_clipping=False, num_threads=1)
        ours.reset(seed=g)
        native.reset(seed=g)
        rng = np.random.default_rng(g)
        scores, stacks_ours, stacks_native = np.zeros(2), [], []
        for t in range(max_steps):
            if env_id.startswith("Breakout") and rng.random() >= epsilon:
                ram = ours.unwrapped.ale.getRAM()
                ball_x, ball_y, paddle_x = int(ram[99]), int(ram[101]), int(ram[72])
                action = 1 if ball_y == 0 or t % 20 == 0 else 2 if ball_x > paddle_x + 8 else 3 if ball_x < paddle_x + 4 else 0
            else:
                action = int(rng.integers(ours.action_space.n))
            start = time.time()
            obs, reward, term, trunc, _ = ours.step(action)
            t_ours += time.time() - start
            start = time.time()
            obs_native, reward_native, term_native, trunc_native, _ = native.step(np.array([action]))
            t_native += time.time() - start
            scores += reward, reward_native[0]
            stacks_ours.append(np.asarray(obs))
            stacks_native.append(obs_native[0])
            steps += 1
            if term or trunc or term_native[0] or trunc_native[0]:
                break
        ours.close()
        native.close()
        games.append((scores, np.stack(stacks_ours), np.stack(stacks_native)))
    return games, steps / t_ours, steps / t_native


def compare_native(env_id, reward_model, max_steps=3000):
    """Our env stack against ale-py's AtariVectorEnv (benchmarks/atari_ale_vector_env.py) on the same games: how far
    their frames and r_hat differ, and the reward net's ranking of the games on both."""
    games, sps_ours, sps_native = lockstep_games(env_id, np.linspace(0.0, 0.9, 12), max_steps)
    device = torch.device("cpu")
    net = ta.load_reward_model(reward_model, env_id, device).eval()
    mask = ta.MASKS.get(ta.game_of(env_id), (0, 0))

    def r_hat(stacks):
        with torch.no_grad():
            return torch.cat([net(ta.preprocess(stacks[i : i + 512], mask, device)) for i in range(0, len(stacks), 512)])

    scores, sums, means, pixel_diffs, reward_diffs = [], [], [], [], []
    for score, ours, native in games:
        assert score[0] == score[1], f"the stacks played different games: scores {score}"
        r_ours, r_native = r_hat(ours), r_hat(native)
        # from each game's 4th stack on: at a reset our stack repeats the first frame, ale-py pads with zeros
        pixel_diffs.append(np.abs(ours[3:].astype(int) - native[3:].astype(int)).ravel())
        reward_diffs.append((r_ours[3:] - r_native[3:]).abs().numpy())
        scores.append(score[0])
        sums.append((float(r_ours.sum()), float(r_native.sum())))
        means.append((float(r_ours.mean()), float(r_native.mean())))
    sums, means, pixel_diffs, reward_diffs = (
        np.array(sums),
        np.array(means),
        np.concatenate(pixel_diffs),
        np.concatenate(reward_diffs),
    )
    return {
        "games": len(games),
        "scores": [float(x) for x in scores],
        "pixels_differing": float((pixel_diffs > 0).mean()),
        "mean_pixel_difference": float(pixel_diffs.mean()),
        "max_pixel_difference": int(pixel_diffs.max()),
        "mean_reward_difference_per_state": float(reward_diffs.mean()),
        "max_reward_difference_per_state": float(reward_diffs.max()),
        "summed_reward_ours": [round(float(x), 2) for x in sums[:, 0]],
        "summed_reward_native": [round(float(x), 2) for x in sums[:, 1]],
        "spearman_summed_ours_vs_native": ta.spearman(sums[:, 0], sums[:, 1]),
        "spearman_summed_with_score": [ta.spearman(scores, sums[:, 0]), ta.spearman(scores, sums[:, 1])],
        "spearman_mean_per_state_ours_vs_native": ta.spearman(means[:, 0], means[:, 1]),
        "spearman_mean_per_state_with_score": [ta.spearman(scores, means[:, 0]), ta.spearman(scores, means[:, 1])],
        "single_env_sps_ours": round(sps_ours, 1),
        "single_env_sps_native": round(sps_native, 1),
    }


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
        native_sps = ppo_sps(ta.RewardNet(), args, args.updates, AleVectorGames)
        print(
            f"learned reward, ale-py vector env  : {native_sps:7.1f} agent steps/s ({native_sps / learned_sps:.2f}x our stack)"
        )
        result = compare_native(args.env, args.reward_model)
        print(
            f"ale-py AtariVectorEnv vs our env stack, {result['games']} games in step (scores "
            f"{min(result['scores']):.0f}..{max(result['scores']):.0f}, equal on both): pixels differing "
            f"{100 * result['pixels_differing']:.4f} % (ale-py grays before the max-pool), mean |difference| "
            f"{result['mean_pixel_difference']:.2g} / 255; r_hat per state differs by "
            f"{result['mean_reward_difference_per_state']:.2g} "
            f"on average, {result['max_reward_difference_per_state']:.2g} at most"
        )
        print(
            "Spearman, our stack vs ale-py, of each game's summed r_hat "
            f"{result['spearman_summed_ours_vs_native']:.3f} and mean r_hat per state "
            f"{result['spearman_mean_per_state_ours_vs_native']:.3f}; with the true score (ours, ale-py): summed "
            f"{result['spearman_summed_with_score'][0]:.3f}, {result['spearman_summed_with_score'][1]:.3f}, mean per state "
            f"{result['spearman_mean_per_state_with_score'][0]:.3f}, {result['spearman_mean_per_state_with_score'][1]:.3f}"
        )
        print(f"single-env steps/s: ours {result['single_env_sps_ours']:.0f}, ale-py {result['single_env_sps_native']:.0f}")
        print(json.dumps(result))


if __name__ == "__main__":
    main()
