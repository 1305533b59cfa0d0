"""Behavioral Cloning from Observation (Torabi et al. 2018), the T-REX paper's first baseline (§5, App. C), on MuJoCo and
Atari (chosen from the env id), fed the same demo files as trex_mujoco.py / trex_atari.py.

    python bco.py --env HalfCheetah-v5 --stage 1
    python bco.py --env BreakoutNoFrameskip-v4

1. a uniform-random policy plays --pre-steps steps; its transitions (s, a, s') train an inverse dynamics model
   a ~ P(a | s, s') (MuJoCo: MLP regression; Atari: DQN CNN on both 4x84x84 stacks, 8x84x84);
2. the model labels the demo state pairs with actions (the demo actions are never used to learn);
3. a policy is behaviour-cloned on the labelled demo states (MuJoCo: the best demo of the stage, as the paper; Atari:
   all 12 demos). BCO(alpha): --iterations rounds of alpha * pre-steps policy steps added to the inverse model's data,
   relabel, re-clone; alpha = 0 is the paper's.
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
from functools import partial
from typing import Annotated, Optional

# speed: the frame resize is two small matmuls per step; OpenBLAS threads waking for each can make env steps many times
# slower when the cores are busy. Set before numpy loads.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import ale_py  # noqa: E402
import gymnasium as gym  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
import torch.nn as nn  # noqa: E402
import torch.nn.functional as F  # noqa: E402
import tyro  # noqa: E402
from gymnasium.wrappers import FrameStackObservation  # noqa: E402
from PIL import Image  # noqa: E402
from torch.utils.tensorboard import SummaryWriter  # noqa: E402

gym.register_envs(ale_py)

EVAL_SEED_OFFSET = 17  # evaluation env seeds: seed * 1000 + EVAL_SEED_OFFSET + episode, apart from training seeds
HERE = os.path.dirname(os.path.abspath(__file__))
if sys.platform.startswith("linux"):  # video: MuJoCo's GL backend (its docs: MUJOCO_GL); EGL renders without a display
    os.environ.setdefault("MUJOCO_GL", "egl")
STAGES = {"HalfCheetah-v5": (9, 12, 24), "Hopper-v5": (9, 12, 18), "Ant-v5": (12, 40)}
# the same env options as gen_demos_ppo.py and trex_mujoco.py (Ant-v5 without contact forces, 27-d)
ENV_KWARGS = {"Ant-v5": {"include_cfrc_ext_in_observation": False}}


@dataclass
class Args:
    env: Annotated[str, tyro.conf.arg(aliases=["--env-id"])] = "HalfCheetah-v5"
    """MuJoCo id (HalfCheetah-v5, ...) or Atari id (BreakoutNoFrameskip-v4, ...)"""
    stage: int = 1
    """MuJoCo: paper stage; BCO clones the best of its worst-N demos (paper §5.1)"""
    demos: str = os.path.join(HERE, "demos", "HalfCheetah-v5.npz")
    """demo file from gen_demos_ppo.py (default: the shipped demos/<env>.npz beside this script)"""
    seed: int = 1
    """seed of the random interaction, the networks and evaluation"""
    pre_steps: int = 20_000
    """steps of the uniform-random policy before the demonstrations (App. C)"""
    lr: float = 1e-4
    """Adam learning rate of both networks (App. C)"""
    l2: float = 1e-4
    """L2 regularisation (Adam weight decay) of both networks (App. C)"""
    idm_steps: int = 10_000
    """Adam steps of the inverse dynamics model per round"""
    bc_steps: int = 10_000
    """Adam steps of behaviour cloning per round"""
    batch_size: int = 64
    """transitions per Adam step"""
    alpha: float = 0.0
    """BCO(alpha): each post-demonstration round adds alpha * pre_steps policy steps"""
    iterations: int = 0
    """post-demonstration rounds (0: the paper's BCO(0))"""
    eval_episodes: int = 5
    """stochastic evaluation episodes (default: 5 MuJoCo, 30 full games Atari: the T-REX scripts', paper App. B, §5.2)"""
    run_name: Optional[str] = None
    """folder under runs/; None: <env>__bco__<seed>__<unix time>"""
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


def make_atari_env(env_id, render_mode=None):
    """Baselines' Atari stack, as the authors' code used it, without episodic life (BCO plays and is evaluated on
    full games): NoopReset(30) -> MaxAndSkip(4) -> FireReset -> gray 84x84 -> stack of 4 (oldest first)."""

    def thunk():
        env = MaxAndSkip(NoopReset(gym.make(env_id, render_mode=render_mode)))
        if "FIRE" in env.unwrapped.get_action_meanings():
            env = FireReset(env)
        return FrameStackObservation(WarpFrame(env), 4)

    return thunk


# ---- Demonstrations: state pairs (s_t, s_{t+1}) within episodes; actions only for a marked report ----
@dataclass
class Transitions:
    """Observations and where each transition's s_t is (s_{t+1} is the next one); never across an episode end."""

    obs: np.ndarray  # MuJoCo (N, obs_dim) float32; Atari (N, 84, 84) uint8 frames
    now: np.ndarray  # (M,) index of s_t (MuJoCo: a row of obs; Atari: the newest frame of the stack)
    first: np.ndarray  # Atari: (M,) index of the episode's first frame, for the stack padding
    actions: Optional[np.ndarray] = None  # the action taken at s_t, where known


def stacks(frames, index, first):
    """4-stacks ending at frames[index], oldest first, the episode's first frame repeated before it."""
    return frames[np.maximum(index[:, None] + np.arange(-3, 1), first[:, None])]


def load_mujoco_demo(path, env_id, stage):
    """The best trajectory of the stage's worst-N set (paper §5.1: BCO gets the best demo only)."""
    data, meta = read_demo_file(path, env_id)
    check_mujoco_demos(data, meta, path, env_id, stage)
    num = STAGES[env_id][stage - 1]
    best = np.argsort(data["traj_return"], kind="stable")[num - 1]
    start, end = data["traj_ptr"][best], data["traj_ptr"][best + 1]
    ep = data["episode_ptr"]
    bounds = np.concatenate([[start], ep[(ep > start) & (ep < end)], [end]]) - start
    now = np.concatenate([np.arange(a, b - 1) for a, b in zip(bounds[:-1], bounds[1:])])
    demo = Transitions(data["obs"][start:end], now, now, data["actions"][start:end][now])
    return demo, {"return": float(data["traj_return"][best]), "distance": float(data["traj_distance"][best]), "num_demos": num}


def load_atari_demos(path, env_id):
    """All demos (not the extrapolation set) of a trex_atari.py demo file, replay or frames form."""
    data, meta = read_demo_file(path, env_id)
    if problem := atari_demo_problem(data):
        raise UserError(
            f"demo file '{path}': {problem} (docs/demos.md's formats); make one with: python gen_demos_ppo.py --env {env_id}"
        )
    if "frames" in data:
        frames, ptr = data["frames"], data["episode_ptr"]
    else:
        frames, ptr = cached_replay(path, lambda: replay_all(data, meta, env_id, path))
    keep = np.flatnonzero(~data.get("episode_extrapolation", np.zeros(len(ptr) - 1, bool)))
    now = np.concatenate([np.arange(ptr[i], ptr[i + 1] - 1) for i in keep])
    first = np.concatenate([np.full(ptr[i + 1] - 1 - ptr[i], ptr[i]) for i in keep])
    actions = None
    if "frames" not in data:  # the replay form knows the actions: kept only to report the model's accuracy
        aptr = data["episode_ptr"]
        actions = np.concatenate([data["actions"][aptr[i] : aptr[i + 1]] for i in keep]).astype(np.int64)
    scores = data["episode_return"][keep]
    info = {"return": float(scores.max()), "mean_return": float(scores.mean()), "num_demos": len(keep)}
    return Transitions(frames, now, first, actions), info


def replay_all(data, meta, env_id, path):
    """Frames and per-episode frame offsets of every episode of a replay-form file, each score checked against the file's."""
    ptr, chunks, frame_ptr = data["episode_ptr"], [], [0]
    print(f"replaying {len(ptr) - 1} episodes of {path} (cached afterwards) ...", flush=True)
    for i in range(len(ptr) - 1):
        env = make_atari_env(env_id)()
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


# ---- Interaction: transitions of a policy, never paired across a reset (App. C) ----
def collect(env, policy, steps, seed, atari):
    """steps transitions of policy(obs) -> action; returns Transitions with the actions taken."""
    obs, _ = env.reset(seed=seed)
    store = [obs[-1] if atari else obs]
    now, first, actions = [], [], []
    episode_start = 0
    for _ in range(steps):
        action = policy(obs)
        obs, _, terminated, truncated, _ = env.step(action)
        now.append(len(store) - 1)
        first.append(episode_start)
        actions.append(action)
        store.append(obs[-1] if atari else obs)
        if terminated or truncated:
            obs, _ = env.reset()
            episode_start = len(store)
            store.append(obs[-1] if atari else obs)
    now = np.asarray(now)
    return Transitions(np.asarray(store), now, np.asarray(first), np.asarray(actions))


def merge(a, b):
    offset = len(a.obs)
    return Transitions(
        np.concatenate([a.obs, b.obs]),
        np.concatenate([a.now, b.now + offset]),
        np.concatenate([a.first, b.first + offset]),
        np.concatenate([a.actions, b.actions]),
    )


# ---- Networks: inverse dynamics model and policy ----
class MLP(nn.Module):
    def __init__(self, n_in, n_out):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(n_in, 256), nn.ReLU(), nn.Linear(256, 256), nn.ReLU(), nn.Linear(256, n_out))

    def forward(self, x):
        return self.net(x)


class DQNNet(nn.Module):
    """The DQN (Nature) CNN of App. C, on stacked uint8 frames; outputs action logits."""

    def __init__(self, in_channels, num_actions):
        super().__init__()
        self.net = nn.Sequential(
            nn.Conv2d(in_channels, 32, 8, stride=4),
            nn.ReLU(),
            nn.Conv2d(32, 64, 4, stride=2),
            nn.ReLU(),
            nn.Conv2d(64, 64, 3, stride=1),
            nn.ReLU(),
            nn.Flatten(),
            nn.Linear(64 * 7 * 7, 512),
            nn.ReLU(),
            nn.Linear(512, num_actions),
        )

    def forward(self, x):
        return self.net(x.float() / 255.0)


class Domain:
    """What differs between MuJoCo and Atari: inputs, losses, action choice."""

    def __init__(self, atari, obs_mean=None, obs_std=None, device="cpu"):
        self.atari, self.device = atari, device
        self.obs_mean, self.obs_std = obs_mean, obs_std

    def state(self, t, positions):
        """Network input of the states at obs positions (with their episodes' first positions, Atari)."""
        index, first = positions
        if self.atari:
            return torch.as_tensor(stacks(t.obs, index, first), device=self.device)
        return torch.as_tensor((t.obs[index] - self.obs_mean) / self.obs_std, dtype=torch.float32)

    def states(self, t, rows):
        """s_t of the transitions at rows: the policy's input."""
        return self.state(t, (t.now[rows], t.first[rows]))

    def idm_input(self, t, rows):
        """(s_t, s_{t+1}) of the transitions at rows, concatenated (Atari: 8x84x84, App. C)."""
        return torch.cat([self.states(t, rows), self.state(t, (t.now[rows] + 1, t.first[rows]))], 1)

    def idm_loss(self, output, target):
        if self.atari:
            return F.cross_entropy(output, torch.as_tensor(target, dtype=torch.long, device=self.device))
        return F.mse_loss(output, torch.as_tensor(target, dtype=torch.float32))

    def bc_loss(self, output, target):
        """Atari: cross-entropy of the action logits; MuJoCo: Gaussian NLL (the policy outputs mean and log-std, so that
        evaluation samples actions as the T-REX scripts' policies do)."""
        if self.atari:
            return self.idm_loss(output, target)
        mean, log_std = output.chunk(2, -1)
        log_std = log_std.clamp(-5, 2)
        return (((torch.as_tensor(target) - mean) / log_std.exp()) ** 2 / 2 + log_std).sum(-1).mean()

    def obs_input(self, obs):
        """The policy's input for one env observation."""
        if self.atari:
            return torch.as_tensor(obs[None], device=self.device)
        return torch.as_tensor((obs[None] - self.obs_mean) / self.obs_std, dtype=torch.float32)

    def labels(self, output):
        return output.argmax(1).cpu().numpy() if self.atari else output.clamp(-1, 1).detach().numpy()


def make_nets(env, atari, random_data, device):
    """The input handling, the inverse model and the policy (MuJoCo inputs normalised by the random data's statistics)."""
    if atari:
        num_actions = env.action_space.n
        return Domain(True, device=device), DQNNet(8, num_actions).to(device), DQNNet(4, num_actions).to(device)
    domain = Domain(False, random_data.obs.mean(0), random_data.obs.std(0) + 1e-6)
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    return domain, MLP(2 * obs_dim, act_dim), MLP(obs_dim, 2 * act_dim)


def cloned_policy(policy_net, domain, env):
    """BCO(alpha)'s interaction policy: the cloned policy's most likely action (MuJoCo: its mean, clipped)."""

    def act(obs):
        with torch.no_grad():
            out = policy_net(domain.obs_input(obs))
        if domain.atari:
            return int(out.argmax())
        return np.clip(out.chunk(2, -1)[0].numpy()[0], env.action_space.low, env.action_space.high)

    return act


def train(net, inputs, rows, targets, loss_fn, steps, tag, lr, l2, batch_size, rng, writer):
    """Adam (lr, L2 as weight decay) on random minibatches of the rows (net(inputs(rows)) against targets[rows]); returns
    the last mean loss."""
    optimizer = torch.optim.Adam(net.parameters(), lr=lr, weight_decay=l2)
    running, start_time = [], time.time()
    for step in range(1, steps + 1):
        batch = rows[rng.integers(0, len(rows), batch_size)]
        loss = loss_fn(net(inputs(batch)), targets[batch])
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        running.append(loss.item())
        if step % 1000 == 0 or step == steps:
            writer.add_scalar(f"losses/{tag}", np.mean(running), step)
            times = elapsed_and_left(start_time, step, steps)
            print(f"{tag} step {step:6d}/{steps} loss {np.mean(running):.4f} | {times}", flush=True)
            last, running = np.mean(running), []
    return float(last)


def predict(net, inputs, rows, domain, chunk=256):
    """The net's labels (Atari: actions, MuJoCo: clipped to [-1, 1]) of inputs(rows), chunk rows at a time."""
    with torch.no_grad():
        return np.concatenate([domain.labels(net(inputs(rows[s : s + chunk]))) for s in range(0, len(rows), chunk)])


def idm_quality(predicted, true, atari):
    """Atari: accuracy; MuJoCo: mean squared error per action dimension."""
    return float(np.mean(predicted == true)) if atari else float(np.mean((predicted - true) ** 2))


# ---- Evaluation (as the T-REX scripts: MuJoCo 5 rollouts, distance and return; Atari 30 full games) ----
def evaluate_policy(policy_net, env_id, atari, domain, episodes, seed, video_path=None):
    render_mode = "rgb_array" if video_path else None
    env = (make_atari_env(env_id, render_mode) if atari else make_mujoco_env(env_id, render_mode))()
    generator = torch.Generator().manual_seed(seed)
    returns, distances = [], []
    for ep in range(episodes):
        obs, _ = env.reset(seed=seed + ep)
        done, score = False, 0.0
        frames = [env.render()] if video_path and ep == 0 else None  # video: the reset frame, then one per step
        while not done:
            with torch.no_grad():
                out = policy_net(domain.obs_input(obs)).cpu()
                if atari:
                    action = int(torch.multinomial(out.softmax(-1), 1, generator=generator))
                else:
                    mean, log_std = out.chunk(2, -1)
                    action = (mean + log_std.clamp(-5, 2).exp() * torch.randn(mean.shape, generator=generator)).numpy()[0]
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
    demo, demo_info = load_atari_demos(args.demos, args.env) if atari else load_mujoco_demo(args.demos, args.env, args.stage)
    run_dir = make_run_dir(args.run_name or f"{args.env}__bco__{args.seed}__{int(time.time())}")
    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    device = torch.device("cuda" if atari and torch.cuda.is_available() and args.cuda else "cpu")
    if not atari:
        torch.set_num_threads(1)
    writer = SummaryWriter(run_dir)
    writer.add_text("hyperparameters", "|param|value|\n|-|-|\n" + "\n".join(f"|{k}|{v}|" for k, v in vars(args).items()))
    env = (make_atari_env(args.env) if atari else make_mujoco_env(args.env))()
    env.action_space.seed(args.seed)
    rng = np.random.default_rng(args.seed)
    fit = dict(lr=args.lr, l2=args.l2, batch_size=args.batch_size, rng=rng, writer=writer)
    print(
        f"{args.env}: BCO on {len(demo.now)} demo transitions ({demo_info['num_demos']} demos"
        f"{'' if atari else ', the best of stage ' + str(args.stage)}); {args.pre_steps:,} random steps"
    )

    # 1. pre-demonstration interaction: a uniform-random policy; 10 % held out to measure the model
    random_data = collect(env, lambda obs: env.action_space.sample(), args.pre_steps, args.seed, atari)
    domain, idm, policy_net = make_nets(env, atari, random_data, device)
    held = rng.permutation(len(random_data.now))
    held_out, idm_rows = held[: len(held) // 10], held[len(held) // 10 :]
    data, history, demo_rows, extra_steps = random_data, [], np.arange(len(demo.now)), int(args.alpha * args.pre_steps)
    for round_ in range(args.iterations + 1):
        # 2. inverse dynamics model on the interaction transitions
        pairs = partial(domain.idm_input, data)
        idm_loss = train(idm, pairs, idm_rows, data.actions, domain.idm_loss, args.idm_steps, f"idm_round{round_}", **fit)
        # 3. label the demo state pairs, then behaviour-clone on them
        inferred = predict(idm, partial(domain.idm_input, demo), demo_rows, domain)
        states = partial(domain.states, demo)
        bc_loss = train(policy_net, states, demo_rows, inferred, domain.bc_loss, args.bc_steps, f"bc_round{round_}", **fit)
        held_labels = predict(idm, partial(domain.idm_input, random_data), held_out, domain)
        held_quality = idm_quality(held_labels, random_data.actions[held_out], atari)
        demo_quality = None if demo.actions is None else idm_quality(inferred, demo.actions, atari)  # a report only
        history.append(report_round(round_, idm_loss, bc_loss, held_quality, demo_quality, atari, writer))
        if round_ < args.iterations:  # BCO(alpha): more interaction with the cloned policy
            extra = collect(env, cloned_policy(policy_net, domain, env), extra_steps, args.seed + round_ + 1, atari)
            idm_rows = np.concatenate([idm_rows, len(data.now) + np.arange(len(extra.now))])
            data = merge(data, extra)
    env.close()

    episodes, eval_seed = args.eval_episodes, args.seed * 1000 + EVAL_SEED_OFFSET
    video_path = os.path.join("videos", os.path.basename(run_dir), "eval-episode-0.webp") if args.capture_video else None
    policy_metrics = evaluate_policy(policy_net, args.env, atari, domain, episodes, eval_seed, video_path)
    # obs_rms: the MuJoCo policy's input normalisation, (obs - mean) / std with the random-interaction statistics
    obs_rms = None if atari else {"mean": domain.obs_mean, "std": domain.obs_std}
    policy = {"env": args.env, "agent": policy_net.state_dict(), "obs_rms": obs_rms, "idm": idm.state_dict()}
    save_atomic(os.path.join(run_dir, "policy.pt"), lambda p: torch.save(policy, p))
    m = policy_metrics
    if atari:
        print(f"policy: score {m['mean_return']:.1f} +- {m['std_return']:.1f} over {episodes} games, best", end=" ")
        print(f"{m['best_episode']:g} (best demo {demo_info['return']:g})")
    else:
        print(f"policy: distance {m['mean_distance']:.2f} +- {m['std_distance']:.2f}, return {m['mean_return']:.1f}", end=" ")
        print(f"(cloned demo: distance {demo_info['distance']:.2f})")
    writer.add_scalar("eval/mean_return", policy_metrics["mean_return"], 0)
    demos_summary = {"best_return": demo_info["return"]}
    demos_summary.update({"mean_return": demo_info["mean_return"]} if atari else {"best_distance": demo_info["distance"]})
    results = {"env": args.env, "algo": "bco", "seed": args.seed, "stage": None if atari else args.stage}
    results.update(num_demos=demo_info["num_demos"], demo_transitions=int(len(demo.now)), demos=demos_summary)
    results.update(alpha=args.alpha, iterations=args.iterations, inverse_model=history, policy=policy_metrics)
    results["total_timesteps"] = int(args.pre_steps + args.iterations * extra_steps)
    writer.close()
    write_results(os.path.join(run_dir, "results.json"), results, t0, args)


def report_round(round_, idm_loss, bc_loss, held_quality, demo_quality, atari, writer):
    """Print and log a round's losses and the inverse model's quality (MuJoCo MSE, Atari accuracy); its results entry."""
    name = "accuracy" if atari else "mse"
    note = "" if demo_quality is None else f", on demo transitions {demo_quality:.3f} (demo actions used for this report only)"
    print(f"round {round_}: inverse model held-out random {name} {held_quality:.3f}{note}")
    writer.add_scalar(f"idm/heldout_random_{name}", held_quality, round_)
    if demo_quality is not None:
        writer.add_scalar(f"idm/demo_{name}", demo_quality, round_)
    entry = {"round": round_, "idm_loss": idm_loss, "bc_loss": bc_loss, f"idm_heldout_{name}": held_quality}
    return entry | {f"idm_demo_{name}": demo_quality}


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


# ---- input checks and files ----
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


def env_from_argv(argv, default):
    """The --env (or --env-id) value on the command line, read before tyro parses the rest."""
    for i, arg in enumerate(argv):
        if arg in ("--env", "--env-id") and i + 1 < len(argv):
            return argv[i + 1]
        if arg.startswith(("--env=", "--env-id=")):
            return arg.split("=", 1)[1]
    return default


def env_defaults(env_id):
    """The Args defaults that depend on the env: its shipped demo file and the evaluation episodes. An unknown env gets
    the MuJoCo values (run() then rejects it in one line)."""
    atari = env_id in gym.registry and is_atari(env_id)
    return {"demos": os.path.join(HERE, "demos", f"{env_id}.npz"), "eval_episodes": 30 if atari else 5}


def is_atari(env_id):
    return "ale_py" in str(gym.spec(env_id).entry_point)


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
    for name, least in {
        "pre_steps": 10,
        "idm_steps": 1,
        "bc_steps": 1,
        "batch_size": 1,
        "eval_episodes": 1,
        "iterations": 0,
    }.items():
        if getattr(args, name) < least:
            raise UserError(f"--{name.replace('_', '-')} must be at least {least}, not {getattr(args, name)}")
    if args.iterations > 0 and int(args.alpha * args.pre_steps) < 1:
        raise UserError(
            f"--alpha {args.alpha} x --pre-steps {args.pre_steps} gives no policy steps per round; pass a larger --alpha"
        )
    if os.path.isfile(args.demos) and not zipfile.is_zipfile(args.demos):
        raise UserError(f"'{args.demos}' is not a demo file (not an .npz archive); make one with gen_demos_ppo.py")
    if args.capture_video:
        check_renderer((make_atari_env if is_atari(args.env) else make_mujoco_env)(args.env, "rgb_array"))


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


def make_run_dir(run_name):
    run_dir = os.path.join("runs", run_name)
    os.makedirs(run_dir, exist_ok=True)
    return run_dir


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
    # Adam's L2 term drives the weights of dead units geometrically to 0, through float32's denormal range, where CPU
    # convolutions crawl (the Breakout IDM slowed from 0.12 to 0.5 s per step)
    torch.set_flush_denormal(True)
    try:
        run(args)
    except UserError as e:
        sys.exit(f"error: {e}")


if __name__ == "__main__":
    main()
