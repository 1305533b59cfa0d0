"""trex_atari.py with PPO on ale-py's C++ AtariVectorEnv (its own threads) instead of our gymnasium stack: the same
command line and outputs, for many cores or a GPU (the paper's 50M agent steps). Nearly the same frames as our stack;
the differences are in AleVectorGames below, and benchmarks/atari_ppo_sps.py measures them.

    python benchmarks/atari_ale_vector_env.py --env BreakoutNoFrameskip-v4 --num-envs 16
"""

import os
import sys

import gymnasium as gym
import numpy as np
from ale_py.vector_env import AtariVectorEnv

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import trex_atari as ta  # noqa: E402


def rom_name(env_id):
    """ale-py's ROM name of an Atari id: SpaceInvadersNoFrameskip-v4 -> space_invaders."""
    return "".join("_" + c.lower() if c.isupper() else c for c in ta.game_of(env_id)).lstrip("_")


class AleVectorGames(gym.vector.VectorWrapper):
    """ale-py's AtariVectorEnv, reporting like our stack: a lost life ends the learner's episode and the game goes on;
    each finished game's true score comes as final_info["game_return"]. Differences from our stack: gray before the
    max-pool, so pixels that change between a step's last two frames can differ; no-op starts from ale-py's RNG; FIRE
    pressed once at a game's start and not after a lost life; stacks zero-padded after a reset."""

    def __init__(self, env_id, num_envs):
        super().__init__(
            AtariVectorEnv(
                rom_name(env_id),
                num_envs,
                num_threads=min(num_envs, os.cpu_count() or 1),
                autoreset_mode="SameStep",
                noop_max=30,
                life_loss_info=True,
                reward_clipping=False,
                repeat_action_probability=0.0,
            )
        )
        self.lives, self.game_return = np.zeros(num_envs, np.int64), np.zeros(num_envs)

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self.lives, self.game_return[:] = info["lives"].copy(), 0.0
        return obs, info

    def step(self, actions):
        obs, reward, terminations, truncations, info = self.env.step(actions)
        self.game_return += reward
        life_lost = terminations & (info["lives"] < self.lives)  # the game goes on: obs is the true next state
        game_over = (terminations | truncations) & ~life_lost
        if life_lost.any():  # ale-py's final_obs is meant for resets
            info["final_obs"] = np.where(life_lost[:, None, None, None], obs, info["final_obs"])
        if game_over.any():
            info["final_info"] = {"game_return": self.game_return.copy(), "_game_return": game_over}
        self.game_return[game_over] = 0.0
        self.lives = info["lives"].copy()
        return obs, reward, terminations, truncations, info


if __name__ == "__main__":
    ta.main(make_envs=AleVectorGames)
