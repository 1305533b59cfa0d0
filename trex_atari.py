"""T-REX on Atari (Brown et al. 2019, §5.2, App. E-F), one file: ranked demos -> snippet pairs with the
progress prior -> reward net on masked frame stacks -> PPO on sigmoid(r_hat) -> evaluation.

    python trex_atari.py --env BreakoutNoFrameskip-v4

"50M frames" in the paper means 5e7 *agent steps* in the authors' code (2e8 frames); --total-timesteps
counts agent steps. Demo files come from gen_demos_ppo.py (replay form: actions and reset seeds, frames
regenerated on load) or hold the frames themselves (your own recordings); both forms are in the README.
"""
import csv
import hashlib
import json
import os
import random
import sys
import time
from dataclasses import dataclass
from typing import Annotated, Optional

# The frame resize is two small matmuls per step; OpenBLAS threads waking for each made env steps
# 20x slower on a busy 2-core machine. Set before numpy loads.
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
from torch.utils.tensorboard import SummaryWriter  # noqa: E402

gym.register_envs(ale_py)

# SPEC §3: rows zeroed in all 4 frames (after /255) so that r_hat cannot read the score or the lives
MASKS = {"Breakout": (10, 0), "Pong": (10, 0), "SpaceInvaders": (10, 0), "MontezumaRevenge": (10, 0),
         "BeamRider": (16, 11), "Enduro": (0, 14), "Hero": (0, 30), "Qbert": (12, 0), "Seaquest": (12, 16),
         "MsPacman": (0, 15), "VideoPinball": (15, 0)}
FRAME_KEYS = ("frames", "episode_ptr", "episode_return", "episode_name")
REPLAY_KEYS = ("actions", "episode_ptr", "episode_seed", "episode_return", "episode_name")


@dataclass
class Args:
    env: Annotated[str, tyro.conf.arg(aliases=["--env-id"])] = "BreakoutNoFrameskip-v4"
    """Atari id, <Game>NoFrameskip-v4"""
    demos: Optional[str] = None
    """demo file (gen_demos_ppo.py replay form, or a frames file); None: the shipped demos/<env>.npz"""
    preferences: Optional[str] = None
    """CSV of pairwise labels (A,B,label,...; SPEC §4) on demo names; None: rank the demos by true return"""
    seed: int = 1
    """seed of pair sampling, the reward net, PPO and evaluation"""

    # reward learning (paper §5.2, App. E; SPEC §3)
    num_pairs: Optional[int] = None
    """training snippet pairs; None: 6,000 (Enduro mode 2,000)"""
    num_val_pairs: int = 500
    """held-out validation pairs, drawn like the training pairs"""
    min_snippet_len: int = 50
    """shortest snippet, in frame stacks before keeping every 2nd"""
    max_snippet_len: int = 100
    """snippet length L ~ U{min..max-1}; every 2nd stack is kept (25-50 stacks)"""
    enduro_mode: Optional[bool] = None
    """pairs of whole trajectories, cropped 0-5 stacks and down-sampled by a shared stride 3-6 (App. E);
    None: on for Enduro only"""
    reward_steps: Optional[int] = None
    """Adam steps; None: 30,000 = 5 epochs over 6,000 pairs (Enduro mode 10,000)"""
    reward_batch_size: int = 1
    """snippet pairs per Adam step (the authors' code: 1)"""
    reward_lr: float = 5e-5
    """Adam learning rate of the reward net"""
    reward_only: bool = False
    """stop after reward learning and its evaluation"""
    reward_model: Optional[str] = None
    """reuse a reward net and skip reward learning: a run's reward_model.pt or the authors' .params file"""
    attention_maps: bool = True
    """App. F occlusion maps of the max- and min-reward demo observations (a few CPU seconds)"""

    # PPO on sigmoid(r_hat) (SPEC §3: Baselines / CleanRL ppo_atari defaults)
    total_timesteps: int = 50_000_000
    """PPO agent steps (the paper's "50M"; 4 frames each)"""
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
    cuda: bool = True
    """use the GPU when there is one"""


class UserError(Exception):
    """Bad input: reported as one line, non-zero exit."""


def save_atomic(path, save_fn):
    """Write through a temp name so that a killed run never leaves a half-written file."""
    tmp = path + ".tmp"
    save_fn(tmp)
    os.replace(tmp, path)


def game_of(env_id):
    return env_id.split("NoFrameskip")[0]


# ---- Env stack (SPEC §3, the authors' Baselines wrappers) ----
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


def make_env(env_id, training):
    """NoopReset(30) -> MaxAndSkip(4) -> [EpisodicLife, RL training only] -> FireReset -> gray 84x84 ->
    stack of 4, oldest first. No reward clipping: the true score is recorded, and T-REX's PPO never
    sees the true reward."""
    def thunk():
        env = gym.make(env_id)  # NoFrameskip-v4: frameskip 1, no sticky actions
        env = MaxAndSkip(NoopReset(env))
        if training:
            env = EpisodicLife(env)
        if "FIRE" in env.unwrapped.get_action_meanings():
            env = FireReset(env)
        return FrameStackObservation(WarpFrame(env), 4)

    return thunk


# ---- Demonstrations (paper §5.2: 12 PPO checkpoints, one episode each; App. E) ----
@dataclass
class Demo:
    """One full-game episode, kept with its score and name (SPEC §8)."""
    name: str  # checkpoint name, e.g. "00050"; what a preferences CSV refers to
    true_return: float
    frames: np.ndarray  # (T+1, 84, 84) uint8, the newest frame of each observation o_0..o_T
    extrapolation: bool  # held out: the extrapolation set, never trained on


def stack_indices(t):
    """Frame indices of the 4-stacks at positions t, oldest first; the first frame repeats at the start,
    as FrameStackObservation pads after reset."""
    return np.maximum(np.asarray(t)[..., None] + np.arange(-3, 1), 0)


def replay_episode(env_id, seed, actions):
    """Regenerate one episode's frames from its reset seed and actions; returns (frames, score)."""
    env = make_env(env_id, training=False)()
    obs, _ = env.reset(seed=int(seed))
    frames, score = [obs[-1]], 0.0
    for action in actions:
        obs, reward, terminated, truncated, _ = env.step(int(action))
        frames.append(obs[-1])
        score += reward
        if terminated or truncated:
            break
    env.close()
    return np.asarray(frames), score


def load_demos(path, env_id):
    """Read a demo file in either form; list of Demo, the demos sorted worst -> best by true return, then
    the extrapolation set sorted the same way. Replayed frames are cached beside the file."""
    make = f"make one with: python gen_demos_ppo.py --env {env_id}"
    if not os.path.exists(path):
        raise UserError(f"demo file '{path}' not found; {make}")
    try:
        with np.load(path, allow_pickle=False) as f:
            data = {k: f[k] for k in f.files}
        meta = json.loads(str(data["meta"])) if "meta" in data else {}
    except Exception as e:
        raise UserError(f"cannot read demo file '{path}' ({type(e).__name__}: {e}); it is corrupt or not a demo "
                        f"file; {make}") from None
    required = FRAME_KEYS if "frames" in data else REPLAY_KEYS
    missing = [k for k in required if k not in data]
    if missing:
        raise UserError(f"'{path}' is not an Atari demo file (missing {', '.join(missing)}); {make}")
    if meta.get("env_id") != env_id:
        raise UserError(f"demo file '{path}' was made for {meta.get('env_id')}, not {env_id}; pass --env "
                        f"{meta.get('env_id')} or a demo file for {env_id}")
    if "frames" in data:
        frames, ptr = data["frames"], data["episode_ptr"]
        if frames.dtype != np.uint8 or frames.shape[1:] != (84, 84):
            raise UserError(f"'{path}': frames must be uint8 (N, 84, 84) preprocessed frames, got {frames.dtype} "
                            f"{frames.shape}")
    else:
        frames, ptr = cached_replay(data, meta, env_id, path)
    extrapolation = data.get("episode_extrapolation", np.zeros(len(ptr) - 1, bool))
    demos = [Demo(str(name), float(ret), frames[ptr[i]:ptr[i + 1]], bool(extrapolation[i]))
             for i, (name, ret) in enumerate(zip(data["episode_name"], data["episode_return"]))]
    return sorted([d for d in demos if not d.extrapolation], key=lambda d: d.true_return) + \
        sorted([d for d in demos if d.extrapolation], key=lambda d: d.true_return)


def cached_replay(data, meta, env_id, path):
    """Frames and per-episode frame offsets of a replay-form file, from <file>.frames.npz when that
    cache was made from the same file, else by replaying (and then caching)."""
    with open(path, "rb") as f:
        digest = hashlib.sha1(f.read()).hexdigest()
    cache = os.path.splitext(path)[0] + ".frames.npz"
    if os.path.exists(cache):
        with np.load(cache, allow_pickle=False) as f:
            if str(f["source_sha1"]) == digest:
                return f["frames"], f["frame_ptr"]
    frames, frame_ptr = replay_all(data, meta, env_id, path)

    def write(p):
        with open(p, "wb") as f:
            np.savez_compressed(f, frames=frames, frame_ptr=frame_ptr, source_sha1=np.asarray(digest))

    try:
        save_atomic(cache, write)
    except OSError as e:
        print(f"note: could not cache the replayed frames at {cache} ({e})")
    return frames, frame_ptr


def replay_all(data, meta, env_id, path):
    """Replay every episode of a replay-form file and check its score against the recorded one."""
    ptr, chunks, frame_ptr = data["episode_ptr"], [], [0]
    print(f"replaying {len(ptr) - 1} episodes of {path} (cached afterwards) ...", flush=True)
    for i in range(len(ptr) - 1):
        frames, score = replay_episode(env_id, data["episode_seed"][i], data["actions"][ptr[i]:ptr[i + 1]])
        if score != data["episode_return"][i] or len(frames) != ptr[i + 1] - ptr[i] + 1:
            made_with = meta.get("versions", {}).get("ale_py", "?")
            raise UserError(f"replay of episode {data['episode_name'][i]} in '{path}' gave score {score:g}, the file "
                            f"says {data['episode_return'][i]:g} (made with ale-py {made_with}, this is ale-py "
                            f"{ale_py.__version__}); regenerate it with gen_demos_ppo.py or use a frames file")
        chunks.append(frames)
        frame_ptr.append(frame_ptr[-1] + len(frames))
    return np.concatenate(chunks), np.asarray(frame_ptr, np.int64)


def read_preferences(path, demos):
    """SPEC §4 CSV: columns A,B,label[,scoreA,scoreB]; A, B name demos; label 1 = B preferred, 0 = A.
    Returns a list of (worse, better) demo indices."""
    index = {d.name: i for i, d in enumerate(demos) if not d.extrapolation}
    if not os.path.exists(path):
        raise UserError(f"preferences file '{path}' not found")
    pairs = []
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    if not rows or [c.strip() for c in rows[0][:3]] != ["A", "B", "label"]:
        raise UserError(f"'{path}' line 1: expected a header starting A,B,label")
    for line, row in enumerate(rows[1:], start=2):
        if not row:
            continue
        if len(row) < 3 or row[2].strip() not in ("0", "1"):
            raise UserError(f"'{path}' line {line}: expected A,B,label with label 0 or 1, got {','.join(row)}")
        a, b = row[0].strip(), row[1].strip()
        for name in (a, b):
            if name not in index:
                raise UserError(f"'{path}' line {line}: demo '{name}' is not in the demo file (its demos: "
                                f"{', '.join(sorted(index))})")
        pairs.append((index[a], index[b]) if row[2].strip() == "1" else (index[b], index[a]))
    if not pairs:
        raise UserError(f"'{path}' holds no labelled pairs")
    return pairs


# ---- Snippet pairs (paper §5.2 and App. E: progress prior; Enduro: whole down-sampled trajectories) ----
# A snippet is an index range into one demo's frames: (demo, start, count, stride); stacks never copied.
def ranked_pairs_by_score(demos):
    """Every (worse, better) pair of demos with different true scores (ties give no label)."""
    return [(i, j) for i in range(len(demos)) for j in range(len(demos)) if demos[i].true_return < demos[j].true_return]


def sample_pairs(lengths, ranked_pairs, num_pairs, args, enduro, rng):
    """Draw num_pairs snippet pairs from ranked_pairs, a list of (worse, better) demo indices. Returns
    int64 arrays a, b of shape (num_pairs, 4) = (demo, start, count, stride) and labels (1: b better)."""
    a, b, labels = np.zeros((num_pairs, 4), np.int64), np.zeros((num_pairs, 4), np.int64), np.zeros(num_pairs, np.int64)
    for k in range(num_pairs):
        worse, better = ranked_pairs[rng.integers(len(ranked_pairs))]
        if enduro:
            stride = rng.integers(3, 7)  # one stride for both, crops 0..5 each
            snip_w = (worse, rng.integers(0, 6), stride)
            snip_b = (better, rng.integers(0, 6), stride)
            snip_w = (*snip_w[:2], len(range(snip_w[1], lengths[worse], stride)), stride)
            snip_b = (*snip_b[:2], len(range(snip_b[1], lengths[better], stride)), stride)
        else:
            length = min(rng.integers(args.min_snippet_len, args.max_snippet_len), lengths[worse], lengths[better])
            start_w = rng.integers(0, min(lengths[worse], lengths[better]) - length + 1)
            start_b = rng.integers(start_w, lengths[better] - length + 1)  # progress prior: better starts later
            count = len(range(0, length, 2))
            snip_w, snip_b = (worse, start_w, count, 2), (better, start_b, count, 2)
        if rng.random() < 0.5:
            a[k], b[k], labels[k] = snip_w, snip_b, 1
        else:
            a[k], b[k], labels[k] = snip_b, snip_w, 0
    return a, b, labels


# ---- Reward net (paper App. E; layer names as the authors', so their .params load strictly) ----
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
    """uint8 stacks (N, 4, 84, 84) -> float in [0, 1] with the score/lives rows zeroed (SPEC §3)."""
    x = torch.as_tensor(stacks, device=device).float() / 255.0
    top, bottom = mask
    x[:, :, :top] = 0.0
    if bottom:
        x[:, :, 84 - bottom:] = 0.0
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
    a, b, labels = pairs
    correct = []
    with torch.no_grad():
        for s in range(0, len(labels), chunk):
            returns = snippet_returns(net, demos_frames, np.concatenate([a[s:s + chunk], b[s:s + chunk]]), mask, device)
            n = len(labels[s:s + chunk])
            correct.append(((returns[n:] > returns[:n]).long().cpu().numpy() == labels[s:s + chunk]))
    return float(np.concatenate(correct).mean())


def learn_reward(train_demos, ranked_pairs, args, mask, enduro, device, writer):
    frames = [d.frames for d in train_demos]
    lengths = np.array([len(f) for f in frames])
    train = sample_pairs(lengths, ranked_pairs, args.num_pairs, args, enduro, np.random.default_rng([args.seed, 1]))
    val = sample_pairs(lengths, ranked_pairs, args.num_val_pairs, args, enduro, np.random.default_rng([args.seed, 2]))
    net = RewardNet().to(device)
    optimizer = optim.Adam(net.parameters(), lr=args.reward_lr)
    order, rng = np.array([], np.int64), np.random.default_rng([args.seed, 3])
    running_loss, running_acc, t0 = 0.0, 0.0, time.time()
    for step in range(1, args.reward_steps + 1):
        if len(order) < args.reward_batch_size:  # epochs over the pairs, reshuffled each time
            order = np.concatenate([order, rng.permutation(args.num_pairs)])
        batch, order = order[:args.reward_batch_size], order[args.reward_batch_size:]
        returns = snippet_returns(net, frames, np.concatenate([train[0][batch], train[1][batch]]), mask, device)
        returns_a, returns_b = returns[:len(batch)], returns[len(batch):]
        labels = torch.as_tensor(train[2][batch], device=device)
        loss = trex_loss(returns_a, returns_b, labels)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        running_loss += loss.item()
        running_acc += ((returns_b > returns_a).long() == labels).float().mean().item()
        if step % 1000 == 0 or step == args.reward_steps:
            n = step % 1000 or 1000
            writer.add_scalar("losses/reward_loss", running_loss / n, step)
            writer.add_scalar("reward/train_accuracy", running_acc / n, step)
            print(f"reward step {step:6d}/{args.reward_steps} loss {running_loss / n:.4f} train acc {running_acc / n:.3f} "
                  f"({time.time() - t0:.0f} s)", flush=True)
            running_loss, running_acc = 0.0, 0.0
    val_accuracy = pair_accuracy(net, frames, val, mask, device)
    writer.add_scalar("reward/val_accuracy", val_accuracy, args.reward_steps)
    return net, val_accuracy, val


def save_reward_model(path, net, env_id):
    save_atomic(path, lambda p: torch.save({"env": env_id, "state_dict": net.state_dict()}, p))


def load_reward_model(path, env_id, device):
    """A run's reward_model.pt, or a bare state_dict such as the authors' .params files; strict."""
    if not os.path.exists(path):
        raise UserError(f"reward model '{path}' not found; train one with: python trex_atari.py --env {env_id} --reward-only")
    try:
        saved = torch.load(path, map_location="cpu", weights_only=True)
        state = saved["state_dict"] if "state_dict" in saved else saved
        if "env" in saved and saved["env"] != env_id:
            raise UserError(f"reward model '{path}' was learned for {saved['env']}, not {env_id}")
        net = RewardNet()
        net.load_state_dict(state, strict=True)
    except UserError:
        raise
    except Exception as e:
        raise UserError(f"cannot load reward model '{path}' ({type(e).__name__}); it must be a trex_atari.py "
                        f"reward_model.pt or a state_dict with layers conv1..conv4, fc1, fc2") from None
    return net.to(device)


# ---- Reward evaluation (paper §5.2, Fig. 4; App. F attention maps) ----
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
        return np.concatenate([net(preprocess(frames[stack_indices(np.arange(s, min(s + batch, len(frames))))],
                                              mask, device)).cpu().numpy() for s in range(0, len(frames), batch)])


def attention_map(net, stack, mask, device):
    """App. F: slide a 3x3 zero occluder (stride 1) over each of the 4 frames; accumulate per pixel the
    change |sigmoid(r_hat(occluded)) - sigmoid(r_hat(stack))|. Returns (4, 84, 84)."""
    x = preprocess(stack[None], mask, device)[0]
    heat = torch.zeros(4, 84, 84)
    positions = [(f, i, j) for f in range(4) for i in range(82) for j in range(82)]
    with torch.no_grad():
        base = torch.sigmoid(net(x[None]))[0]
        for s in range(0, len(positions), 1024):
            chunk = positions[s:s + 1024]
            occluded = x.repeat(len(chunk), 1, 1, 1)
            for n, (f, i, j) in enumerate(chunk):
                occluded[n, f, i:i + 3, j:j + 3] = 0.0
            delta = (torch.sigmoid(net(occluded)) - base).abs().cpu()
            for n, (f, i, j) in enumerate(chunk):
                heat[f, i:i + 3, j:j + 3] += delta[n]
    return heat.numpy()


def evaluate_reward(net, demos, val_accuracy, mask, device, run_dir, writer, env_id, train_label, attention):
    """Predicted vs true return of every episode in the demo file: the training demos and the held-out
    extrapolation set. The plot rescales predictions to the true range, as Fig. 4 (left: summed r_hat,
    as the paper; right: mean r_hat per state)."""
    rewards = [per_state_rewards(net, d.frames, mask, device) for d in demos]
    true = np.array([d.true_return for d in demos])
    pred = np.array([r.sum() for r in rewards])
    # Equal-length snippet pairs fix r_hat only up to a constant c, and c * length enters the sum of an
    # episode: so the mean r_hat per state is reported too, the one ranking free of c.
    per_state = np.array([r.mean() for r in rewards])
    demo_mask = np.array([not d.extrapolation for d in demos])
    held = ~demo_mask
    metrics = {"val_accuracy": val_accuracy}
    for suffix, values in (("", pred), ("_per_state", per_state)):
        metrics.update({
            f"pearson_all{suffix}": pearson(true, values), f"spearman_all{suffix}": spearman(true, values),
            f"pearson_demos{suffix}": pearson(true[demo_mask], values[demo_mask]),
            f"spearman_demos{suffix}": spearman(true[demo_mask], values[demo_mask]),
            f"pearson_heldout{suffix}": pearson(true[held], values[held]) if held.sum() > 1 else None,
            f"spearman_heldout{suffix}": spearman(true[held], values[held]) if held.sum() > 1 else None})
    metrics["trajectories"] = [{"name": d.name, "true_return": d.true_return, "predicted_return": float(p),
                                "mean_predicted_reward": float(m), "length": len(d.frames), "demo": not d.extrapolation}
                               for d, p, m in zip(demos, pred, per_state)]
    fig, axes = plt.subplots(1, 2, figsize=(10, 4.5))
    for ax, values, suffix, label in ((axes[0], pred, "", "predicted return (rescaled)"),
                                      (axes[1], per_state, "_per_state", "mean r_hat per state (rescaled)")):
        scaled = (values - values.min()) / (values.max() - values.min() + 1e-12) * (true.max() - true.min()) + true.min()
        ax.plot([true.min(), true.max()], [true.min(), true.max()], "k--", lw=1, label="perfect")
        ax.scatter(true[held], scaled[held], c="tab:blue", s=22, label="extrapolation set (held out)")
        ax.scatter(true[demo_mask], scaled[demo_mask], c="tab:red", s=22, label=f"demos ({train_label})")
        ax.set_xlabel("ground-truth return")
        ax.set_ylabel(label)
        rho = metrics[f"spearman_heldout{suffix}"]
        ax.set_title(f"{game_of(env_id)}: Spearman {metrics[f'spearman_all{suffix}']:.2f}, held out "
                     f"{float('nan') if rho is None else rho:.2f}", fontsize=10)
        ax.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    save_atomic(os.path.join(run_dir, "extrapolation.png"), lambda p: fig.savefig(p, dpi=110, format="png"))
    writer.add_figure("reward/extrapolation", fig)
    plt.close(fig)

    if attention:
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
            axes[row, 0].set_title(f"{'max' if row == 0 else 'min'} r_hat {value:.2f} (demo {d.name}, t={t})",
                                   fontsize=9, loc="left")
        fig.tight_layout()
        save_atomic(os.path.join(run_dir, "attention.png"), lambda p: fig.savefig(p, dpi=100, format="png"))
        writer.add_figure("reward/attention", fig)
        plt.close(fig)
    for key in ("val_accuracy", "pearson_all", "spearman_all", "pearson_heldout", "spearman_heldout",
                "spearman_all_per_state", "spearman_heldout_per_state"):
        if metrics[key] is not None:
            writer.add_scalar(f"reward/{key}", metrics[key], 0)
    return metrics


# ---- PPO on the learned reward sigmoid(r_hat(s_{t+1})) (paper §5.2 "Reinforcement learning") ----
def layer_init(layer, std=np.sqrt(2), bias_const=0.0):
    torch.nn.init.orthogonal_(layer.weight, std)
    torch.nn.init.constant_(layer.bias, bias_const)
    return layer


class Agent(nn.Module):
    """Nature-CNN trunk shared by a categorical policy and a value head; uint8 frames in."""

    def __init__(self, num_actions):
        super().__init__()
        self.network = nn.Sequential(
            layer_init(nn.Conv2d(4, 32, 8, stride=4)), nn.ReLU(),
            layer_init(nn.Conv2d(32, 64, 4, stride=2)), nn.ReLU(),
            layer_init(nn.Conv2d(64, 64, 3, stride=1)), nn.ReLU(),
            nn.Flatten(),
            layer_init(nn.Linear(64 * 7 * 7, 512)), nn.ReLU(),
        )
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


def make_vector_env(env_id, num_envs):
    # envs in subprocesses pay only with spare cores: on a busy 2-core machine AsyncVectorEnv was far slower
    vector_env = gym.vector.AsyncVectorEnv if (os.cpu_count() or 1) > 4 else gym.vector.SyncVectorEnv
    return vector_env([make_env(env_id, training=True) for _ in range(num_envs)],
                      autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)


def train_ppo(reward_net, mask, args, device, run_dir, writer):
    """PPO with r_t = sigmoid(r_hat(masked s_{t+1})), batched over the envs. reward_net None: the true
    reward, clipped to its sign as in Baselines (for the speed benchmark)."""
    envs = make_vector_env(args.env, args.num_envs)
    batch_size = args.num_envs * args.num_steps
    minibatch_size = batch_size // args.num_minibatches
    num_updates = args.total_timesteps // batch_size
    agent = Agent(envs.single_action_space.n).to(device)
    optimizer = optim.Adam(agent.parameters(), lr=args.learning_rate, eps=1e-5)
    first_update, global_step = 1, 0
    ckpt_path = os.path.join(run_dir, "ppo_checkpoint.pt")
    if args.resume and os.path.exists(ckpt_path):
        ckpt = torch.load(ckpt_path, map_location="cpu", weights_only=False)
        agent.load_state_dict(ckpt["agent"])
        optimizer.load_state_dict(ckpt["optimizer"])
        first_update, global_step = ckpt["update"] + 1, ckpt["global_step"]
        torch.set_rng_state(ckpt["torch_rng"])
        np.random.set_state(ckpt["numpy_rng"])
        print(f"resumed PPO at update {first_update} (step {global_step:,})")

    obs_buf = torch.zeros((args.num_steps, args.num_envs, 4, 84, 84), dtype=torch.uint8, device=device)
    act_buf = torch.zeros((args.num_steps, args.num_envs), dtype=torch.long, device=device)
    logp_buf, rew_buf, done_buf, val_buf = (torch.zeros((args.num_steps, args.num_envs), device=device) for _ in range(4))
    # a resumed run starts fresh games: emulator state is not checkpointed
    next_obs = torch.as_tensor(envs.reset(seed=args.seed + first_update)[0], device=device)
    next_done = torch.zeros(args.num_envs, device=device)
    learned_game_return, game_length = np.zeros(args.num_envs), np.zeros(args.num_envs, np.int64)
    recent_true, recent_learned = [], []
    start_time = time.time()

    for update in range(first_update, num_updates + 1):
        frac = 1.0 - (update - 1.0) / num_updates
        optimizer.param_groups[0]["lr"] = frac * args.learning_rate
        for step in range(args.num_steps):
            global_step += args.num_envs
            obs_buf[step], done_buf[step] = next_obs, next_done
            with torch.no_grad():
                action, logprob, _, value = agent.get_action_and_value(next_obs)
            val_buf[step], act_buf[step], logp_buf[step] = value.flatten(), action, logprob
            obs, true_reward, terminated, truncated, infos = envs.step(action.cpu().numpy())
            done = terminated | truncated
            final = infos.get("final_info", {})
            if reward_net is None:
                reward = np.sign(true_reward)
            else:
                post_step = obs  # s_{t+1}: at an episode end the final observation, not the reset one
                if done.any():
                    post_step = obs.copy()
                    post_step[done] = np.stack(infos["final_obs"][done])
                with torch.no_grad():
                    reward = torch.sigmoid(reward_net(preprocess(post_step, mask, device))).cpu().numpy()
            rew_buf[step] = torch.as_tensor(reward, dtype=torch.float32, device=device)
            next_obs = torch.as_tensor(obs, device=device)
            next_done = torch.as_tensor(done, dtype=torch.float32, device=device)
            learned_game_return += reward
            game_length += 1
            for i in np.flatnonzero(final.get("_game_return", [])):
                writer.add_scalar("charts/episodic_return", final["game_return"][i], global_step)
                writer.add_scalar("charts/learned_episodic_return", learned_game_return[i], global_step)
                writer.add_scalar("charts/episodic_length", game_length[i], global_step)
                recent_true.append(final["game_return"][i])
                recent_learned.append(learned_game_return[i])
                learned_game_return[i], game_length[i] = 0.0, 0

        with torch.no_grad():
            next_value = agent.get_value(next_obs).flatten()
            advantages = torch.zeros_like(rew_buf)
            lastgaelam = 0
            for t in reversed(range(args.num_steps)):  # a lost life ends the episode for GAE (Baselines)
                next_nonterminal = 1.0 - (next_done if t == args.num_steps - 1 else done_buf[t + 1])
                next_values = next_value if t == args.num_steps - 1 else val_buf[t + 1]
                delta = rew_buf[t] + args.gamma * next_values * next_nonterminal - val_buf[t]
                advantages[t] = lastgaelam = delta + args.gamma * args.gae_lambda * next_nonterminal * lastgaelam
            returns = advantages + val_buf

        b_obs, b_act = obs_buf.reshape(-1, 4, 84, 84), act_buf.reshape(-1)
        b_logp, b_adv, b_ret, b_val = logp_buf.reshape(-1), advantages.reshape(-1), returns.reshape(-1), val_buf.reshape(-1)
        clip = frac * args.clip_coef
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
                pg_loss = torch.max(-mb_adv * ratio, -mb_adv * torch.clamp(ratio, 1 - clip, 1 + clip)).mean()
                v_unclipped = (newvalue.flatten() - b_ret[mb]) ** 2
                v_clipped = b_val[mb] + torch.clamp(newvalue.flatten() - b_val[mb], -clip, clip)
                v_loss = 0.5 * torch.max(v_unclipped, (v_clipped - b_ret[mb]) ** 2).mean()
                entropy_loss = entropy.mean()
                loss = pg_loss - args.ent_coef * entropy_loss + args.vf_coef * v_loss
                optimizer.zero_grad()
                loss.backward()
                nn.utils.clip_grad_norm_(agent.parameters(), args.max_grad_norm)
                optimizer.step()
        sps = int((global_step - (first_update - 1) * batch_size) / (time.time() - start_time))
        writer.add_scalar("charts/learning_rate", optimizer.param_groups[0]["lr"], global_step)
        writer.add_scalar("losses/value_loss", v_loss.item(), global_step)
        writer.add_scalar("losses/policy_loss", pg_loss.item(), global_step)
        writer.add_scalar("losses/entropy", entropy_loss.item(), global_step)
        writer.add_scalar("losses/approx_kl", approx_kl.item(), global_step)
        writer.add_scalar("charts/SPS", sps, global_step)
        if recent_true:
            print(f"PPO update {update:5d}/{num_updates} step {global_step:10,d} SPS {sps:5d} | last games: true "
                  f"return {np.mean(recent_true):7.1f} learned {np.mean(recent_learned):8.1f}", flush=True)
            recent_true, recent_learned = [], []
        if update % args.save_every == 0 or update == num_updates:
            state = {"agent": agent.state_dict(), "optimizer": optimizer.state_dict(), "update": update,
                     "global_step": global_step, "torch_rng": torch.get_rng_state(), "numpy_rng": np.random.get_state()}
            save_atomic(ckpt_path, lambda p: torch.save(state, p))
    envs.close()
    return agent, global_step


# ---- Policy evaluation (paper §5.2: 30 stochastic full-game episodes, no episodic life) ----
def evaluate_policy(agent, env_id, episodes, seed, device):
    env = make_env(env_id, training=False)()
    generator = torch.Generator().manual_seed(seed)
    returns = []
    for ep in range(episodes):
        obs, _ = env.reset(seed=seed + ep)
        done, score = False, 0.0
        while not done:
            with torch.no_grad():
                logits = agent.actor(agent.network(torch.as_tensor(obs[None], device=device) / 255.0)).cpu()
            obs, reward, terminated, truncated, _ = env.step(int(torch.multinomial(logits.softmax(-1), 1, generator=generator)))
            score += reward
            done = terminated or truncated
        returns.append(score)
    env.close()
    return {"episodes": episodes, "mean_return": float(np.mean(returns)), "std_return": float(np.std(returns)),
            "best_episode": float(np.max(returns)), "returns": [float(r) for r in returns]}


def main():
    args = tyro.cli(Args)
    try:
        run(args)
    except UserError as e:
        sys.exit(f"error: {e}")


def run(args):
    t0 = time.time()
    command = "python " + " ".join(sys.argv)
    if args.env not in gym.registry:
        raise UserError(f"unknown env '{args.env}'; use an Atari id such as BreakoutNoFrameskip-v4")
    if "ale_py" not in str(gym.spec(args.env).entry_point):
        raise UserError(f"'{args.env}' is not an Atari env; trex_atari.py runs <Game>NoFrameskip-v4 ids "
                        f"(trex_mujoco.py runs MuJoCo)")
    game = game_of(args.env)
    if game not in MASKS:
        print(f"warning: no score mask for {game} (SPEC §3 masks {', '.join(MASKS)}); the reward net sees the whole "
              f"screen, score included", file=sys.stderr)
    mask = MASKS.get(game, (0, 0))
    enduro = game == "Enduro" if args.enduro_mode is None else args.enduro_mode
    args.num_pairs = args.num_pairs or (2000 if enduro else 6000)
    args.reward_steps = args.reward_steps or (10_000 if enduro else 30_000)
    if args.min_snippet_len < 1 or args.max_snippet_len <= args.min_snippet_len:
        raise UserError("need 1 <= --min-snippet-len < --max-snippet-len")

    demo_path = args.demos or os.path.join(os.path.dirname(os.path.abspath(__file__)), "demos", f"{args.env}.npz")
    demos = load_demos(demo_path, args.env)
    train_demos = [d for d in demos if not d.extrapolation]
    if len(train_demos) < 2:
        raise UserError(f"need at least 2 demos, but '{demo_path}' holds {len(train_demos)}")
    ranked_pairs = read_preferences(args.preferences, train_demos) if args.preferences else ranked_pairs_by_score(train_demos)
    if not ranked_pairs:
        raise UserError(f"all demos in '{demo_path}' have the same score; nothing to rank")
    ranking = "preferences" if args.preferences else "gt"
    run_name = args.run_name or f"{args.env}__trex__{ranking}__{args.seed}__{int(time.time())}"
    run_dir = os.path.join("runs", run_name)
    if args.resume and not os.path.isdir(run_dir):
        raise UserError(f"--resume: no run folder {run_dir}; pass the --run-name of the run to continue")
    if not args.resume and os.path.exists(os.path.join(run_dir, "reward_model.pt")):
        raise UserError(f"{run_dir} already holds a run; pass --resume to continue it, or another --run-name")
    os.makedirs(run_dir, exist_ok=True)
    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    device = torch.device("cuda" if torch.cuda.is_available() and args.cuda else "cpu")
    scores = np.array([d.true_return for d in train_demos])
    print(f"{args.env}: {len(train_demos)} demos (scores {scores.min():g}..{scores.max():g}, mean {scores.mean():.1f}), "
          f"{len(demos) - len(train_demos)} held-out episodes; ranking: {args.preferences or 'true score'}; "
          f"{'Enduro mode, ' if enduro else ''}device {device}")

    writer = SummaryWriter(run_dir)
    writer.add_text("hyperparameters", "|param|value|\n|-|-|\n" + "\n".join(f"|{k}|{v}|" for k, v in vars(args).items()))
    reward_path = os.path.join(run_dir, "reward_model.pt")
    reward_source = args.reward_model or (reward_path if args.resume and os.path.exists(reward_path) else None)
    if reward_source is None:
        net, val_accuracy, _ = learn_reward(train_demos, ranked_pairs, args, mask, enduro, device, writer)
        save_reward_model(reward_path, net, args.env)
    else:
        net = load_reward_model(reward_source, args.env, device)
        print(f"loaded reward net from {reward_source}")
        lengths = np.array([len(d.frames) for d in train_demos])
        val = sample_pairs(lengths, ranked_pairs, args.num_val_pairs, args, enduro, np.random.default_rng([args.seed, 2]))
        val_accuracy = pair_accuracy(net, [d.frames for d in train_demos], val, mask, device)
        if reward_source != reward_path:
            save_reward_model(reward_path, net, args.env)
    net.eval()
    reward_metrics = evaluate_reward(net, demos, val_accuracy, mask, device, run_dir, writer, args.env, ranking,
                                     args.attention_maps)
    rho = reward_metrics["spearman_heldout"]
    rho_state = reward_metrics["spearman_heldout_per_state"]
    print(f"reward: val accuracy {val_accuracy:.3f} | Spearman of summed r_hat: all {reward_metrics['spearman_all']:.3f}, "
          f"demos {reward_metrics['spearman_demos']:.3f}, held out {'n/a' if rho is None else f'{rho:.3f}'} | of mean "
          f"r_hat per state: all {reward_metrics['spearman_all_per_state']:.3f}, demos "
          f"{reward_metrics['spearman_demos_per_state']:.3f}, held out {'n/a' if rho_state is None else f'{rho_state:.3f}'}")

    policy_metrics, total_steps = None, 0
    if not args.reward_only:
        for p in net.parameters():
            p.requires_grad_(False)
        agent, total_steps = train_ppo(net, mask, args, device, run_dir, writer)
        save_atomic(os.path.join(run_dir, "policy.pt"), lambda p: torch.save({"env": args.env, "agent": agent.state_dict()}, p))
        policy_metrics = evaluate_policy(agent, args.env, args.eval_episodes, args.seed * 1000 + 17, device)
        writer.add_scalar("eval/mean_return", policy_metrics["mean_return"], total_steps)
        print(f"policy: score {policy_metrics['mean_return']:.1f} +- {policy_metrics['std_return']:.1f} over "
              f"{args.eval_episodes} games, best {policy_metrics['best_episode']:g} (best demo {scores.max():g})")

    results = {
        "env": args.env, "algo": "trex", "seed": args.seed, "num_demos": len(train_demos), "ranking": ranking,
        "preferences": args.preferences, "enduro_mode": enduro, "mask": list(mask),
        "demos": {"best_return": float(scores.max()), "mean_return": float(scores.mean())},
        "reward": reward_metrics, "policy": policy_metrics,
        "total_timesteps": total_steps, "wall_time_s": time.time() - t0, "command": command, "args": vars(args),
    }
    save_atomic(os.path.join(run_dir, "results.json"), lambda p: open(p, "w").write(json.dumps(results, indent=2)))
    writer.close()
    print(f"results: {os.path.join(run_dir, 'results.json')}")


if __name__ == "__main__":
    main()
