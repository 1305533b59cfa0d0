"""T-REX on Atari (Brown et al. 2019, §5.2; App. D "Atari reward learning details"; App. G attention maps), one file:
ranked demos -> snippet pairs with the progress prior -> reward net on masked frame stacks -> PPO on sigmoid(r_hat) ->
evaluation.

    python trex_atari.py --env BreakoutNoFrameskip-v4

"50M frames" in the paper means 5e7 *agent steps* in the authors' code (2e8 frames); --total-timesteps counts agent
steps. Demo files come from gen_demos_ppo.py (replay form: actions and reset seeds, frames regenerated on load) or hold
the frames themselves (your own recordings). benchmarks/atari_ale_vector_env.py runs this script's PPO on ale-py's
C++ vector env instead, for many cores or a GPU.
"""

import csv
import hashlib
import json
import os
import random
import sys
import time
import warnings
from dataclasses import dataclass
from typing import Annotated, Optional

# The frame resize is two small matmuls per step; OpenBLAS threads waking for each made env steps up to
# 20x slower when other jobs share the cores. Set before numpy loads.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import ale_py
import gymnasium as gym
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
import torch.nn as nn  # noqa: E402
import torch.nn.functional as F  # noqa: E402
import torch.optim as optim  # noqa: E402
import tyro  # noqa: E402
from gymnasium.wrappers import FrameStackObservation  # noqa: E402
from PIL import Image  # noqa: E402
from torch.distributions.categorical import Categorical  # noqa: E402
from torch.utils.tensorboard import SummaryWriter  # noqa: E402

gym.register_envs(ale_py)


EVAL_SEED_OFFSET = 17  # evaluation env seeds: seed * 1000 + EVAL_SEED_OFFSET + episode, apart from training seeds
REWARD_LOG_EVERY = 1000  # reward-learning Adam steps between its log lines and its resume checkpoints
REWARD_PASS_BATCH = 256  # frame stacks per reward-net pass over a PPO rollout (a 29 MB float32 copy at a time)
# (top, bottom) rows zeroed in all 4 frames (after /255), the authors' per-game masks: paper App. D masks the score
# and the lives left in every game, and also Beam Rider's sector and enemies left, the bottom of Enduro's dashboard
# (the car's position in the race), Seaquest's divers and oxygen, Hero's power and inventory
MASKS = {
    "Breakout": (10, 0),
    "Pong": (10, 0),
    "SpaceInvaders": (10, 0),
    "MontezumaRevenge": (10, 0),
    "BeamRider": (16, 11),
    "Enduro": (0, 14),
    "Hero": (0, 30),
    "Qbert": (12, 0),
    "Seaquest": (12, 16),
    "MsPacman": (0, 15),
    "VideoPinball": (15, 0),
}


def shipped_demos(env_id):
    """The demo file shipped for env_id: demos/<env>.npz beside this script."""
    return os.path.join(os.path.dirname(os.path.abspath(__file__)), "demos", f"{env_id}.npz")


@dataclass
class Args:
    env: Annotated[str, tyro.conf.arg(aliases=["--env-id"])] = "BreakoutNoFrameskip-v4"
    """Atari id, <Game>NoFrameskip-v4"""
    demos: str = shipped_demos("BreakoutNoFrameskip-v4")
    """demo file (gen_demos_ppo.py replay form, or a frames file); the shipped demos/<env>.npz unless given"""
    preferences: Optional[str] = None
    """CSV of pairwise labels on demo names (A,B,label[,scoreA,scoreB]; label 1: B preferred); None: rank by true return"""
    seed: int = 1
    """seed of pair sampling, the reward net, PPO and evaluation"""

    # reward learning (paper §5.2 "Experimental Setup", App. D)
    num_pairs: int = 6000
    """training snippet pairs (6,000; 2,000 in Enduro mode)"""
    num_val_pairs: int = 500
    """held-out validation pairs, drawn like the training pairs (their accuracy is reported)"""
    min_snippet_len: int = 50
    """shortest snippet, in frame stacks before keeping every 2nd"""
    max_snippet_len: int = 100
    """snippet length L ~ U{min..max-1}; every 2nd stack is kept (25-50 stacks)"""
    enduro_mode: bool = False
    """pairs of whole trajectories, cropped 0-5 stacks, down-sampled by a shared stride 3-6 (App. D); on for Enduro only"""
    reward_steps: int = 30_000
    """Adam steps (30,000 = 5 epochs over 6,000 pairs; 10,000 in Enduro mode)"""
    reward_batch_size: int = 1
    """snippet pairs per Adam step (the authors' code: 1)"""
    reward_lr: float = 5e-5
    """Adam learning rate of the reward net"""
    reward_only: bool = False
    """stop after reward learning and its evaluation"""
    reward_model: Optional[str] = None
    """reuse a reward net and skip reward learning: a run's reward_model.pt or the authors' .params file; None: learn one"""
    attention_maps: bool = True
    """App. G occlusion maps of the max- and min-reward demo observations (a few CPU seconds)"""

    # PPO on sigmoid(r_hat): the authors' Baselines ppo2 Atari settings (paper App. D: Baselines defaults, 9 workers),
    # which are CleanRL ppo_atari's but for 9 envs, 50M steps and a clip range annealed to 0
    total_timesteps: int = 50_000_000
    """PPO agent steps (the paper's "50M"; 4 frames each)"""
    anneal_timesteps: Optional[int] = None
    """agent steps over which the learning rate and clip range anneal to 0 (None: --total-timesteps); a run shorter
    than this is the first part of a longer run's schedule, e.g. 2M steps of the paper's 50M"""
    num_envs: int = 9
    """parallel envs (the authors used 9)"""
    num_steps: int = 128
    """steps per env per rollout"""
    learning_rate: float = 2.5e-4
    """Adam learning rate, linearly annealed to 0"""
    gamma: float = 0.99
    """discount"""
    gae_lambda: float = 0.95
    """GAE lambda"""
    num_minibatches: int = 4
    """minibatches per epoch"""
    update_epochs: int = 4
    """epochs per update"""
    clip_coef: float = 0.1
    """PPO clip range, linearly annealed to 0"""
    ent_coef: float = 0.01
    """entropy bonus"""
    vf_coef: float = 0.5
    """value loss weight"""
    max_grad_norm: float = 0.5
    """gradient clipping"""

    eval_episodes: int = 30
    """stochastic full-game episodes of the final policy (paper: 30)"""
    run_name: Optional[str] = None
    """folder under runs/; None: <env>__trex__<gt|preferences>__<seed>__<unix time>"""
    save_every: int = 50
    """PPO updates between resume checkpoints"""
    resume: bool = False
    """continue the run in runs/<run_name> from its last checkpoint"""
    capture_video: bool = False
    """save the first evaluation episode as an animated WebP in videos/<run_name>/"""
    cuda: bool = True
    """use the GPU when there is one"""


def make_env(env_id, training, render_mode=None):
    """NoopReset(30) -> MaxAndSkip(4) -> [EpisodicLife, RL training only] -> FireReset -> gray 84x84 -> stack of 4,
    oldest first. No reward clipping: the true score is recorded, and T-REX's PPO never sees the true reward."""

    def thunk():
        env = gym.make(env_id, render_mode=render_mode)  # NoFrameskip-v4: frameskip 1, no sticky actions
        env = MaxAndSkip(NoopReset(env))
        if training:
            env = EpisodicLife(env)
        if "FIRE" in env.unwrapped.get_action_meanings():
            env = FireReset(env)
        return FrameStackObservation(WarpFrame(env), 4)

    return thunk


def make_vector_env(env_id, num_envs):
    """PPO's envs. SAME_STEP autoreset: the step that ends an episode returns the reset observation, and the final one
    in infos["final_obs"], as CleanRL's loop assumes (gymnasium 1.x's default, NEXT_STEP, adds a step that is no
    transition). Envs in subprocesses pay only when there are cores to spare."""
    vector_env = gym.vector.AsyncVectorEnv if (os.cpu_count() or 1) > 4 else gym.vector.SyncVectorEnv
    return vector_env(
        [make_env(env_id, training=True) for _ in range(num_envs)], autoreset_mode=gym.vector.AutoresetMode.SAME_STEP
    )


def game_of(env_id):
    return env_id.split("NoFrameskip")[0]


# ---- Demonstrations (paper §5.2 "Demonstrations": 12 PPO checkpoints, one full episode each) ----
@dataclass
class Demo:
    """One full-game episode, kept together with its score and name, so that a ranking can never pair one trajectory
    with another's return."""

    name: str  # checkpoint name, e.g. "00050"; what a preferences CSV refers to
    true_return: float
    frames: np.ndarray  # (T+1, 84, 84) uint8, the newest frame of each observation o_0..o_T
    extrapolation: bool  # held out: the extrapolation set, never trained on


def stack_indices(t):
    """Frame indices of the 4-stacks at positions t, oldest first; the first frame repeats at the start, as
    FrameStackObservation pads after reset."""
    return np.maximum(np.asarray(t)[..., None] + np.arange(-3, 1), 0)


def replay_episode(env_id, seed, actions):
    """Regenerate one episode's frames from its reset seed and actions; returns (frames o_0..o_T, the true reward of
    each step 1..T); the score is their sum."""
    env = make_env(env_id, training=False)()
    obs, _ = env.reset(seed=int(seed))
    frames, rewards = [obs[-1]], []
    for action in actions:
        obs, reward, terminated, truncated, _ = env.step(int(action))
        frames.append(obs[-1])
        rewards.append(float(reward))
        if terminated or truncated:
            break
    env.close()
    return np.asarray(frames), np.asarray(rewards)


def replay_all(data, meta, env_id, path):
    """Frames and per-episode frame offsets of every episode of a replay-form file, each score checked against the file's."""
    ptr, chunks, frame_ptr = data["episode_ptr"], [], [0]
    print(f"replaying {len(ptr) - 1} episodes of {path} (cached afterwards) ...", flush=True)
    for i in range(len(ptr) - 1):
        frames, rewards = replay_episode(env_id, data["episode_seed"][i], data["actions"][ptr[i] : ptr[i + 1]])
        if rewards.sum() != data["episode_return"][i] or len(frames) != ptr[i + 1] - ptr[i] + 1:
            raise UserError(
                f"replay of episode {data['episode_name'][i]} in '{path}' gave score {rewards.sum():g}, the file says "
                f"{data['episode_return'][i]:g} (made with ale-py {meta.get('versions', {}).get('ale_py', '?')}, this is "
                f"ale-py {ale_py.__version__}); regenerate it with gen_demos_ppo.py or use a frames file"
            )
        chunks.append(frames)
        frame_ptr.append(frame_ptr[-1] + len(frames))
    return np.concatenate(chunks), np.asarray(frame_ptr, np.int64)


def load_demos(path, env_id):
    """The demos of a demo file in either form, sorted worst -> best by true return, then the extrapolation set sorted the
    same way. Replayed frames are cached beside the file."""
    data, meta = read_demo_arrays(path, env_id)
    if "frames" in data:
        frames, ptr = data["frames"], data["episode_ptr"]
    else:
        frames, ptr = cached_replay(path, lambda: replay_all(data, meta, env_id, path))
    extrapolation = data.get("episode_extrapolation", np.zeros(len(ptr) - 1, bool))
    demos = [
        Demo(str(name), float(ret), frames[ptr[i] : ptr[i + 1]], bool(extrapolation[i]))
        for i, (name, ret) in enumerate(zip(data["episode_name"], data["episode_return"]))
    ]
    return sorted(demos, key=lambda d: (d.extrapolation, d.true_return))


# ---- Ranking: by true return, or by human preferences (paper §5.3, App. F; read_preferences below) ----
def ranked_pairs_by_score(demos):
    """Every (worse, better) pair of demos with different true scores (ties give no label)."""
    return [(i, j) for i in range(len(demos)) for j in range(len(demos)) if demos[i].true_return < demos[j].true_return]


# ---- Snippet pairs (paper §5.2: progress prior; App. D: Enduro's whole down-sampled trajectories) ----
# A snippet is an index range into one demo's frames: (demo, start, count, stride); stacks never copied.
def sample_pairs(lengths, ranked_pairs, num_pairs, snippet_len, enduro, rng):
    """Draw num_pairs snippet pairs from ranked_pairs, a list of (worse, better) demo indices; snippet_len = (min, max).
    Returns int64 arrays a, b of shape (num_pairs, 4) = (demo, start, count, stride) and labels (1: b better)."""
    a, b, labels = np.zeros((num_pairs, 4), np.int64), np.zeros((num_pairs, 4), np.int64), np.zeros(num_pairs, np.int64)
    for k in range(num_pairs):
        worse, better = ranked_pairs[rng.integers(len(ranked_pairs))]
        if enduro:
            stride = rng.integers(3, 7)  # one stride for both, crops 0..5 each
            start_worse, start_better = rng.integers(0, 6), rng.integers(0, 6)
            snip_worse = (worse, start_worse, len(range(start_worse, lengths[worse], stride)), stride)
            snip_better = (better, start_better, len(range(start_better, lengths[better], stride)), stride)
        else:
            length = min(rng.integers(*snippet_len), lengths[worse], lengths[better])
            start_worse = rng.integers(0, min(lengths[worse], lengths[better]) - length + 1)
            start_better = rng.integers(start_worse, lengths[better] - length + 1)  # progress prior: better starts later
            count = len(range(0, length, 2))
            snip_worse, snip_better = (worse, start_worse, count, 2), (better, start_better, count, 2)
        if rng.random() < 0.5:
            a[k], b[k], labels[k] = snip_worse, snip_better, 1
        else:
            a[k], b[k], labels[k] = snip_better, snip_worse, 0
    return a, b, labels


# ---- Reward net (paper §5.2 "Experimental Setup"; layer names as the authors', so their .params load strictly) ----
class RewardNet(nn.Module):
    def __init__(self):
        super().__init__()
        self.conv1 = nn.Conv2d(4, 16, 7, stride=3)
        self.conv2 = nn.Conv2d(16, 16, 5, stride=2)
        self.conv3 = nn.Conv2d(16, 16, 3, stride=1)
        self.conv4 = nn.Conv2d(16, 16, 3, stride=1)
        self.fc1 = nn.Linear(784, 64)
        self.fc2 = nn.Linear(64, 1)

    def forward(self, x):
        """x: (N, 4, 84, 84) masked stacks in [0, 1] (channels = frames, oldest first); r_hat per stack."""
        for conv in (self.conv1, self.conv2, self.conv3, self.conv4):
            x = F.leaky_relu(conv(x))
        return self.fc2(F.leaky_relu(self.fc1(x.flatten(1)))).squeeze(-1)


def preprocess(stacks, mask, device):
    """uint8 stacks (N, 4, 84, 84) -> float in [0, 1] with the score/lives rows zeroed (paper §5.2, App. D)."""
    x = torch.as_tensor(stacks, device=device).float().div_(255.0)  # in place: the same values, one pass fewer
    top, bottom = mask
    x[:, :, :top] = 0.0
    if bottom:
        x[:, :, 84 - bottom :] = 0.0
    return x


def snippet_returns(net, demos_frames, snippets, mask, device):
    """Predicted return (sum of r_hat) of each snippet, all in one forward pass."""
    stacks, owner = [], []
    for k, (demo, start, count, stride) in enumerate(snippets):
        stacks.append(demos_frames[demo][stack_indices(start + stride * np.arange(count))])
        owner.append(np.full(count, k))
    rewards = net(preprocess(np.concatenate(stacks), mask, device))
    owner = torch.as_tensor(np.concatenate(owner), device=device)
    return torch.zeros(len(snippets), device=device).index_add(0, owner, rewards)


def trex_loss(returns_a, returns_b, labels):
    """Paper eq. 3 (Bradley-Terry): cross-entropy with the two predicted returns as logits."""
    return F.cross_entropy(torch.stack([returns_a, returns_b], 1), labels)


def pair_accuracy(net, demos_frames, pairs, mask, device, chunk=16):
    """Share of snippet pairs (a, b, labels) whose better snippet the net predicts the higher return."""
    a, b, labels = pairs
    correct = []
    with torch.no_grad():
        for s in range(0, len(labels), chunk):
            returns = snippet_returns(net, demos_frames, np.concatenate([a[s : s + chunk], b[s : s + chunk]]), mask, device)
            n = len(labels[s : s + chunk])
            correct.append(((returns[n:] > returns[:n]).long().cpu().numpy() == labels[s : s + chunk]))
    return float(np.concatenate(correct).mean())


# ---- Reward learning (paper §5.2: Adam, one pair per step) ----
def learn_reward(frames, train_pairs, val_pairs, mask, device, writer, seed, steps, batch_size, lr, checkpoint_path):
    """Train a reward net on the snippet pairs train_pairs (a, b, labels, as sample_pairs returns them) of the demos'
    frames; returns it and its accuracy on the held-out val_pairs. Every REWARD_LOG_EVERY steps it checkpoints to
    checkpoint_path, and continues from it if it exists (only --resume reaches a run folder that holds one: Enduro
    mode's whole trajectories take hours on a CPU)."""
    a, b, pair_labels = train_pairs
    net = RewardNet().to(device, memory_format=torch.channels_last)  # channels_last: faster convs on a CPU
    optimizer = optim.Adam(net.parameters(), lr=lr)
    order, rng, first_step = np.array([], np.int64), np.random.default_rng([seed, 3]), 1
    if os.path.exists(checkpoint_path):  # resume: the net, its optimizer and the pair order
        checkpoint = load_checkpoint(checkpoint_path, device, net=net, optimizer=optimizer)
        order, rng.bit_generator.state, first_step = checkpoint["order"], checkpoint["rng"], checkpoint["step"] + 1
        print(f"resumed reward learning at step {first_step}")
    running_loss, running_acc, t0 = 0.0, 0.0, time.time()
    for step in range(first_step, steps + 1):
        if len(order) < batch_size:  # epochs over the pairs, reshuffled each time
            order = np.concatenate([order, rng.permutation(len(pair_labels))])
        batch, order = order[:batch_size], order[batch_size:]
        returns = snippet_returns(net, frames, np.concatenate([a[batch], b[batch]]), mask, device)
        returns_a, returns_b = returns[: len(batch)], returns[len(batch) :]
        labels = torch.as_tensor(pair_labels[batch], device=device)
        loss = trex_loss(returns_a, returns_b, labels)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        running_loss += loss.item()
        running_acc += ((returns_b > returns_a).long() == labels).float().mean().item()
        if step % REWARD_LOG_EVERY == 0 or step == steps:
            n = step % REWARD_LOG_EVERY or REWARD_LOG_EVERY
            writer.add_scalar("losses/reward_loss", running_loss / n, step)
            writer.add_scalar("reward/train_accuracy", running_acc / n, step)
            progress = f"loss {running_loss / n:.4f} train acc {running_acc / n:.3f}"
            times = elapsed_and_left(t0, step - first_step + 1, steps - first_step + 1)
            print(f"reward step {step:6d}/{steps} {progress} | {times}", flush=True)
            running_loss, running_acc = 0.0, 0.0
            state = {"order": order, "rng": rng.bit_generator.state, "step": step}
            save_checkpoint(checkpoint_path, net=net, optimizer=optimizer, **state)  # resume: checkpoint
    net = net.to(memory_format=torch.contiguous_format)  # as a reloaded reward_model.pt: the same r_hat to the bit
    val_accuracy = pair_accuracy(net, frames, val_pairs, mask, device)
    writer.add_scalar("reward/val_accuracy", val_accuracy, steps)
    return net, val_accuracy


# ---- Reward evaluation (paper §5.2 "Reward Extrapolation", Fig. 4; App. G attention maps) ----
def spearman(x, y):
    def ranks(v):
        order = np.argsort(v, kind="stable")
        r = np.empty(len(v))
        r[order] = np.arange(len(v))
        for value in np.unique(v):  # ties share their mean rank
            r[v == value] = r[v == value].mean()
        return r

    return float(np.corrcoef(ranks(np.asarray(x)), ranks(np.asarray(y)))[0, 1])


def pearson(x, y):
    return float(np.corrcoef(x, y)[0, 1])


def per_state_rewards(net, frames, mask, device, batch=512):
    """r_hat of every observation o_0..o_T of one episode."""
    with torch.no_grad():
        return np.concatenate(
            [
                net(preprocess(frames[stack_indices(np.arange(s, min(s + batch, len(frames))))], mask, device)).cpu().numpy()
                for s in range(0, len(frames), batch)
            ]
        )


def evaluate_reward(net, demos, mask, device):
    """Predicted vs true return of every episode in the demo file, the training demos and the held-out extrapolation set:
    Pearson and Spearman of the summed r_hat (the paper's predicted return) and of the mean r_hat per state. Returns the
    metrics and each episode's r_hat per state."""
    rewards = [per_state_rewards(net, d.frames, mask, device) for d in demos]
    true, held = np.array([d.true_return for d in demos]), np.array([d.extrapolation for d in demos])
    # Equal-length snippet pairs fix r_hat only up to a constant c, and c * length enters the sum of an episode: so the
    # mean r_hat per state is reported too, the one ranking free of c.
    pred, per_state = np.array([r.sum() for r in rewards]), np.array([r.mean() for r in rewards])
    metrics = {}
    for suffix, values in (("", pred), ("_per_state", per_state)):
        for part, keep in (("all", np.ones_like(held)), ("demos", ~held), ("heldout", held)):
            enough = keep.sum() > 1  # always so for all and demos
            metrics[f"pearson_{part}{suffix}"] = pearson(true[keep], values[keep]) if enough else None
            metrics[f"spearman_{part}{suffix}"] = spearman(true[keep], values[keep]) if enough else None
    metrics["trajectories"] = [
        {
            "name": d.name,
            "true_return": d.true_return,
            "predicted_return": float(p),
            "mean_predicted_reward": float(m),
            "length": len(d.frames),
            "demo": not d.extrapolation,
        }
        for d, p, m in zip(demos, pred, per_state)
    ]
    return metrics, rewards


def plot_extrapolation(demos, rewards, metrics, title, train_label):
    """Fig. 4: predicted vs true return, the predictions rescaled to the true range (left: summed r_hat, as the paper;
    right: mean r_hat per state)."""
    true, held = np.array([d.true_return for d in demos]), np.array([d.extrapolation for d in demos])
    fig, axes = plt.subplots(1, 2, figsize=(10, 4.5))
    for ax, values, suffix, label in (
        (axes[0], np.array([r.sum() for r in rewards]), "", "predicted return (rescaled)"),
        (axes[1], np.array([r.mean() for r in rewards]), "_per_state", "mean r_hat per state (rescaled)"),
    ):
        scaled = (values - values.min()) / (values.max() - values.min() + 1e-12) * (true.max() - true.min()) + true.min()
        ax.plot([true.min(), true.max()], [true.min(), true.max()], "k--", lw=1, label="perfect")
        ax.scatter(true[held], scaled[held], c="tab:blue", s=22, label="extrapolation set (held out)")
        ax.scatter(true[~held], scaled[~held], c="tab:red", s=22, label=f"demos ({train_label})")
        ax.set_xlabel("ground-truth return")
        ax.set_ylabel(label)
        rho = metrics[f"spearman_heldout{suffix}"]
        ax.set_title(
            f"{title}: Spearman {metrics[f'spearman_all{suffix}']:.2f}, held out {float('nan') if rho is None else rho:.2f}",
            fontsize=10,
        )
        ax.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    return fig


def attention_map(net, stack, mask, device):
    """App. G: slide a 3x3 zero occluder (stride 1) over each of the 4 frames; accumulate per pixel the
    change |sigmoid(r_hat(occluded)) - sigmoid(r_hat(stack))|. Returns (4, 84, 84)."""
    x = preprocess(stack[None], mask, device)[0]
    heat = torch.zeros(4, 84, 84)
    positions = [(f, i, j) for f in range(4) for i in range(82) for j in range(82)]
    with torch.no_grad():
        base = torch.sigmoid(net(x[None]))[0]
        for s in range(0, len(positions), 1024):
            chunk = positions[s : s + 1024]
            occluded = x.repeat(len(chunk), 1, 1, 1)
            for n, (f, i, j) in enumerate(chunk):
                occluded[n, f, i : i + 3, j : j + 3] = 0.0
            delta = (torch.sigmoid(net(occluded)) - base).abs().cpu()
            for n, (f, i, j) in enumerate(chunk):
                heat[f, i : i + 3, j : j + 3] += delta[n]
    return heat.numpy()


def plot_attention(net, demos, rewards, mask, device):
    """App. G: the attention maps of the demo observations with the highest and the lowest r_hat."""
    demo_rewards = [(r, d) for r, d in zip(rewards, demos) if not d.extrapolation]
    best = max(((r.max(), int(r.argmax()), d) for r, d in demo_rewards), key=lambda t: t[0])
    worst = min(((r.min(), int(r.argmin()), d) for r, d in demo_rewards), key=lambda t: t[0])
    fig, axes = plt.subplots(2, 4, figsize=(10, 5.4))
    for row, (value, t, d) in enumerate((best, worst)):
        stack = d.frames[stack_indices(t)]
        heat = attention_map(net, stack, mask, device)
        for f in range(4):
            axes[row, f].imshow(stack[f], cmap="gray")
            axes[row, f].imshow(heat[f], cmap="jet", alpha=0.5)
            axes[row, f].axis("off")
        axes[row, 0].set_title(
            f"{'max' if row == 0 else 'min'} r_hat {value:.2f} (demo {d.name}, t={t})", fontsize=9, loc="left"
        )
    fig.tight_layout()
    return fig


# ---- PPO on the learned reward sigmoid(r_hat(s_{t+1})) (paper §5.2 "Experimental Setup") ----
def layer_init(layer, std=np.sqrt(2), bias_const=0.0):
    torch.nn.init.orthogonal_(layer.weight, std)
    torch.nn.init.constant_(layer.bias, bias_const)
    return layer


class Agent(nn.Module):
    def __init__(self, envs):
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
        self.actor = layer_init(nn.Linear(512, envs.single_action_space.n), std=0.01)
        self.critic = layer_init(nn.Linear(512, 1), std=1)

    def get_value(self, x):
        return self.critic(self.network(x / 255.0))

    def get_action_and_value(self, x, action=None):
        hidden = self.network(x / 255.0)
        logits = self.actor(hidden)
        probs = Categorical(logits=logits)
        if action is None:
            action = probs.sample()
        return action, probs.log_prob(action), probs.entropy(), self.critic(hidden)


def rollout_rewards(reward_net, next_frames, mask, device):
    """r_t = sigmoid(r_hat(masked s_{t+1})) (paper §5.2) for a whole rollout of uint8 stacks (T, N, 4, 84, 84) -> (T, N),
    REWARD_PASS_BATCH stacks per forward pass instead of one small pass per env step."""
    with torch.no_grad():
        flat_frames = next_frames.reshape((-1,) + next_frames.shape[2:])
        r_hat = torch.cat([reward_net(preprocess(chunk, mask, device)) for chunk in flat_frames.split(REWARD_PASS_BATCH)])
    return torch.sigmoid(r_hat).view(next_frames.shape[:2])


def log_games(writer, game_sums, rewards, game_ends):
    """Adds each step's learned reward to game_sums (2, N: learned return, length) and logs each game in game_ends
    ((step, env, true score, global step), in step order) at its end; returns (true score, learned return) of those."""
    finished = []
    for step, step_rewards in enumerate(rewards):
        game_sums += (step_rewards, np.ones(len(step_rewards)))
        while game_ends and game_ends[0][0] == step:
            _, i, true_return, end_step = game_ends.pop(0)
            writer.add_scalar("charts/episodic_return", true_return, end_step)
            writer.add_scalar("charts/learned_episodic_return", game_sums[0, i], end_step)
            writer.add_scalar("charts/episodic_length", game_sums[1, i], end_step)
            finished.append((true_return, game_sums[0, i]))
            game_sums[:, i] = 0.0
    return finished


def train_ppo(reward_net, mask, args, device, run_dir, writer, make_envs=make_vector_env):
    """CleanRL's ppo_atari loop, with the env reward replaced by r_t = sigmoid(r_hat(masked s_{t+1})) (paper §5.2)."""
    args.batch_size = int(args.num_envs * args.num_steps)
    args.minibatch_size = int(args.batch_size // args.num_minibatches)
    args.num_iterations = args.total_timesteps // args.batch_size
    anneal_iterations = (args.anneal_timesteps or args.total_timesteps) // args.batch_size  # Baselines: a schedule's prefix

    # env setup
    envs = make_envs(args.env, args.num_envs)  # Baselines: the authors' wrappers (make_vector_env), not CleanRL's
    assert isinstance(envs.single_action_space, gym.spaces.Discrete), "only discrete action space is supported"

    agent = Agent(envs).to(device)
    optimizer = optim.Adam(agent.parameters(), lr=args.learning_rate, eps=1e-5)

    # ALGO Logic: Storage setup
    # speed: uint8 frames, a quarter of CleanRL's float32 buffer, the same numbers (the agent divides by 255)
    obs = torch.zeros((args.num_steps, args.num_envs) + envs.single_observation_space.shape, dtype=torch.uint8).to(device)
    actions = torch.zeros((args.num_steps, args.num_envs) + envs.single_action_space.shape).to(device)
    logprobs = torch.zeros((args.num_steps, args.num_envs)).to(device)
    rewards = torch.zeros((args.num_steps, args.num_envs)).to(device)
    dones = torch.zeros((args.num_steps, args.num_envs)).to(device)
    values = torch.zeros((args.num_steps, args.num_envs)).to(device)
    next_frames = torch.zeros_like(obs)  # T-REX: s_{t+1} of every step, scored by the reward net after the rollout
    game_sums = np.zeros((2, args.num_envs))  # log: each env's game so far: its learned return and its length

    # TRY NOT TO MODIFY: start the game
    checkpoint_path = os.path.join(run_dir, "checkpoint.pt")  # resume: the agent, its optimizer and the RNGs
    first_iteration, global_step = resume_ppo(checkpoint_path, agent, optimizer) if args.resume else (1, 0)
    start_time = time.time()
    # resume: a resumed run starts fresh games (the emulator state is not checkpointed), seeded by its first iteration
    next_obs, _ = envs.reset(seed=args.seed + first_iteration)
    next_obs = torch.as_tensor(next_obs).to(device)  # speed: uint8, see obs
    next_done = torch.zeros(args.num_envs).to(device)

    for iteration in range(first_iteration, args.num_iterations + 1):  # resume: from the checkpoint's iteration
        # Annealing the rate if instructed to do so.
        # Baselines: always (CleanRL's anneal_lr), over the whole schedule, and the clip range too (CleanRL: fixed)
        frac = 1.0 - (iteration - 1.0) / anneal_iterations
        lrnow = frac * args.learning_rate
        optimizer.param_groups[0]["lr"] = lrnow
        clip_coef = frac * args.clip_coef

        game_ends = []  # log: (step, env, true score, global_step) of each game that ended in this rollout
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
            next_obs, _, terminations, truncations, infos = envs.step(action.cpu().numpy())  # T-REX: env reward unused
            next_done = np.logical_or(terminations, truncations)
            # T-REX: the reward sees s_{t+1}; for an episode that ended that is its final observation, not the reset one
            next_frames[step] = torch.as_tensor(next_obs).to(device)
            if next_done.any():
                final_frames = np.stack(infos["final_obs"][next_done])
                next_frames[step, torch.as_tensor(next_done)] = torch.as_tensor(final_frames).to(device)
            next_obs, next_done = torch.as_tensor(next_obs).to(device), torch.Tensor(next_done).to(device)  # speed: uint8

            # log: EpisodicLife ends an episode at each lost life; a game's true score comes as final_info["game_return"]
            # when the game really ends (gymnasium 1.x final_info: a dict of arrays, "_<key>" marks the envs)
            final_info = infos.get("final_info", {})
            for i in np.flatnonzero(final_info.get("_game_return", [])):
                game_ends.append((step, i, final_info["game_return"][i], global_step))

        rewards[:] = rollout_rewards(reward_net, next_frames, mask, device)  # T-REX: the learned reward, in one pass
        finished = log_games(writer, game_sums, rewards.cpu().numpy(), game_ends)  # log: each game's learned return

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

                _, newlogprob, entropy, newvalue = agent.get_action_and_value(b_obs[mb_inds], b_actions.long()[mb_inds])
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
                # Baselines: always clipped (CleanRL's clip_vloss), with the annealed clip range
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

        # TRY NOT TO MODIFY: record rewards for plotting purposes
        writer.add_scalar("charts/learning_rate", optimizer.param_groups[0]["lr"], global_step)
        writer.add_scalar("losses/value_loss", v_loss.item(), global_step)
        writer.add_scalar("losses/policy_loss", pg_loss.item(), global_step)
        writer.add_scalar("losses/entropy", entropy_loss.item(), global_step)
        writer.add_scalar("losses/old_approx_kl", old_approx_kl.item(), global_step)
        writer.add_scalar("losses/approx_kl", approx_kl.item(), global_step)
        writer.add_scalar("losses/clipfrac", np.mean(clipfracs), global_step)
        writer.add_scalar("losses/explained_variance", explained_var, global_step)
        sps = int((global_step - (first_iteration - 1) * args.batch_size) / (time.time() - start_time))  # resume: this run's
        writer.add_scalar("charts/SPS", sps, global_step)
        if finished:  # log: the true score of the games that ended beside their learned return, not CleanRL's SPS line
            true_r, learned_r = np.mean(finished, 0)
            times = elapsed_and_left(start_time, iteration - first_iteration + 1, args.num_iterations - first_iteration + 1)
            print(f"PPO update {iteration:5d}/{args.num_iterations} step {global_step:10,d} SPS {sps:5d} | last games: true "
                  f"return {true_r:7.1f} learned {learned_r:8.1f} | {times}", flush=True)  # fmt: skip
        if iteration % args.save_every == 0 or iteration == args.num_iterations:  # resume: checkpoint
            save_ppo_checkpoint(checkpoint_path, agent, optimizer, iteration, global_step)

    envs.close()
    return agent, global_step


# ---- Policy evaluation (paper Table 1: 30 trials; here stochastic full games, no episodic life) ----
def evaluate_policy(agent, env_id, episodes, seed, device, video_path=None):
    env = make_env(env_id, training=False, render_mode="rgb_array" if video_path else None)()
    generator = torch.Generator().manual_seed(seed)
    returns = []
    for ep in range(episodes):
        obs, _ = env.reset(seed=seed + ep)
        done, score = False, 0.0
        frames = [env.render()] if video_path and ep == 0 else None  # video: the reset frame, then one per step
        while not done:
            with torch.no_grad():
                logits = agent.actor(agent.network(torch.as_tensor(obs[None], device=device) / 255.0)).cpu()
            obs, reward, terminated, truncated, _ = env.step(
                int(torch.multinomial(logits.softmax(-1), 1, generator=generator))
            )
            score += reward
            done = terminated or truncated
            if frames is not None:
                frames.append(env.render())
        returns.append(score)
        if frames is not None:  # the console's 60 frames/s (ale-py's render_fps says 30), MaxAndSkip's 4 a step
            save_video(video_path, frames, 60 / 4)
    env.close()
    return {
        "episodes": episodes,
        "mean_return": float(np.mean(returns)),
        "std_return": float(np.std(returns)),
        "best_episode": float(np.max(returns)),
        "returns": [float(r) for r in returns],
    }


def run(args, make_envs=make_vector_env):
    """The whole experiment: demos and their ranking -> reward learning (or a reward net to reuse) -> reward evaluation
    -> PPO on the learned reward -> policy evaluation -> runs/<run name>/results.json."""
    t0, command = time.time(), "python " + " ".join(sys.argv)
    mask, ranking = MASKS.get(game_of(args.env), (0, 0)), "preferences" if args.preferences else "gt"
    run_dir = os.path.join("runs", args.run_name or f"{args.env}__trex__{ranking}__{args.seed}__{int(time.time())}")
    reward_path, reward_checkpoint_path = (os.path.join(run_dir, f) for f in ("reward_model.pt", "reward_checkpoint.pt"))
    check_args(args, run_dir, reward_path, reward_checkpoint_path)  # input checks, files and resume: below

    demos = load_demos(args.demos, args.env)
    train_demos = [d for d in demos if not d.extrapolation]
    ranked_pairs = read_preferences(args.preferences, train_demos) if args.preferences else ranked_pairs_by_score(train_demos)
    check_ranking(train_demos, ranked_pairs, args.demos)
    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    device = torch.device("cuda" if torch.cuda.is_available() and args.cuda else "cpu")
    reward_source = args.reward_model or (reward_path if args.resume and os.path.exists(reward_path) else None)
    # a reward net to reuse is loaded (and so checked) before the run folder exists: a bad one leaves no folder behind
    net = None if reward_source is None else load_reward_model(reward_source, args.env, device)
    os.makedirs(run_dir, exist_ok=True)
    scores = np.array([d.true_return for d in train_demos])
    print(
        f"{args.env}: {len(train_demos)} demos (scores {scores.min():g}..{scores.max():g}, mean {scores.mean():.1f}), "
        f"{len(demos) - len(train_demos)} held-out episodes; ranking: {args.preferences or 'true score'}; "
        f"{'Enduro mode, ' if args.enduro_mode else ''}device {device}"
    )
    agreement = label_agreement(np.array(ranked_pairs), scores) if args.preferences else None
    if agreement is not None:
        print(f"{args.preferences}: {len(ranked_pairs)} labelled pairs, agreement with the true ranking {agreement:.3f}")
    writer = SummaryWriter(run_dir)
    writer.add_text("hyperparameters", "|param|value|\n|-|-|\n" + "\n".join(f"|{k}|{v}|" for k, v in vars(args).items()))

    frames, snippet_len = [d.frames for d in train_demos], (args.min_snippet_len, args.max_snippet_len)
    lengths, rng = np.array([len(f) for f in frames]), np.random.default_rng([args.seed, 2])
    val_pairs = sample_pairs(lengths, ranked_pairs, args.num_val_pairs, snippet_len, args.enduro_mode, rng)
    if net is None:
        rng = np.random.default_rng([args.seed, 1])
        train_pairs = sample_pairs(lengths, ranked_pairs, args.num_pairs, snippet_len, args.enduro_mode, rng)
        net, val_accuracy = learn_reward(
            frames, train_pairs, val_pairs, mask, device, writer, args.seed, args.reward_steps, args.reward_batch_size,
            args.reward_lr, reward_checkpoint_path
        )  # fmt: skip
        save_reward_model(reward_path, net, args.env)
        os.remove(reward_checkpoint_path)  # resume: from here on a resumed run loads reward_model.pt
    else:
        print(f"loaded reward net from {reward_source}")
        val_accuracy = pair_accuracy(net, frames, val_pairs, mask, device)
        if reward_source != reward_path:
            save_reward_model(reward_path, net, args.env)
    net.eval()
    metrics, rewards = evaluate_reward(net, demos, mask, device)
    reward_metrics = {"val_accuracy": val_accuracy, **metrics}
    save_figure(
        plot_extrapolation(demos, rewards, reward_metrics, game_of(args.env), ranking), run_dir, "extrapolation", writer, 110
    )
    if args.attention_maps:
        save_figure(plot_attention(net, demos, rewards, mask, device), run_dir, "attention", writer, 100)
    log_reward_metrics(reward_metrics, writer)

    policy_metrics, total_steps = None, 0
    if not args.reward_only:
        net.requires_grad_(False)
        agent, total_steps = train_ppo(net, mask, args, device, run_dir, writer, make_envs)
        policy = {"env": args.env, "agent": agent.state_dict(), "obs_rms": None}  # Atari: no observation normalisation
        save_atomic(os.path.join(run_dir, "policy.pt"), lambda p: torch.save(policy, p))
        video_path = os.path.join("videos", os.path.basename(run_dir), "eval-episode-0.webp") if args.capture_video else None
        eval_seed = args.seed * 1000 + EVAL_SEED_OFFSET
        policy_metrics = evaluate_policy(agent, args.env, args.eval_episodes, eval_seed, device, video_path)
        writer.add_scalar("eval/mean_return", policy_metrics["mean_return"], total_steps)
        print(
            f"policy: score {policy_metrics['mean_return']:.1f} +- {policy_metrics['std_return']:.1f} over "
            f"{args.eval_episodes} games, best {policy_metrics['best_episode']:g} (best demo {scores.max():g})"
        )
    results = {
        "env": args.env,
        "algo": "trex",
        "seed": args.seed,
        "num_demos": len(train_demos),
        "ranking": ranking,
        "preferences": args.preferences,
        "label_agreement": agreement,
        "enduro_mode": args.enduro_mode,
        "mask": list(mask),
        "demos": {"best_return": float(scores.max()), "mean_return": float(scores.mean())},
        "demos_sha256": hashlib.sha256(open(args.demos, "rb").read()).hexdigest(),  # with the file's meta.command
        "reward": reward_metrics,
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


# ---- Atari wrappers: OpenAI Baselines' (CleanRL imports them from stable-baselines3), as the authors' code ----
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
class UserError(Exception):
    """Bad input: reported as one line, exit status 1."""


def check_args(args, run_dir, reward_path, reward_checkpoint_path):
    """Settings and the run folder, checked before anything is read or written."""
    if args.env not in gym.registry or "ale_py" not in str(gym.spec(args.env).entry_point):
        what = "is not an Atari env" if args.env in gym.registry else "is an unknown env"
        raise UserError(f"'{args.env}' {what}; trex_atari.py runs <Game>NoFrameskip-v4 ids (trex_mujoco.py runs MuJoCo)")
    if game_of(args.env) not in MASKS:
        masks = ", ".join(MASKS)
        print(
            f"warning: no score mask for {game_of(args.env)} (masks exist for {masks}); the reward net sees the whole screen",
            file=sys.stderr,
        )
    counts = "num_pairs num_val_pairs min_snippet_len reward_steps reward_batch_size total_timesteps num_envs num_steps"
    for name in counts.split() + ["num_minibatches", "update_epochs", "eval_episodes", "save_every"]:
        if getattr(args, name) < 1:
            raise UserError(f"--{name.replace('_', '-')} is {getattr(args, name)}; it is a count, pass 1 or more")
    if args.max_snippet_len <= args.min_snippet_len:
        raise UserError("need 1 <= --min-snippet-len < --max-snippet-len")
    rollout = args.num_envs * args.num_steps
    if args.total_timesteps < rollout or args.num_minibatches > rollout:
        raise UserError(
            f"one PPO update is --num-envs x --num-steps = {rollout} agent steps: pass --total-timesteps at least that and "
            f"--num-minibatches at most that (got {args.total_timesteps} and {args.num_minibatches})"
        )
    if args.anneal_timesteps is not None and args.anneal_timesteps < args.total_timesteps:
        raise UserError(
            f"--anneal-timesteps {args.anneal_timesteps} is below --total-timesteps {args.total_timesteps}: the learning "
            "rate would turn negative; anneal over at least the whole run"
        )
    if args.resume and not os.path.isdir(run_dir):
        raise UserError(f"--resume: no run folder {run_dir}; pass the --run-name of the run to continue")
    if not args.resume and (os.path.exists(reward_path) or os.path.exists(reward_checkpoint_path)):
        raise UserError(f"{run_dir} already holds a run; pass --resume to continue it, or another --run-name")
    if args.capture_video:
        check_renderer(make_env(args.env, training=False, render_mode="rgb_array"))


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


def read_demo_arrays(path, env_id):
    """The arrays and the meta dict of a demo file in either form, checked."""
    make = f"make one with: python gen_demos_ppo.py --env {env_id}"
    if not os.path.exists(path):
        raise UserError(f"demo file '{path}' not found; {make}")
    try:
        with np.load(path, allow_pickle=False) as f:
            data = {k: f[k] for k in f.files}
        meta = json.loads(str(data["meta"])) if "meta" in data else None
    except Exception as e:  # numpy's own message may suggest allow_pickle=True, which a demo file never needs
        raise UserError(f"'{path}' is not a demo file (cannot read it as .npz: {type(e).__name__}); {make}") from None
    if not isinstance(meta, dict) or "env_id" not in meta:
        raise UserError(f"demo file '{path}' has no meta with an env_id (JSON, docs/demos.md); add one: "
                        f"meta=json.dumps({{'env_id': '{env_id}'}}) for a file of {env_id}")  # fmt: skip
    if meta["env_id"] != env_id:
        env = meta["env_id"]
        raise UserError(f"demo file '{path}' was made for {env}, not {env_id}; pass --env {env} or a demo file for {env_id}")
    if problem := atari_demo_problem(data):
        raise UserError(f"demo file '{path}': {problem} (docs/demos.md's formats); {make}")
    if bad := [k for k, v in data.items() if v.dtype.kind == "f" and not np.isfinite(v).all()]:
        what = f"non-finite values (NaN or inf) in {', '.join(bad)}"
        raise UserError(f"demo file '{path}' has {what}; regenerate it: python gen_demos_ppo.py --env {env_id}")
    return data, meta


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


def read_preferences(path, demos):
    """CSV of pairwise labels, the form of the authors' human_rankings.csv (paper App. F): columns A,B,label[,scoreA,
    scoreB]; A, B name demos; label 1 = B preferred, 0 = A; a UTF-8 BOM is accepted. Returns (worse, better) demo
    indices. Where the CSV carries scoreA/scoreB, they must be the scores of the demos of those names."""
    index = {d.name: i for i, d in enumerate(demos) if not d.extrapolation}
    if not os.path.exists(path):
        raise UserError(f"preferences file '{path}' not found")
    with open(path, newline="", encoding="utf-8-sig") as f:  # utf-8-sig: spreadsheet programs write a BOM
        rows = list(csv.reader(f))
    header = [c.strip() for c in rows[0]] if rows else []
    if header[:3] != ["A", "B", "label"]:
        raise UserError(f"'{path}' line 1: expected a header starting A,B,label")
    pairs, scored = [], header[3:5] == ["scoreA", "scoreB"]
    for line, row in enumerate(([c.strip() for c in row] for row in rows[1:]), start=2):
        if not row:
            continue
        if len(row) > len(header):
            raise UserError(f"'{path}' line {line}: {len(row)} fields, the header has {len(header)}; remove the extra field")
        if len(row) < 3 or row[2] not in ("0", "1"):
            raise UserError(f"'{path}' line {line}: expected A,B,label with label 0 or 1, got {','.join(row)}")
        unknown = [n for n in row[:2] if n not in index]
        if unknown:
            raise UserError(
                f"'{path}' line {line}: demo '{unknown[0]}' is not in the demo file (its demos: {', '.join(sorted(index))})"
            )
        for name, said in zip(row[:2], row[3:5] if scored else []):
            ours = demos[index[name]].true_return
            if said and float(said) != ours:
                raise UserError(
                    f"'{path}' line {line}: demo {name} scored {float(said):g} by the CSV but {ours:g} in the demo file: the "
                    "labels describe other trajectories of the same names; label this file's demos"
                )
        a, b = index[row[0]], index[row[1]]
        pairs.append((a, b) if row[2] == "1" else (b, a))
    if not pairs:
        raise UserError(f"'{path}' holds no labelled pairs")
    return pairs


def label_agreement(labelled, true_returns):
    """Share of labelled pairs whose preferred demo has the higher true return (paper App. F: 63-88 %); ties left out."""
    worse, better = true_returns[labelled[:, 0]], true_returns[labelled[:, 1]]
    return float(np.mean(better[worse != better] > worse[worse != better]))


def check_ranking(train_demos, ranked_pairs, path):
    if len(train_demos) < 2:
        raise UserError(f"need at least 2 demos, but '{path}' holds {len(train_demos)}")
    if not ranked_pairs:
        raise UserError(f"all demos in '{path}' have the same score; nothing to rank")


def save_reward_model(path, net, env_id):
    save_atomic(path, lambda p: torch.save({"env": env_id, "state_dict": net.state_dict()}, p))


def load_reward_model(path, env_id, device):
    """A run's reward_model.pt, or a bare state_dict such as the authors' .params files; strict."""
    if not os.path.exists(path):
        raise UserError(f"reward model '{path}' not found; train one with: python trex_atari.py --env {env_id} --reward-only")
    net = RewardNet()
    try:
        saved = torch.load(path, map_location="cpu", weights_only=True)
        net.load_state_dict(saved.get("state_dict", saved), strict=True)
    except Exception as e:
        raise UserError(
            f"cannot load reward model '{path}' ({type(e).__name__}); it must be a trex_atari.py reward_model.pt or a "
            "state_dict with layers conv1..conv4, fc1, fc2"
        ) from None
    if saved.get("env", env_id) != env_id:
        raise UserError(f"reward model '{path}' was learned for {saved['env']}, not {env_id}")
    return net.to(device)


def save_checkpoint(path, **state):
    """Modules and optimizers (their state_dicts) and plain values, in one atomically written file."""
    state = {k: v.state_dict() if hasattr(v, "state_dict") else v for k, v in state.items()}
    save_atomic(path, lambda p: torch.save(state, p))


def load_checkpoint(path, device, **modules):
    """Loads the modules' and optimizers' states from a save_checkpoint file; returns the whole checkpoint."""
    checkpoint = torch.load(path, map_location=device, weights_only=False)
    for k, module in modules.items():
        module.load_state_dict(checkpoint[k])
    return checkpoint


def save_ppo_checkpoint(path, agent, optimizer, iteration, global_step):
    rngs = {"torch_rng": torch.get_rng_state(), "numpy_rng": np.random.get_state()}
    save_checkpoint(path, agent=agent, optimizer=optimizer, iteration=iteration, global_step=global_step, **rngs)


def resume_ppo(path, agent, optimizer):
    """The agent, its optimizer and the RNGs from a PPO checkpoint, if there is one; returns (first iteration, step)."""
    if not os.path.exists(path):
        return 1, 0
    checkpoint = load_checkpoint(path, "cpu", agent=agent, optimizer=optimizer)
    torch.set_rng_state(checkpoint["torch_rng"])
    np.random.set_state(checkpoint["numpy_rng"])
    print(f"resumed PPO at update {checkpoint['iteration'] + 1} (step {checkpoint['global_step']:,})")
    return checkpoint["iteration"] + 1, checkpoint["global_step"]


def save_figure(fig, run_dir, name, writer, dpi):
    save_atomic(os.path.join(run_dir, f"{name}.png"), lambda p: fig.savefig(p, dpi=dpi, format="png"))
    writer.add_figure(f"reward/{name}", fig)
    plt.close(fig)


def log_reward_metrics(metrics, writer):
    logged = "val_accuracy pearson_all spearman_all pearson_heldout spearman_heldout spearman_all_per_state"
    for key in [k for k in logged.split() + ["spearman_heldout_per_state"] if metrics[k] is not None]:
        writer.add_scalar(f"reward/{key}", metrics[key], 0)
    rho, rho_state = (
        f"{r:.3f}" if r is not None else "n/a" for r in (metrics["spearman_heldout"], metrics["spearman_heldout_per_state"])
    )
    print(
        f"reward: val accuracy {metrics['val_accuracy']:.3f} | Spearman of summed r_hat: all {metrics['spearman_all']:.3f}, "
        f"demos {metrics['spearman_demos']:.3f}, held out {rho} | of mean r_hat per state: all "
        f"{metrics['spearman_all_per_state']:.3f}, demos {metrics['spearman_demos_per_state']:.3f}, held out {rho_state}"
    )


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


def env_from_argv(argv, default):
    """The --env (or --env-id) value on the command line, read before tyro parses the rest."""
    for i, arg in enumerate(argv):
        if arg in ("--env", "--env-id") and i + 1 < len(argv):
            return argv[i + 1]
        if arg.startswith(("--env=", "--env-id=")):
            return arg.split("=", 1)[1]
    return default


def parse_args(argv=None):
    """Args from the command line, the env-dependent defaults filled in first so that --help shows them: the shipped
    demo file, and Enduro mode (on for Enduro only, unless --enduro-mode or --no-enduro-mode says, the last one wins) with
    its pair and step counts (paper §5.2 and App. D: 6,000 pairs, 30,000 steps; Enduro 2,000 pairs, 10,000 steps)."""
    argv = sys.argv[1:] if argv is None else list(argv)
    env_id = env_from_argv(argv, Args.env)
    flags = [a.replace("_", "-") for a in argv if a.replace("_", "-") in ("--enduro-mode", "--no-enduro-mode")]
    enduro = flags[-1] == "--enduro-mode" if flags else game_of(env_id) == "Enduro"
    pairs, steps = (2000, 10_000) if enduro else (6000, 30_000)
    default = Args(env=env_id, demos=shipped_demos(env_id), enduro_mode=enduro, num_pairs=pairs, reward_steps=steps)
    return tyro.cli(Args, args=argv, default=default)


def main(make_envs=make_vector_env):
    args = parse_args()
    try:
        run(args, make_envs)
    except UserError as e:
        sys.exit(f"error: {e}")


if __name__ == "__main__":
    main()
