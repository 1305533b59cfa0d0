"""Where along one game a learned Atari reward rises or falls: replays one episode of a demo file and prints, per window
of agent steps, the true score reached and the mean r_hat per state (the masked stack the net sees), so that a low
per-state number in trex_atari.py's reward evaluation can be traced to the part of the game that causes it.

    python benchmarks/atari_reward_along_game.py --env QbertNoFrameskip-v4 \
        --reward-model reference/icml2019_trex/qbert_progress_masking.params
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
import trex_atari as ta  # noqa: E402


@dataclass
class Args:
    env: str = "QbertNoFrameskip-v4"
    """the Atari env of the demo file"""
    reward_model: str = "reference/icml2019_trex/qbert_progress_masking.params"
    """a trex_atari.py run's reward_model.pt or one of the authors' .params nets"""
    demos: Optional[str] = None
    """replay-form demo file (None: the shipped demos/<env>.npz)"""
    episodes: int = 3
    """how many of the file's best-scoring episodes to replay (demos and held-out games alike)"""
    window: int = 100
    """agent steps per printed row"""
    out: Optional[str] = None
    """also write the rows to this JSON file"""


def main(args):
    torch.set_num_threads(1)
    path = args.demos or ta.shipped_demos(args.env)
    if not os.path.exists(path):
        sys.exit(f"error: demo file '{path}' not found; make one with: python gen_demos_ppo.py --env {args.env}")
    with np.load(path, allow_pickle=False) as f:
        data = {k: f[k] for k in f.files}
    if "actions" not in data:
        sys.exit(f"error: '{path}' is not a replay-form demo file (no actions); pass one made by gen_demos_ppo.py")
    net = ta.load_reward_model(args.reward_model, args.env, "cpu")
    mask = ta.MASKS.get(ta.game_of(args.env), (0, 0))
    ptr, report = data["episode_ptr"], []
    held_out = data.get("episode_extrapolation", np.zeros(len(ptr) - 1, bool))
    for i in np.argsort(-data["episode_return"], kind="stable")[: args.episodes]:
        frames, rewards = ta.replay_episode(args.env, data["episode_seed"][i], data["actions"][ptr[i] : ptr[i + 1]])
        score, r_hat = np.cumsum(np.concatenate([[0.0], rewards])), ta.per_state_rewards(net, frames, mask, "cpu")  # at o_t
        name, kind = str(data["episode_name"][i]), "held out" if held_out[i] else "demo"
        values = {int(v): int(n) for v, n in zip(*np.unique(rewards, return_counts=True))}  # steps 1..T
        print(f"episode {name} ({kind}): score {score[-1]:.0f}, {len(frames) - 1} steps, step rewards (value: count) {values}")
        rows = []
        for start in range(0, len(frames), args.window):
            end = min(start + args.window, len(frames))
            first, last, mean = float(score[start]), float(score[end - 1]), float(r_hat[start:end].mean())
            print(f"  steps {start:5d}..{end - 1:5d}  score {first:7.0f} -> {last:7.0f}  mean r_hat {mean:.2f}")
            rows.append({"steps": [start, end - 1], "score": [first, last], "mean_r_hat": mean})
        report.append(
            {
                "episode": name,
                "held_out": bool(held_out[i]),
                "score": float(score[-1]),
                "step_rewards": values,
                "windows": rows,
            }
        )
    if args.out:
        with open(args.out + ".tmp", "w") as f:
            json.dump({"args": vars(args), "episodes": report}, f, indent=2)
        os.replace(args.out + ".tmp", args.out)


if __name__ == "__main__":
    try:
        main(tyro.cli(Args))
    except ta.UserError as e:
        sys.exit(f"error: {e}")
