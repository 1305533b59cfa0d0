"""Make ranked, suboptimal demonstrations the way the T-REX paper did (Brown et al. 2019, §5.1).

Train PPO on the true reward, checkpoint the policy every K updates from the start of training, roll
each checkpoint out with stochastic actions (full episodes until >= 1000 steps), and write every
trajectory with its true return, forward distance and checkpoint index to one demo file.

    python gen_demos_ppo.py --env Hopper-v5

Demo file (``.npz``, readable with numpy alone, format described in the README):
    obs (N, obs_dim) float32, actions (N, act_dim) float32, rewards (N,) float32, x_position (N,)
    float32 (after each step), traj_ptr (T+1,) int64 and episode_ptr (E+1,) int64 (start offsets of
    trajectories / episodes into the step arrays), traj_checkpoint (T,) int64 (PPO update number),
    traj_return / traj_distance (T,) float64 (mean episode return / mean final x position), and meta
    (a JSON string: env id, seed, command, package versions).
"""
import json
import os
import random
import sys
import time
from dataclasses import dataclass
from typing import Annotated, Optional

import gymnasium as gym
import mujoco
import numpy as np
import torch
import torch.nn as nn
import torch.optim as optim
import tyro
from torch.utils.tensorboard import SummaryWriter

# Checkpoint schedule per env: (updates between checkpoints, number of checkpoints). HalfCheetah and
# Hopper: the paper's stages (worst 9/12/24, 9/12/18 trajectories) then have best-demo distances within
# 2x of paper Table 5, and later checkpoints give better trajectories for extrapolation. Ant: this
# schedule does not reach Table 5's qualities yet (stage 1 too good, stage 2 too poor; see README).
SCHEDULES = {
    "HalfCheetah-v5": (5, 50),
    "Hopper-v5": (5, 40),
    "Ant-v5": (20, 50),
}
# Env options that differ from Gymnasium's defaults. Ant-v5 leaves out the 78 contact-force values of
# its 105-d observation (27-d, the Ant-v4 default): PPO learns faster on it and the demo file fits the
# size budget. The option is recorded in the demo file, and trex_mujoco.py makes the same env.
ENV_KWARGS = {"Ant-v5": {"include_cfrc_ext_in_observation": False}}
FORMAT_VERSION = 1


@dataclass
class Args:
    env: Annotated[str, tyro.conf.arg(aliases=["--env-id"])] = "HalfCheetah-v5"
    """Gymnasium MuJoCo env id"""
    seed: int = 1
    """seed of the PPO run and of the demo rollouts"""
    checkpoint_every: Optional[int] = None
    """PPO updates between two policy checkpoints; None: the env's entry in SCHEDULES"""
    num_checkpoints: Optional[int] = None
    """number of checkpoints, training stops at the last; None: the env's entry in SCHEDULES"""
    min_demo_steps: int = 1000
    """each checkpoint is rolled out for full episodes until at least this many steps"""
    out: Optional[str] = None
    """demo file to write; None: demos/<env>.npz"""
    run_name: Optional[str] = None
    """TensorBoard and checkpoint folder under runs/; None: gen_demos__<env>__<seed>"""
    resume: bool = False
    """continue runs/<run_name> from its last checkpoint (the episode then in progress starts afresh)"""

    # PPO (SPEC §2: Baselines / CleanRL ppo_continuous_action defaults)
    num_envs: int = 1
    """parallel training envs"""
    num_steps: int = 2048
    """steps per env per rollout"""
    learning_rate: float = 3e-4
    """Adam learning rate, linearly annealed to 0 over the run"""
    gamma: float = 0.99
    """discount"""
    gae_lambda: float = 0.95
    """GAE lambda"""
    num_minibatches: int = 32
    """minibatches per epoch"""
    update_epochs: int = 10
    """epochs per update"""
    clip_coef: float = 0.2
    """PPO clip range"""
    ent_coef: float = 0.0
    """entropy bonus"""
    vf_coef: float = 0.5
    """value loss weight"""
    max_grad_norm: float = 0.5
    """gradient clipping"""


def silence_settotalmass_warning():
    """mujoco 4 warns about Gymnasium's XML attribute 'settotalmass' on every model load and writes each
    warning to MUJOCO_LOG.TXT in the working directory; drop that one message, keep all others."""
    mujoco.set_mju_user_warning(lambda msg: None if "settotalmass" in msg else print(f"MuJoCo warning: {msg}", file=sys.stderr))


def make_env(env_id):
    # no ClipAction wrapper: actions are clipped explicitly, so the demo file stores the applied action
    def thunk():
        return gym.make(env_id, **ENV_KWARGS.get(env_id, {}))

    return thunk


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


def layer_init(layer, std=np.sqrt(2), bias_const=0.0):
    torch.nn.init.orthogonal_(layer.weight, std)
    torch.nn.init.constant_(layer.bias, bias_const)
    return layer


class Agent(nn.Module):
    def __init__(self, obs_dim, act_dim):
        super().__init__()
        self.critic = nn.Sequential(
            layer_init(nn.Linear(obs_dim, 64)), nn.Tanh(),
            layer_init(nn.Linear(64, 64)), nn.Tanh(),
            layer_init(nn.Linear(64, 1), std=1.0),
        )
        self.actor_mean = nn.Sequential(
            layer_init(nn.Linear(obs_dim, 64)), nn.Tanh(),
            layer_init(nn.Linear(64, 64)), nn.Tanh(),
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


# ---- Demonstrations (paper §5.1: one demo per checkpoint, stochastic actions) ----
def rollout_checkpoint(agent, obs_rms, env_id, seed, min_steps):
    """Full episodes of the checkpointed policy, stochastic actions, until >= min_steps steps.
    Uses its own env and torch generator, so the PPO run is the same whatever the schedule."""
    env = make_env(env_id)()
    generator = torch.Generator().manual_seed(seed)
    obs_list, act_list, rew_list, x_list, episode_lengths, episode_returns, final_x = [], [], [], [], [], [], []
    obs, _ = env.reset(seed=seed)
    length, ret = 0, 0.0
    while True:
        with torch.no_grad():
            x = torch.as_tensor(obs_rms.normalize(obs[None]), dtype=torch.float32)
            mean = agent.actor_mean(x)
            std = agent.actor_logstd.expand_as(mean).exp()
            action = (mean + std * torch.randn(mean.shape, generator=generator)).numpy()[0]
        action = np.clip(action, env.action_space.low, env.action_space.high)
        next_obs, reward, terminated, truncated, info = env.step(action)
        obs_list.append(obs)
        act_list.append(action)
        rew_list.append(reward)
        x_list.append(info["x_position"])
        length += 1
        ret += reward
        obs = next_obs
        if terminated or truncated:
            episode_lengths.append(length)
            episode_returns.append(ret)
            final_x.append(info["x_position"])
            if sum(episode_lengths) >= min_steps:
                break
            obs, _ = env.reset()
            length, ret = 0, 0.0
    env.close()
    return {
        "obs": np.asarray(obs_list, np.float32),
        "actions": np.asarray(act_list, np.float32),
        "rewards": np.asarray(rew_list, np.float32),
        "x_position": np.asarray(x_list, np.float32),
        "episode_lengths": np.asarray(episode_lengths, np.int64),
        "return": float(np.mean(episode_returns)),
        "distance": float(np.mean(final_x)),
    }


def save_demo_file(path, trajectories, checkpoints, meta):
    """Concatenate the trajectories into flat arrays with offsets; write to a temp name, then rename."""
    traj_lengths = [len(t["rewards"]) for t in trajectories]
    episode_lengths = np.concatenate([t["episode_lengths"] for t in trajectories])
    arrays = {
        "obs": np.concatenate([t["obs"] for t in trajectories]),
        "actions": np.concatenate([t["actions"] for t in trajectories]),
        "rewards": np.concatenate([t["rewards"] for t in trajectories]),
        "x_position": np.concatenate([t["x_position"] for t in trajectories]),
        "traj_ptr": np.concatenate([[0], np.cumsum(traj_lengths)]).astype(np.int64),
        "episode_ptr": np.concatenate([[0], np.cumsum(episode_lengths)]).astype(np.int64),
        "traj_checkpoint": np.asarray(checkpoints, np.int64),
        "traj_return": np.asarray([t["return"] for t in trajectories], np.float64),
        "traj_distance": np.asarray([t["distance"] for t in trajectories], np.float64),
        "meta": np.asarray(json.dumps(meta)),
    }
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    tmp = path + ".tmp.npz"
    np.savez_compressed(tmp, **arrays)
    os.replace(tmp, path)


def main():
    args = tyro.cli(Args)
    silence_settotalmass_warning()
    if args.env not in gym.registry:
        sys.exit(f"error: unknown env '{args.env}'; use a Gymnasium MuJoCo id such as HalfCheetah-v5, Hopper-v5, Ant-v5")
    default_every, default_count = SCHEDULES.get(args.env, (5, 40))
    checkpoint_every = args.checkpoint_every or default_every
    num_checkpoints = args.num_checkpoints or default_count
    num_updates = checkpoint_every * num_checkpoints
    out_path = args.out or os.path.join("demos", f"{args.env}.npz")
    run_name = args.run_name or f"gen_demos__{args.env}__{args.seed}"
    batch_size = args.num_envs * args.num_steps
    minibatch_size = batch_size // args.num_minibatches

    resume_path = os.path.join("runs", run_name, "resume.pt")
    if args.resume and not os.path.exists(resume_path):
        sys.exit(f"error: --resume: no checkpoint {resume_path}; pass the --run-name of the run to continue")
    writer = SummaryWriter(f"runs/{run_name}")
    writer.add_text("hyperparameters", "|param|value|\n|-|-|\n" + "\n".join(f"|{k}|{v}|" for k, v in vars(args).items()))
    ckpt_dir = os.path.join("runs", run_name, "checkpoints")
    os.makedirs(ckpt_dir, exist_ok=True)

    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    torch.set_num_threads(1)

    envs = gym.vector.SyncVectorEnv(
        [make_env(args.env) for _ in range(args.num_envs)], autoreset_mode=gym.vector.AutoresetMode.SAME_STEP
    )
    obs_dim = envs.single_observation_space.shape[0]
    act_dim = envs.single_action_space.shape[0]
    act_low, act_high = envs.single_action_space.low, envs.single_action_space.high
    agent = Agent(obs_dim, act_dim)
    optimizer = optim.Adam(agent.parameters(), lr=args.learning_rate, eps=1e-5)
    obs_rms, return_rms = RunningMeanStd((obs_dim,)), RunningMeanStd(())
    discounted_return = np.zeros(args.num_envs)

    obs_buf = torch.zeros((args.num_steps, args.num_envs, obs_dim))
    act_buf = torch.zeros((args.num_steps, args.num_envs, act_dim))
    logp_buf = torch.zeros((args.num_steps, args.num_envs))
    rew_buf = torch.zeros((args.num_steps, args.num_envs))
    done_buf = torch.zeros((args.num_steps, args.num_envs))
    val_buf = torch.zeros((args.num_steps, args.num_envs))

    trajectories, checkpoints = [], []
    first_update, global_step = 1, 0
    if args.resume:
        state = torch.load(resume_path, map_location="cpu", weights_only=False)
        agent.load_state_dict(state["agent"])
        optimizer.load_state_dict(state["optimizer"])
        obs_rms.load_state_dict(state["obs_rms"])
        return_rms.load_state_dict(state["return_rms"])
        torch.set_rng_state(state["torch_rng"])
        np.random.set_state(state["numpy_rng"])
        trajectories, checkpoints = state["trajectories"], state["checkpoints"]
        first_update, global_step = state["update"] + 1, state["global_step"]
        print(f"resumed at update {first_update} with {len(checkpoints)} demos")
    raw_obs, _ = envs.reset(seed=args.seed if first_update == 1 else args.seed + first_update)
    if first_update == 1:
        obs_rms.update(raw_obs)
    next_obs = torch.as_tensor(obs_rms.normalize(raw_obs), dtype=torch.float32)
    next_done = torch.zeros(args.num_envs)
    episode_return, episode_length = np.zeros(args.num_envs), np.zeros(args.num_envs, np.int64)
    start_step, start_time = global_step, time.time()
    print(f"PPO on {args.env}: {num_updates} updates ({num_updates * batch_size:,} steps), "
          f"checkpoint every {checkpoint_every} updates -> {num_checkpoints} demos", flush=True)

    for update in range(first_update, num_updates + 1):
        optimizer.param_groups[0]["lr"] = (1.0 - (update - 1.0) / num_updates) * args.learning_rate
        for step in range(args.num_steps):
            global_step += args.num_envs
            obs_buf[step], done_buf[step] = next_obs, next_done
            with torch.no_grad():
                action, logprob, _, value = agent.get_action_and_value(next_obs)
            val_buf[step], act_buf[step], logp_buf[step] = value.flatten(), action, logprob
            raw_obs, reward, terminated, truncated, infos = envs.step(np.clip(action.numpy(), act_low, act_high))
            done = terminated | truncated
            episode_return += reward
            episode_length += 1
            # reward normalisation by the running std of the discounted return (VecNormalize)
            discounted_return = discounted_return * args.gamma + reward
            return_rms.update(discounted_return)
            rew_buf[step] = torch.as_tensor(np.clip(reward / np.sqrt(return_rms.var + 1e-8), -10, 10), dtype=torch.float32)
            discounted_return[done] = 0.0
            obs_rms.update(raw_obs)
            next_obs = torch.as_tensor(obs_rms.normalize(raw_obs), dtype=torch.float32)
            next_done = torch.as_tensor(done, dtype=torch.float32)
            for i in np.flatnonzero(done):
                writer.add_scalar("charts/episodic_return", episode_return[i], global_step)
                writer.add_scalar("charts/episodic_length", episode_length[i], global_step)
                writer.add_scalar("charts/episodic_distance", infos["final_info"]["x_position"][i], global_step)
                episode_return[i], episode_length[i] = 0.0, 0

        # GAE; time-limit truncation is treated as termination, as in Baselines (SPEC §8)
        with torch.no_grad():
            next_value = agent.get_value(next_obs).flatten()
            advantages = torch.zeros_like(rew_buf)
            lastgaelam = 0
            for t in reversed(range(args.num_steps)):
                next_nonterminal = 1.0 - (next_done if t == args.num_steps - 1 else done_buf[t + 1])
                next_values = next_value if t == args.num_steps - 1 else val_buf[t + 1]
                delta = rew_buf[t] + args.gamma * next_values * next_nonterminal - val_buf[t]
                advantages[t] = lastgaelam = delta + args.gamma * args.gae_lambda * next_nonterminal * lastgaelam
            returns = advantages + val_buf

        b_obs, b_act = obs_buf.reshape(-1, obs_dim), act_buf.reshape(-1, act_dim)
        b_logp, b_adv, b_ret, b_val = logp_buf.reshape(-1), advantages.reshape(-1), returns.reshape(-1), val_buf.reshape(-1)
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
                pg_loss = torch.max(-mb_adv * ratio, -mb_adv * torch.clamp(ratio, 1 - args.clip_coef, 1 + args.clip_coef)).mean()
                v_unclipped = (newvalue.flatten() - b_ret[mb]) ** 2
                v_clipped = b_val[mb] + torch.clamp(newvalue.flatten() - b_val[mb], -args.clip_coef, args.clip_coef)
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
        sps = int((global_step - start_step) / (time.time() - start_time))
        writer.add_scalar("charts/SPS", sps, global_step)

        if update % checkpoint_every == 0:
            torch.save({"agent": agent.state_dict(), "obs_rms": obs_rms.state_dict(), "update": update,
                        "global_step": global_step, "env": args.env},
                       os.path.join(ckpt_dir, f"update_{update:05d}.pt"))
            demo = rollout_checkpoint(agent, obs_rms, args.env, args.seed * 100_000 + update, args.min_demo_steps)
            trajectories.append(demo)
            checkpoints.append(update)
            writer.add_scalar("demos/return", demo["return"], update)
            writer.add_scalar("demos/distance", demo["distance"], update)
            state = {"agent": agent.state_dict(), "optimizer": optimizer.state_dict(), "obs_rms": obs_rms.state_dict(),
                     "return_rms": return_rms.state_dict(), "torch_rng": torch.get_rng_state(),
                     "numpy_rng": np.random.get_state(), "trajectories": trajectories, "checkpoints": checkpoints,
                     "update": update, "global_step": global_step}
            torch.save(state, resume_path + ".tmp")
            os.replace(resume_path + ".tmp", resume_path)
            print(f"update {update:4d}/{num_updates} step {global_step:8,d} SPS {sps:5d} "
                  f"| demo {len(checkpoints):3d}: return {demo['return']:8.1f} distance {demo['distance']:7.2f} "
                  f"episodes {len(demo['episode_lengths'])}", flush=True)

    meta = {
        "format_version": FORMAT_VERSION,
        "env_id": args.env,
        "env_kwargs": ENV_KWARGS.get(args.env, {}),
        "seed": args.seed,
        "checkpoint_every": checkpoint_every,
        "num_checkpoints": num_checkpoints,
        "min_demo_steps": args.min_demo_steps,
        "command": "python " + " ".join(sys.argv),
        "versions": {"numpy": np.__version__, "torch": torch.__version__, "gymnasium": gym.__version__,
                     "mujoco": mujoco.__version__},
    }
    save_demo_file(out_path, trajectories, checkpoints, meta)
    returns = np.array([t["return"] for t in trajectories])
    print(f"wrote {out_path}: {len(trajectories)} trajectories, returns {returns.min():.1f} .. {returns.max():.1f}")
    envs.close()
    writer.close()


if __name__ == "__main__":
    main()
