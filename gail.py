"""Generative Adversarial Imitation Learning (Ho & Ermon 2016), the T-REX paper's second baseline (§5.1.3, §5.2.2), on
MuJoCo and Atari (chosen from the env id), reading the T-REX scripts' demo files. Unlike T-REX and BCO it uses the
demonstrators' actions: MuJoCo all demos of the stage (§5.1.3), Atari 10 games of the checkpoint that made the best
T-REX demo (§5.2.2; gen_demos_ppo.py --rollout-from CHECKPOINT --rollout-episodes 10 makes them).

    python gail.py --env HalfCheetah-v5 --stage 1
    python gail.py --env BreakoutNoFrameskip-v4 --demos demos/BreakoutNoFrameskip-v4_gail.npz

A discriminator D(s, a) learns to tell demo pairs (1) from the policy's (0); CleanRL's PPO (ppo_continuous_action.py,
ppo_atari.py) maximises r = -log(1 - D) = softplus(logit), never negative, a bonus for staying alive (log D is never
positive: it punishes living and fails where episodes end early, a fallen Hopper or Ant).
"""

import hashlib
import json
import os
import random
import sys
import time
import warnings
import zipfile
from dataclasses import dataclass
from typing import Annotated, Optional

# speed: the frame resize is two small matmuls per step; OpenBLAS threads waking up for each one made env steps many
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
from PIL import Image  # noqa: E402
from torch.utils.tensorboard import SummaryWriter  # noqa: E402

gym.register_envs(ale_py)

REPO_DIR = os.path.dirname(os.path.abspath(__file__))
if sys.platform.startswith("linux"):  # video: MuJoCo's GL backend (its docs: MUJOCO_GL); EGL renders without a display
    os.environ.setdefault("MUJOCO_GL", "egl")
# evaluation env seeds: seed * 1000 + EVAL_SEED_OFFSET + episode, apart from training seeds
EVAL_SEED_OFFSET = 17
# worst-N demos of each stage (paper §5.1.1)
STAGES = {"HalfCheetah-v5": (9, 12, 24), "Hopper-v5": (9, 12, 18), "Ant-v5": (12, 40)}
# the same env options as gen_demos_ppo.py and trex_mujoco.py (Ant-v5 without contact forces, 27-d)
ENV_KWARGS = {"Ant-v5": {"include_cfrc_ext_in_observation": False}}
# Atari's values of the fields whose default depends on the domain (the Args defaults are MuJoCo's): OpenAI Baselines'
# PPO defaults, which the paper used (§5.1.1, §5.2.1), with 9 parallel envs (appendix D); 30 evaluation games (Table 1)
ATARI_DEFAULTS = dict(total_timesteps=10_000_000, num_envs=9, num_steps=128, learning_rate=2.5e-4, num_minibatches=4)
ATARI_DEFAULTS.update(update_epochs=4, clip_coef=0.1, ent_coef=0.01, eval_episodes=30)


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
    disc_entropy_coef: float = 1e-3
    """weight of the entropy bonus of D's output (Ho & Ermon's regulariser)"""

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
    capture_video: bool = False
    """save the first evaluation episode as an animated WebP in videos/<run_name>/"""


# ---- Env makers (the T-REX scripts' stacks) ----
def make_mujoco_env(env_id, render_mode=None):
    # video: the model's camera "track" follows the body from the side (Gymnasium's default camera stays where it starts)
    video = {"render_mode": render_mode, "camera_name": "track"} if render_mode else {}

    def thunk():
        return gym.make(env_id, **video, **ENV_KWARGS.get(env_id, {}))

    return thunk


def make_atari_env(env_id, training, render_mode=None):
    """The T-REX scripts' Atari stack (OpenAI Baselines' wrappers): NoopReset(30) -> MaxAndSkip(4) -> [EpisodicLife,
    training only] -> FireReset -> 84x84 -> stack 4. Rewards unclipped: the GAIL reward replaces them."""

    def thunk():
        env = MaxAndSkip(NoopReset(gym.make(env_id, render_mode=render_mode)))
        if training:
            env = EpisodicLife(env)
        if "FIRE" in env.unwrapped.get_action_meanings():
            env = FireReset(env)
        return FrameStackObservation(WarpFrame(env), 4)

    return thunk


def make_envs(env_id, atari, num_envs):
    """The training envs, reset in the step that ends an episode (Baselines); Atari in subprocesses given the cores."""
    vector_env = gym.vector.AsyncVectorEnv if atari and (os.cpu_count() or 1) > 4 else gym.vector.SyncVectorEnv
    thunks = [make_atari_env(env_id, training=True) if atari else make_mujoco_env(env_id) for _ in range(num_envs)]
    return vector_env(thunks, autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)


# ---- Demonstrations: (s, a) pairs ----
def load_mujoco_demos(path, env_id, stage):
    """Every (s, a) of the stage's worst-N trajectories (paper §5.1: GAIL gets all demos)."""
    data, meta = read_demo_file(path, env_id)
    check_mujoco_demos(data, meta, path, env_id, stage)
    num = STAGES[env_id][stage - 1]
    order = np.argsort(data["traj_return"], kind="stable")[:num]
    ptr = data["traj_ptr"]
    rows = np.concatenate([np.arange(ptr[i], ptr[i + 1]) for i in order])
    returns, distances = data["traj_return"][order], data["traj_distance"][order]
    info = {"num_demos": num, "best_return": float(returns.max()), "mean_return": float(returns.mean())}
    info.update(best_distance=float(distances.max()), mean_distance=float(distances.mean()))
    return data["obs"][rows], data["actions"][rows], info


def load_atari_demos(path, env_id):
    """Every (stack, action) of a replay-form file's games (its extrapolation set left out)."""
    data, meta = read_demo_file(path, env_id)
    if "actions" not in data or "episode_seed" not in data:
        raise UserError(
            f"'{path}' is not a replay-form Atari demo file (GAIL needs the demo actions); make one "
            f"with: python gen_demos_ppo.py --env {env_id} --rollout-from CHECKPOINT --rollout-episodes 10"
        )
    if problem := atari_demo_problem(data):
        raise UserError(
            f"demo file '{path}': {problem} (docs/demos.md's formats); make one with: python gen_demos_ppo.py --env {env_id}"
        )
    frames, frame_ptr = cached_replay(path, lambda: replay_all(data, meta, env_id, path))
    keep = np.flatnonzero(~data.get("episode_extrapolation", np.zeros(len(frame_ptr) - 1, bool)))
    aptr = data["episode_ptr"]
    # the stack before each action: positions 0..T-1 of each game, the first frame repeated at the start
    index = np.concatenate([np.arange(frame_ptr[i], frame_ptr[i + 1] - 1) for i in keep])
    first = np.concatenate([np.full(frame_ptr[i + 1] - 1 - frame_ptr[i], frame_ptr[i]) for i in keep])
    obs = frames[np.maximum(index[:, None] + np.arange(-3, 1), first[:, None])]
    actions = np.concatenate([data["actions"][aptr[i] : aptr[i + 1]] for i in keep]).astype(np.int64)
    scores = data["episode_return"][keep]
    return obs, actions, {"num_demos": len(keep), "best_return": float(scores.max()), "mean_return": float(scores.mean())}


def replay_all(data, meta, env_id, path):
    """Frames and per-episode frame offsets of every episode of a replay-form file, each score checked against the file's."""
    ptr, chunks, frame_ptr = data["episode_ptr"], [], [0]
    print(f"replaying {len(ptr) - 1} episodes of {path} (cached afterwards) ...", flush=True)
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


# ---- Discriminator D(s, a) and the GAIL reward ----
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
    """Logit of "this (s, a) is the demonstrator's". MuJoCo: MLP on the demo-normalised observation and the action;
    Atari: Nature-CNN trunk on the uint8 stack, the one-hot action joined after it."""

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

    def forward(self, obs, actions):
        if self.atari:
            x = torch.cat([self.trunk(obs.float() / 255.0), F.one_hot(actions.long(), self.num_actions).float()], 1)
        else:
            x = torch.cat([(obs - self.obs_mean) / self.obs_std, actions], 1)
        return self.head(x).squeeze(-1)


def gail_reward(disc, obs, actions):
    """-log(1 - D) = softplus(logit), 1024 pairs at a time: large for demo-like pairs, never negative (a bonus for staying
    alive, where log D would punish it) and never inf, however sure D is."""
    with torch.no_grad():
        return torch.cat([F.softplus(disc(o, a)) for o, a in zip(obs.split(1024), actions.split(1024))])


def disc_step(disc, optimizer, expert, policy, entropy_coef):
    """One BCE step, expert = 1, policy = 0, minus entropy_coef x the entropy of D's output (Ho & Ermon: reward D's
    uncertainty); returns both accuracies and the loss."""
    logit_e, logit_p = disc(*expert), disc(*policy)
    loss = F.binary_cross_entropy_with_logits(logit_e, torch.ones_like(logit_e)) + F.binary_cross_entropy_with_logits(
        logit_p, torch.zeros_like(logit_p)
    )
    logits = torch.cat([logit_e, logit_p])
    entropy = (F.softplus(-logits) * torch.sigmoid(logits) + F.softplus(logits) * torch.sigmoid(-logits)).mean()
    loss = loss - entropy_coef * entropy
    optimizer.zero_grad()
    loss.backward()
    optimizer.step()
    return (logit_e > 0).float().mean().item(), (logit_p < 0).float().mean().item(), loss.item()


def train_disc(disc, optimizer, expert, policy, steps, batch_size, entropy_coef):
    """steps minibatch steps of D, demo pairs against this rollout's; returns the last step's accuracies and loss."""
    for _ in range(steps):
        e = torch.randint(len(expert[0]), (batch_size,), device=policy[0].device)
        p = torch.randint(len(policy[0]), (batch_size,), device=policy[0].device)
        result = disc_step(disc, optimizer, (expert[0][e], expert[1][e]), (policy[0][p], policy[1][p]), entropy_coef)
    return result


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


def scale_rewards(reward, dones, next_done, return_rms, gamma):
    """Baselines' VecNormalize reward scaling (MuJoCo): each step's reward divided by the running std of the discounted
    return, clipped to [-10, 10]."""
    scaled = torch.zeros_like(reward)
    discounted_return = np.zeros(reward.shape[1])
    for t in range(len(reward)):
        discounted_return = discounted_return * gamma + reward[t].numpy()
        return_rms.update(discounted_return)
        scaled[t] = torch.as_tensor(np.clip(reward[t].numpy() / np.sqrt(return_rms.var + 1e-8), -10, 10))
        ends = (dones[t + 1] if t + 1 < len(reward) else next_done).numpy() > 0
        discounted_return[ends] = 0.0
    return scaled


class Agent(nn.Module):
    """MuJoCo (CleanRL ppo_continuous_action): Gaussian policy and value, separate 2x64 tanh MLPs, state-independent
    log-std."""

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


def make_nets(envs, atari, expert_obs, device):
    """The agent, D and (MuJoCo) the observation statistics, made in this order from the seeded RNG."""
    if atari:
        num_actions = envs.single_action_space.n
        return AtariAgent(num_actions).to(device), Discriminator(True, None, num_actions).to(device), None
    obs_dim, act_dim = envs.single_observation_space.shape[0], envs.single_action_space.shape[0]
    agent = Agent(obs_dim, act_dim)
    disc = Discriminator(False, obs_dim, act_dim, expert_obs.mean(0), expert_obs.std(0) + 1e-6)
    return agent, disc, RunningMeanStd((obs_dim,))  # obs_rms: VecNormalize by hand, so that D sees the raw observation


def agent_input(raw_obs, obs_rms, dtype, device):
    """The agent's input: Atari the uint8 frames, MuJoCo the observation normalised by VecNormalize's statistics."""
    return torch.as_tensor(raw_obs if obs_rms is None else obs_rms.normalize(raw_obs), dtype=dtype, device=device)


class EpisodeLog:
    """The true return and length of each finished episode (MuJoCo: its distance too; Atari: the full game's score,
    from EpisodicLife), D's numbers, and a progress line."""

    def __init__(self, num_envs, atari, writer):
        self.atari, self.writer = atari, writer
        self.ep_return, self.ep_length = np.zeros(num_envs), np.zeros(num_envs, np.int64)
        self.returns, self.accuracies = [], []

    def step(self, true_reward, done, infos, global_step):
        self.ep_return += true_reward
        self.ep_length += 1
        final_info = infos.get("final_info", {})
        ended = np.flatnonzero(final_info.get("_game_return", [])) if self.atari else np.flatnonzero(done)
        for i in ended:
            episodic_return = final_info["game_return"][i] if self.atari else self.ep_return[i]
            self.writer.add_scalar("charts/episodic_return", episodic_return, global_step)
            self.writer.add_scalar("charts/episodic_length", self.ep_length[i], global_step)
            if not self.atari:
                self.writer.add_scalar("charts/episodic_distance", final_info["x_position"][i], global_step)
            self.returns.append(episodic_return)
            self.ep_return[i], self.ep_length[i] = 0.0, 0

    def disc(self, acc_e, acc_p, loss, reward, global_step):
        self.writer.add_scalar("disc/accuracy_expert", acc_e, global_step)
        self.writer.add_scalar("disc/accuracy_policy", acc_p, global_step)
        self.writer.add_scalar("losses/disc_loss", loss, global_step)
        self.writer.add_scalar("charts/gail_reward", reward, global_step)
        self.accuracies.append((acc_e, acc_p))

    def progress(self, iteration, num_iterations, global_step, sps, times):
        if self.returns:
            accuracy_e, accuracy_p = np.mean([a for a, _ in self.accuracies]), np.mean([b for _, b in self.accuracies])
            print(
                f"GAIL iteration {iteration:5d}/{num_iterations} step {global_step:10,d} SPS {sps:5d} | true return "
                f"{np.mean(self.returns):8.1f} | D accuracy expert {accuracy_e:.2f} policy {accuracy_p:.2f} | {times}",
                flush=True,
            )
            self.returns, self.accuracies = [], []


def train_gail(expert_obs, expert_actions, atari, args, device, run_dir, writer):
    """PPO on the GAIL reward, CleanRL's loop for both domains; returns (agent, obs_rms or None, agent steps)."""
    envs = make_envs(args.env, atari, args.num_envs)  # Baselines: the T-REX scripts' env stacks
    agent, disc, obs_rms = make_nets(envs, atari, expert_obs, device)  # GAIL: D beside the agent
    optimizer = optim.Adam(agent.parameters(), lr=args.learning_rate, eps=1e-5, foreach=True)  # speed: foreach
    disc_optimizer = optim.Adam(disc.parameters(), lr=args.disc_lr)  # GAIL
    return_rms = RunningMeanStd(())  # Baselines: VecNormalize's reward scaling (MuJoCo), by hand
    expert = torch.as_tensor(expert_obs, device=device), torch.as_tensor(expert_actions, device=device)  # GAIL
    act_low, act_high = (None, None) if atari else (envs.single_action_space.low, envs.single_action_space.high)
    batch_size = args.num_envs * args.num_steps
    minibatch_size = batch_size // args.num_minibatches
    num_iterations = args.total_timesteps // batch_size
    ckpt = agent, disc, optimizer, disc_optimizer, obs_rms, return_rms  # resume: what checkpoint.pt holds
    first_iteration, global_step = load_checkpoint(os.path.join(run_dir, "checkpoint.pt"), ckpt) if args.resume else (1, 0)

    # ALGO Logic: Storage setup
    obs_dtype, act_dtype = (torch.uint8, torch.long) if atari else (torch.float32, torch.float32)  # speed: Atari integers
    obs = torch.zeros((args.num_steps, args.num_envs) + envs.single_observation_space.shape, dtype=obs_dtype).to(device)
    actions = torch.zeros((args.num_steps, args.num_envs) + envs.single_action_space.shape, dtype=act_dtype).to(device)
    logprobs = torch.zeros((args.num_steps, args.num_envs)).to(device)
    rewards = torch.zeros((args.num_steps, args.num_envs)).to(device)
    dones = torch.zeros((args.num_steps, args.num_envs)).to(device)
    values = torch.zeros((args.num_steps, args.num_envs)).to(device)
    disc_obs, disc_actions = torch.zeros_like(obs), torch.zeros_like(actions)  # GAIL: D's pairs, raw obs and applied action

    # TRY NOT TO MODIFY: start the game
    start_time = time.time()
    raw_obs, _ = envs.reset(seed=args.seed + first_iteration)  # resume: a resumed run starts fresh episodes, new seed
    if not atari and first_iteration == 1:  # Baselines: VecNormalize's observation statistics, by hand
        obs_rms.update(raw_obs)
    next_obs = agent_input(raw_obs, obs_rms, obs_dtype, device)  # Baselines: VecNormalize's observation normalisation
    next_disc_obs = torch.as_tensor(raw_obs, dtype=obs_dtype, device=device)  # GAIL
    next_done = torch.zeros(args.num_envs).to(device)
    episodes = EpisodeLog(args.num_envs, atari, writer)  # log: no RecordEpisodeStatistics, full games on Atari

    for iteration in range(first_iteration, num_iterations + 1):  # resume:
        # Annealing the rate if instructed to do so.
        frac = 1.0 - (iteration - 1.0) / num_iterations  # Baselines: always annealed (CleanRL: --anneal-lr)
        lrnow = frac * args.learning_rate
        optimizer.param_groups[0]["lr"] = lrnow
        clip_coef = frac * args.clip_coef if atari else args.clip_coef  # Baselines: Atari anneals the clip range too

        for step in range(0, args.num_steps):
            global_step += args.num_envs
            obs[step] = next_obs
            disc_obs[step] = next_disc_obs  # GAIL
            dones[step] = next_done

            # ALGO LOGIC: action logic
            with torch.no_grad():
                action, logprob, _, value = agent.get_action_and_value(next_obs)
                values[step] = value.flatten()
            actions[step] = action
            logprobs[step] = logprob

            # TRY NOT TO MODIFY: execute the game and log data.
            applied = action.cpu().numpy() if atari else np.clip(action.numpy(), act_low, act_high)  # Baselines: clipped
            disc_actions[step] = torch.as_tensor(applied, device=device)  # GAIL: D judges the applied action
            raw_obs, true_reward, terminations, truncations, infos = envs.step(applied)  # GAIL: the env's reward only logged
            next_done = np.logical_or(terminations, truncations)
            episodes.step(true_reward, next_done, infos, global_step)  # log:
            if not atari:  # Baselines: VecNormalize's observation statistics, by hand
                obs_rms.update(raw_obs)
            next_obs = agent_input(raw_obs, obs_rms, obs_dtype, device)  # Baselines: VecNormalize's observation normalisation
            next_disc_obs = torch.as_tensor(raw_obs, dtype=obs_dtype, device=device)  # GAIL
            next_done = torch.Tensor(next_done).to(device)  # Baselines: next_obs is normalised above

        # GAIL: D takes a few minibatch steps on this rollout (disc_warmup on the first one), then gives the reward
        policy = disc_obs.flatten(0, 1), disc_actions.flatten(0, 1)
        steps = args.disc_warmup if iteration == first_iteration else args.disc_steps
        acc_e, acc_p, d_loss = train_disc(
            disc, disc_optimizer, expert, policy, steps, args.disc_batch_size, args.disc_entropy_coef
        )
        rewards[:] = gail_reward(disc, *policy).view_as(rewards)
        episodes.disc(acc_e, acc_p, d_loss, rewards.mean().item(), global_step)  # log:
        if not atari:  # Baselines: VecNormalize's reward scaling, by hand
            rewards[:] = scale_rewards(rewards, dones, next_done, return_rms, args.gamma)

        # bootstrap value if not done
        with torch.no_grad():
            next_value = agent.get_value(next_obs).reshape(1, -1)
            advantages = torch.zeros_like(rewards).to(device)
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
        b_obs = obs.reshape((-1,) + envs.single_observation_space.shape)
        b_logprobs = logprobs.reshape(-1)
        b_actions = actions.reshape((-1,) + envs.single_action_space.shape)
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
                    clipfracs += [((ratio - 1.0).abs() > clip_coef).float().mean().item()]  # Baselines: clip_coef

                mb_advantages = b_advantages[mb_inds]
                # Baselines: always normalised (CleanRL: --norm-adv)
                mb_advantages = (mb_advantages - mb_advantages.mean()) / (mb_advantages.std() + 1e-8)

                # Policy loss
                pg_loss1 = -mb_advantages * ratio
                pg_loss2 = -mb_advantages * torch.clamp(ratio, 1 - clip_coef, 1 + clip_coef)  # Baselines: clip_coef
                pg_loss = torch.max(pg_loss1, pg_loss2).mean()

                # Value loss
                newvalue = newvalue.view(-1)
                v_loss_unclipped = (newvalue - b_returns[mb_inds]) ** 2  # Baselines: always clipped (CleanRL: --clip-vloss)
                v_clipped = b_values[mb_inds] + torch.clamp(
                    newvalue - b_values[mb_inds],
                    -clip_coef,  # Baselines: clip_coef
                    clip_coef,  # Baselines: clip_coef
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

        # TRY NOT TO MODIFY: record rewards for plotting purposes
        writer.add_scalar("charts/learning_rate", optimizer.param_groups[0]["lr"], global_step)
        writer.add_scalar("losses/value_loss", v_loss.item(), global_step)
        writer.add_scalar("losses/policy_loss", pg_loss.item(), global_step)
        writer.add_scalar("losses/entropy", entropy_loss.item(), global_step)
        writer.add_scalar("losses/old_approx_kl", old_approx_kl.item(), global_step)
        writer.add_scalar("losses/approx_kl", approx_kl.item(), global_step)
        writer.add_scalar("losses/clipfrac", np.mean(clipfracs), global_step)
        writer.add_scalar("losses/explained_variance", explained_var, global_step)
        sps = int((global_step - (first_iteration - 1) * batch_size) / (time.time() - start_time))  # resume: since the start
        writer.add_scalar("charts/SPS", sps, global_step)
        times = elapsed_and_left(start_time, iteration - first_iteration + 1, num_iterations - first_iteration + 1)
        episodes.progress(iteration, num_iterations, global_step, sps, times)  # log:
        if iteration % args.save_every == 0 or iteration == num_iterations:  # resume:
            save_checkpoint(os.path.join(run_dir, "checkpoint.pt"), ckpt, iteration, global_step)
    envs.close()
    return agent, obs_rms, global_step


# ---- Evaluation (as the T-REX scripts: MuJoCo 5 rollouts, distance and return; Atari 30 full games) ----
def evaluate_policy(agent, obs_rms, env_id, atari, episodes, seed, device, video_path=None):
    render_mode = "rgb_array" if video_path else None
    env = (make_atari_env(env_id, False, render_mode) if atari else make_mujoco_env(env_id, render_mode))()
    generator = torch.Generator().manual_seed(seed)
    returns, distances = [], []
    for ep in range(episodes):
        obs, _ = env.reset(seed=seed + ep)
        done, score = False, 0.0
        frames = [env.render()] if video_path and ep == 0 else None  # video: the reset frame, then one per step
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
            if frames is not None:
                frames.append(env.render())
        returns.append(score)
        if not atari:
            distances.append(float(info["x_position"]))
        if frames is not None:  # Atari: the console's 60 frames/s (ale-py's render_fps says 30), MaxAndSkip's 4 a step
            save_video(video_path, frames, 60 / 4 if atari else env.metadata["render_fps"])
    env.close()
    result = {"episodes": episodes, "mean_return": float(np.mean(returns)), "std_return": float(np.std(returns))}
    result["returns"] = [float(r) for r in returns]
    if atari:
        result["best_episode"] = float(np.max(returns))
    else:
        result.update(mean_distance=float(np.mean(distances)), std_distance=float(np.std(distances)), distances=distances)
    return result


def run(args):
    t0 = time.time()
    check_args(args)
    atari = is_atari(args.env)
    expert_obs, expert_actions, demo_info = (
        load_atari_demos(args.demos, args.env) if atari else load_mujoco_demos(args.demos, args.env, args.stage)
    )
    run_dir = make_run_dir(args.run_name or f"{args.env}__gail__{args.seed}__{int(time.time())}", args.resume)
    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    device = torch.device("cuda" if atari and torch.cuda.is_available() and args.cuda else "cpu")
    if not atari:
        torch.set_num_threads(1)  # speed: small MLPs, one thread is fastest
    print(
        f"{args.env}: GAIL on {len(expert_actions)} demo (s, a) pairs from {demo_info['num_demos']} demos "
        f"(best return {demo_info['best_return']:.1f}); {args.total_timesteps:,} PPO steps"
    )
    writer = SummaryWriter(run_dir)
    writer.add_text("hyperparameters", "|param|value|\n|-|-|\n" + "\n".join(f"|{k}|{v}|" for k, v in vars(args).items()))
    agent, obs_rms, total_steps = train_gail(expert_obs, expert_actions, atari, args, device, run_dir, writer)
    policy_state = {"env": args.env, "agent": agent.state_dict(), "obs_rms": None if obs_rms is None else obs_rms.state_dict()}
    save_atomic(os.path.join(run_dir, "policy.pt"), lambda p: torch.save(policy_state, p))
    seed = args.seed * 1000 + EVAL_SEED_OFFSET
    video_path = os.path.join("videos", os.path.basename(run_dir), "eval-episode-0.webp") if args.capture_video else None
    policy_metrics = evaluate_policy(agent, obs_rms, args.env, atari, args.eval_episodes, seed, device, video_path)
    writer.add_scalar("eval/mean_return", policy_metrics["mean_return"], total_steps)
    m, d = policy_metrics, demo_info
    if atari:
        print(f"policy: score {m['mean_return']:.1f} +- {m['std_return']:.1f}, best {m['best_episode']:g}", end=" ")
        print(f"(best demo {d['best_return']:g})")
    else:
        print(f"policy: distance {m['mean_distance']:.2f} +- {m['std_distance']:.2f}, return {m['mean_return']:.1f}", end=" ")
        print(f"(best demo distance {d['best_distance']:.2f})")
    results = {"env": args.env, "algo": "gail", "seed": args.seed, "stage": None if atari else args.stage}
    results.update(num_demos=demo_info["num_demos"], demo_pairs=int(len(expert_actions)))
    results.update(demos={k: v for k, v in demo_info.items() if k != "num_demos"}, policy=policy_metrics)
    results["total_timesteps"] = total_steps
    writer.close()
    write_results(os.path.join(run_dir, "results.json"), results, t0, args)


# ---- Atari wrappers: OpenAI Baselines' (CleanRL imports them from stable-baselines3), as the T-REX scripts ----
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


# ---- input checks, files and resume ----
def cached_replay(path, replay):
    """Frames and per-episode frame offsets of a replay-form demo file: from the cache <file>.frames.npz when it was made
    from this very file (the same SHA-1), else from replay(), then cached (written atomically; a note if it cannot be)."""
    with open(path, "rb") as f:
        digest = hashlib.sha1(f.read()).hexdigest()
    cache = os.path.splitext(path)[0] + ".frames.npz"
    if os.path.exists(cache):
        with np.load(cache, allow_pickle=False) as f:
            if str(f["source_sha1"]) == digest:
                return f["frames"], f["frame_ptr"]
    frames, frame_ptr = replay()

    def write(p):
        with open(p, "wb") as f:
            np.savez_compressed(f, frames=frames, frame_ptr=frame_ptr, source_sha1=np.asarray(digest))

    try:
        save_atomic(cache, write)
    except OSError as e:
        print(f"note: could not cache the replayed frames at {cache} ({e})")
        if os.path.exists(cache + ".tmp"):
            os.remove(cache + ".tmp")
    return frames, frame_ptr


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
    """The defaults that depend on the env, so that --help shows the values a run uses: the shipped demo file, and on
    Atari ATARI_DEFAULTS."""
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


def save_video(path, frames, fps):
    """Frames as a looping animated WebP, written by Pillow (which matplotlib installs): no video codec to install. Above
    50 frames/s every k-th frame only, since browsers show a frame of 10 ms or less for 100 ms."""
    every = -(-int(fps) // 50)
    first, *rest = [Image.fromarray(frame) for frame in frames[::every]]
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    save_atomic(path, lambda p: first.save(p, "WEBP", save_all=True, append_images=rest, duration=1000 * every / fps))


def elapsed_and_left(start_time, done, total):
    """'elapsed 0:02:05, left 1d 3:04:05': the time since start_time and, at the speed so far, the time the rest takes."""
    elapsed = time.time() - start_time
    texts = []
    for seconds in map(int, (elapsed, elapsed / max(done, 1) * (total - done))):
        days, hours, minutes = seconds // 86400, seconds // 3600 % 24, seconds // 60 % 60
        texts.append((f"{days}d " if days else "") + f"{hours}:{minutes:02d}:{seconds % 60:02d}")
    return f"elapsed {texts[0]}, left {texts[1]}"


def silence_settotalmass_warning():
    """mujoco 4 warns about Gymnasium's XML attribute 'settotalmass' on every model load and writes each
    warning to MUJOCO_LOG.TXT in the working directory; drop that one message, keep all others."""
    mujoco.set_mju_user_warning(
        lambda msg: None if "settotalmass" in msg else print(f"MuJoCo warning: {msg}", file=sys.stderr)
    )


def check_args(args):
    """Every count and size a run uses, the env and the demo file's form, before any file is written."""
    if args.env not in gym.registry:
        raise UserError(
            f"unknown env '{args.env}'; use a MuJoCo id such as HalfCheetah-v5 or an Atari id such as BreakoutNoFrameskip-v4"
        )
    counts = "num_envs num_steps num_minibatches update_epochs disc_steps disc_warmup disc_batch_size eval_episodes save_every"
    for name in counts.split():
        if getattr(args, name) < 1:
            raise UserError(f"--{name.replace('_', '-')} must be at least 1, not {getattr(args, name)}")
    rollout = args.num_envs * args.num_steps
    if args.total_timesteps < rollout:
        raise UserError(
            f"--total-timesteps must be at least one rollout, --num-envs x --num-steps = {rollout}; not {args.total_timesteps}"
        )
    if args.num_minibatches > rollout:
        raise UserError(f"--num-minibatches must be at most the {rollout} steps of a rollout, not {args.num_minibatches}")
    if os.path.isfile(args.demos) and not zipfile.is_zipfile(args.demos):
        raise UserError(
            f"'{args.demos}' is not a demo file (not an .npz archive); make one with: python gen_demos_ppo.py --env {args.env}"
        )
    if args.capture_video:
        check_renderer(
            make_atari_env(args.env, False, "rgb_array") if is_atari(args.env) else make_mujoco_env(args.env, "rgb_array")
        )


def check_renderer(make):
    """Render one frame before any work (--capture-video), so that a renderer that cannot start costs no training."""
    try:
        with warnings.catch_warnings(), make() as env:
            warnings.simplefilter("ignore")  # glfw warns before it fails
            env.reset(seed=0)
            env.render()
    except Exception as e:
        sys.unraisablehook = lambda _: None  # the half-made GL context fails again as it is freed; the run stops here
        gl = os.environ.get("MUJOCO_GL")
        raise UserError(
            f"cannot render a frame ({type(e).__name__}) with MUJOCO_GL={gl}; without a display, set MUJOCO_GL=egl"
        ) from None


def check_mujoco_demos(data, meta, path, env_id, stage):
    keys = "obs actions rewards x_position traj_ptr episode_ptr traj_checkpoint traj_return traj_distance".split()
    if missing := [k for k in keys if k not in data]:
        raise UserError(
            f"'{path}' is not a MuJoCo demo file (missing {', '.join(missing)}); "
            f"make one with: python gen_demos_ppo.py --env {env_id}"
        )
    if meta.get("env_kwargs", {}) != ENV_KWARGS.get(env_id, {}):
        raise UserError(
            f"demo file '{path}' was made with env options {meta.get('env_kwargs', {})}, this script "
            f"uses {ENV_KWARGS.get(env_id, {})}; regenerate it with: python gen_demos_ppo.py --env {env_id}"
        )
    if problem := mujoco_demo_problem(data):
        raise UserError(
            f"demo file '{path}': {problem} (docs/demos.md's format); regenerate it: python gen_demos_ppo.py --env {env_id}"
        )
    if env_id not in STAGES or not 1 <= stage <= len(STAGES[env_id]):
        raise UserError(f"{env_id} has no stage {stage} (stages: {STAGES.get(env_id, 'none')})")
    if STAGES[env_id][stage - 1] > len(data["traj_return"]):
        raise UserError(
            f"stage {stage} needs {STAGES[env_id][stage - 1]} demos, but '{path}' holds {len(data['traj_return'])}"
        )


def mujoco_demo_problem(data):
    """What is wrong with a MuJoCo demo file's arrays against docs/demos.md's table (dtype kind, shape, pointers), or None."""
    n, t = len(data["obs"]), len(data["traj_ptr"]) - 1
    spec = {"obs": ("f", 2, n), "actions": ("f", 2, n), "rewards": ("f", 1, n), "x_position": ("f", 1, n),
            "traj_ptr": ("iu", 1, t + 1), "episode_ptr": ("iu", 1, None), "traj_checkpoint": ("iu", 1, t),
            "traj_return": ("f", 1, t), "traj_distance": ("f", 1, t)}  # fmt: skip
    for key, (kinds, ndim, rows) in spec.items():
        v = data[key]
        if v.dtype.kind not in kinds or v.ndim != ndim or (rows is not None and len(v) != rows):
            kind = {"f": "float", "iu": "integer"}[kinds]
            return f"{key} is {v.dtype} {v.shape}, expected {ndim}-d {kind} with {rows or 'E+1'} rows"
    for key in ("traj_ptr", "episode_ptr"):
        ptr = data[key]
        if len(ptr) < 2 or ptr[0] != 0 or ptr[-1] != n:
            ends = f"{ptr[0]}..{ptr[-1]}" if len(ptr) else "empty"
            return f"{key} must run from 0 to {n} (the rows of obs) with at least 2 entries, it is {ends}"
        if (np.diff(ptr) <= 0).any():
            k = int(np.argmax(np.diff(ptr) <= 0)) + 1
            return f"{key} must increase, but entry {k} ({ptr[k]}) is not above entry {k - 1} ({ptr[k - 1]})"
    if not np.isin(data["traj_ptr"], data["episode_ptr"]).all():
        return "a traj_ptr entry is not an episode boundary (a trajectory is whole episodes)"
    return None


def atari_demo_problem(data):
    """What is wrong with an Atari demo file's arrays against docs/demos.md's tables (dtype, shape, pointers), or None."""
    frames = "frames" in data
    required = ("frames",) if frames else ("actions", "episode_seed")
    if missing := [k for k in (*required, "episode_ptr", "episode_return", "episode_name") if k not in data]:
        return f"not an Atari demo file (missing {', '.join(missing)})"
    n, e = len(data["frames" if frames else "actions"]), len(data["episode_ptr"]) - 1
    spec = {"episode_ptr": ("iu", e + 1), "episode_return": ("fiu", e), "episode_name": ("U", e)}
    spec |= {"frames": ("u", n)} if frames else {"actions": ("iu", n), "episode_seed": ("iu", e)}
    spec |= {k: v for k, v in {"episode_extrapolation": ("b", e), "episode_length": ("iu", e)}.items() if k in data}
    for key, (kinds, rows) in spec.items():
        v = data[key]
        if v.dtype.kind not in kinds or len(v.shape) != (3 if key == "frames" else 1) or len(v) != rows:
            kind = {"iu": "integer", "fiu": "numeric", "U": "string", "b": "bool", "u": "uint8"}[kinds]
            return f"{key} is {v.dtype} {v.shape}, expected {rows} rows of {kind}"
    if frames and (data["frames"].dtype != np.uint8 or data["frames"].shape[1:] != (84, 84)):
        return f"frames must be uint8 (N, 84, 84) preprocessed frames, got {data['frames'].dtype} {data['frames'].shape}"
    ptr, least = data["episode_ptr"], 2 if frames else 1  # frames: o_0..o_T of each episode, T >= 1
    if len(ptr) < 2 or ptr[0] != 0 or ptr[-1] != n:
        ends = f"{ptr[0]}..{ptr[-1]}" if len(ptr) else "empty"
        return f"episode_ptr must run from 0 to {n} (the rows it indexes) with at least 2 entries, it is {ends}"
    if (np.diff(ptr) < least).any():
        k = int(np.argmax(np.diff(ptr) < least)) + 1
        return f"episode_ptr must increase by at least {least}, but entry {k} ({ptr[k]}) follows {ptr[k - 1]}"
    return None


def read_demo_file(path, env_id):
    make = f"make one with: python gen_demos_ppo.py --env {env_id}"
    if not os.path.exists(path):
        raise UserError(f"demo file '{path}' not found; {make}")
    try:
        with np.load(path, allow_pickle=False) as f:
            data = {k: f[k] for k in f.files}
        meta = json.loads(str(data["meta"])) if "meta" in data else None
    except Exception as e:
        raise UserError(
            f"cannot read demo file '{path}' ({type(e).__name__}: {e}); it is corrupt or not a demo file; {make}"
        ) from None
    if not isinstance(meta, dict) or "env_id" not in meta:
        raise UserError(f"demo file '{path}' has no meta with an env_id (JSON, docs/demos.md); {make}")
    if meta.get("env_id") != env_id:
        raise UserError(
            f"demo file '{path}' was made for {meta.get('env_id')}, not {env_id}; pass --env "
            f"{meta.get('env_id')} or a demo file for {env_id}"
        )
    if bad := [k for k, v in data.items() if v.dtype.kind == "f" and not np.isfinite(v).all()]:
        raise UserError(f"demo file '{path}' has non-finite values (NaN or inf) in {', '.join(bad)}; {make}")
    return data, meta


def make_run_dir(run_name, resume):
    run_dir = os.path.join("runs", run_name)
    if resume and not os.path.isdir(run_dir):
        raise UserError(f"--resume: no run folder {run_dir}; pass the --run-name of the run to continue")
    os.makedirs(run_dir, exist_ok=True)
    return run_dir


CHECKPOINT_PARTS = ("agent", "disc", "optimizer", "disc_optimizer", "obs_rms", "return_rms")


def save_checkpoint(path, parts, iteration, global_step):
    """The state --resume continues from: the CHECKPOINT_PARTS (nets, optimizers, running statistics), the step, the RNGs."""
    state = {name: None if part is None else part.state_dict() for name, part in zip(CHECKPOINT_PARTS, parts)}
    state.update(
        iteration=iteration, global_step=global_step, torch_rng=torch.get_rng_state(), numpy_rng=np.random.get_state()
    )
    save_atomic(path, lambda p: torch.save(state, p))


def load_checkpoint(path, parts):
    """Load save_checkpoint's state into parts; returns (first iteration, global step), (1, 0) without a checkpoint."""
    if not os.path.exists(path):
        return 1, 0
    ckpt = torch.load(path, map_location="cpu", weights_only=False)
    for name, part in zip(CHECKPOINT_PARTS, parts):
        if part is not None:
            part.load_state_dict(ckpt[name])
    torch.set_rng_state(ckpt["torch_rng"])
    np.random.set_state(ckpt["numpy_rng"])
    print(f"resumed at iteration {ckpt['iteration'] + 1} (step {ckpt['global_step']:,})")
    return ckpt["iteration"] + 1, ckpt["global_step"]


def write_results(path, results, t0, args):
    results.update(wall_time_s=time.time() - t0, cpu_time_s=time.process_time())  # cpu: all threads of this process
    with open(args.demos, "rb") as f:  # the demo file's data, together with its meta.command
        results.update(demos_sha256=hashlib.sha256(f.read()).hexdigest())
    results.update(command="python " + " ".join(sys.argv), args=vars(args))
    save_atomic(path, lambda p: open(p, "w").write(json.dumps(results, indent=2)))
    print(f"results: {path}")


def main():
    env = env_from_argv(sys.argv[1:], Args.env)
    args = tyro.cli(Args, default=Args(env=env, **env_defaults(env)))
    silence_settotalmass_warning()
    try:
        run(args)
    except UserError as e:
        sys.exit(f"error: {e}")


if __name__ == "__main__":
    main()
