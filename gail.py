"""Generative Adversarial Imitation Learning (Ho & Ermon 2016), the T-REX paper's second baseline (paper §5.1.3,
§5.2.2), on MuJoCo and Atari (chosen from the env id), reading the same demo files as the T-REX scripts. Unlike
T-REX and BCO it uses the demonstrators' actions.

    python gail.py --env HalfCheetah-v5 --stage 1
    python gail.py --env BreakoutNoFrameskip-v4 --demos demos/BreakoutNoFrameskip-v4_gail.npz

A discriminator D(s, a) learns to tell demo pairs (label 1) from the policy's (label 0); PPO maximises
r = -log(1 - D(s, a)) = softplus(logit), computed stably. That reward is never negative, a bonus for staying
alive; the log D form is never positive, so it punishes living and fails on envs that end episodes early
(a fallen Hopper or Ant). The PPO is CleanRL's (ppo_continuous_action.py on MuJoCo, ppo_atari.py on Atari),
inline in train_gail, the GAIL changes marked "# GAIL:". Demos as the paper: MuJoCo all demos of the stage
(§5.1.3); Atari 10 games of the checkpoint that made the best T-REX demo (§5.2.2; make them with
gen_demos_ppo.py --rollout-from CHECKPOINT --rollout-episodes 10).
"""

import hashlib
import json
import os
import random
import sys
import time
from dataclasses import dataclass
from typing import Annotated, Literal, Optional

# The frame resize is two small matmuls per step; OpenBLAS threads waking up for each one made env steps many
# times slower when the CPUs are busy. Set before numpy loads.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import ale_py  # noqa: E402
import gymnasium as gym  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
import torch.nn as nn  # noqa: E402
import torch.nn.functional as F  # noqa: E402
import torch.optim as optim  # noqa: E402
import tyro  # noqa: E402
from gymnasium.wrappers import FrameStackObservation  # noqa: E402
from torch.utils.tensorboard import SummaryWriter  # noqa: E402

gym.register_envs(ale_py)

REPO_DIR = os.path.dirname(os.path.abspath(__file__))
# evaluation env seeds: seed * 1000 + EVAL_SEED_OFFSET + episode, apart from training seeds
EVAL_SEED_OFFSET = 17
# worst-N demos of each stage (paper §5.1.1)
STAGES = {"HalfCheetah-v5": (9, 12, 24), "Hopper-v5": (9, 12, 18), "Ant-v5": (12, 40)}
# the same env options as gen_demos_ppo.py and trex_mujoco.py (Ant-v5 without contact forces, 27-d)
ENV_KWARGS = {"Ant-v5": {"include_cfrc_ext_in_observation": False}}
# Atari's values of the PPO fields whose default depends on the domain (the Args defaults are MuJoCo's): both are
# OpenAI Baselines' PPO defaults, which the paper used (§5.1.1, §5.2.1), with 9 parallel envs on Atari (appendix D);
# evaluation: 5 rollouts of each policy on MuJoCo (appendix B) and 30 games on Atari (Table 1)
ATARI_DEFAULTS = {
    "total_timesteps": 10_000_000,
    "num_envs": 9,
    "num_steps": 128,
    "learning_rate": 2.5e-4,
    "num_minibatches": 4,
    "update_epochs": 4,
    "clip_coef": 0.1,
    "ent_coef": 0.01,
    "eval_episodes": 30,
}


@dataclass
class Args:
    env: Annotated[str, tyro.conf.arg(aliases=["--env-id"])] = "HalfCheetah-v5"
    """MuJoCo id (HalfCheetah-v5, ...) or Atari id (BreakoutNoFrameskip-v4, ...)"""
    stage: int = 1
    """MuJoCo: paper stage; GAIL imitates all of its worst-N demos (paper §5.1.3)"""
    demos: str = os.path.join(REPO_DIR, "demos", "HalfCheetah-v5.npz")
    """demo file (default: MuJoCo demos/<env>.npz, Atari demos/<env>_gail.npz, 10 games of one checkpoint)"""
    seed: int = 1
    """seed of everything"""

    # discriminator
    disc_lr: float = 3e-4
    """Adam learning rate of D"""
    disc_steps: int = 5
    """D minibatch steps per PPO iteration"""
    disc_warmup: int = 100
    """D minibatch steps on the first rollout, before the first PPO iteration"""
    disc_batch_size: int = 128
    """expert and policy pairs per D step (each)"""
    disc_reg: Literal["entropy", "gp"] = "entropy"
    """D regularisation: entropy bonus of D's output (Ho & Ermon) or gradient penalty on interpolates"""
    disc_entropy_coef: float = 1e-3
    """weight of D's entropy bonus (--disc-reg entropy)"""
    disc_gp_coef: float = 10.0
    """weight of the gradient penalty (--disc-reg gp)"""

    # PPO generator; defaults: MuJoCo / Atari (python gail.py --env BreakoutNoFrameskip-v4 --help shows Atari's)
    total_timesteps: int = 1_000_000
    """PPO agent steps (default: 1M MuJoCo, 10M Atari)"""
    num_envs: int = 1
    """parallel envs (default: 1 MuJoCo, 9 Atari)"""
    num_steps: int = 2048
    """steps per env per rollout (default: 2048 MuJoCo, 128 Atari)"""
    learning_rate: float = 3e-4
    """Adam learning rate, linearly annealed to 0 (default: 3e-4 MuJoCo, 2.5e-4 Atari)"""
    gamma: float = 0.99
    """discount"""
    gae_lambda: float = 0.95
    """GAE lambda"""
    num_minibatches: int = 32
    """minibatches per epoch (default: 32 MuJoCo, 4 Atari)"""
    update_epochs: int = 10
    """epochs per iteration (default: 10 MuJoCo, 4 Atari)"""
    clip_coef: float = 0.2
    """PPO clip range (default: 0.2 MuJoCo, 0.1 Atari, where it is annealed to 0 with the learning rate)"""
    ent_coef: float = 0.0
    """entropy bonus (default: 0 MuJoCo, 0.01 Atari)"""
    vf_coef: float = 0.5
    """value loss weight"""
    max_grad_norm: float = 0.5
    """gradient clipping"""

    eval_episodes: int = 5
    """stochastic evaluation episodes, as the T-REX scripts (default: 5 MuJoCo, 30 full games Atari)"""
    run_name: Optional[str] = None
    """folder under runs/ (None: <env>__gail__<seed>__<unix time>)"""
    save_every: int = 10
    """PPO iterations between resume checkpoints"""
    resume: bool = False
    """continue the run in runs/<run_name> from its last checkpoint"""
    cuda: bool = True
    """Atari: use the GPU when there is one"""


def is_atari(env_id):
    return "ale_py" in str(gym.spec(env_id).entry_point)


def env_from_argv(argv, default):
    """The --env (or --env-id) value on the command line, read before tyro parses the rest."""
    for i, arg in enumerate(argv):
        if arg in ("--env", "--env-id") and i + 1 < len(argv):
            return argv[i + 1]
        if arg.startswith(("--env=", "--env-id=")):
            return arg.split("=", 1)[1]
    return default


def env_defaults(env_id):
    """The defaults that depend on the env, so that --help shows the values a run uses: the shipped demo file, and
    on Atari ATARI_DEFAULTS."""
    try:
        atari = is_atari(env_id)
    except Exception:
        return {}  # an unknown env is reported by run()
    defaults = {"demos": os.path.join(REPO_DIR, "demos", f"{env_id}{'_gail' if atari else ''}.npz")}
    if atari:
        defaults.update(ATARI_DEFAULTS)
    return defaults


class UserError(Exception):
    """Bad input: reported as one line, exit status 1."""


def save_atomic(path, save_fn):
    """Write through a temp name so that a killed run never leaves a half-written file."""
    tmp = path + ".tmp"
    save_fn(tmp)
    os.replace(tmp, path)


def silence_settotalmass_warning():
    """mujoco 4 warns about Gymnasium's XML attribute 'settotalmass' on every model load and writes each
    warning to MUJOCO_LOG.TXT in the working directory; drop that one message, keep all others."""
    mujoco.set_mju_user_warning(
        lambda msg: None if "settotalmass" in msg else print(f"MuJoCo warning: {msg}", file=sys.stderr)
    )


# ---- Env makers (the T-REX scripts' stacks) ----
def make_mujoco_env(env_id):
    def thunk():
        return gym.make(env_id, **ENV_KWARGS.get(env_id, {}))

    return thunk


class NoopReset(gym.Wrapper):
    """Up to 30 no-ops after reset, drawn from the env's seeded RNG (so a reset seed fixes them)."""

    def __init__(self, env, noop_max=30):
        super().__init__(env)
        self.noop_max = noop_max

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        for _ in range(self.unwrapped.np_random.integers(1, self.noop_max + 1)):
            obs, _, terminated, truncated, info = self.env.step(0)
            if terminated or truncated:
                obs, info = self.env.reset()
        return obs, info


class MaxAndSkip(gym.Wrapper):
    """Repeat the action 4 frames, sum the rewards, observe the pixel max of the last 2 RGB frames."""

    def __init__(self, env, skip=4):
        super().__init__(env)
        self.skip = skip
        self.frames = np.zeros((2, *env.observation_space.shape), np.uint8)

    def step(self, action):
        total_reward = 0.0
        for i in range(self.skip):
            obs, reward, terminated, truncated, info = self.env.step(action)
            if i >= self.skip - 2:
                self.frames[i - (self.skip - 2)] = obs
            total_reward += reward
            if terminated or truncated:
                break
        return self.frames.max(0), total_reward, terminated, truncated, info


class EpisodicLife(gym.Wrapper):
    """RL training only: a lost life ends the episode for the learner, the game goes on. Reports the full
    game's true score as info["game_return"] when the game really ends."""

    def __init__(self, env):
        super().__init__(env)
        self.lives, self.game_over, self.game_return = 0, True, 0.0

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.game_return += reward
        self.game_over = terminated or truncated
        lives = self.unwrapped.ale.lives()
        if self.game_over:
            info["game_return"] = self.game_return
        elif 0 < lives < self.lives:
            terminated = True
        self.lives = lives
        return obs, reward, terminated, truncated, info

    def reset(self, **kwargs):
        if self.game_over:
            obs, info = self.env.reset(**kwargs)
            self.game_return = 0.0
        else:
            obs, _, _, _, info = self.env.step(0)
        self.lives = self.unwrapped.ale.lives()
        return obs, info


class FireReset(gym.Wrapper):
    """Press FIRE (then action 2) after reset, for games that wait for it."""

    def reset(self, **kwargs):
        self.env.reset(**kwargs)
        for action in (1, 2):
            obs, _, terminated, truncated, info = self.env.step(action)
            if terminated or truncated:
                obs, info = self.env.reset()
        return obs, info


def area_resize_matrix(n_in, n_out):
    """(n_out, n_in) weights of an area-average resize (OpenCV's INTER_AREA when shrinking)."""
    scale = n_in / n_out
    weights = np.zeros((n_out, n_in), np.float32)
    for i in range(n_out):
        lo, hi = i * scale, (i + 1) * scale
        for j in range(int(lo), min(int(np.ceil(hi)), n_in)):
            weights[i, j] = (min(hi, j + 1) - max(lo, j)) / scale
    return weights


class WarpFrame(gym.ObservationWrapper):
    """RGB -> gray (ITU-R 601 luma, rounded to uint8) -> 84x84 by area averaging, the full screen."""

    def __init__(self, env, size=84):
        super().__init__(env)
        h, w, _ = env.observation_space.shape
        self.rows, self.cols = area_resize_matrix(h, size), area_resize_matrix(w, size).T
        self.observation_space = gym.spaces.Box(0, 255, (size, size), np.uint8)

    def observation(self, obs):
        rgb = obs.astype(np.float32)
        gray = np.round(0.299 * rgb[..., 0] + 0.587 * rgb[..., 1] + 0.114 * rgb[..., 2])
        return np.round(self.rows @ gray @ self.cols).astype(np.uint8)


def make_atari_env(env_id, training):
    """The T-REX scripts' Atari stack (OpenAI Baselines' wrappers): NoopReset(30) -> MaxAndSkip(4) -> [EpisodicLife,
    training only] -> FireReset -> 84x84 -> stack 4. Rewards unclipped: the GAIL reward replaces them."""

    def thunk():
        env = MaxAndSkip(NoopReset(gym.make(env_id)))
        if training:
            env = EpisodicLife(env)
        if "FIRE" in env.unwrapped.get_action_meanings():
            env = FireReset(env)
        return FrameStackObservation(WarpFrame(env), 4)

    return thunk


# ---- Demonstrations: (s, a) pairs ----
def read_demo_file(path, env_id):
    make = f"make one with: python gen_demos_ppo.py --env {env_id}"
    if not os.path.exists(path):
        raise UserError(f"demo file '{path}' not found; {make}")
    try:
        with np.load(path, allow_pickle=False) as f:
            data = {k: f[k] for k in f.files}
        meta = json.loads(str(data["meta"]))
    except Exception as e:
        raise UserError(
            f"cannot read demo file '{path}' ({type(e).__name__}: {e}); it is corrupt or not a demo file; {make}"
        ) from None
    if meta.get("env_id") != env_id:
        raise UserError(
            f"demo file '{path}' was made for {meta.get('env_id')}, not {env_id}; pass --env "
            f"{meta.get('env_id')} or a demo file for {env_id}"
        )
    return data, meta


def load_mujoco_demos(path, env_id, stage):
    """Every (s, a) of the stage's worst-N trajectories (paper §5.1: GAIL gets all demos)."""
    data, meta = read_demo_file(path, env_id)
    missing = [k for k in ("obs", "actions", "traj_ptr", "traj_return", "traj_distance") if k not in data]
    if missing:
        raise UserError(f"'{path}' is not a MuJoCo demo file (missing {', '.join(missing)})")
    if meta.get("env_kwargs", {}) != ENV_KWARGS.get(env_id, {}):
        raise UserError(
            f"demo file '{path}' was made with env options {meta.get('env_kwargs', {})}, this script "
            f"uses {ENV_KWARGS.get(env_id, {})}; regenerate it with: python gen_demos_ppo.py --env {env_id}"
        )
    if env_id not in STAGES or not 1 <= stage <= len(STAGES[env_id]):
        raise UserError(f"{env_id} has no stage {stage} (stages: {STAGES.get(env_id, 'none')})")
    num = STAGES[env_id][stage - 1]
    order = np.argsort(data["traj_return"], kind="stable")[:num]
    if num > len(data["traj_return"]):
        raise UserError(f"stage {stage} needs {num} demos, but '{path}' holds {len(data['traj_return'])}")
    ptr = data["traj_ptr"]
    rows = np.concatenate([np.arange(ptr[i], ptr[i + 1]) for i in order])
    info = {
        "num_demos": num,
        "best_return": float(data["traj_return"][order].max()),
        "mean_return": float(data["traj_return"][order].mean()),
        "best_distance": float(data["traj_distance"][order].max()),
        "mean_distance": float(data["traj_distance"][order].mean()),
    }
    return data["obs"][rows], data["actions"][rows], info


def load_atari_demos(path, env_id):
    """Every (stack, action) of a replay-form file's games (its extrapolation set left out)."""
    data, meta = read_demo_file(path, env_id)
    if "actions" not in data or "episode_seed" not in data:
        raise UserError(
            f"'{path}' is not a replay-form Atari demo file (GAIL needs the demo actions); make one "
            f"with: python gen_demos_ppo.py --env {env_id} --rollout-from CHECKPOINT --rollout-episodes 10"
        )
    with open(path, "rb") as f:
        digest = hashlib.sha1(f.read()).hexdigest()
    cache = os.path.splitext(path)[0] + ".frames.npz"
    frames = None
    if os.path.exists(cache):
        with np.load(cache, allow_pickle=False) as f:
            if str(f["source_sha1"]) == digest:
                frames, frame_ptr = f["frames"], f["frame_ptr"]
    if frames is None:
        frames, frame_ptr = replay(data, meta, env_id, path)

        def write(p):
            with open(p, "wb") as f:
                np.savez_compressed(f, frames=frames, frame_ptr=frame_ptr, source_sha1=np.asarray(digest))

        try:
            save_atomic(cache, write)
        except OSError as e:
            print(f"note: could not cache the replayed frames at {cache} ({e})")
    keep = np.flatnonzero(~data.get("episode_extrapolation", np.zeros(len(frame_ptr) - 1, bool)))
    aptr = data["episode_ptr"]
    # the stack before each action: positions 0..T-1 of each game, the first frame repeated at the start
    index = np.concatenate([np.arange(frame_ptr[i], frame_ptr[i + 1] - 1) for i in keep])
    first = np.concatenate([np.full(frame_ptr[i + 1] - 1 - frame_ptr[i], frame_ptr[i]) for i in keep])
    obs = frames[np.maximum(index[:, None] + np.arange(-3, 1), first[:, None])]
    actions = np.concatenate([data["actions"][aptr[i] : aptr[i + 1]] for i in keep]).astype(np.int64)
    scores = data["episode_return"][keep]
    return obs, actions, {"num_demos": len(keep), "best_return": float(scores.max()), "mean_return": float(scores.mean())}


def replay(data, meta, env_id, path):
    """Regenerate a replay-form file's frames and check each game's score (see trex_atari.py)."""
    ptr, chunks, frame_ptr = data["episode_ptr"], [], [0]
    print(f"replaying {len(ptr) - 1} episodes of {path} ...", flush=True)
    for i in range(len(ptr) - 1):
        env = make_atari_env(env_id, training=False)()
        obs, _ = env.reset(seed=int(data["episode_seed"][i]))
        frames, score = [obs[-1]], 0.0
        for action in data["actions"][ptr[i] : ptr[i + 1]]:
            obs, reward, terminated, truncated, _ = env.step(int(action))
            frames.append(obs[-1])
            score += reward
            if terminated or truncated:
                break
        env.close()
        if score != data["episode_return"][i] or len(frames) != ptr[i + 1] - ptr[i] + 1:
            raise UserError(
                f"replay of episode {data['episode_name'][i]} in '{path}' gave score {score:g}, the file "
                f"says {data['episode_return'][i]:g} (made with ale-py {meta.get('versions', {}).get('ale_py', '?')}, "
                f"this is ale-py {ale_py.__version__}); regenerate it with gen_demos_ppo.py"
            )
        chunks.append(np.asarray(frames))
        frame_ptr.append(frame_ptr[-1] + len(frames))
    return np.concatenate(chunks), np.asarray(frame_ptr, np.int64)


# ---- Discriminator D(s, a) ----
def layer_init(layer, std=np.sqrt(2), bias_const=0.0):
    torch.nn.init.orthogonal_(layer.weight, std)
    torch.nn.init.constant_(layer.bias, bias_const)
    return layer


def nature_cnn():
    return nn.Sequential(
        layer_init(nn.Conv2d(4, 32, 8, stride=4)),
        nn.ReLU(),
        layer_init(nn.Conv2d(32, 64, 4, stride=2)),
        nn.ReLU(),
        layer_init(nn.Conv2d(64, 64, 3, stride=1)),
        nn.ReLU(),
        nn.Flatten(),
        layer_init(nn.Linear(64 * 7 * 7, 512)),
        nn.ReLU(),
    )


class Discriminator(nn.Module):
    """Logit of "this (s, a) is the demonstrator's". MuJoCo: MLP on the demo-normalised observation and
    the action; Atari: Nature-CNN trunk on the uint8 stack, the one-hot action joined after it."""

    def __init__(self, atari, obs_dim, num_actions, obs_mean=None, obs_std=None):
        super().__init__()
        self.atari, self.num_actions = atari, num_actions
        if atari:
            self.trunk = nature_cnn()
            self.head = nn.Sequential(nn.Linear(512 + num_actions, 256), nn.ReLU(), nn.Linear(256, 1))
        else:
            self.register_buffer("obs_mean", torch.as_tensor(obs_mean, dtype=torch.float32))
            self.register_buffer("obs_std", torch.as_tensor(obs_std, dtype=torch.float32))
            self.head = nn.Sequential(
                nn.Linear(obs_dim + num_actions, 100), nn.Tanh(), nn.Linear(100, 100), nn.Tanh(), nn.Linear(100, 1)
            )

    def features(self, obs, actions):
        if self.atari:
            return torch.cat([self.trunk(obs.float() / 255.0), F.one_hot(actions.long(), self.num_actions).float()], 1)
        return torch.cat([(obs - self.obs_mean) / self.obs_std, actions], 1)

    def forward(self, obs, actions):
        return self.head(self.features(obs, actions)).squeeze(-1)


def gail_reward(disc, obs, actions):
    """-log(1 - D) = softplus(logit): large for demo-like pairs, never negative (a bonus for staying alive, where
    log D would punish it) and never inf, however sure D is."""
    with torch.no_grad():
        return F.softplus(disc(obs, actions))


def disc_step(disc, optimizer, expert, policy, args):
    """One BCE step, expert = 1, policy = 0, plus the chosen regulariser; returns both accuracies."""
    logit_e, logit_p = disc(*expert), disc(*policy)
    loss = F.binary_cross_entropy_with_logits(logit_e, torch.ones_like(logit_e)) + F.binary_cross_entropy_with_logits(
        logit_p, torch.zeros_like(logit_p)
    )
    if args.disc_reg == "entropy":  # Ho & Ermon: reward D's uncertainty
        logits = torch.cat([logit_e, logit_p])
        entropy = (F.softplus(-logits) * torch.sigmoid(logits) + F.softplus(logits) * torch.sigmoid(-logits)).mean()
        loss = loss - args.disc_entropy_coef * entropy
    else:  # gradient penalty on interpolated features (WGAN-GP style, on D's head)
        with torch.no_grad():
            fe, fp = disc.features(*expert), disc.features(*policy)
        eps = torch.rand(len(fe), 1, device=fe.device)
        mix = (eps * fe + (1 - eps) * fp).requires_grad_(True)
        grad = torch.autograd.grad(disc.head(mix).sum(), mix, create_graph=True)[0]
        loss = loss + args.disc_gp_coef * ((grad.norm(dim=1) - 1) ** 2).mean()
    optimizer.zero_grad()
    loss.backward()
    optimizer.step()
    return (logit_e > 0).float().mean().item(), (logit_p < 0).float().mean().item(), loss.item()


# ---- PPO generator (CleanRL's PPO, the T-REX scripts' settings) ----
class RunningMeanStd:
    """Running mean and variance (parallel algorithm), as Baselines' VecNormalize keeps them."""

    def __init__(self, shape=()):
        self.mean = np.zeros(shape, np.float64)
        self.var = np.ones(shape, np.float64)
        self.count = 1e-4

    def update(self, x):
        if x.shape[0] == 1:  # one env: the numbers the reductions below give, without their cost at every step
            batch_mean, batch_var, batch_count = x[0], 0.0, 1
        else:
            batch_mean, batch_var, batch_count = x.mean(0), x.var(0), x.shape[0]
        delta = batch_mean - self.mean
        total = self.count + batch_count
        self.mean = self.mean + delta * batch_count / total
        m2 = self.var * self.count + batch_var * batch_count + delta**2 * self.count * batch_count / total
        self.var = m2 / total
        self.count = total

    def normalize(self, x):
        return np.clip((x - self.mean) / np.sqrt(self.var + 1e-8), -10.0, 10.0)

    def state_dict(self):
        return {"mean": self.mean, "var": self.var, "count": self.count}

    def load_state_dict(self, state):
        self.mean, self.var, self.count = np.asarray(state["mean"]), np.asarray(state["var"]), float(state["count"])


class Agent(nn.Module):
    """MuJoCo (CleanRL ppo_continuous_action): Gaussian policy and value, separate 2x64 tanh MLPs,
    state-independent log-std."""

    def __init__(self, obs_dim, act_dim):
        super().__init__()
        self.critic = nn.Sequential(
            layer_init(nn.Linear(obs_dim, 64)),
            nn.Tanh(),
            layer_init(nn.Linear(64, 64)),
            nn.Tanh(),
            layer_init(nn.Linear(64, 1), std=1.0),
        )
        self.actor_mean = nn.Sequential(
            layer_init(nn.Linear(obs_dim, 64)),
            nn.Tanh(),
            layer_init(nn.Linear(64, 64)),
            nn.Tanh(),
            layer_init(nn.Linear(64, act_dim), std=0.01),
        )
        self.actor_logstd = nn.Parameter(torch.zeros(1, act_dim))

    def get_value(self, x):
        return self.critic(x)

    def get_action_and_value(self, x, action=None):
        mean = self.actor_mean(x)
        dist = torch.distributions.Normal(mean, self.actor_logstd.expand_as(mean).exp())
        if action is None:
            action = dist.sample()
        return action, dist.log_prob(action).sum(1), dist.entropy().sum(1), self.critic(x)


class AtariAgent(nn.Module):
    """Atari (CleanRL ppo_atari): Nature-CNN trunk shared by a categorical policy and a value head; uint8 frames in."""

    def __init__(self, num_actions):
        super().__init__()
        self.network = nature_cnn()
        self.actor = layer_init(nn.Linear(512, num_actions), std=0.01)
        self.critic = layer_init(nn.Linear(512, 1), std=1)

    def get_value(self, x):
        return self.critic(self.network(x / 255.0))

    def get_action_and_value(self, x, action=None):
        hidden = self.network(x / 255.0)
        dist = torch.distributions.Categorical(logits=self.actor(hidden))
        if action is None:
            action = dist.sample()
        return action, dist.log_prob(action), dist.entropy(), self.critic(hidden)


def train_gail(expert_obs, expert_actions, atari, args, device, run_dir, writer):
    """PPO on the GAIL reward, CleanRL's loop for both domains; returns (agent, obs_rms or None, agent steps)."""
    if atari:
        vector_env = gym.vector.AsyncVectorEnv if (os.cpu_count() or 1) > 4 else gym.vector.SyncVectorEnv
        envs = vector_env(
            [make_atari_env(args.env, training=True) for _ in range(args.num_envs)],
            autoreset_mode=gym.vector.AutoresetMode.SAME_STEP,
        )
        agent = AtariAgent(envs.single_action_space.n).to(device)
        disc = Discriminator(True, None, envs.single_action_space.n).to(device)  # GAIL
        obs_rms = None  # Atari: uint8 frames, the agent divides by 255
    else:
        envs = gym.vector.SyncVectorEnv(
            [make_mujoco_env(args.env) for _ in range(args.num_envs)], autoreset_mode=gym.vector.AutoresetMode.SAME_STEP
        )
        obs_dim, act_dim = envs.single_observation_space.shape[0], envs.single_action_space.shape[0]
        act_low, act_high = envs.single_action_space.low, envs.single_action_space.high
        agent = Agent(obs_dim, act_dim)
        disc = Discriminator(False, obs_dim, act_dim, expert_obs.mean(0), expert_obs.std(0) + 1e-6)  # GAIL
        # obs normalisation by hand (VecNormalize's), so that D sees the raw observation
        obs_rms = RunningMeanStd((obs_dim,))
    obs_shape, act_shape = envs.single_observation_space.shape, envs.single_action_space.shape
    # foreach: one call for all tensors, the same numbers as the per-tensor default, less Python per step
    optimizer = optim.Adam(agent.parameters(), lr=args.learning_rate, eps=1e-5, foreach=True)
    disc_optimizer = optim.Adam(disc.parameters(), lr=args.disc_lr)  # GAIL
    return_rms = RunningMeanStd(())  # MuJoCo: VecNormalize's reward scaling, by hand
    expert_obs_t = torch.as_tensor(expert_obs, device=device)  # GAIL
    expert_actions_t = torch.as_tensor(expert_actions, device=device)  # GAIL
    batch_size = args.num_envs * args.num_steps
    minibatch_size = batch_size // args.num_minibatches
    num_iterations = args.total_timesteps // batch_size
    first_iteration, global_step = 1, 0
    ckpt_path = os.path.join(run_dir, "checkpoint.pt")
    if args.resume and os.path.exists(ckpt_path):
        ckpt = torch.load(ckpt_path, map_location="cpu", weights_only=False)
        agent.load_state_dict(ckpt["agent"])
        disc.load_state_dict(ckpt["disc"])
        optimizer.load_state_dict(ckpt["optimizer"])
        disc_optimizer.load_state_dict(ckpt["disc_optimizer"])
        if obs_rms is not None:
            obs_rms.load_state_dict(ckpt["obs_rms"])
        return_rms.load_state_dict(ckpt["return_rms"])
        first_iteration, global_step = ckpt["iteration"] + 1, ckpt["global_step"]
        torch.set_rng_state(ckpt["torch_rng"])
        np.random.set_state(ckpt["numpy_rng"])
        print(f"resumed at iteration {first_iteration} (step {global_step:,})")

    obs_dtype = torch.uint8 if atari else torch.float32
    obs = torch.zeros((args.num_steps, args.num_envs) + obs_shape, dtype=obs_dtype, device=device)
    actions = torch.zeros(
        (args.num_steps, args.num_envs) + act_shape, dtype=torch.long if atari else torch.float32, device=device
    )
    logprobs = torch.zeros((args.num_steps, args.num_envs), device=device)
    rewards = torch.zeros((args.num_steps, args.num_envs), device=device)
    dones = torch.zeros((args.num_steps, args.num_envs), device=device)
    values = torch.zeros((args.num_steps, args.num_envs), device=device)
    # GAIL: the pairs D judges: the raw observation (MuJoCo: not normalised) and the action the env applied (clipped)
    disc_obs = torch.zeros_like(obs)
    disc_actions = torch.zeros_like(actions)

    def agent_input(raw_obs):
        return torch.as_tensor(raw_obs if atari else obs_rms.normalize(raw_obs), dtype=obs_dtype, device=device)

    # a resumed run starts fresh episodes from a new reset seed: env state is not checkpointed
    raw_obs, _ = envs.reset(seed=args.seed + first_iteration)
    if not atari and first_iteration == 1:
        obs_rms.update(raw_obs)
    next_obs = agent_input(raw_obs)
    next_disc_obs = torch.as_tensor(raw_obs, dtype=obs_dtype, device=device)  # GAIL
    next_done = torch.zeros(args.num_envs, device=device)
    # episode statistics by hand (no RecordEpisodeStatistics): on Atari the full game's score, which EpisodicLife
    # reports when the last life is lost
    ep_return, ep_length = np.zeros(args.num_envs), np.zeros(args.num_envs, np.int64)
    recent_returns, recent_accuracies = [], []
    start_time = time.time()

    for iteration in range(first_iteration, num_iterations + 1):
        frac = 1.0 - (iteration - 1.0) / num_iterations
        lrnow = frac * args.learning_rate
        optimizer.param_groups[0]["lr"] = lrnow
        # GAIL: on Atari the clip range is annealed with the learning rate, as in Baselines' Atari PPO (the paper's);
        # CleanRL keeps it fixed
        clip_coef = frac * args.clip_coef if atari else args.clip_coef

        for step in range(0, args.num_steps):
            global_step += args.num_envs
            obs[step] = next_obs
            disc_obs[step] = next_disc_obs  # GAIL
            dones[step] = next_done

            with torch.no_grad():
                action, logprob, _, value = agent.get_action_and_value(next_obs)
                values[step] = value.flatten()
            actions[step] = action
            logprobs[step] = logprob

            # MuJoCo: the env gets the action clipped to its bounds (no ClipAction wrapper), the buffer the sample
            applied_action = action.cpu().numpy() if atari else np.clip(action.numpy(), act_low, act_high)
            disc_actions[step] = torch.as_tensor(applied_action, device=device)  # GAIL: D judges the applied action
            raw_obs, true_reward, terminations, truncations, infos = envs.step(applied_action)
            done = terminations | truncations
            if not atari:
                obs_rms.update(raw_obs)
            next_obs = agent_input(raw_obs)
            next_disc_obs = torch.as_tensor(raw_obs, dtype=obs_dtype, device=device)  # GAIL
            next_done = torch.as_tensor(done, dtype=torch.float32, device=device)
            # GAIL: the true reward is only recorded, PPO learns from D's reward below
            ep_return += true_reward
            ep_length += 1
            final_info = infos.get("final_info", {})
            ended = np.flatnonzero(final_info.get("_game_return", [])) if atari else np.flatnonzero(done)
            for i in ended:
                episodic_return = final_info["game_return"][i] if atari else ep_return[i]
                writer.add_scalar("charts/episodic_return", episodic_return, global_step)
                writer.add_scalar("charts/episodic_length", ep_length[i], global_step)
                if not atari:
                    writer.add_scalar("charts/episodic_distance", final_info["x_position"][i], global_step)
                recent_returns.append(episodic_return)
                ep_return[i], ep_length[i] = 0.0, 0

        # GAIL: D takes a few minibatch steps on this rollout (disc_warmup on the first one), then gives its reward
        b_disc_obs, b_disc_actions = disc_obs.reshape((-1,) + obs_shape), disc_actions.reshape((-1,) + act_shape)
        for _ in range(args.disc_warmup if iteration == first_iteration else args.disc_steps):
            e = torch.randint(len(expert_obs_t), (args.disc_batch_size,), device=device)
            p = torch.randint(len(b_disc_obs), (args.disc_batch_size,), device=device)
            acc_e, acc_p, d_loss = disc_step(
                disc, disc_optimizer, (expert_obs_t[e], expert_actions_t[e]), (b_disc_obs[p], b_disc_actions[p]), args
            )
        writer.add_scalar("disc/accuracy_expert", acc_e, global_step)
        writer.add_scalar("disc/accuracy_policy", acc_p, global_step)
        writer.add_scalar("losses/disc_loss", d_loss, global_step)
        recent_accuracies.append((acc_e, acc_p))
        disc_reward = torch.cat(
            [gail_reward(disc, b_disc_obs[s : s + 1024], b_disc_actions[s : s + 1024]) for s in range(0, batch_size, 1024)]
        ).reshape(args.num_steps, args.num_envs)
        writer.add_scalar("charts/gail_reward", disc_reward.mean().item(), global_step)
        if atari:
            rewards[:] = disc_reward  # GAIL
        else:  # GAIL: D's reward divided by the running std of its discounted return (VecNormalize), step by step
            discounted_return = np.zeros(args.num_envs)
            for t in range(args.num_steps):
                discounted_return = discounted_return * args.gamma + disc_reward[t].numpy()
                return_rms.update(discounted_return)
                rewards[t] = torch.as_tensor(np.clip(disc_reward[t].numpy() / np.sqrt(return_rms.var + 1e-8), -10, 10))
                ends = (dones[t + 1] if t + 1 < args.num_steps else next_done).numpy() > 0
                discounted_return[ends] = 0.0

        # bootstrap value if not done; a time-limit truncation (and on Atari a lost life) ends the episode, as in Baselines
        with torch.no_grad():
            next_value = agent.get_value(next_obs).reshape(1, -1)
            advantages = torch.zeros_like(rewards)
            lastgaelam = 0
            for t in reversed(range(args.num_steps)):
                if t == args.num_steps - 1:
                    nextnonterminal = 1.0 - next_done
                    nextvalues = next_value
                else:
                    nextnonterminal = 1.0 - dones[t + 1]
                    nextvalues = values[t + 1]
                delta = rewards[t] + args.gamma * nextvalues * nextnonterminal - values[t]
                advantages[t] = lastgaelam = delta + args.gamma * args.gae_lambda * nextnonterminal * lastgaelam
            returns = advantages + values

        # flatten the batch
        b_obs = obs.reshape((-1,) + obs_shape)
        b_logprobs = logprobs.reshape(-1)
        b_actions = actions.reshape((-1,) + act_shape)
        b_advantages = advantages.reshape(-1)
        b_returns = returns.reshape(-1)
        b_values = values.reshape(-1)

        # Optimizing the policy and value network
        b_inds = np.arange(batch_size)
        clipfracs = []
        for epoch in range(args.update_epochs):
            np.random.shuffle(b_inds)
            for start in range(0, batch_size, minibatch_size):
                end = start + minibatch_size
                mb_inds = b_inds[start:end]

                _, newlogprob, entropy, newvalue = agent.get_action_and_value(b_obs[mb_inds], b_actions[mb_inds])
                logratio = newlogprob - b_logprobs[mb_inds]
                ratio = logratio.exp()

                with torch.no_grad():
                    # calculate approx_kl http://joschu.net/blog/kl-approx.html
                    old_approx_kl = (-logratio).mean()
                    approx_kl = ((ratio - 1) - logratio).mean()
                    clipfracs += [((ratio - 1.0).abs() > clip_coef).float().mean().item()]

                mb_advantages = b_advantages[mb_inds]
                mb_advantages = (mb_advantages - mb_advantages.mean()) / (mb_advantages.std() + 1e-8)

                # Policy loss
                pg_loss1 = -mb_advantages * ratio
                pg_loss2 = -mb_advantages * torch.clamp(ratio, 1 - clip_coef, 1 + clip_coef)
                pg_loss = torch.max(pg_loss1, pg_loss2).mean()

                # Value loss
                newvalue = newvalue.view(-1)
                v_loss_unclipped = (newvalue - b_returns[mb_inds]) ** 2
                v_clipped = b_values[mb_inds] + torch.clamp(
                    newvalue - b_values[mb_inds],
                    -clip_coef,
                    clip_coef,
                )
                v_loss_clipped = (v_clipped - b_returns[mb_inds]) ** 2
                v_loss_max = torch.max(v_loss_unclipped, v_loss_clipped)
                v_loss = 0.5 * v_loss_max.mean()

                entropy_loss = entropy.mean()
                loss = pg_loss - args.ent_coef * entropy_loss + v_loss * args.vf_coef

                optimizer.zero_grad()
                loss.backward()
                nn.utils.clip_grad_norm_(agent.parameters(), args.max_grad_norm)
                optimizer.step()

        y_pred, y_true = b_values.cpu().numpy(), b_returns.cpu().numpy()
        var_y = np.var(y_true)
        explained_var = np.nan if var_y == 0 else 1 - np.var(y_true - y_pred) / var_y

        sps = int((global_step - (first_iteration - 1) * batch_size) / (time.time() - start_time))
        writer.add_scalar("charts/learning_rate", optimizer.param_groups[0]["lr"], global_step)
        writer.add_scalar("losses/value_loss", v_loss.item(), global_step)
        writer.add_scalar("losses/policy_loss", pg_loss.item(), global_step)
        writer.add_scalar("losses/entropy", entropy_loss.item(), global_step)
        writer.add_scalar("losses/old_approx_kl", old_approx_kl.item(), global_step)
        writer.add_scalar("losses/approx_kl", approx_kl.item(), global_step)
        writer.add_scalar("losses/clipfrac", np.mean(clipfracs), global_step)
        writer.add_scalar("losses/explained_variance", explained_var, global_step)
        writer.add_scalar("charts/SPS", sps, global_step)
        if recent_returns:
            print(
                f"GAIL iteration {iteration:5d}/{num_iterations} step {global_step:10,d} SPS {sps:5d} | true return "
                f"{np.mean(recent_returns):8.1f} | D accuracy expert {np.mean([a for a, _ in recent_accuracies]):.2f} "
                f"policy {np.mean([b for _, b in recent_accuracies]):.2f}",
                flush=True,
            )
            recent_returns, recent_accuracies = [], []
        if iteration % args.save_every == 0 or iteration == num_iterations:
            state = {
                "agent": agent.state_dict(),
                "disc": disc.state_dict(),
                "optimizer": optimizer.state_dict(),
                "disc_optimizer": disc_optimizer.state_dict(),
                "obs_rms": None if obs_rms is None else obs_rms.state_dict(),
                "return_rms": return_rms.state_dict(),
                "iteration": iteration,
                "global_step": global_step,
                "torch_rng": torch.get_rng_state(),
                "numpy_rng": np.random.get_state(),
            }
            save_atomic(ckpt_path, lambda p: torch.save(state, p))
    envs.close()
    return agent, obs_rms, global_step


# ---- Evaluation (as the T-REX scripts: MuJoCo 5 rollouts, distance and return; Atari 30 full games) ----
def evaluate_policy(agent, obs_rms, env_id, atari, episodes, seed, device):
    env = (make_atari_env(env_id, training=False) if atari else make_mujoco_env(env_id))()
    generator = torch.Generator().manual_seed(seed)
    returns, distances = [], []
    for ep in range(episodes):
        obs, _ = env.reset(seed=seed + ep)
        done, score = False, 0.0
        while not done:
            with torch.no_grad():
                if atari:
                    logits = agent.actor(agent.network(torch.as_tensor(obs[None], device=device) / 255.0)).cpu()
                    action = int(torch.multinomial(logits.softmax(-1), 1, generator=generator))
                else:
                    mean = agent.actor_mean(torch.as_tensor(obs_rms.normalize(obs[None]), dtype=torch.float32))
                    action = (mean + agent.actor_logstd.exp() * torch.randn(mean.shape, generator=generator)).numpy()[0]
                    action = np.clip(action, env.action_space.low, env.action_space.high)
            obs, reward, terminated, truncated, info = env.step(action)
            score += reward
            done = terminated or truncated
        returns.append(score)
        if not atari:
            distances.append(float(info["x_position"]))
    env.close()
    result = {
        "episodes": episodes,
        "mean_return": float(np.mean(returns)),
        "std_return": float(np.std(returns)),
        "returns": [float(r) for r in returns],
    }
    if atari:
        result["best_episode"] = float(np.max(returns))
    else:
        result.update(mean_distance=float(np.mean(distances)), std_distance=float(np.std(distances)), distances=distances)
    return result


def main():
    env = env_from_argv(sys.argv[1:], Args.env)
    args = tyro.cli(Args, default=Args(env=env, **env_defaults(env)))
    silence_settotalmass_warning()
    try:
        run(args)
    except UserError as e:
        sys.exit(f"error: {e}")


def run(args):
    t0 = time.time()
    command = "python " + " ".join(sys.argv)
    if args.env not in gym.registry:
        raise UserError(
            f"unknown env '{args.env}'; use a MuJoCo id such as HalfCheetah-v5 or an Atari id such as BreakoutNoFrameskip-v4"
        )
    atari = is_atari(args.env)
    expert_obs, expert_actions, demo_info = (
        load_atari_demos(args.demos, args.env) if atari else load_mujoco_demos(args.demos, args.env, args.stage)
    )
    run_name = args.run_name or f"{args.env}__gail__{args.seed}__{int(time.time())}"
    run_dir = os.path.join("runs", run_name)
    if args.resume and not os.path.isdir(run_dir):
        raise UserError(f"--resume: no run folder {run_dir}; pass the --run-name of the run to continue")
    os.makedirs(run_dir, exist_ok=True)
    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    device = torch.device("cuda" if atari and torch.cuda.is_available() and args.cuda else "cpu")
    if not atari:
        torch.set_num_threads(1)  # small MLPs: one thread is fastest
    print(
        f"{args.env}: GAIL on {len(expert_actions)} demo (s, a) pairs from {demo_info['num_demos']} demos "
        f"(best return {demo_info['best_return']:.1f}); {args.total_timesteps:,} PPO steps"
    )
    writer = SummaryWriter(run_dir)
    writer.add_text("hyperparameters", "|param|value|\n|-|-|\n" + "\n".join(f"|{k}|{v}|" for k, v in vars(args).items()))
    agent, obs_rms, total_steps = train_gail(expert_obs, expert_actions, atari, args, device, run_dir, writer)
    policy_state = {"env": args.env, "agent": agent.state_dict(), "obs_rms": None if obs_rms is None else obs_rms.state_dict()}
    save_atomic(os.path.join(run_dir, "policy.pt"), lambda p: torch.save(policy_state, p))
    policy_metrics = evaluate_policy(
        agent, obs_rms, args.env, atari, args.eval_episodes, args.seed * 1000 + EVAL_SEED_OFFSET, device
    )
    writer.add_scalar("eval/mean_return", policy_metrics["mean_return"], total_steps)
    if atari:
        print(
            f"policy: score {policy_metrics['mean_return']:.1f} +- {policy_metrics['std_return']:.1f}, best "
            f"{policy_metrics['best_episode']:g} (best demo {demo_info['best_return']:g})"
        )
    else:
        print(
            f"policy: distance {policy_metrics['mean_distance']:.2f} +- {policy_metrics['std_distance']:.2f}, return "
            f"{policy_metrics['mean_return']:.1f} (best demo distance {demo_info['best_distance']:.2f})"
        )
    results = {
        "env": args.env,
        "algo": "gail",
        "seed": args.seed,
        "stage": None if atari else args.stage,
        "num_demos": demo_info["num_demos"],
        "demo_pairs": int(len(expert_actions)),
        "demos": {k: v for k, v in demo_info.items() if k != "num_demos"},
        "policy": policy_metrics,
        "total_timesteps": total_steps,
        "wall_time_s": time.time() - t0,
        "cpu_time_s": time.process_time(),  # all threads of this process: the CPU cost, however many runs shared the cores
        "command": command,
        "args": vars(args),
    }
    save_atomic(os.path.join(run_dir, "results.json"), lambda p: open(p, "w").write(json.dumps(results, indent=2)))
    writer.close()
    print(f"results: {os.path.join(run_dir, 'results.json')}")


if __name__ == "__main__":
    main()
