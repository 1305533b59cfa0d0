"""Ranked, suboptimal demonstrations made the way the T-REX paper made them (Brown et al. 2019, §5.1, §5.2, App. F).

PPO learns the env's true reward; its policy at checkpoints of rising quality plays the demos. The PPO is CleanRL's
(ppo_continuous_action.py / ppo_atari.py) inline in `train`; its lines that differ from CleanRL's are marked "# demos:",
"# Baselines:" (the authors' PPO settings), "# resume:", "# speed:" or "# log:". The file format: docs/demos.md.

    python gen_demos_ppo.py --env Hopper-v5               # MuJoCo: update 1, then every 5 updates; >= 1000 steps each
    python gen_demos_ppo.py --env BreakoutNoFrameskip-v4  # Atari: a game at updates 50..600, then the extrapolation set
    python gen_demos_ppo.py --env BreakoutNoFrameskip-v4 --rollout-from runs/RUN/checkpoints/update_00350.pt  # GAIL's
    python gen_demos_ppo.py --env QbertNoFrameskip-v4 --agc-dir atari_v1  # human demos, Atari Grand Challenge (App. F)
"""

import json
import os
import pickle
import random
import sys
import time
import warnings
from dataclasses import dataclass, field
from typing import Annotated, Optional

# The frame resize is two small matmuls per step; OpenBLAS threads waking for each can make env steps
# many times slower when the cores are busy. Set before numpy loads.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import ale_py  # noqa: E402
import gymnasium as gym  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
import torch.nn as nn  # noqa: E402
import torch.optim as optim  # noqa: E402
import tyro  # noqa: E402
from gymnasium.wrappers import FrameStackObservation  # noqa: E402
from PIL import Image  # noqa: E402
from torch.utils.tensorboard import SummaryWriter  # noqa: E402

gym.register_envs(ale_py)

# MuJoCo: (updates between checkpoints, checkpoints) per env, else (5, 40). The paper's stages (§5.1) then have best
# demos within 2x of its App. B distances, and later checkpoints give better trajectories for extrapolation.
SCHEDULES = {"HalfCheetah-v5": (5, 50), "Hopper-v5": (5, 40), "Ant-v5": (10, 48)}
# Env options that differ from Gymnasium's: Ant-v5 without its 78 contact forces (27-d, as Ant-v4): PPO learns faster
# and the demo file fits the size budget. The demo file records them, and the other scripts make the same env.
ENV_KWARGS = {"Ant-v5": {"include_cfrc_ext_in_observation": False}}
FORMAT_VERSION = 1
ATARI_STACK = "NoopReset(30), MaxAndSkip(4), FireReset, gray, area-resize 84x84, stack 4"  # the meta's env_stack
if sys.platform.startswith("linux"):  # video: MuJoCo's GL backend (its docs: MUJOCO_GL); EGL renders without a display
    os.environ.setdefault("MUJOCO_GL", "egl")


def atari_schedule(env_id):
    """The paper's Atari checkpoint updates (§5.2: 12 demos every 50 updates from 50; Seaquest every 5 from 10; Enduro
    every 50 from 3,100), and the 17 after them at the same spacing for the extrapolation set."""
    game = env_id.split("NoFrameskip")[0]
    first, step = {"Seaquest": (10, 5), "Enduro": (3100, 50)}.get(game, (50, 50))
    demos = list(range(first, first + 12 * step, step))
    return demos, list(range(demos[-1] + step, demos[-1] + 18 * step, step))


@dataclass
class Args:
    env: Annotated[str, tyro.conf.arg(aliases=["--env-id"])] = "HalfCheetah-v5"
    """Gymnasium MuJoCo id (HalfCheetah-v5, ...) or Atari id (BreakoutNoFrameskip-v4, ...); sets the defaults below"""
    seed: int = 1
    """seed of the PPO run and of the demo rollouts"""
    checkpoint_every: int = 5
    """MuJoCo: PPO updates between two policy checkpoints (SCHEDULES: 10 Ant-v5, else 5)"""
    num_checkpoints: int = 50
    """MuJoCo: number of checkpoints; training stops at the last (SCHEDULES: 50 HalfCheetah, 40 Hopper, 48 Ant, else 40)"""
    checkpoint_update_1: bool = True
    """MuJoCo: also roll out the near-random policy of update 1 (Baselines' ppo2 saved one, so the authors had it)"""
    min_demo_steps: int = 1000
    """MuJoCo: each checkpoint plays full episodes until at least this many steps"""
    demo_updates: list[int] = field(default_factory=lambda: atari_schedule("BreakoutNoFrameskip-v4")[0])
    """Atari: the PPO updates whose policy plays one demo game each (the paper's, §5.2)"""
    extrapolation_updates: list[int] = field(default_factory=lambda: atari_schedule("BreakoutNoFrameskip-v4")[1])
    """Atari: later updates played for the held-out extrapolation set (the 17 after the last demo update)"""
    extrapolation_episodes: int = 3
    """Atari: games per extrapolation checkpoint"""
    save_every: int = 10
    """Atari: PPO updates between two saves of checkpoint.pt for --resume (also saved at each demo update)"""
    rollout_from: Optional[str] = None
    """Atari: no training; play --rollout-episodes games of this saved runs/RUN/checkpoints/update_XXXXX.pt (GAIL, §5.2)"""
    rollout_episodes: int = 10
    """games for --rollout-from"""
    agc_dir: Optional[str] = None
    """Atari: no training; the paper's 12 human demos from this Atari Grand Challenge folder (App. F; see AGC_GAMES)"""
    out: Optional[str] = None
    """demo file to write; None: demos/<env>.npz (--rollout-from: demos/<env>_gail.npz, --agc-dir: demos/<env>_agc.npz)"""
    overwrite: bool = False
    """replace an existing --out demo file"""
    run_name: Optional[str] = None
    """TensorBoard and checkpoint folder under runs/; None: gen_demos__<env>__<seed>"""
    resume: bool = False
    """continue runs/<run_name> from its checkpoint.pt (the episode then in progress starts afresh)"""
    cuda: bool = True
    """Atari: train on the GPU when there is one"""
    capture_video: bool = False
    """save the last checkpoint's first demo episode as an animated WebP in videos/<run_name>/"""

    # PPO: Baselines' defaults, the paper's (§5.1, §5.2); CleanRL's, except Atari's 9 envs (App. D) and annealed clip
    num_envs: int = 1
    """parallel training envs (Atari: 9)"""
    num_steps: int = 2048
    """steps per env per rollout (Atari: 128)"""
    learning_rate: float = 3e-4
    """Adam learning rate, annealed linearly to 0 (Atari: 2.5e-4)"""
    gamma: float = 0.99
    """discount"""
    gae_lambda: float = 0.95
    """GAE lambda"""
    num_minibatches: int = 32
    """minibatches per epoch (Atari: 4)"""
    update_epochs: int = 10
    """epochs per update (Atari: 4)"""
    clip_coef: float = 0.2
    """PPO clip range (Atari: 0.1, annealed like the learning rate)"""
    ent_coef: float = 0.0
    """entropy bonus (Atari: 0.01)"""
    vf_coef: float = 0.5
    """value loss weight"""
    max_grad_norm: float = 0.5
    """gradient clipping"""


# ---- Env makers ----
# MuJoCo. The demo rollouts clip their actions themselves, so the demo file stores the applied action
def make_mujoco_env(env_id, render_mode=None):
    # video: the model's camera "track" follows the body from the side (Gymnasium's default camera stays where it starts)
    video = {"render_mode": render_mode, "camera_name": "track"} if render_mode else {}

    def thunk():
        return gym.make(env_id, **video, **ENV_KWARGS.get(env_id, {}))

    return thunk


def make_atari_env(env_id, training, render_mode=None):
    """Baselines' Atari stack, as the authors' code used it (the wrappers are at the end of the file): NoopReset(30) ->
    MaxAndSkip(4) -> [EpisodicLife, training only] -> FireReset -> gray 84x84 -> stack of 4 (oldest first). Rewards
    are left unclipped; make_envs clips them for training."""

    def thunk():
        env = gym.make(env_id, render_mode=render_mode)  # NoFrameskip-v4: frameskip 1, no sticky actions
        env = MaxAndSkip(NoopReset(env))
        if training:
            env = EpisodicLife(env)
        if "FIRE" in env.unwrapped.get_action_meanings():
            env = FireReset(env)
        return FrameStackObservation(WarpFrame(env), 4)

    return thunk


def make_envs(env_id, num_envs, gamma):
    """The training envs, as the authors' Baselines runs had them (CleanRL: the wrappers in make_env): Atari's rewards
    clipped to their sign after EpisodicLife has seen the true score; MuJoCo's episode statistics, clipped actions and
    VecNormalize (at the end of the file). SAME_STEP autoreset: an episode's end and the next one's reset come in one
    step, as CleanRL's loop expects; Gymnasium 1.x's default NEXT_STEP would add a step that is no transition."""
    if is_atari(env_id):
        # envs in subprocesses only pay with cores to spare; with few, stepping them in this process is faster
        vector_env = gym.vector.AsyncVectorEnv if (os.cpu_count() or 1) > 4 else gym.vector.SyncVectorEnv
        envs = vector_env([make_atari_env(env_id, training=True) for _ in range(num_envs)], autoreset_mode="SameStep")
        return gym.wrappers.vector.TransformReward(envs, np.sign)

    def mujoco_env():
        return gym.wrappers.ClipAction(gym.wrappers.RecordEpisodeStatistics(make_mujoco_env(env_id)()))

    return VecNormalize(gym.vector.SyncVectorEnv([mujoco_env] * num_envs, autoreset_mode="SameStep"), gamma)


# ---- Agents ----
def layer_init(layer, std=np.sqrt(2), bias_const=0.0):
    torch.nn.init.orthogonal_(layer.weight, std)
    torch.nn.init.constant_(layer.bias, bias_const)
    return layer


class Agent(nn.Module):
    """MuJoCo: Gaussian policy and value, separate 2x64 tanh MLPs, state-independent log-std."""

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
        action_mean = self.actor_mean(x)
        action_logstd = self.actor_logstd.expand_as(action_mean)
        action_std = torch.exp(action_logstd)
        probs = torch.distributions.Normal(action_mean, action_std)
        if action is None:
            action = probs.sample()
        return action, probs.log_prob(action).sum(1), probs.entropy().sum(1), self.critic(x)


class AtariAgent(nn.Module):
    """Atari: Nature-CNN trunk shared by a categorical policy and a value head; uint8 frames in."""

    def __init__(self, num_actions):
        super().__init__()
        self.network = nn.Sequential(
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
        self.actor = layer_init(nn.Linear(512, num_actions), std=0.01)
        self.critic = layer_init(nn.Linear(512, 1), std=1)

    def get_value(self, x):
        return self.critic(self.network(x / 255.0))

    def get_action_and_value(self, x, action=None):
        hidden = self.network(x / 255.0)
        logits = self.actor(hidden)
        probs = torch.distributions.Categorical(logits=logits)
        if action is None:
            action = probs.sample()
        return action, probs.log_prob(action), probs.entropy(), self.critic(hidden)


# ---- PPO on the true reward (CleanRL's ppo_continuous_action.py / ppo_atari.py), demos at checkpoints ----
def train(args, writer, run_dir, demo_iterations, device):
    """PPO on the env's true reward; at the updates in demo_iterations the policy is saved and plays demos."""
    atari = is_atari(args.env)

    # env setup
    envs = make_envs(args.env, args.num_envs, args.gamma)  # Baselines: the authors' env stack and vector env
    if atari:  # demos: one script for both domains
        agent = AtariAgent(envs.single_action_space.n).to(device)
    else:
        agent = Agent(envs.single_observation_space.shape[0], envs.single_action_space.shape[0]).to(device)
    optimizer = optim.Adam(agent.parameters(), lr=args.learning_rate, eps=1e-5, foreach=True)  # speed: foreach

    # ALGO Logic: Storage setup
    obs_dtype, action_dtype = (torch.uint8, torch.long) if atari else (torch.float32, torch.float32)  # speed: Atari
    obs = torch.zeros((args.num_steps, args.num_envs) + envs.single_observation_space.shape, dtype=obs_dtype).to(device)
    actions = torch.zeros((args.num_steps, args.num_envs) + envs.single_action_space.shape, dtype=action_dtype).to(device)
    logprobs = torch.zeros((args.num_steps, args.num_envs)).to(device)
    rewards = torch.zeros((args.num_steps, args.num_envs)).to(device)
    dones = torch.zeros((args.num_steps, args.num_envs)).to(device)
    values = torch.zeros((args.num_steps, args.num_envs)).to(device)

    # TRY NOT TO MODIFY: start the game
    norm = None if atari else envs  # resume: VecNormalize's statistics are saved too
    first_iteration, global_step, demos = 1, 0, []  # demos: the demos so far
    if args.resume:  # resume:
        first_iteration, global_step, demos = load_resume_state(run_dir, agent, optimizer, norm)
    start_step, start_time = global_step, time.time()  # resume: SPS of this run
    next_obs, _ = envs.reset(seed=args.seed if first_iteration == 1 else args.seed + first_iteration)  # resume: own seed
    next_obs = torch.as_tensor(next_obs, dtype=obs.dtype, device=device)  # speed: Atari's frames stay uint8
    next_done = torch.zeros(args.num_envs).to(device)

    for iteration in range(first_iteration, args.num_iterations + 1):  # resume:
        # Baselines: always annealed; on Atari the clip range too, as ppo2 did for the paper (CleanRL keeps it fixed)
        frac = 1.0 - (iteration - 1.0) / args.num_iterations
        lrnow = frac * args.learning_rate
        optimizer.param_groups[0]["lr"] = lrnow
        clip_coef = frac * args.clip_coef if atari else args.clip_coef

        for step in range(0, args.num_steps):
            global_step += args.num_envs
            obs[step] = next_obs
            dones[step] = next_done

            # ALGO LOGIC: action logic
            with torch.no_grad():
                action, logprob, _, value = agent.get_action_and_value(next_obs)
                values[step] = value.flatten()
            actions[step] = action
            logprobs[step] = logprob

            # TRY NOT TO MODIFY: execute the game and log data.
            next_obs, reward, terminations, truncations, infos = envs.step(action.cpu().numpy())
            next_done = np.logical_or(terminations, truncations)
            rewards[step] = torch.tensor(reward).to(device).view(-1)
            # speed: Atari's frames stay uint8
            next_obs, next_done = torch.as_tensor(next_obs, dtype=obs.dtype, device=device), torch.Tensor(next_done).to(device)

            if "final_info" in infos:  # log: Gymnasium 1.x's arrays; Atari: the game's true score (EpisodicLife)
                final = infos["final_info"]
                for i in np.flatnonzero(final.get("_episode", [])):
                    writer.add_scalar("charts/episodic_return", final["episode"]["r"][i], global_step)
                    writer.add_scalar("charts/episodic_length", final["episode"]["l"][i], global_step)
                    writer.add_scalar("charts/episodic_distance", final["x_position"][i], global_step)
                for i in np.flatnonzero(final.get("_game_return", [])):
                    writer.add_scalar("charts/episodic_return", final["game_return"][i], global_step)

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
        b_inds = np.arange(args.batch_size)
        clipfracs = []
        for epoch in range(args.update_epochs):
            np.random.shuffle(b_inds)
            for start in range(0, args.batch_size, args.minibatch_size):
                end = start + args.minibatch_size
                mb_inds = b_inds[start:end]

                _, newlogprob, entropy, newvalue = agent.get_action_and_value(b_obs[mb_inds], b_actions[mb_inds])
                logratio = newlogprob - b_logprobs[mb_inds]
                ratio = logratio.exp()

                with torch.no_grad():
                    # calculate approx_kl http://joschu.net/blog/kl-approx.html
                    old_approx_kl = (-logratio).mean()
                    approx_kl = ((ratio - 1) - logratio).mean()
                    clipfracs += [((ratio - 1.0).abs() > clip_coef).float().mean().item()]  # Baselines: annealed clip

                mb_advantages = b_advantages[mb_inds]
                mb_advantages = (mb_advantages - mb_advantages.mean()) / (mb_advantages.std() + 1e-8)  # Baselines: always

                # Policy loss
                pg_loss1 = -mb_advantages * ratio
                pg_loss2 = -mb_advantages * torch.clamp(ratio, 1 - clip_coef, 1 + clip_coef)  # Baselines: annealed clip
                pg_loss = torch.max(pg_loss1, pg_loss2).mean()

                # Value loss
                newvalue = newvalue.view(-1)
                v_loss_unclipped = (newvalue - b_returns[mb_inds]) ** 2  # Baselines: always clipped, annealed clip
                v_clipped = b_values[mb_inds] + torch.clamp(newvalue - b_values[mb_inds], -clip_coef, clip_coef)  # Baselines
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
        sps = int((global_step - start_step) / (time.time() - start_time))  # resume: steps of this run
        writer.add_scalar("charts/SPS", sps, global_step)
        times = elapsed_and_left(start_time, iteration - first_iteration + 1, args.num_iterations - first_iteration + 1)
        progress = f"update {iteration:5d}/{args.num_iterations} step {global_step:10,d} SPS {sps:5d} | {times}"  # log:
        if atari and iteration % 10 == 0:  # log:
            print(progress, flush=True)

        if iteration in demo_iterations:  # demos: save the policy, let it play the demos
            obs_rms = None if atari else envs.obs_rms
            save_policy(run_dir, args.env, agent, obs_rms, iteration, global_step)
            extrapolation = atari and iteration in args.extrapolation_updates
            num_games = args.extrapolation_episodes if extrapolation else 1
            last = args.capture_video and iteration == args.num_iterations  # video: the last checkpoint's first episode
            video = os.path.join("videos", os.path.basename(run_dir), f"update_{iteration:05d}.webp") if last else None
            new = record_demos(
                agent, obs_rms, args.env, args.seed, iteration, args.min_demo_steps, num_games, extrapolation, device, video
            )
            log_demos(writer, new, iteration, progress)
            demos += new
        if iteration in demo_iterations or (atari and iteration % args.save_every == 0):  # resume:
            save_resume_state(run_dir, agent, optimizer, iteration, global_step, demos, norm, out_path(args))
    envs.close()
    return demos


# ---- Demonstrations (paper §5.1, §5.2: one demo per checkpoint, stochastic actions) ----
def rollout_checkpoint(agent, obs_rms, env_id, seed, min_steps, video_path=None):
    """MuJoCo: full episodes of the checkpointed policy, stochastic actions, until >= min_steps steps.
    Uses its own env and torch generator, so the PPO run is the same whatever the schedule."""
    env = make_mujoco_env(env_id, render_mode="rgb_array" if video_path else None)()
    generator = torch.Generator().manual_seed(seed)
    steps, episode_lengths, episode_returns, final_x = [], [], [], []  # steps: (obs, action, reward, x after the step)
    obs, _ = env.reset(seed=seed)
    frames = [env.render()] if video_path else None  # video: the first episode's reset frame, then one per step
    length, ret = 0, 0.0
    while True:
        with torch.no_grad():
            x = torch.as_tensor(obs_rms.normalize(obs[None]), dtype=torch.float32)
            mean = agent.actor_mean(x)
            std = agent.actor_logstd.expand_as(mean).exp()
            action = (mean + std * torch.randn(mean.shape, generator=generator)).numpy()[0]
        action = np.clip(action, env.action_space.low, env.action_space.high)
        next_obs, reward, terminated, truncated, info = env.step(action)
        if frames is not None:
            frames.append(env.render())
        steps.append((obs, action, reward, info["x_position"]))
        length, ret, obs = length + 1, ret + reward, next_obs
        if terminated or truncated:
            if frames is not None:
                save_video(video_path, frames, env.metadata["render_fps"])
                frames = None
            episode_lengths.append(length)
            episode_returns.append(ret)
            final_x.append(info["x_position"])
            if sum(episode_lengths) >= min_steps:
                break
            obs, _ = env.reset()
            length, ret = 0, 0.0
    env.close()
    columns = [np.asarray(column, np.float32) for column in zip(*steps)]
    return {
        **dict(zip(("obs", "actions", "rewards", "x_position"), columns)),
        "episode_lengths": np.asarray(episode_lengths, np.int64),
        "return": float(np.mean(episode_returns)),
        "distance": float(np.mean(final_x)),
    }


def rollout_atari_episode(agent, env_id, seed, device, video_path=None):
    """Atari (§5.2): one full game (no episodic life) of the checkpointed policy, stochastic actions.
    The reset seed and the actions replay it exactly; its own env and generator leave training alone."""
    env = make_atari_env(env_id, training=False, render_mode="rgb_array" if video_path else None)()
    generator = torch.Generator().manual_seed(seed)
    obs, _ = env.reset(seed=seed)
    frames = [env.render()] if video_path else None  # video: the reset frame, then one per step
    actions, ret = [], 0.0
    while True:
        with torch.no_grad():
            logits = agent.actor(agent.network(torch.as_tensor(obs[None], device=device) / 255.0)).cpu()
            action = int(torch.multinomial(logits.softmax(-1), 1, generator=generator))
        obs, reward, terminated, truncated, _ = env.step(action)
        if frames is not None:
            frames.append(env.render())
        actions.append(action)
        ret += reward
        if terminated or truncated:
            break
    env.close()
    if frames is not None:  # the console's 60 frames/s (ale-py's render_fps says 30), MaxAndSkip's 4 a step
        save_video(video_path, frames, 60 / 4)
    return {"seed": seed, "actions": np.asarray(actions, np.uint8), "return": ret}


def record_demos(agent, obs_rms, env_id, seed, update, min_steps, num_games, extrapolation, device, video_path=None):
    """The demos of the policy at `update`: MuJoCo (obs_rms given) one trajectory of >= min_steps steps; Atari
    `num_games` games, named after the update (00050, then 00050_1, ...). video_path: a WebP of the first episode."""
    if obs_rms is not None:
        trajectory = rollout_checkpoint(agent, obs_rms, env_id, seed * 100_000 + update, min_steps, video_path)
        return [{**trajectory, "checkpoint": update}]
    seeds = [seed * 100_000_000 + update * 100 + k for k in range(num_games)]
    games = [rollout_atari_episode(agent, env_id, s, device, None if k else video_path) for k, s in enumerate(seeds)]
    names = [f"{update:05d}" + (f"_{k}" if k else "") for k in range(num_games)]
    return [{**game, "checkpoint": update, "name": name, "extrapolation": extrapolation} for game, name in zip(games, names)]


def log_demos(writer, demos, update, progress):
    """demos/return (MuJoCo: and demos/distance) in TensorBoard, and one line per demo."""
    for demo in demos:
        writer.add_scalar("demos/return", demo["return"], update)
        if "distance" in demo:
            writer.add_scalar("demos/distance", demo["distance"], update)
            size = f"distance {demo['distance']:.2f}, {len(demo['episode_lengths'])} episodes"
        else:
            size = f"{len(demo['actions'])} steps"
        kind = "extrapolation" if demo.get("extrapolation") else "demo"
        print(f"{progress} | {kind} {demo.get('name', update)}: return {demo['return']:.1f}, {size}", flush=True)


def main():
    env = env_from_argv(sys.argv[1:], Args.env)
    args = tyro.cli(Args, default=Args(env=env, **env_defaults(env)))
    silence_settotalmass_warning()
    try:
        check_args(args)  # before any folder or file is made
        if args.rollout_from:
            return rollout_saved_checkpoint(args)
        if args.agc_dir:
            return convert_agc(args)
    except UserError as e:
        sys.exit(f"error: {e}")
    atari = is_atari(args.env)
    if atari:  # demos: the updates whose policy is saved and plays demos; training stops at the last
        demo_iterations = set(args.demo_updates) | set(args.extrapolation_updates)
    else:
        every, last = args.checkpoint_every, args.checkpoint_every * args.num_checkpoints
        demo_iterations = set(range(every, last + 1, every)) | ({1} if args.checkpoint_update_1 else set())
    args.batch_size = int(args.num_envs * args.num_steps)
    args.minibatch_size = int(args.batch_size // args.num_minibatches)
    args.num_iterations = max(demo_iterations)
    run_name = args.run_name or f"gen_demos__{args.env}__{args.seed}"
    writer = SummaryWriter(f"runs/{run_name}")
    writer.add_text("hyperparameters", "|param|value|\n|-|-|\n" + "\n".join(f"|{k}|{v}|" for k, v in vars(args).items()))

    # TRY NOT TO MODIFY: seeding
    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    if not atari:
        torch.set_num_threads(1)  # small MLPs: more threads only add overhead
    device = torch.device("cuda" if atari and torch.cuda.is_available() and args.cuda else "cpu")
    print(f"PPO on {args.env} ({device}): {args.num_iterations} updates, {args.num_iterations * args.batch_size:,} steps")
    demos = train(args, writer, os.path.join("runs", run_name), demo_iterations, device)
    writer.close()
    if atari:  # demos: the demo file
        meta = dict(form="replay", env_id=args.env, env_stack=ATARI_STACK, seed=args.seed, demo_updates=args.demo_updates)
        meta.update(extrapolation_updates=args.extrapolation_updates)
    else:
        schedule = ("checkpoint_every", "num_checkpoints", "checkpoint_update_1", "min_demo_steps")
        meta = dict(env_id=args.env, env_kwargs=ENV_KWARGS.get(args.env, {}), seed=args.seed)
        meta.update((k, getattr(args, k)) for k in schedule)
    save_demo_file(out_path(args), demos, ale_py if atari else mujoco, **meta)


# ---- More demo sources: more games of one checkpoint (GAIL's demos, §5.2) and human demos (App. F) ----
def rollout_saved_checkpoint(args):
    """Play --rollout-episodes stochastic games of one saved Atari checkpoint into a replay-form file."""
    agent, update = load_checkpoint(args.rollout_from, args.env)
    games = []
    for k in range(args.rollout_episodes):  # seeds apart from the checkpoint's demo games
        game = rollout_atari_episode(agent, args.env, args.seed * 100_000_000 + update * 100 + 10 + k, torch.device("cpu"))
        games.append({**game, "checkpoint": update, "name": f"{update:05d}_g{k}", "extrapolation": False})
        print(f"game {k}: return {game['return']:.0f}, {len(game['actions'])} steps", flush=True)
    out = out_path(args)
    save_demo_file(out, games, ale_py, form="replay", env_id=args.env, seed=args.seed, rollout_from=args.rollout_from)


# dataset game name -> (env id, the authors' spacing: every k-th trajectory of those with distinct final scores)
AGC_GAMES = {
    "spaceinvaders": ("SpaceInvadersNoFrameskip-v4", 4),
    "qbert": ("QbertNoFrameskip-v4", 3),
    "mspacman": ("MsPacmanNoFrameskip-v4", 3),
    "pinball": ("VideoPinballNoFrameskip-v4", 1),
    "revenge": ("MontezumaRevengeNoFrameskip-v4", 1),
}
AGC_DEMOS = 12  # App. F: "selected 12 of these demonstrations"


def read_agc_trajectory(path):
    """(final score, ends in a game over, number of emulator frames) of trajectories/<game>/<id>.txt: a metadata
    line, the header frame,reward,score,terminal,action, then one row per frame."""
    with open(path) as f:
        lines = [line.strip() for line in f if line.strip()]
    if len(lines) < 3 or not lines[1].replace(" ", "").startswith("frame,reward,score,terminal"):
        raise UserError(f"'{path}' is not an Atari Grand Challenge trajectory (a metadata line, a header, a row per frame)")
    last = lines[-1].split(",")
    try:
        return float(last[2]), last[3].strip().lower() in ("true", "1"), len(lines) - 2
    except (IndexError, ValueError):
        raise UserError(f"'{path}': cannot read the score and terminal flag of its last row '{lines[-1]}'") from None


def agc_frames(screens_dir, num_frames):
    """One 84x84 frame per agent step, as MaxAndSkip(4) and WarpFrame make them from the emulator: the pixel max of
    frames 4k+2 and 4k+3 (<frame>.png, RGB 210x160), gray, area-resized (the authors' agc_demos.py does the same)."""
    from PIL import Image  # Pillow, installed with matplotlib

    class Screens(gym.Env):  # only lends WarpFrame the screen's shape
        observation_space = gym.spaces.Box(0, 255, (210, 160, 3), np.uint8)

    warp, frames = WarpFrame(Screens()), []
    for k in range(num_frames // 4):
        paths = [os.path.join(screens_dir, f"{4 * k + i}.png") for i in (2, 3)]
        if not all(os.path.exists(p) for p in paths):
            raise UserError(f"'{screens_dir}' lacks {paths[0]} or {paths[1]}: the screens of this game are incomplete")
        frames.append(warp.observation(np.maximum(*[np.asarray(Image.open(p).convert("RGB")) for p in paths])))
    if not frames:
        raise UserError(f"'{screens_dir}': a trajectory of {num_frames} frames, fewer than one agent step of 4")
    return np.stack(frames)


def convert_agc(args):
    """The paper's selection (App. F, as the authors' agc_demos.py): trajectories that end in a game over (all of
    them for Montezuma's Revenge, where few do), sorted by final score, one per distinct score, then every k-th
    from the lowest, 12 in all; written in the frames form that trex_atari.py reads."""
    game = next((name for name, (env_id, _) in AGC_GAMES.items() if env_id == args.env), None)
    if game is None:
        games = ", ".join(env_id for env_id, _ in AGC_GAMES.values())
        raise UserError(f"the Atari Grand Challenge has no {args.env}; its games: {games}")
    trajectories, screens = (os.path.join(args.agc_dir, sub, game) for sub in ("trajectories", "screens"))
    if not (os.path.isdir(trajectories) and os.path.isdir(screens)):
        raise UserError(
            f"'{args.agc_dir}' has no trajectories/{game}/ and screens/{game}/; pass the folder of the Atari Grand "
            "Challenge dataset (atarigrandchallenge.com) that holds trajectories/ and screens/"
        )
    ids = sorted((f[: -len(".txt")] for f in os.listdir(trajectories) if f.endswith(".txt")), key=lambda i: (len(i), i))
    candidates = [(*read_agc_trajectory(os.path.join(trajectories, f"{i}.txt")), i) for i in ids]
    distinct = {}  # score -> (id, frames); a repeated score keeps its first trajectory
    for score, terminal, num_frames, traj_id in sorted(candidates, key=lambda c: c[0]):
        if (terminal or game == "revenge") and score not in distinct:
            distinct[score] = (traj_id, num_frames)
    step = AGC_GAMES[game][1]
    chosen = list(distinct.items())[: AGC_DEMOS * step : step]
    if len(chosen) < AGC_DEMOS:
        raise UserError(
            f"'{trajectories}': {len(distinct)} usable trajectories with distinct scores, the paper's selection needs "
            f"{(AGC_DEMOS - 1) * step + 1} (12, every {step})"
        )
    frames = []
    for score, (traj_id, num_frames) in chosen:
        if not os.path.isdir(os.path.join(screens, traj_id)):
            raise UserError(f"'{screens}' has no folder {traj_id}/ for trajectory {traj_id}: the dataset is incomplete")
        frames.append(agc_frames(os.path.join(screens, traj_id), num_frames))
        print(f"human demo {traj_id}: score {score:g}, {len(frames[-1])} agent steps", flush=True)
    source = f"Atari Grand Challenge, {game}: game-over trajectories, distinct scores, every {step}"
    arrays = {
        "frames": np.concatenate(frames),
        "episode_ptr": np.concatenate([[0], np.cumsum([len(f) for f in frames])]).astype(np.int64),
        "episode_return": np.array([score for score, _ in chosen]),
        "episode_name": np.array([traj_id for _, (traj_id, _) in chosen]),
        "meta": demo_meta(ale_py, form="frames", env_id=args.env, source=source),
    }
    out = out_path(args)
    save_npz(out, arrays)
    print(f"wrote {out}: {len(chosen)} human demos, scores {chosen[0][0]:g} .. {chosen[-1][0]:g}")


# ---- input checks, files and resume ----
def env_from_argv(argv, default):
    """The --env (or --env-id) value on the command line, read before tyro parses the rest."""
    for i, arg in enumerate(argv):
        if arg in ("--env", "--env-id") and i + 1 < len(argv):
            return argv[i + 1]
        if arg.startswith(("--env=", "--env-id=")):
            return arg.split("=", 1)[1]
    return default


def env_defaults(env_id):
    """The Args defaults that depend on the env: its MuJoCo checkpoint schedule (SCHEDULES), the paper's Atari demo
    updates, and on Atari CleanRL's ppo_atari PPO settings with 9 envs. An unknown env gets the MuJoCo values."""
    every, count = SCHEDULES.get(env_id, (5, 40))
    demos, extrapolation = atari_schedule(env_id)
    defaults = dict(checkpoint_every=every, num_checkpoints=count, demo_updates=demos, extrapolation_updates=extrapolation)
    if env_id in gym.registry and is_atari(env_id):
        ppo_atari = dict(num_envs=9, num_steps=128, learning_rate=2.5e-4, num_minibatches=4, update_epochs=4, clip_coef=0.1)
        defaults.update(ppo_atari, ent_coef=0.01)
    return defaults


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


def is_atari(env_id):
    return "ale_py" in str(gym.spec(env_id).entry_point)


class UserError(Exception):
    """Bad input: reported as one line, exit status 1."""


def check_args(args):
    """The env, every count and size, --out and --resume: a bad value is one line (UserError), before any output."""
    if args.env not in gym.registry:
        raise UserError(
            f"unknown env '{args.env}'; use a Gymnasium MuJoCo id such as HalfCheetah-v5, Hopper-v5, "
            f"Ant-v5, or an Atari id such as BreakoutNoFrameskip-v4"
        )
    atari = is_atari(args.env)
    if not atari and "mujoco" not in str(gym.spec(args.env).entry_point):
        raise UserError(f"'{args.env}' is neither a MuJoCo nor an Atari env; pass one such as Hopper-v5")
    if args.out is not None and os.path.isdir(args.out):
        raise UserError(f"--out '{args.out}' is a folder; pass the demo file to write, e.g. {args.out}/demos.npz")
    if not atari and (args.rollout_from or args.agc_dir):
        raise UserError("--rollout-from and --agc-dir are for Atari; a MuJoCo demo file already holds every checkpoint")
    training = not (args.rollout_from or args.agc_dir)
    counts = ["rollout_episodes"] if args.rollout_from else []
    if training:
        counts += ["num_envs", "num_steps", "num_minibatches", "update_epochs", "extrapolation_episodes", "save_every"]
        counts += [] if atari else ["checkpoint_every", "num_checkpoints", "min_demo_steps"]
    for name in counts:
        if getattr(args, name) < 1:
            raise UserError(f"--{name.replace('_', '-')} must be 1 or more, not {getattr(args, name)}")
    if training and args.num_minibatches > args.num_envs * args.num_steps:
        raise UserError(
            f"--num-minibatches {args.num_minibatches}: more than the {args.num_envs * args.num_steps} steps of a batch"
        )
    if training and atari and (not args.demo_updates or min(args.demo_updates + args.extrapolation_updates) < 1):
        raise UserError("--demo-updates needs one or more PPO updates; updates count from 1")
    resume_path = os.path.join("runs", args.run_name or f"gen_demos__{args.env}__{args.seed}", "checkpoint.pt")
    if training and args.resume and not os.path.exists(resume_path):
        raise UserError(f"--resume: no checkpoint {resume_path}; pass the --run-name of the run to continue")
    out = out_path(args)
    if os.path.exists(out) and not args.overwrite:  # a --resume replaces the file of the run it continues, no other
        state = training and args.resume and torch.load(resume_path, map_location="cpu", weights_only=False)
        if not (state and state.get("out") == os.path.abspath(out)):
            shipped = " (the shipped demos when run from the repository root)" if args.out is None else ""
            raise UserError(f"{out} exists{shipped}; pass --out NEW.npz, or --overwrite to replace it")
    if args.capture_video:
        check_renderer(make_atari_env(args.env, False, "rgb_array") if atari else make_mujoco_env(args.env, "rgb_array"))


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


def out_path(args):
    """The demo file a run writes: --out, else demos/<env>.npz, <env>_gail.npz (--rollout-from), <env>_agc.npz (--agc-dir)."""
    suffix = "_gail" if args.rollout_from else "_agc" if args.agc_dir else ""
    return args.out or os.path.join("demos", f"{args.env}{suffix}.npz")


def load_checkpoint(path, env_id):
    """The agent and update of one policy checkpoint, runs/RUN/checkpoints/update_XXXXX.pt of an Atari run."""
    if not os.path.exists(path):
        raise UserError(f"checkpoint '{path}' not found; gen_demos_ppo.py saves them under runs/<run>/checkpoints/")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=False)
        env, state, update = ckpt.get("env"), ckpt["agent"], ckpt["update"]
    except (pickle.UnpicklingError, EOFError, RuntimeError, KeyError, AttributeError, TypeError):
        raise UserError(f"'{path}' is not a policy checkpoint of gen_demos_ppo.py (runs/<run>/checkpoints/)") from None
    if env != env_id:
        raise UserError(f"checkpoint '{path}' is for {env}, not {env_id}")
    agent = AtariAgent(gym.make(env_id).action_space.n)
    agent.load_state_dict(state)
    return agent, update


def save_atomic(path, save_fn):
    """Write through a temp name so that a killed run never leaves a half-written file."""
    tmp = path + ".tmp"
    save_fn(tmp)
    os.replace(tmp, path)


def save_npz(path, arrays):
    def write(p):
        with open(p, "wb") as f:  # a file object: np.savez_compressed would add ".npz" to the temp name
            np.savez_compressed(f, **arrays)

    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    save_atomic(path, write)


def demo_meta(sim, **fields):
    """The file's meta, a JSON string: the format version, `fields`, the command and the package versions."""
    versions = dict(
        numpy=np.__version__, torch=torch.__version__, gymnasium=gym.__version__, **{sim.__name__: sim.__version__}
    )
    meta = {"format_version": FORMAT_VERSION, **fields, "command": "python " + " ".join(sys.argv), "versions": versions}
    return np.asarray(json.dumps(meta))


def save_demo_file(path, demos, sim, **meta):
    """The demo file: MuJoCo trajectories as flat step arrays with offsets, or Atari games in replay form (per game its
    reset seed, actions, score, length, checkpoint and name)."""
    lengths = [len(d["actions"]) for d in demos]
    ptr = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
    if "seed" in demos[0]:
        arrays = {
            "actions": np.concatenate([d["actions"] for d in demos]),
            "episode_ptr": ptr,
            "episode_seed": np.asarray([d["seed"] for d in demos], np.int64),
            "episode_return": np.asarray([d["return"] for d in demos], np.float64),
            "episode_length": np.asarray(lengths, np.int64),
            "episode_checkpoint": np.asarray([d["checkpoint"] for d in demos], np.int64),
            "episode_name": np.asarray([d["name"] for d in demos]),
            "episode_extrapolation": np.asarray([d["extrapolation"] for d in demos], bool),
        }
    else:
        arrays = {key: np.concatenate([d[key] for d in demos]) for key in ("obs", "actions", "rewards", "x_position")}
        episode_lengths = np.concatenate([d["episode_lengths"] for d in demos])
        arrays.update(traj_ptr=ptr, episode_ptr=np.concatenate([[0], np.cumsum(episode_lengths)]).astype(np.int64))
        for key, dtype in (("checkpoint", np.int64), ("return", np.float64), ("distance", np.float64)):
            arrays[f"traj_{key}"] = np.asarray([d[key] for d in demos], dtype)
    save_npz(path, {**arrays, "meta": demo_meta(sim, **meta)})
    returns = [d["return"] for d in demos]
    print(f"wrote {path}: {len(demos)} demos, returns {min(returns):.1f} .. {max(returns):.1f}")


def save_policy(run_dir, env_id, agent, obs_rms, update, global_step):
    """runs/RUN/checkpoints/update_XXXXX.pt: the policy of one checkpoint (and MuJoCo's observation statistics)."""
    os.makedirs(os.path.join(run_dir, "checkpoints"), exist_ok=True)
    state = {"env": env_id, "agent": agent.state_dict(), "obs_rms": None if obs_rms is None else obs_rms.state_dict()}
    path = os.path.join(run_dir, "checkpoints", f"update_{update:05d}.pt")
    save_atomic(path, lambda p: torch.save({**state, "update": update, "global_step": global_step}, p))


def save_resume_state(run_dir, agent, optimizer, update, global_step, demos, norm, out):
    """runs/RUN/checkpoint.pt: what --resume needs to go on after `update` (RNG states, MuJoCo's VecNormalize statistics,
    the demos so far and the demo file the run writes)."""
    state = {
        "out": os.path.abspath(out),
        "agent": agent.state_dict(),
        "optimizer": optimizer.state_dict(),
        "torch_rng": torch.get_rng_state(),
        "numpy_rng": np.random.get_state(),
        "update": update,
        "global_step": global_step,
    }
    if norm is None:  # Atari
        state["episodes"] = demos
    else:
        state.update(obs_rms=norm.obs_rms.state_dict(), return_rms=norm.return_rms.state_dict(), trajectories=demos)
        state["checkpoints"] = [d["checkpoint"] for d in demos]
    save_atomic(os.path.join(run_dir, "checkpoint.pt"), lambda p: torch.save(state, p))


def load_resume_state(run_dir, agent, optimizer, norm):
    """Restore runs/RUN/checkpoint.pt; returns the next update, the global step and the demos so far."""
    state = torch.load(os.path.join(run_dir, "checkpoint.pt"), map_location="cpu", weights_only=False)
    agent.load_state_dict(state["agent"])
    optimizer.load_state_dict(state["optimizer"])
    torch.set_rng_state(state["torch_rng"])
    np.random.set_state(state["numpy_rng"])
    if norm is None:  # Atari
        demos = state["episodes"]
    else:
        norm.obs_rms.load_state_dict(state["obs_rms"])
        norm.return_rms.load_state_dict(state["return_rms"])
        norm.resumed = True
        demos = [{**t, "checkpoint": c} for t, c in zip(state["trajectories"], state["checkpoints"])]
    print(f"resumed at update {state['update'] + 1} with {len(demos)} " + ("episodes" if norm is None else "demos"))
    return state["update"] + 1, state["global_step"], demos


# ---- Baselines' Atari wrappers and VecNormalize (CleanRL imports its wrappers from SB3 and Gymnasium) ----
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


class VecNormalize(gym.vector.VectorWrapper):
    """Baselines' VecNormalize (CleanRL: NormalizeObservation / NormalizeReward wrappers), by hand so that each
    checkpoint saves its statistics and the demo file keeps raw observations: observations standardised, rewards
    scaled by the running std of the discounted return, both clipped at 10. A resumed run's first reset adds nothing."""

    def __init__(self, envs, gamma):
        super().__init__(envs)
        self.obs_rms, self.return_rms = RunningMeanStd(self.single_observation_space.shape), RunningMeanStd(())
        self.gamma, self.discounted_return, self.resumed = gamma, np.zeros(self.num_envs), False

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        if not self.resumed:
            self.obs_rms.update(obs)
        return self.obs_rms.normalize(obs), info

    def step(self, actions):
        obs, reward, terminations, truncations, infos = self.env.step(actions)
        self.discounted_return = self.discounted_return * self.gamma + reward
        self.return_rms.update(self.discounted_return)
        scaled_reward = np.clip(reward / np.sqrt(self.return_rms.var + 1e-8), -10, 10)
        self.discounted_return[terminations | truncations] = 0.0
        self.obs_rms.update(obs)
        return self.obs_rms.normalize(obs), scaled_reward, terminations, truncations, infos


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


if __name__ == "__main__":
    main()
