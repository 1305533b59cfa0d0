"""What an Atari reward net says at the start of each life under two frame-stack paddings: the authors' Baselines
stack (VecFrameStack) zeroes the frames from before a reset, and their PPO resets at every life lost (EpisodicLife),
so their reward wrapper scores the life-losing step and the 3 after it on stacks with 3, 2, 1 zero frames; ours
repeats the first frame (Gymnasium's FrameStackObservation) and scores the losing step on its own final stack.

    python benchmarks/atari_stack_padding.py ../shared/reference/icml2019_trex/breakout_progress_masking.params
    python benchmarks/atari_stack_padding.py runs/BreakoutNoFrameskip-v4__trex__gt__1/reward_model.pt

Replays every game of the demo file, finds each life start (the first observation of a game and each one right after
a life is lost), and prints as JSON the mean sigmoid(r_hat) over all demo states, the mean at a life start and the 3
steps after it with zero padding (the authors' PPO) and with the first frame repeated (ours), and what one life lost
adds to a PPO return under each: the sum of those 4 rewards minus 4 times the mean.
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
    reward_model: tyro.conf.Positional[str] = "runs/reward_model.pt"
    """a trex_atari.py run's reward_model.pt or the authors' .params file"""
    env: str = "BreakoutNoFrameskip-v4"
    """Atari id the net was learned for"""
    demos: Optional[str] = None
    """replay-form demo file (None: the shipped demos/<env>.npz)"""


def replay_with_lives(env_id, seed, actions):
    """One game's newest frames o_0..o_T and the lives left at each."""
    env = ta.make_env(env_id, training=False)()
    obs, info = env.reset(seed=int(seed))
    frames, lives = [obs[-1]], [info["lives"]]
    for action in actions:
        obs, _, terminated, truncated, info = env.step(int(action))
        frames.append(obs[-1])
        lives.append(info["lives"])
        if terminated or truncated:
            break
    env.close()
    return np.asarray(frames), np.asarray(lives)


def main():
    args = tyro.cli(Args)
    net = ta.load_reward_model(args.reward_model, args.env, "cpu").eval()
    mask = ta.MASKS[ta.game_of(args.env)]
    with np.load(args.demos or ta.shipped_demos(args.env)) as f:
        ptr, seeds, actions = f["episode_ptr"], f["episode_seed"], f["actions"]

    def sigmoid_r(stacks):
        with torch.no_grad():
            return torch.sigmoid(net(ta.preprocess(np.asarray(stacks), mask, "cpu"))).numpy()

    all_states, zero_padded, repeated = [], [[] for _ in range(4)], [[] for _ in range(4)]
    for e in range(len(seeds)):
        frames, lives = replay_with_lives(args.env, seeds[e], actions[ptr[e] : ptr[e + 1]])
        all_states.append(sigmoid_r(frames[ta.stack_indices(np.arange(len(frames)))]))
        starts = [0] + [t for t in range(1, len(frames)) if lives[t] < lives[t - 1]]
        blank = np.zeros_like(frames[0])
        for t in [t for t in starts if t + 3 < len(frames)]:
            for k in range(4):  # k frames of the new life so far, then the newest
                new = list(frames[t : t + k + 1])
                zero_padded[k].append([blank] * (3 - k) + new)
                repeated[k].append([frames[t]] * (3 - k) + new)
    mean = float(np.concatenate(all_states).mean())
    zero = [float(sigmoid_r(s).mean()) for s in zero_padded]
    rep = [float(sigmoid_r(s).mean()) for s in repeated]
    print(
        json.dumps(
            {
                "reward_model": args.reward_model,
                "env": args.env,
                "games": len(seeds),
                "life_starts": len(zero_padded[0]),
                "mean_sigmoid_r_all_states": round(mean, 4),
                "life_start_zero_padded": [round(r, 4) for r in zero],
                "life_start_first_frame_repeated": [round(r, 4) for r in rep],
                "per_life_lost_zero_padded": round(sum(zero) - 4 * mean, 4),
                "per_life_lost_first_frame_repeated": round(sum(rep) - 4 * mean, 4),
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
