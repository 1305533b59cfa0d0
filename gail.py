"""Generative Adversarial Imitation Learning (Ho & Ermon 2016), the T-REX paper's second baseline (§5),
on MuJoCo and Atari (chosen from the env id), reading the same demo files as the T-REX scripts. Unlike
T-REX and BCO it uses the demonstrators' actions.

    python gail.py --env HalfCheetah-v5 --stage 1
    python gail.py --env BreakoutNoFrameskip-v4 --demos demos/BreakoutNoFrameskip-v4_gail.npz

A discriminator D(s, a) learns to tell demo pairs (label 1) from the policy's (label 0); PPO maximises
r = -log(1 - D(s, a)) = softplus(logit), computed stably (SPEC §5: the log D form fails with early
termination). Demos as the paper: MuJoCo all demos of the stage; Atari 10 games of the checkpoint that
made the best T-REX demo (gen_demos_ppo.py --rollout-from CHECKPOINT --rollout-episodes 10).
"""
import hashlib
import json
import os
import random
import sys
import time
from dataclasses import dataclass
from typing import Annotated, Literal, Optional

# The frame resize is two small matmuls per step; OpenBLAS threads waking for each made env steps
# 20x slower on a busy 2-core machine. Set before numpy loads.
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

STAGES = {"HalfCheetah-v5": (9, 12, 24), "Hopper-v5": (9, 12, 18), "Ant-v5": (12, 40)}
# the same env options as gen_demos_ppo.py and trex_mujoco.py (Ant-v5 without contact forces, 27-d)
ENV_KWARGS = {"Ant-v5": {"include_cfrc_ext_in_observation": False}}
# the T-REX scripts' PPO settings per domain (SPEC §2, §3)
PPO_DEFAULTS = {
    "mujoco": {"total_timesteps": 1_000_000, "num_envs": 1, "num_steps": 2048, "learning_rate": 3e-4,
               "num_minibatches": 32, "update_epochs": 10, "clip_coef": 0.2, "ent_coef": 0.0, "eval_episodes": 5},
    "atari": {"total_timesteps": 10_000_000, "num_envs": 9, "num_steps": 128, "learning_rate": 2.5e-4,
              "num_minibatches": 4, "update_epochs": 4, "clip_coef": 0.1, "ent_coef": 0.01, "eval_episodes": 30},
}


@dataclass
class Args:
    env: Annotated[str, tyro.conf.arg(aliases=["--env-id"])] = "HalfCheetah-v5"
    """MuJoCo id (HalfCheetah-v5, ...) or Atari id (BreakoutNoFrameskip-v4, ...)"""
    stage: int = 1
    """MuJoCo: paper stage; GAIL imitates all of its worst-N demos (paper §5.1)"""
    demos: Optional[str] = None
    """demo file; None: MuJoCo demos/<env>.npz, Atari demos/<env>_gail.npz (10 games of one checkpoint)"""
    seed: int = 1
    """seed of everything"""

    # discriminator
    disc_lr: float = 3e-4
    """Adam learning rate of D"""
    disc_steps: int = 5
    """D minibatch steps per PPO update"""
    disc_warmup: int = 100
    """D minibatch steps on the first rollout, before the first PPO update"""
    disc_batch_size: int = 128
    """expert and policy pairs per D step (each)"""
    disc_reg: Literal["entropy", "gp"] = "entropy"
    """D regularisation: entropy bonus of D's output (Ho & Ermon) or gradient penalty on interpolates"""
    disc_reg_coef: Optional[float] = None
    """its weight; None: 1e-3 (entropy) / 10 (gp)"""

    # PPO generator; None: the domain's value in PPO_DEFAULTS (MuJoCo / Atari)
    total_timesteps: Optional[int] = None
    """PPO agent steps (1M / 10M)"""
    num_envs: Optional[int] = None
    """parallel envs (1 / 9)"""
    num_steps: Optional[int] = None
    """steps per env per rollout (2048 / 128)"""
    learning_rate: Optional[float] = None
    """Adam learning rate, linearly annealed to 0 (3e-4 / 2.5e-4)"""
    gamma: float = 0.99
    """discount"""
    gae_lambda: float = 0.95
    """GAE lambda"""
    num_minibatches: Optional[int] = None
    """minibatches per epoch (32 / 4)"""
    update_epochs: Optional[int] = None
    """epochs per update (10 / 4)"""
    clip_coef: Optional[float] = None
    """PPO clip range (0.2 / 0.1, annealed on Atari)"""
    ent_coef: Optional[float] = None
    """entropy bonus (0 / 0.01)"""
    vf_coef: float = 0.5
    """value loss weight"""
    max_grad_norm: float = 0.5
    """gradient clipping"""

    eval_episodes: Optional[int] = None
    """stochastic evaluation episodes (5 / 30 full games), as the T-REX scripts"""
    run_name: Optional[str] = None
    """folder under runs/; None: <env>__gail__<seed>__<unix time>"""
    save_every: int = 10
    """PPO updates between resume checkpoints"""
    resume: bool = False
    """continue the run in runs/<run_name> from its last checkpoint"""
    cuda: bool = True
    """Atari: use the GPU when there is one"""


class UserError(Exception):
    """Bad input: reported as one line, non-zero exit."""


def save_atomic(path, save_fn):
    tmp = path + ".tmp"
    save_fn(tmp)
    os.replace(tmp, path)


def silence_settotalmass_warning():
    mujoco.set_mju_user_warning(lambda msg: None if "settotalmass" in msg else print(f"MuJoCo warning: {msg}", file=sys.stderr))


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
    """SPEC §3: NoopReset(30) -> MaxAndSkip(4) -> [EpisodicLife, training only] -> FireReset -> 84x84 -> stack 4."""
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
        raise UserError(f"cannot read demo file '{path}' ({type(e).__name__}: {e}); it is corrupt or not a demo "
                        f"file; {make}") from None
    if meta.get("env_id") != env_id:
        raise UserError(f"demo file '{path}' was made for {meta.get('env_id')}, not {env_id}; pass --env "
                        f"{meta.get('env_id')} or a demo file for {env_id}")
    return data, meta


def load_mujoco_demos(path, env_id, stage):
    """Every (s, a) of the stage's worst-N trajectories (paper §5.1: GAIL gets all demos)."""
    data, meta = read_demo_file(path, env_id)
    missing = [k for k in ("obs", "actions", "traj_ptr", "traj_return", "traj_distance") if k not in data]
    if missing:
        raise UserError(f"'{path}' is not a MuJoCo demo file (missing {', '.join(missing)})")
    if meta.get("env_kwargs", {}) != ENV_KWARGS.get(env_id, {}):
        raise UserError(f"demo file '{path}' was made with env options {meta.get('env_kwargs', {})}, this script "
                        f"uses {ENV_KWARGS.get(env_id, {})}; regenerate it with: python gen_demos_ppo.py --env {env_id}")
    if env_id not in STAGES or not 1 <= stage <= len(STAGES[env_id]):
        raise UserError(f"{env_id} has no stage {stage} (stages: {STAGES.get(env_id, 'none')})")
    num = STAGES[env_id][stage - 1]
    order = np.argsort(data["traj_return"], kind="stable")[:num]
    if num > len(data["traj_return"]):
        raise UserError(f"stage {stage} needs {num} demos, but '{path}' holds {len(data['traj_return'])}")
    ptr = data["traj_ptr"]
    rows = np.concatenate([np.arange(ptr[i], ptr[i + 1]) for i in order])
    info = {"num_demos": num, "best_return": float(data["traj_return"][order].max()),
            "mean_return": float(data["traj_return"][order].mean()),
            "best_distance": float(data["traj_distance"][order].max()),
            "mean_distance": float(data["traj_distance"][order].mean())}
    return data["obs"][rows], data["actions"][rows], info


def load_atari_demos(path, env_id):
    """Every (stack, action) of a replay-form file's games (its extrapolation set left out)."""
    data, meta = read_demo_file(path, env_id)
    if "actions" not in data or "episode_seed" not in data:
        raise UserError(f"'{path}' is not a replay-form Atari demo file (GAIL needs the demo actions); make one "
                        f"with: python gen_demos_ppo.py --env {env_id} --rollout-from CHECKPOINT --rollout-episodes 10")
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
    actions = np.concatenate([data["actions"][aptr[i]:aptr[i + 1]] for i in keep]).astype(np.int64)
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
        for action in data["actions"][ptr[i]:ptr[i + 1]]:
            obs, reward, terminated, truncated, _ = env.step(int(action))
            frames.append(obs[-1])
            score += reward
            if terminated or truncated:
                break
        env.close()
        if score != data["episode_return"][i] or len(frames) != ptr[i + 1] - ptr[i] + 1:
            raise UserError(f"replay of episode {data['episode_name'][i]} in '{path}' gave score {score:g}, the file "
                            f"says {data['episode_return'][i]:g} (made with ale-py {meta.get('versions', {}).get('ale_py', '?')}, "
                            f"this is ale-py {ale_py.__version__}); regenerate it with gen_demos_ppo.py")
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
        layer_init(nn.Conv2d(4, 32, 8, stride=4)), nn.ReLU(),
        layer_init(nn.Conv2d(32, 64, 4, stride=2)), nn.ReLU(),
        layer_init(nn.Conv2d(64, 64, 3, stride=1)), nn.ReLU(),
        nn.Flatten(), layer_init(nn.Linear(64 * 7 * 7, 512)), nn.ReLU(),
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
            self.head = nn.Sequential(nn.Linear(obs_dim + num_actions, 100), nn.Tanh(), nn.Linear(100, 100), nn.Tanh(),
                                      nn.Linear(100, 1))

    def features(self, obs, actions):
        if self.atari:
            return torch.cat([self.trunk(obs.float() / 255.0), F.one_hot(actions.long(), self.num_actions).float()], 1)
        return torch.cat([(obs - self.obs_mean) / self.obs_std, actions], 1)

    def forward(self, obs, actions):
        return self.head(self.features(obs, actions)).squeeze(-1)


def gail_reward(disc, obs, actions):
    """-log(1 - D) = softplus(logit): large for demo-like pairs, never -inf (SPEC §5)."""
    with torch.no_grad():
        return F.softplus(disc(obs, actions))


def disc_step(disc, optimizer, expert, policy, args):
    """One BCE step, expert = 1, policy = 0, plus the chosen regulariser; returns both accuracies."""
    logit_e, logit_p = disc(*expert), disc(*policy)
    loss = F.binary_cross_entropy_with_logits(logit_e, torch.ones_like(logit_e)) + \
        F.binary_cross_entropy_with_logits(logit_p, torch.zeros_like(logit_p))
    if args.disc_reg == "entropy":  # Ho & Ermon: reward D's uncertainty
        logits = torch.cat([logit_e, logit_p])
        entropy = (F.softplus(-logits) * torch.sigmoid(logits) + F.softplus(logits) * torch.sigmoid(-logits)).mean()
        loss = loss - args.disc_reg_coef * entropy
    else:  # gradient penalty on interpolated features (WGAN-GP style, on D's head)
        with torch.no_grad():
            fe, fp = disc.features(*expert), disc.features(*policy)
        eps = torch.rand(len(fe), 1, device=fe.device)
        mix = (eps * fe + (1 - eps) * fp).requires_grad_(True)
        grad = torch.autograd.grad(disc.head(mix).sum(), mix, create_graph=True)[0]
        loss = loss + args.disc_reg_coef * ((grad.norm(dim=1) - 1) ** 2).mean()
    optimizer.zero_grad()
    loss.backward()
    optimizer.step()
    return (logit_e > 0).float().mean().item(), (logit_p < 0).float().mean().item(), loss.item()


# ---- PPO generator (the T-REX scripts' PPO) ----
class RunningMeanStd:
    """Running mean and variance (parallel algorithm), as Baselines' VecNormalize keeps them."""

    def __init__(self, shape=()):
        self.mean = np.zeros(shape, np.float64)
        self.var = np.ones(shape, np.float64)
        self.count = 1e-4

    def update(self, x):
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


class MujocoAgent(nn.Module):
    """Gaussian policy and value, separate 2x64 tanh MLPs, state-independent log-std."""

    def __init__(self, obs_dim, act_dim):
        super().__init__()
        self.critic = nn.Sequential(layer_init(nn.Linear(obs_dim, 64)), nn.Tanh(), layer_init(nn.Linear(64, 64)), nn.Tanh(),
                                    layer_init(nn.Linear(64, 1), std=1.0))
        self.actor_mean = nn.Sequential(layer_init(nn.Linear(obs_dim, 64)), nn.Tanh(), layer_init(nn.Linear(64, 64)),
                                        nn.Tanh(), layer_init(nn.Linear(64, act_dim), std=0.01))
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
    """Nature-CNN trunk shared by a categorical policy and a value head; uint8 frames in."""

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


def compute_gae(rew_buf, val_buf, done_buf, next_value, next_done, gamma, gae_lambda):
    """GAE; time-limit truncation (and on Atari a lost life) ends the episode, as in Baselines."""
    num_steps = rew_buf.shape[0]
    advantages = torch.zeros_like(rew_buf)
    lastgaelam = 0
    for t in reversed(range(num_steps)):
        next_nonterminal = 1.0 - (next_done if t == num_steps - 1 else done_buf[t + 1])
        next_values = next_value if t == num_steps - 1 else val_buf[t + 1]
        delta = rew_buf[t] + gamma * next_values * next_nonterminal - val_buf[t]
        advantages[t] = lastgaelam = delta + gamma * gae_lambda * next_nonterminal * lastgaelam
    return advantages, advantages + val_buf


def ppo_update(agent, optimizer, batch, args, clip_coef, writer, global_step):
    """Clipped-surrogate PPO with clipped value loss over shuffled minibatches of one rollout."""
    b_obs, b_act, b_logp, b_adv, b_ret, b_val = batch
    batch_size = len(b_logp)
    minibatch_size = batch_size // args.num_minibatches
    b_inds = np.arange(batch_size)
    for _ in range(args.update_epochs):
        np.random.shuffle(b_inds)
        for start in range(0, batch_size, minibatch_size):
            mb = b_inds[start:start + minibatch_size]
            _, newlogp, entropy, newvalue = agent.get_action_and_value(b_obs[mb], b_act[mb])
            logratio = newlogp - b_logp[mb]
            ratio = logratio.exp()
            with torch.no_grad():
                approx_kl = ((ratio - 1) - logratio).mean()
            mb_adv = (b_adv[mb] - b_adv[mb].mean()) / (b_adv[mb].std() + 1e-8)
            pg_loss = torch.max(-mb_adv * ratio, -mb_adv * torch.clamp(ratio, 1 - clip_coef, 1 + clip_coef)).mean()
            v_unclipped = (newvalue.flatten() - b_ret[mb]) ** 2
            v_clipped = b_val[mb] + torch.clamp(newvalue.flatten() - b_val[mb], -clip_coef, clip_coef)
            v_loss = 0.5 * torch.max(v_unclipped, (v_clipped - b_ret[mb]) ** 2).mean()
            entropy_loss = entropy.mean()
            loss = pg_loss - args.ent_coef * entropy_loss + args.vf_coef * v_loss
            optimizer.zero_grad()
            loss.backward()
            nn.utils.clip_grad_norm_(agent.parameters(), args.max_grad_norm)
            optimizer.step()
    writer.add_scalar("losses/value_loss", v_loss.item(), global_step)
    writer.add_scalar("losses/policy_loss", pg_loss.item(), global_step)
    writer.add_scalar("losses/entropy", entropy_loss.item(), global_step)
    writer.add_scalar("losses/approx_kl", approx_kl.item(), global_step)


def train_gail(expert_obs, expert_act, atari, args, device, run_dir, writer):
    if atari:
        vector_env = gym.vector.AsyncVectorEnv if (os.cpu_count() or 1) > 4 else gym.vector.SyncVectorEnv
        envs = vector_env([make_atari_env(args.env, training=True) for _ in range(args.num_envs)],
                          autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)
        num_actions = envs.single_action_space.n
        agent = AtariAgent(num_actions).to(device)
        disc = Discriminator(True, None, num_actions).to(device)
        obs_shape, act_shape, act_dtype = (4, 84, 84), (), torch.long
    else:
        envs = gym.vector.SyncVectorEnv([make_mujoco_env(args.env) for _ in range(args.num_envs)],
                                        autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)
        obs_dim, act_dim = envs.single_observation_space.shape[0], envs.single_action_space.shape[0]
        act_low, act_high = envs.single_action_space.low, envs.single_action_space.high
        agent = MujocoAgent(obs_dim, act_dim)
        disc = Discriminator(False, obs_dim, act_dim, expert_obs.mean(0), expert_obs.std(0) + 1e-6)
        obs_shape, act_shape, act_dtype = (obs_dim,), (act_dim,), torch.float32
    optimizer = optim.Adam(agent.parameters(), lr=args.learning_rate, eps=1e-5)
    disc_optimizer = optim.Adam(disc.parameters(), lr=args.disc_lr)
    obs_rms, return_rms = RunningMeanStd(() if atari else obs_shape), RunningMeanStd(())  # MuJoCo only (VecNormalize)
    expert_obs_t = torch.as_tensor(expert_obs, device=device)
    expert_act_t = torch.as_tensor(expert_act, device=device)
    batch_size = args.num_envs * args.num_steps
    num_updates = args.total_timesteps // batch_size
    first_update, global_step = 1, 0
    ckpt_path = os.path.join(run_dir, "gail_checkpoint.pt")
    if args.resume and os.path.exists(ckpt_path):
        ckpt = torch.load(ckpt_path, map_location="cpu", weights_only=False)
        agent.load_state_dict(ckpt["agent"])
        disc.load_state_dict(ckpt["disc"])
        optimizer.load_state_dict(ckpt["optimizer"])
        disc_optimizer.load_state_dict(ckpt["disc_optimizer"])
        obs_rms.load_state_dict(ckpt["obs_rms"])
        return_rms.load_state_dict(ckpt["return_rms"])
        first_update, global_step = ckpt["update"] + 1, ckpt["global_step"]
        torch.set_rng_state(ckpt["torch_rng"])
        np.random.set_state(ckpt["numpy_rng"])
        print(f"resumed at update {first_update} (step {global_step:,})")

    # raw observations (what D sees) and the agent's inputs (normalised on MuJoCo)
    raw_buf = torch.zeros((args.num_steps, args.num_envs, *obs_shape), dtype=torch.uint8 if atari else torch.float32, device=device)
    obs_buf = torch.zeros_like(raw_buf)
    act_buf = torch.zeros((args.num_steps, args.num_envs, *act_shape), dtype=act_dtype, device=device)
    applied_buf = torch.zeros_like(act_buf)  # what D judges: the action the env applied (MuJoCo: clipped)
    logp_buf, rew_buf, done_buf, val_buf = (torch.zeros((args.num_steps, args.num_envs), device=device) for _ in range(4))
    raw_obs, _ = envs.reset(seed=args.seed + first_update)
    if not atari and first_update == 1:
        obs_rms.update(raw_obs)

    def agent_input(raw):
        return torch.as_tensor(raw if atari else obs_rms.normalize(raw), dtype=raw_buf.dtype, device=device)

    next_obs, next_raw = agent_input(raw_obs), torch.as_tensor(raw_obs, dtype=raw_buf.dtype, device=device)
    next_done = torch.zeros(args.num_envs, device=device)
    ep_true, ep_gail, ep_length = np.zeros(args.num_envs), np.zeros(args.num_envs), np.zeros(args.num_envs, np.int64)
    recent_true, recent_acc = [], []
    start_time = time.time()

    for update in range(first_update, num_updates + 1):
        frac = 1.0 - (update - 1.0) / num_updates
        optimizer.param_groups[0]["lr"] = frac * args.learning_rate
        for step in range(args.num_steps):
            global_step += args.num_envs
            obs_buf[step], raw_buf[step], done_buf[step] = next_obs, next_raw, next_done
            with torch.no_grad():
                action, logprob, _, value = agent.get_action_and_value(next_obs)
            val_buf[step], act_buf[step], logp_buf[step] = value.flatten(), action, logprob
            applied = action.cpu().numpy() if atari else np.clip(action.numpy(), act_low, act_high)
            applied_buf[step] = torch.as_tensor(applied, device=device)
            raw_obs, true_reward, terminated, truncated, infos = envs.step(applied)
            done = terminated | truncated
            if not atari:
                obs_rms.update(raw_obs)
            next_obs, next_raw = agent_input(raw_obs), torch.as_tensor(raw_obs, dtype=raw_buf.dtype, device=device)
            next_done = torch.as_tensor(done, dtype=torch.float32, device=device)
            ep_true += true_reward
            ep_length += 1
            final = infos.get("final_info", {})
            ended = np.flatnonzero(final.get("_game_return", [])) if atari else np.flatnonzero(done)
            for i in ended:
                true_return = final["game_return"][i] if atari else ep_true[i]
                writer.add_scalar("charts/episodic_return", true_return, global_step)
                writer.add_scalar("charts/episodic_length", ep_length[i], global_step)
                if not atari:
                    writer.add_scalar("charts/episodic_distance", final["x_position"][i], global_step)
                recent_true.append(true_return)
                ep_true[i], ep_length[i] = 0.0, 0

        # discriminator: a few steps per update (many on the first rollout), then the GAIL reward
        flat_raw, flat_act = raw_buf.reshape(-1, *obs_shape), applied_buf.reshape(-1, *act_shape)
        for _ in range(args.disc_warmup if update == first_update else args.disc_steps):
            e = torch.randint(len(expert_obs_t), (args.disc_batch_size,), device=device)
            p = torch.randint(len(flat_raw), (args.disc_batch_size,), device=device)
            acc_e, acc_p, d_loss = disc_step(disc, disc_optimizer, (expert_obs_t[e], expert_act_t[e]),
                                             (flat_raw[p], flat_act[p]), args)
        writer.add_scalar("disc/accuracy_expert", acc_e, global_step)
        writer.add_scalar("disc/accuracy_policy", acc_p, global_step)
        writer.add_scalar("losses/disc_loss", d_loss, global_step)
        recent_acc.append((acc_e, acc_p))
        reward = torch.cat([gail_reward(disc, flat_raw[s:s + 1024], flat_act[s:s + 1024])
                            for s in range(0, len(flat_raw), 1024)]).reshape(args.num_steps, args.num_envs)
        writer.add_scalar("charts/gail_reward", reward.mean().item(), global_step)
        if atari:
            rew_buf[:] = reward
        else:  # reward normalisation by the running std of the discounted return (VecNormalize), step by step
            discounted = np.zeros(args.num_envs)
            for t in range(args.num_steps):
                discounted = discounted * args.gamma + reward[t].numpy()
                return_rms.update(discounted)
                rew_buf[t] = torch.as_tensor(np.clip(reward[t].numpy() / np.sqrt(return_rms.var + 1e-8), -10, 10))
                ends = (done_buf[t + 1] if t + 1 < args.num_steps else next_done).numpy() > 0
                discounted[ends] = 0.0

        with torch.no_grad():
            next_value = agent.get_value(next_obs).flatten()
            advantages, returns = compute_gae(rew_buf, val_buf, done_buf, next_value, next_done, args.gamma, args.gae_lambda)
        batch = (obs_buf.reshape(-1, *obs_shape), act_buf.reshape(-1, *act_shape), logp_buf.reshape(-1),
                 advantages.reshape(-1), returns.reshape(-1), val_buf.reshape(-1))
        ppo_update(agent, optimizer, batch, args, frac * args.clip_coef if atari else args.clip_coef, writer, global_step)
        sps = int((global_step - (first_update - 1) * batch_size) / (time.time() - start_time))
        writer.add_scalar("charts/SPS", sps, global_step)
        if recent_true:
            print(f"GAIL update {update:5d}/{num_updates} step {global_step:10,d} SPS {sps:5d} | true return "
                  f"{np.mean(recent_true):8.1f} | D accuracy expert {np.mean([a for a, _ in recent_acc]):.2f} policy "
                  f"{np.mean([b for _, b in recent_acc]):.2f}", flush=True)
            recent_true, recent_acc = [], []
        if update % args.save_every == 0 or update == num_updates:
            state = {"agent": agent.state_dict(), "disc": disc.state_dict(), "optimizer": optimizer.state_dict(),
                     "disc_optimizer": disc_optimizer.state_dict(), "obs_rms": obs_rms.state_dict(),
                     "return_rms": return_rms.state_dict(), "update": update, "global_step": global_step,
                     "torch_rng": torch.get_rng_state(), "numpy_rng": np.random.get_state()}
            save_atomic(ckpt_path, lambda p: torch.save(state, p))
    envs.close()
    return agent, disc, obs_rms, global_step


# ---- Evaluation (as the T-REX scripts: MuJoCo 5 rollouts, distance and return; Atari 30 full games) ----
def evaluate(agent, obs_rms, env_id, atari, episodes, seed, device):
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
    result = {"episodes": episodes, "mean_return": float(np.mean(returns)), "std_return": float(np.std(returns)),
              "returns": [float(r) for r in returns]}
    if atari:
        result["best_episode"] = float(np.max(returns))
    else:
        result.update(mean_distance=float(np.mean(distances)), std_distance=float(np.std(distances)), distances=distances)
    return result


def main():
    args = tyro.cli(Args)
    silence_settotalmass_warning()
    try:
        run(args)
    except UserError as e:
        sys.exit(f"error: {e}")


def run(args):
    t0 = time.time()
    command = "python " + " ".join(sys.argv)
    if args.env not in gym.registry:
        raise UserError(f"unknown env '{args.env}'; use a MuJoCo id such as HalfCheetah-v5 or an Atari id such as "
                        f"BreakoutNoFrameskip-v4")
    atari = "ale_py" in str(gym.spec(args.env).entry_point)
    for name, value in PPO_DEFAULTS["atari" if atari else "mujoco"].items():
        if getattr(args, name) is None:
            setattr(args, name, value)
    if args.disc_reg_coef is None:
        args.disc_reg_coef = 1e-3 if args.disc_reg == "entropy" else 10.0
    shipped = os.path.join(os.path.dirname(os.path.abspath(__file__)), "demos", f"{args.env}{'_gail' if atari else ''}.npz")
    demo_path = args.demos or shipped
    expert_obs, expert_act, demo_info = (load_atari_demos(demo_path, args.env) if atari
                                         else load_mujoco_demos(demo_path, args.env, args.stage))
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
        torch.set_num_threads(1)
    print(f"{args.env}: GAIL on {len(expert_act)} demo (s, a) pairs from {demo_info['num_demos']} demos "
          f"(best return {demo_info['best_return']:.1f}); {args.total_timesteps:,} PPO steps")
    writer = SummaryWriter(run_dir)
    writer.add_text("hyperparameters", "|param|value|\n|-|-|\n" + "\n".join(f"|{k}|{v}|" for k, v in vars(args).items()))
    agent, disc, obs_rms, total_steps = train_gail(expert_obs, expert_act, atari, args, device, run_dir, writer)
    save_atomic(os.path.join(run_dir, "policy.pt"), lambda p: torch.save(
        {"env": args.env, "agent": agent.state_dict(), "disc": disc.state_dict(), "obs_rms": obs_rms.state_dict()}, p))
    policy_metrics = evaluate(agent, obs_rms, args.env, atari, args.eval_episodes, args.seed * 1000 + 17, device)
    writer.add_scalar("eval/mean_return", policy_metrics["mean_return"], total_steps)
    if atari:
        print(f"policy: score {policy_metrics['mean_return']:.1f} +- {policy_metrics['std_return']:.1f}, best "
              f"{policy_metrics['best_episode']:g} (best demo {demo_info['best_return']:g})")
    else:
        print(f"policy: distance {policy_metrics['mean_distance']:.2f} +- {policy_metrics['std_distance']:.2f}, return "
              f"{policy_metrics['mean_return']:.1f} (best demo distance {demo_info['best_distance']:.2f})")
    results = {
        "env": args.env, "algo": "gail", "seed": args.seed, "stage": None if atari else args.stage,
        "num_demos": demo_info["num_demos"], "demo_pairs": int(len(expert_act)),
        "demos": {k: v for k, v in demo_info.items() if k != "num_demos"}, "policy": policy_metrics,
        "total_timesteps": total_steps, "wall_time_s": time.time() - t0, "command": command, "args": vars(args),
    }
    save_atomic(os.path.join(run_dir, "results.json"), lambda p: open(p, "w").write(json.dumps(results, indent=2)))
    writer.close()
    print(f"results: {os.path.join(run_dir, 'results.json')}")


if __name__ == "__main__":
    main()
