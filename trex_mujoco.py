"""T-REX on MuJoCo (Brown, Goo, Nagarajan, Niekum, ICML 2019, §4 and §5.1).

Ranked suboptimal demos -> random snippet pairs -> an ensemble of reward nets trained with the Bradley-Terry loss
(eq. 3) -> PPO on the learned reward -> the policy's forward distance.

    python trex_mujoco.py --env HalfCheetah-v5 --stage 1

The numbers are the paper's (§5.1, App. B) where it gives them and the authors' released code where it does not;
docs/paper_vs_code.md lists every place where the two differ and which one this script follows.
"""

import csv
import hashlib
import inspect
import json
import os
import random
import sys
import time
import warnings
from dataclasses import dataclass
from typing import Annotated, Literal, Optional

import gymnasium as gym
import matplotlib.pyplot as plt
import mujoco
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
import torch.optim as optim
import tyro
from gymnasium.envs.mujoco import MujocoEnv
from gymnasium.envs.registration import load_env_creator
from PIL import Image
from torch.utils.tensorboard import SummaryWriter

# Env options that differ from Gymnasium's defaults, the same as gen_demos_ppo.py's: Ant-v5 without the
# 78 contact-force values (27-d observation). A demo file records the options it was made with.
ENV_KWARGS = {"Ant-v5": {"include_cfrc_ext_in_observation": False}}
# Paper §5.1: each stage is the worst N trajectories by true return.
STAGES = {"HalfCheetah-v5": (9, 12, 24), "Hopper-v5": (9, 12, 18), "Ant-v5": (12, 40)}
# evaluation env seeds: seed * 1000 + EVAL_SEED_OFFSET + episode, apart from training seeds
EVAL_SEED_OFFSET = 17
REPO_DIR = os.path.dirname(os.path.abspath(__file__))
if sys.platform.startswith("linux"):  # video: MuJoCo's GL backend (its docs: MUJOCO_GL); EGL renders without a display
    os.environ.setdefault("MUJOCO_GL", "egl")


@dataclass
class Args:
    env: Annotated[str, tyro.conf.arg(aliases=["--env-id"])] = "HalfCheetah-v5"
    """Gymnasium MuJoCo env id"""
    stage: int = 1
    """paper stage: the worst N demos by true return (HalfCheetah 9/12/24, Hopper 9/12/18, Ant 12/40)"""
    num_demos: Optional[int] = None
    """use the worst N demos instead of a stage (None: use --stage)"""
    demos: str = os.path.join(REPO_DIR, "demos", "HalfCheetah-v5.npz")
    """demo file from gen_demos_ppo.py (default: the shipped demos/<env>.npz)"""
    ranking: Literal["gt", "time", "noisy"] = "gt"
    """rank demos by true return, by checkpoint (time-ordered, paper §5.3), or by true return with noise"""
    noise_swaps: int = 0
    """--ranking noisy: number of random adjacent swaps applied to the true order (paper §5.3)"""
    preferences: Optional[str] = None
    """CSV of pairwise labels on demo names (label_demos.py; A,B,label[,scoreA,scoreB], label 1: B preferred; a demo's
    name is its checkpoint, 00035); snippet pairs come from the labelled pairs (paper App. F). None: from --ranking"""
    seed: int = 1
    """seed of pair sampling, reward nets, PPO and evaluation"""

    # reward learning (paper §5.1)
    ensemble_size: int = 5
    """reward nets, each trained on its own random pairs"""
    num_pairs: int = 8000
    """training snippet pairs per ensemble member (the authors' code: 10,000 split 80/20; paper §5.1: 5,000)"""
    num_val_pairs: int = 2000
    """held-out validation snippet pairs"""
    snippet_mode: Literal["window", "episode"] = "episode"
    """episode: a window inside one random episode, or the whole shorter episode (the authors' code); window: anywhere"""
    snippet_len: int = 40
    """steps per snippet, at most (the authors' code 40; paper §5.1: 50)"""
    reward_steps: int = 10000
    """Adam steps per ensemble member"""
    reward_batch_size: int = 64
    """snippet pairs per Adam step"""
    reward_lr: float = 1e-4
    """Adam learning rate of the reward nets"""
    reward_l2: float = 0.01
    """weight of the L2 penalty sum ||W||^2 over weight matrices (the authors' code; the paper gives none)"""
    reward_only: bool = False
    """stop after reward learning and its evaluation"""
    reward_model: Optional[str] = None
    """reuse a saved reward ensemble (a run's reward_model.pt) instead of learning one (None: learn one)"""

    # the RL reward (paper §5.1)
    rl_reward: Literal["authors", "running_std"] = "authors"
    """members over their running std, clipped to +-10, then the released code's last member / K, or their mean"""
    ctrl_cost: float = 0.1
    """control penalty weight c in r_hat - c*sum(a^2) (the authors' code: 0.1 in every env)"""
    centre_reward: Literal["off", "running", "demos"] = "off"
    """subtract from each member its running mean (D-REX) or its mean on the training demo states (the authors: off)"""
    fixed_horizon: bool = False
    """PPO trains with terminate_when_unhealthy=False (Hopper, Ant): every episode 1,000 steps; evaluation keeps it"""

    # PPO on the learned reward (paper §5.1: Baselines defaults, equal to CleanRL ppo_continuous_action's)
    total_timesteps: int = 1_000_000
    """PPO environment steps"""
    num_envs: int = 1
    """parallel envs"""
    num_steps: int = 2048
    """steps per env per rollout"""
    learning_rate: float = 3e-4
    """Adam learning rate, linearly annealed to 0"""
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
    init_logstd: float = 0.0
    """initial log-std of the Gaussian policy (CleanRL and the authors' code: 0)"""
    vf_coef: float = 0.5
    """value loss weight"""
    max_grad_norm: float = 0.5
    """gradient clipping"""
    bootstrap_truncated: bool = False
    """bootstrap the value at time-limit truncation (Baselines, used by the authors, treats it as termination)"""

    eval_episodes: int = 5
    """stochastic rollouts of the final policy (paper: 5 per run)"""
    run_name: Optional[str] = None
    """folder under runs/ (None: <env>__trex__s<stage>__<ranking>__<seed>__<unix time>)"""
    save_every: int = 10
    """PPO iterations between resume checkpoints"""
    resume: bool = False
    """continue the run in runs/<run_name> from its last checkpoint"""
    capture_video: bool = False
    """save the first evaluation episode as an animated WebP in videos/<run_name>/"""


def make_env(env_id, render_mode=None, fixed_horizon=False):
    # no ClipAction wrapper: the script clips actions itself, so that the demo files see the action the env applied
    # video: the model's camera "track" follows the body from the side (Gymnasium's default camera stays where it starts)
    video = {"render_mode": render_mode, "camera_name": "track"} if render_mode else {}
    # --fixed-horizon: an env that ends an episode when the robot falls goes on to the time limit (HalfCheetah never ends)
    ends_on_fall = "terminate_when_unhealthy" in inspect.signature(load_env_creator(gym.spec(env_id).entry_point)).parameters
    horizon = {"terminate_when_unhealthy": False} if fixed_horizon and ends_on_fall else {}

    def thunk():
        return gym.make(env_id, **video, **horizon, **ENV_KWARGS.get(env_id, {}))

    return thunk


# ---- Demonstrations and their ranking (paper §5.1, §5.3) ----
@dataclass
class Demo:
    """One trajectory with everything known about it, kept together, so that returns never lose their states."""

    obs: np.ndarray  # (T, obs_dim) float32, all episodes of one checkpoint back to back
    episode_lengths: np.ndarray  # (E,) int, the episodes inside obs, in order
    true_return: float  # mean episode return
    distance: float  # mean final x position
    checkpoint: int  # PPO update that produced it


def rank_demos(demos, ranking, noise_swaps, rng):
    """The order, worst -> best, in which the demonstrator ranks `demos` (which are sorted by true return)."""
    if ranking == "time":
        return sorted(range(len(demos)), key=lambda i: demos[i].checkpoint)
    order = list(range(len(demos)))
    if ranking == "noisy":
        for _ in range(noise_swaps):  # paper §5.3: random adjacent swaps of the true order
            i = int(rng.integers(len(order) - 1))
            order[i], order[i + 1] = order[i + 1], order[i]
    return order


def total_order_correctness(order, true_returns):
    """Fraction of the C(n,2) pairs whose ranked order matches the true-return order (paper §5.3)."""
    n = len(order)
    agree = sum(true_returns[order[a]] < true_returns[order[b]] for a in range(n) for b in range(a + 1, n))
    return agree / (n * (n - 1) / 2)


# ---- Pair sampler (paper §4: partial trajectories, labels from the trajectory ranking) ----
def flatten_demos(demos):
    """All demo states in one tensor, so that a snippet is an index range (no copies of states). Returns the tensor,
    each demo's offset into it, and the start offset and length of every episode, grouped by demo."""
    lengths = np.array([len(d.obs) for d in demos])
    offsets = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    episode_start = np.concatenate(
        [o + np.concatenate([[0], np.cumsum(d.episode_lengths)[:-1]]) for o, d in zip(offsets, demos)]
    )
    episode_len = np.concatenate([d.episode_lengths for d in demos])
    first_episode = np.concatenate([[0], np.cumsum([len(d.episode_lengths) for d in demos])])
    episodes = {"start": episode_start, "length": episode_len, "first": first_episode}
    return torch.as_tensor(np.concatenate([d.obs for d in demos])), lengths, offsets, episodes


def sample_pairs(lengths, offsets, episodes, ranks, num_pairs, snippet_len, snippet_mode, rng, labelled=None):
    """Random pairs of distinct demos, one snippet of each. Returns int arrays (start_a, len_a, start_b, len_b, label):
    snippet starts as offsets into the flattened demo states, and label = 1 if the demo of b ranks higher.
    window: a snippet_len window anywhere in the demo; it may contain an episode reset.
    episode: a random episode of the demo, a snippet_len window inside it, or the whole episode when it is shorter.
    Short episodes then give snippets of unequal length, which pins the constant in r_hat that equal lengths leave free
    (eq. 3 is unchanged by r_hat + c only when both snippets have the same length).
    labelled: (P, 2) (worse, better) demo pairs of a person's labels; each snippet pair then comes from one of them."""
    n = len(lengths)
    if labelled is None:
        demo_a = rng.integers(n, size=num_pairs)
        demo_b = (demo_a + rng.integers(1, n, size=num_pairs)) % n  # never the same demo, so never equal rank
        label = (ranks[demo_b] > ranks[demo_a]).astype(np.int64)
    else:
        pick, label = rng.integers(len(labelled), size=num_pairs), rng.integers(2, size=num_pairs)
        demo_a, demo_b = labelled[pick, 1 - label], labelled[pick, label]  # label 1: b is the better one

    def snippets(demo):
        if snippet_mode == "window":
            return offsets[demo] + rng.integers(lengths[demo] - snippet_len + 1), np.full(num_pairs, snippet_len)
        num_episodes = episodes["first"][demo + 1] - episodes["first"][demo]
        episode = episodes["first"][demo] + (rng.random(num_pairs) * num_episodes).astype(np.int64)
        length = np.minimum(episodes["length"][episode], snippet_len)
        return episodes["start"][episode] + rng.integers(episodes["length"][episode] - length + 1), length

    (start_a, len_a), (start_b, len_b) = snippets(demo_a), snippets(demo_b)
    return start_a, len_a, start_b, len_b, label


# ---- Reward net (paper §5.1 and the authors' code: 3 FC layers of 256, init N(0, 0.02^2)) and ensemble ----
class RewardEnsemble(nn.Module):
    """K reward nets r_k(s), each Linear(obs, 256)-ReLU-Linear(256, 256)-ReLU-Linear(256, 1), stored as stacked weights
    so that one batched matmul runs all members (each member keeps its own initialisation, pairs and minibatches).
    forward(obs) returns each member's r_k per state, (K, ...); the RL reward combines them (paper §5.1)."""

    def __init__(self, obs_dim, num_members, seed=0):
        super().__init__()
        sizes = [(obs_dim, 256), (256, 256), (256, 1)]
        weights = [[] for _ in sizes]
        for k in range(num_members):  # member k's init depends on (seed, k) only
            generator = torch.Generator().manual_seed(seed * 1000 + k)
            for i, (n_in, n_out) in enumerate(sizes):
                weights[i].append(torch.randn(n_in, n_out, generator=generator) * 0.02)
        self.weights = nn.ParameterList([nn.Parameter(torch.stack(w)) for w in weights])
        self.biases = nn.ParameterList([nn.Parameter(torch.zeros(num_members, 1, n_out)) for _, n_out in sizes])
        self.register_buffer("member_std", torch.ones(num_members))  # std_k over the demo states, set after training

    def forward(self, obs):
        """obs (N, obs_dim): the same states for every member, or (K, N, obs_dim): one batch per member -> (K, N)."""
        x = obs.expand(len(self.member_std), *obs.shape) if obs.dim() == 2 else obs
        for i, (w, b) in enumerate(zip(self.weights, self.biases)):
            x = torch.baddbmm(b, x, w)
            if i < len(self.weights) - 1:
                x = F.relu(x)
        return x.squeeze(-1)

    def l2(self):
        """sum ||W||^2 over the weight matrices, per member (K,) (the authors' code)"""
        return sum((w**2).sum((1, 2)) for w in self.weights)


def trex_loss(returns_a, returns_b, label):
    """Paper eq. 3 (Bradley-Terry): cross-entropy with the snippets' predicted returns as logits."""
    return F.cross_entropy(torch.stack([returns_a, returns_b], 1), label)


def snippet_returns(ensemble, obs_flat, starts, lengths, snippet_len):
    """Sum of each member's predicted rewards over each snippet, (K, B). starts and lengths are (K, B) index ranges
    into obs_flat (one batch of snippets per member); a snippet shorter than snippet_len is padded and masked."""
    steps = torch.arange(snippet_len)
    valid = steps < torch.as_tensor(lengths)[..., None]
    idx = torch.where(valid, torch.as_tensor(starts)[..., None] + steps, 0).reshape(len(valid), -1)
    # each state once per member: the snippets of a minibatch overlap, and short ones are padded
    uniques = [torch.unique(row, return_inverse=True) for row in idx]
    width = max(len(states) for states, _ in uniques)
    states = torch.stack([F.pad(states, (0, width - len(states))) for states, _ in uniques])
    r = torch.gather(ensemble(obs_flat[states]), 1, torch.stack([inverse for _, inverse in uniques]))
    return (r.reshape(valid.shape) * valid).sum(-1)


def pair_accuracy(ensemble, obs_flat, pairs, snippet_len):
    """Fraction of the pairs (as sample_pairs returns them) that each member orders like the ranking, (K,)."""
    start_a, len_a, start_b, len_b, label = (np.broadcast_to(field, (len(ensemble.member_std), len(field))) for field in pairs)
    with torch.inference_mode():
        starts, lengths = np.concatenate([start_a, start_b], 1), np.concatenate([len_a, len_b], 1)
        ret_a, ret_b = snippet_returns(ensemble, obs_flat, starts, lengths, snippet_len).chunk(2, 1)
    return ((ret_b > ret_a).long() == torch.as_tensor(np.array(label))).float().mean(-1).numpy()


def learn_reward(obs_flat, train_pairs, val_pairs, writer, seed, snippet_len, steps, batch_size, lr, l2):
    """Reward inference (paper §4, §5.1): member k on its own random pairs train_pairs[k] (as sample_pairs returns them)
    and minibatches, Adam, L2 on the weights (the authors' code); all members in one stacked model. Returns the
    ensemble, with the std of each member over the demo states; val_pairs (shared by the members) only show progress."""
    ensemble_size, num_pairs = len(train_pairs), len(train_pairs[0][0])
    ensemble = RewardEnsemble(obs_flat.shape[1], ensemble_size, seed)
    start_a, len_a, start_b, len_b, label = [np.stack(field) for field in zip(*train_pairs)]  # each (K, num_pairs)
    minibatch_rngs = [np.random.default_rng([seed, k, 1]) for k in range(ensemble_size)]
    optimizer = optim.Adam(ensemble.parameters(), lr=lr)
    rows = np.arange(ensemble_size)[:, None]
    start_time = time.time()
    for step in range(1, steps + 1):
        mb = np.stack([rng.integers(num_pairs, size=batch_size) for rng in minibatch_rngs])
        starts = np.concatenate([start_a[rows, mb], start_b[rows, mb]], 1)
        snippet_lens = np.concatenate([len_a[rows, mb], len_b[rows, mb]], 1)
        ret_a, ret_b = snippet_returns(ensemble, obs_flat, starts, snippet_lens, snippet_len).chunk(2, 1)
        labels = [torch.as_tensor(label[k, mb[k]]) for k in range(ensemble_size)]
        member_loss = torch.stack([trex_loss(ret_a[k], ret_b[k], labels[k]) for k in range(ensemble_size)])
        member_loss = member_loss + l2 * ensemble.l2()
        optimizer.zero_grad()
        member_loss.sum().backward()  # the members share no parameter: each gets the gradient of its own loss
        optimizer.step()
        if step % 500 == 0 or step == steps:
            val_acc = pair_accuracy(ensemble, obs_flat, val_pairs, snippet_len)
            for k in range(ensemble_size):
                writer.add_scalar(f"reward/loss_member{k}", member_loss[k].item(), step)
                writer.add_scalar(f"reward/val_accuracy_member{k}", val_acc[k], step)
            mean_loss = member_loss.mean().item()
            print(f"\rreward nets step {step:6d}/{steps} loss {mean_loss:.4f} val acc {val_acc.mean():.3f} | "
                  f"{elapsed_and_left(start_time, step, steps)}", end="", flush=True)  # fmt: skip
    print()
    with torch.inference_mode():
        ensemble.member_std.copy_(ensemble(obs_flat).std(1))
    return ensemble


# ---- Reward evaluation (paper §5.1 "Reward Extrapolation", Fig. 3) ----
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


def normalised_reward(ensemble, obs):
    """mean_k r_k(s) / std_k per state (paper §5.1), without the control penalty."""
    with torch.inference_mode():
        return (ensemble(torch.as_tensor(obs, dtype=torch.float32)) / ensemble.member_std[:, None]).mean(0).numpy()


def evaluate_reward(ensemble, demos, num_train, val_accuracies, run_dir, writer, env_id, train_label):
    """Predicted vs true return over every trajectory in the demo file: the first num_train are the training demos (the
    worst N), the rest are held out (all better than the best training demo); and Fig. 3's plot of them."""
    true = np.array([d.true_return for d in demos])
    per_state = [normalised_reward(ensemble, d.obs) for d in demos]
    pred = np.array([r.sum() / len(d.episode_lengths) for r, d in zip(per_state, demos)])  # per episode, as true_return
    held = slice(num_train, None)
    has_heldout = len(demos) - num_train > 1
    metrics = {
        "val_accuracy": float(np.mean(val_accuracies)),
        "val_accuracy_members": [float(a) for a in val_accuracies],
        "pearson_all": pearson(true, pred),
        "spearman_all": spearman(true, pred),
        "pearson_heldout": pearson(true[held], pred[held]) if has_heldout else None,
        "spearman_heldout": spearman(true[held], pred[held]) if has_heldout else None,
    }
    for key, value in metrics.items():
        if isinstance(value, float):
            writer.add_scalar(f"reward/{key}", value, 0)
    metrics["trajectories"] = [
        {"checkpoint": d.checkpoint, "true_return": d.true_return, "predicted_return": float(p),
         "mean_reward_per_state": float(r.mean()), "distance": d.distance, "demo": i < num_train}
        for i, (d, p, r) in enumerate(zip(demos, pred, per_state))
    ]  # fmt: skip
    # Fig. 3: predictions rescaled to the true returns' range
    scaled = (pred - pred.min()) / (pred.max() - pred.min() + 1e-12) * (true.max() - true.min()) + true.min()
    fig, ax = plt.subplots(figsize=(5, 4.5))
    ax.plot([true.min(), true.max()], [true.min(), true.max()], "k--", lw=1, label="perfect")
    ax.scatter(true[held], scaled[held], c="tab:blue", s=22, label="held out (better)")
    ax.scatter(true[:num_train], scaled[:num_train], c="tab:red", s=22, label=f"demos ({train_label})")
    ax.set_xlabel("ground-truth return")
    ax.set_ylabel("predicted return (rescaled)")
    heldout_text = f"{metrics['spearman_heldout']:.2f}" if has_heldout else "n/a"
    ax.set_title(f"{env_id}: Spearman {metrics['spearman_all']:.2f}, held out {heldout_text}")
    ax.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    save_atomic(os.path.join(run_dir, "extrapolation.png"), lambda p: fig.savefig(p, dpi=110, format="png"))
    writer.add_figure("reward/extrapolation", fig)
    plt.close(fig)
    return metrics


# ---- PPO on the learned reward (paper §5.1 "Reinforcement learning") ----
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


def layer_init(layer, std=np.sqrt(2), bias_const=0.0):
    torch.nn.init.orthogonal_(layer.weight, std)
    torch.nn.init.constant_(layer.bias, bias_const)
    return layer


class Agent(nn.Module):
    def __init__(self, obs_dim, act_dim, init_logstd=0.0):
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
        self.actor_logstd = nn.Parameter(torch.full((1, act_dim), init_logstd))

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


class LearnedReward:
    """The reward PPO optimises (paper §5.1): each member's r_k(s_{t+1}), less the offset --centre-reward names, over the
    running std of its RL-time outputs, clipped to +-10, combined as --rl-reward says, minus the control penalty
    c * sum(a^2) of the raw action. Scores a whole rollout in one pass; the running statistics still move in step order,
    as the authors' wrapper did."""

    def __init__(self, ensemble, rl_reward, ctrl_cost, centre="off", demo_states=None):
        self.ensemble, self.rl_reward, self.ctrl_cost, self.centre = ensemble, rl_reward, ctrl_cost, centre
        self.member_rms = RunningMeanStd((len(ensemble.member_std),))
        self.offset = 0.0  # --centre-reward off (running uses member_rms.mean instead)
        if centre == "demos":  # each member's mean on the training demo states
            with torch.inference_mode():
                self.offset = ensemble(torch.as_tensor(demo_states, dtype=torch.float32)).double().mean(1).numpy()

    def __call__(self, next_obs, actions):
        """next_obs (T, N, obs_dim) raw s_{t+1}, actions (T, N, act_dim) -> rewards (T, N)."""
        with torch.inference_mode():
            member_r = self.ensemble(torch.as_tensor(next_obs, dtype=torch.float32).reshape(-1, next_obs.shape[-1]))
        member_r = member_r.T.reshape(*next_obs.shape[:2], -1).double().numpy()  # (T, N, K)
        normalised = np.empty_like(member_r)
        for t in range(len(member_r)):
            self.member_rms.update(member_r[t])
            centred = member_r[t] - (self.member_rms.mean if self.centre == "running" else self.offset)
            normalised[t] = np.clip(centred / np.sqrt(self.member_rms.var + 1e-8), -10.0, 10.0)
        # the released code summed the members but returned only the last one / K
        r = normalised.mean(-1) if self.rl_reward == "running_std" else normalised[..., -1] / member_r.shape[-1]
        return r - self.ctrl_cost * np.square(actions).sum(-1)


def scale_rewards(rewards, dones, return_rms, discounted_return, gamma):
    """Baselines' VecNormalize return scaling, in step order: each reward over the running std of the discounted return,
    clipped to +-10; discounted_return (N,) carries over from one rollout to the next."""
    scaled = np.empty_like(rewards)
    for t in range(len(rewards)):
        discounted_return[:] = discounted_return * gamma + rewards[t]
        return_rms.update(discounted_return)
        scaled[t] = np.clip(rewards[t] / np.sqrt(return_rms.var + 1e-8), -10, 10)
        discounted_return[dones[t]] = 0.0
    return scaled


def truncation_bootstrap(agent, obs_rms, final_obs, truncated):
    """V(s_T) of each env whose episode the time limit cut (0 elsewhere): the value that --bootstrap-truncated adds."""
    values = np.zeros(len(final_obs))
    for i in np.flatnonzero(truncated):
        with torch.inference_mode():
            values[i] = agent.get_value(torch.as_tensor(obs_rms.normalize(final_obs[i][None]), dtype=torch.float32)).item()
    return values


def log_episodes(writer, episode_sums, true_rewards, learned, final_x, dones, last_step):
    """Adds each step's true and learned reward to episode_sums (3, N: true return, learned return, length) and logs each
    episode that ends, at the step where it ends; returns (true return, learned return, distance) of those episodes."""
    finished, num_envs, first_step = [], dones.shape[1], last_step - dones.size
    for t in range(len(dones)):
        episode_sums += (true_rewards[t], learned[t], np.ones(num_envs))
        for i in np.flatnonzero(dones[t]):
            true_return, learned_return, length = episode_sums[:, i]
            for tag, value in [("episodic_return", true_return), ("learned_episodic_return", learned_return),
                               ("episodic_length", length), ("episodic_distance", final_x[t, i])]:  # fmt: skip
                writer.add_scalar(f"charts/{tag}", value, first_step + (t + 1) * num_envs)
            finished.append((true_return, learned_return, final_x[t, i]))
            episode_sums[:, i] = 0.0
    return finished


def train_ppo(ensemble, demo_states, obs_dim, act_dim, args, run_dir, writer):
    """CleanRL's PPO loop on the learned reward; VecNormalize (Baselines) by hand, so that r_hat sees raw observations."""
    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    autoreset = gym.vector.AutoresetMode.SAME_STEP  # Baselines: s_{t+1} of a last step is final_obs, reset in the step
    envs = gym.vector.SyncVectorEnv(
        [make_env(args.env, fixed_horizon=args.fixed_horizon) for _ in range(args.num_envs)], autoreset_mode=autoreset
    )  # T-REX: --fixed-horizon
    low, high = envs.single_action_space.low, envs.single_action_space.high
    batch_size = args.num_envs * args.num_steps
    minibatch_size = batch_size // args.num_minibatches
    num_iterations = args.total_timesteps // batch_size
    agent = Agent(obs_dim, act_dim, args.init_logstd)  # T-REX: --init-logstd
    optimizer = optim.Adam(agent.parameters(), lr=args.learning_rate, eps=1e-5, foreach=True)  # speed: one call
    obs_rms, return_rms = RunningMeanStd((obs_dim,)), RunningMeanStd(())  # Baselines: VecNormalize
    learned_reward = LearnedReward(ensemble, args.rl_reward, args.ctrl_cost, args.centre_reward, demo_states)  # T-REX
    state = {"agent": agent, "optimizer": optimizer, "obs_rms": obs_rms, "return_rms": return_rms}  # resume:
    state["member_rms"] = learned_reward.member_rms
    ckpt_path = os.path.join(run_dir, "checkpoint.pt")
    first_iteration, global_step = load_checkpoint(ckpt_path, state)

    obs = torch.zeros((args.num_steps, args.num_envs, obs_dim))
    actions = torch.zeros((args.num_steps, args.num_envs, act_dim))
    logprobs = torch.zeros((args.num_steps, args.num_envs))
    rewards = torch.zeros((args.num_steps, args.num_envs))
    dones = torch.zeros((args.num_steps, args.num_envs))
    values = torch.zeros((args.num_steps, args.num_envs))
    reached_obs = np.zeros((args.num_steps, args.num_envs, obs_dim), np.float32)  # T-REX: r_hat(s_{t+1}) after the rollout
    raw_actions = np.zeros((args.num_steps, args.num_envs, act_dim), np.float32)  # T-REX: for the control penalty
    true_rewards, final_x = np.zeros((args.num_steps, args.num_envs)), np.zeros((args.num_steps, args.num_envs))  # log:
    truncation_values = np.zeros((args.num_steps, args.num_envs))  # Baselines: --bootstrap-truncated

    raw_obs, _ = envs.reset(seed=args.seed + first_iteration)  # resume: a resumed run starts fresh episodes
    if first_iteration == 1:
        obs_rms.update(raw_obs)  # Baselines
    next_obs = torch.as_tensor(obs_rms.normalize(raw_obs), dtype=torch.float32)  # Baselines
    next_done = torch.zeros(args.num_envs)
    discounted_return = np.zeros(args.num_envs)  # Baselines
    episode_sums = np.zeros((3, args.num_envs))  # log: true return, learned return and length of each env's episode
    start_time = time.time()

    for iteration in range(first_iteration, num_iterations + 1):  # resume:
        frac = 1.0 - (iteration - 1.0) / num_iterations
        lrnow = frac * args.learning_rate
        optimizer.param_groups[0]["lr"] = lrnow

        for step in range(0, args.num_steps):
            global_step += args.num_envs
            obs[step] = next_obs
            dones[step] = next_done

            with torch.no_grad():
                action, logprob, _, value = agent.get_action_and_value(next_obs)
                values[step] = value.flatten()
            actions[step] = action
            logprobs[step] = logprob

            raw_actions[step] = action.numpy()  # T-REX: the control penalty sees the raw action (the authors' code)
            # log: the true reward, for the logs only; the action clipped here, where the control penalty sees it raw
            raw_obs, true_rewards[step], terminations, truncations, infos = envs.step(np.clip(action.numpy(), low, high))
            done = terminations | truncations  # T-REX
            reached_obs[step] = raw_obs  # T-REX: r_hat(s_{t+1}); on a reset step s_{t+1} is final_obs
            for i in np.flatnonzero(done):  # T-REX
                reached_obs[step, i] = infos["final_obs"][i]
                final_x[step, i] = infos["final_info"]["x_position"][i]  # log:
            if args.bootstrap_truncated:  # Baselines: off, as in Baselines
                truncation_values[step] = truncation_bootstrap(agent, obs_rms, reached_obs[step], truncations & ~terminations)
            obs_rms.update(raw_obs)  # Baselines
            next_obs = torch.as_tensor(obs_rms.normalize(raw_obs), dtype=torch.float32)  # Baselines
            next_done = torch.as_tensor(done, dtype=torch.float32)  # Baselines: next_obs is normalised above

        learned = learned_reward(reached_obs, raw_actions)  # T-REX: the learned reward of the whole rollout in one pass
        step_dones = torch.cat([dones[1:], next_done[None]]).bool().numpy()  # Baselines: the return scaling restarts
        scaled = scale_rewards(learned, step_dones, return_rms, discounted_return, args.gamma)  # Baselines: VecNormalize
        rewards[:] = torch.as_tensor(scaled + args.gamma * truncation_values, dtype=torch.float32)  # T-REX
        finished = log_episodes(writer, episode_sums, true_rewards, learned, final_x, step_dones, global_step)  # log:
        truncation_values[:] = 0.0  # Baselines

        # bootstrap value if not done; truncation counts as termination unless --bootstrap-truncated (as in Baselines)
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
                    clipfracs += [((ratio - 1.0).abs() > args.clip_coef).float().mean().item()]

                mb_advantages = b_advantages[mb_inds]
                mb_advantages = (mb_advantages - mb_advantages.mean()) / (mb_advantages.std() + 1e-8)

                # Policy loss
                pg_loss1 = -mb_advantages * ratio
                pg_loss2 = -mb_advantages * torch.clamp(ratio, 1 - args.clip_coef, 1 + args.clip_coef)
                pg_loss = torch.max(pg_loss1, pg_loss2).mean()

                # Value loss
                newvalue = newvalue.view(-1)
                v_loss_unclipped = (newvalue - b_returns[mb_inds]) ** 2
                v_clipped = b_values[mb_inds] + torch.clamp(
                    newvalue - b_values[mb_inds],
                    -args.clip_coef,
                    args.clip_coef,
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

        sps = int((global_step - (first_iteration - 1) * batch_size) / (time.time() - start_time))  # resume:
        writer.add_scalar("charts/learning_rate", optimizer.param_groups[0]["lr"], global_step)
        writer.add_scalar("losses/value_loss", v_loss.item(), global_step)
        writer.add_scalar("losses/policy_loss", pg_loss.item(), global_step)
        writer.add_scalar("losses/entropy", entropy_loss.item(), global_step)
        writer.add_scalar("losses/old_approx_kl", old_approx_kl.item(), global_step)
        writer.add_scalar("losses/approx_kl", approx_kl.item(), global_step)
        writer.add_scalar("losses/clipfrac", np.mean(clipfracs), global_step)
        writer.add_scalar("losses/explained_variance", explained_var, global_step)
        writer.add_scalar("charts/SPS", sps, global_step)  # resume: steps of this process
        if finished:  # log:
            true_r, learned_r, distance = np.mean(finished, 0)
            times = elapsed_and_left(start_time, iteration - first_iteration + 1, num_iterations - first_iteration + 1)
            print(f"PPO iteration {iteration:4d}/{num_iterations} step {global_step:9,d} SPS {sps:5d} | last episodes: true "
                  f"return {true_r:8.1f} learned {learned_r:8.1f} distance {distance:7.2f} | {times}", flush=True)  # fmt: skip
        if iteration % args.save_every == 0 or iteration == num_iterations:  # resume:
            save_checkpoint(ckpt_path, state, iteration, global_step)
    envs.close()
    return agent, obs_rms, global_step


# ---- Policy evaluation (paper §5.1: forward distance = final x position, 5 stochastic rollouts) ----
def evaluate_policy(agent, obs_rms, env_id, episodes, seed, video_path=None):
    env = make_env(env_id, render_mode="rgb_array" if video_path else None)()
    returns, distances = [], []
    generator = torch.Generator().manual_seed(seed)
    for ep in range(episodes):
        obs, _ = env.reset(seed=seed + ep)
        done, ep_return = False, 0.0
        frames = [env.render()] if video_path and ep == 0 else None  # video: the reset frame, then one per step
        while not done:
            with torch.inference_mode():
                mean = agent.actor_mean(torch.as_tensor(obs_rms.normalize(obs[None]), dtype=torch.float32))
                action = (mean + agent.actor_logstd.exp() * torch.randn(mean.shape, generator=generator)).numpy()[0]
            obs, reward, terminated, truncated, info = env.step(np.clip(action, env.action_space.low, env.action_space.high))
            ep_return += reward
            done = terminated or truncated
            if frames is not None:
                frames.append(env.render())
        returns.append(ep_return)
        distances.append(float(info["x_position"]))
        if frames is not None:
            save_video(video_path, frames, env.metadata["render_fps"])
    env.close()
    return {"episodes": episodes, "mean_return": float(np.mean(returns)), "std_return": float(np.std(returns)),
            "mean_distance": float(np.mean(distances)), "std_distance": float(np.std(distances)),
            "returns": [float(r) for r in returns], "distances": distances}  # fmt: skip


def run(args):
    t0 = time.time()
    obs_dim, act_dim, num_train, demos = check_inputs(args)
    labelled = read_preferences(args.preferences, demos[:num_train]) if args.preferences else None
    run_dir = make_run_dir(args)
    torch.set_flush_denormal(True)  # speed: the L2-decayed reward nets produce subnormals, which slow CPU matmuls

    # demos and their ranking
    train_demos = demos[:num_train]
    true_returns = np.array([d.true_return for d in train_demos])
    order = rank_demos(train_demos, args.ranking, args.noise_swaps, np.random.default_rng([args.seed, 98]))
    ranks = np.empty(num_train, np.int64)
    ranks[order] = np.arange(num_train)  # ranks[i] = position of train_demos[i] in the ranking
    correctness = total_order_correctness(order, true_returns)
    agreement = None if labelled is None else label_agreement(labelled, true_returns)
    if agreement is not None:
        print(f"{args.preferences}: {len(labelled)} labelled pairs, agreement with the true ranking {agreement:.3f}")
    best_distance = max(d.distance for d in train_demos)
    print(f"{args.env}: {num_train} demos (of {len(demos)}), best return {true_returns.max():.1f}, best distance "
          f"{best_distance:.2f}; ranking '{args.ranking}', total order correctness {correctness:.3f}")  # fmt: skip
    writer = SummaryWriter(run_dir)
    writer.add_text("hyperparameters", "|param|value|\n|-|-|\n" + "\n".join(f"|{k}|{v}|" for k, v in vars(args).items()))

    # reward learning, or a saved reward
    reward_path = os.path.join(run_dir, "reward_model.pt")
    reward_source = args.reward_model or (reward_path if args.resume and os.path.exists(reward_path) else None)
    obs_flat, lengths, offsets, episodes = flatten_demos(train_demos)
    sample = (lengths, offsets, episodes, ranks)
    rng = np.random.default_rng([args.seed, 99])  # validation pairs: one set for every member, learned or loaded
    val_pairs = sample_pairs(*sample, args.num_val_pairs, args.snippet_len, args.snippet_mode, rng, labelled)
    if reward_source is None:
        # member k's pairs depend on (seed, k) only
        rngs = [np.random.default_rng([args.seed, k]) for k in range(args.ensemble_size)]
        train_pairs = [sample_pairs(*sample, args.num_pairs, args.snippet_len, args.snippet_mode, r, labelled) for r in rngs]
        ensemble = learn_reward(
            obs_flat, train_pairs, val_pairs, writer, args.seed, args.snippet_len, args.reward_steps,
            args.reward_batch_size, args.reward_lr, args.reward_l2
        )  # fmt: skip
    else:
        ensemble = load_reward_model(reward_source, args.env, obs_dim)
        print(f"loaded reward ensemble from {reward_source}")
    val_accuracies = pair_accuracy(ensemble, obs_flat, val_pairs, args.snippet_len).tolist()
    if reward_source != reward_path:
        save_reward_model(reward_path, ensemble, args.env, obs_dim)
    reward_metrics = evaluate_reward(ensemble, demos, num_train, val_accuracies, run_dir, writer, args.env, args.ranking)
    m = reward_metrics
    heldout = "n/a" if m["spearman_heldout"] is None else f"{m['spearman_heldout']:.3f}"
    print(f"reward: val accuracy {m['val_accuracy']:.3f} | Spearman all {m['spearman_all']:.3f}, held out {heldout} | "
          f"Pearson all {m['pearson_all']:.3f}")  # fmt: skip

    # PPO on the learned reward, then the policy's evaluation
    policy_metrics, total_steps, t_reward = None, 0, time.time()
    if not args.reward_only:
        torch.set_num_threads(1)  # speed: PPO's small MLPs run fastest on one thread
        agent, obs_rms, total_steps = train_ppo(ensemble, obs_flat, obs_dim, act_dim, args, run_dir, writer)
        save_policy(os.path.join(run_dir, "policy.pt"), agent, obs_rms, args.env)
        eval_seed = args.seed * 1000 + EVAL_SEED_OFFSET
        video_path = os.path.join("videos", os.path.basename(run_dir), "eval-episode-0.webp") if args.capture_video else None
        policy_metrics = evaluate_policy(agent, obs_rms, args.env, args.eval_episodes, eval_seed, video_path)
        writer.add_scalar("eval/mean_distance", policy_metrics["mean_distance"], total_steps)
        writer.add_scalar("eval/mean_return", policy_metrics["mean_return"], total_steps)
        print(f"policy: distance {policy_metrics['mean_distance']:.2f} +- {policy_metrics['std_distance']:.2f}, "
              f"return {policy_metrics['mean_return']:.1f} (best demo distance {best_distance:.2f})")  # fmt: skip

    demo_stats = {"best_return": float(true_returns.max()), "mean_return": float(true_returns.mean())}
    demo_stats |= {"best_distance": float(best_distance), "mean_distance": float(np.mean([d.distance for d in train_demos]))}
    results = {"env": args.env, "algo": "trex", "seed": args.seed, "stage": args.stage if args.num_demos is None else None,
               "num_demos": num_train, "ranking": args.ranking, "noise_swaps": args.noise_swaps,
               "total_order_correctness": correctness, "label_agreement": agreement,
               "demos": demo_stats, "reward": reward_metrics, "policy": policy_metrics,
               "ctrl_cost": args.ctrl_cost, "total_timesteps": total_steps, "wall_time_s": time.time() - t0,
               "phase_wall_time_s": {"demos_and_reward": t_reward - t0, "ppo_and_evaluation": time.time() - t_reward},
               "cpu_time_s": time.process_time(),  # all threads of this process, however many runs shared the cores
               "demos_sha256": hashlib.sha256(open(args.demos, "rb").read()).hexdigest(),  # with the file's meta.command
               "command": "python " + " ".join(sys.argv), "args": vars(args)}  # fmt: skip
    save_atomic(os.path.join(run_dir, "results.json"), lambda p: open(p, "w").write(json.dumps(results, indent=2)))
    writer.close()
    print(f"results: {os.path.join(run_dir, 'results.json')}")


# ---- input checks, files and resume ----
def env_from_argv(argv, default):
    """The --env (or --env-id) value on the command line, read before tyro parses the rest."""
    for i, arg in enumerate(argv):
        if arg in ("--env", "--env-id") and i + 1 < len(argv):
            return argv[i + 1]
        if arg.startswith(("--env=", "--env-id=")):
            return arg.split("=", 1)[1]
    return default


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


DEMO_KEYS = "obs actions rewards x_position traj_ptr episode_ptr traj_checkpoint traj_return traj_distance meta".split()
COUNTS = "ensemble_size num_pairs num_val_pairs snippet_len reward_steps reward_batch_size total_timesteps num_envs num_steps"
COUNTS = (COUNTS + " num_minibatches update_epochs eval_episodes save_every").split()  # each must be >= 1


def load_demos(path, env_id):
    """Read a gen_demos_ppo.py file; list of Demo sorted worst -> best by true return."""
    make = f"python gen_demos_ppo.py --env {env_id}"
    if not os.path.exists(path):
        raise UserError(f"demo file '{path}' not found; make one with: {make}")
    try:
        with np.load(path, allow_pickle=False) as f:
            if missing := [k for k in DEMO_KEYS if k not in f.files]:
                raise UserError(f"'{path}' is not a demo file (missing {', '.join(missing)}); make one with: {make}")
            data = {k: f[k] for k in DEMO_KEYS}
            meta = json.loads(str(data.pop("meta")))
    except UserError:
        raise
    except ValueError:  # np.load's answer to a file that is no .npz archive
        raise UserError(f"'{path}' is not a demo file (not an .npz archive); make one with: {make}") from None
    except Exception as e:
        raise UserError(f"cannot read demo file '{path}' ({type(e).__name__}): it is corrupt; regenerate it: {make}") from None
    if not isinstance(meta, dict) or "env_id" not in meta:
        raise UserError(f"demo file '{path}' has no meta with an env_id (JSON, docs/demos.md); regenerate it: {make}")
    if meta.get("env_id") != env_id:
        raise UserError(f"demo file '{path}' was made for {meta.get('env_id')}, not {env_id}; pass --env {meta.get('env_id')}")
    if meta.get("env_kwargs", {}) != ENV_KWARGS.get(env_id, {}):
        options = f"{meta.get('env_kwargs', {})}, this script uses {ENV_KWARGS.get(env_id, {})}"
        raise UserError(f"demo file '{path}' was made with env options {options}; regenerate it: {make}")
    if problem := mujoco_demo_problem(data):
        raise UserError(f"demo file '{path}': {problem} (docs/demos.md's format); regenerate it: {make}")
    if bad := [k for k in ("obs", "rewards", "traj_return", "traj_distance") if not np.isfinite(data[k]).all()]:
        raise UserError(f"demo file '{path}' has non-finite values (NaN or inf) in {', '.join(bad)}; regenerate it: {make}")
    demos, traj_ptr, episode_ptr = [], data["traj_ptr"], data["episode_ptr"]
    for i, (start, end) in enumerate(zip(traj_ptr[:-1], traj_ptr[1:])):
        episode_lengths = np.diff(episode_ptr[(episode_ptr >= start) & (episode_ptr <= end)])
        true_return, distance = float(data["traj_return"][i]), float(data["traj_distance"][i])
        demos.append(Demo(data["obs"][start:end], episode_lengths, true_return, distance, int(data["traj_checkpoint"][i])))
    return sorted(demos, key=lambda d: d.true_return)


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


def demo_name(demo):
    """A MuJoCo demo's name in a preferences CSV: its checkpoint, as label_demos.py names it."""
    return f"{demo.checkpoint:05d}"


def read_preferences(path, demos):
    """A preferences CSV (the form trex_atari.py reads, paper App. F) on these demos: (P, 2) (worse, better) indices.
    Where it carries scoreA/scoreB, they must be the demo file's true returns of those demos."""
    index = {demo_name(d): i for i, d in enumerate(demos)}
    if len(index) < len(demos):
        raise UserError("two training demos share a checkpoint, so a preferences CSV cannot name them apart")
    if not os.path.exists(path):
        raise UserError(f"preferences file '{path}' not found; make one with label_demos.py")
    with open(path, newline="", encoding="utf-8-sig") as f:  # utf-8-sig: spreadsheet programs write a BOM
        rows = [[c.strip() for c in row] for row in csv.reader(f)]
    if not rows or rows[0][:3] != ["A", "B", "label"]:
        raise UserError(f"'{path}' line 1: expected a header starting A,B,label")
    pairs, scored = [], rows[0][3:5] == ["scoreA", "scoreB"]
    for line, row in ((k, r) for k, r in enumerate(rows[1:], start=2) if r):
        if len(row) < 3 or len(row) > len(rows[0]) or row[2] not in ("0", "1"):
            raise UserError(f"'{path}' line {line}: expected {','.join(rows[0])} with label 0 or 1, got {','.join(row)}")
        if unknown := [n for n in row[:2] if n not in index]:
            raise UserError(f"'{path}' line {line}: demo '{unknown[0]}' is not a training demo (they are {', '.join(index)})")
        if scored and any(s and float(s) != demos[index[n]].true_return for n, s in zip(row[:2], row[3:5])):
            raise UserError(f"'{path}' line {line}: its scores are not the demo file's; the labels describe other demos")
        pairs.append((index[row[0]], index[row[1]])[:: 1 if row[2] == "1" else -1])
    if not pairs:
        raise UserError(f"'{path}' holds no labelled pairs")
    return np.array(pairs, np.int64)


def label_agreement(labelled, true_returns):
    """Share of labelled pairs whose preferred demo has the higher true return (paper App. F: 63-88 %); ties left out."""
    worse, better = true_returns[labelled[:, 0]], true_returns[labelled[:, 1]]
    return float(np.mean(better[worse != better] > worse[worse != better]))


def check_inputs(args):
    """Every check that needs no run folder; returns (obs_dim, act_dim, number of training demos, the demos)."""
    if args.env not in gym.registry:
        raise UserError(f"unknown env '{args.env}'; use a Gymnasium MuJoCo id such as HalfCheetah-v5, Hopper-v5, Ant-v5")
    with make_env(args.env)() as probe:
        if not isinstance(probe.unwrapped, MujocoEnv):
            raise UserError(f"'{args.env}' is not a MuJoCo env; trex_mujoco.py runs HalfCheetah-v5, Hopper-v5, Ant-v5, ...")
        obs_dim, act_dim = probe.observation_space.shape[0], probe.action_space.shape[0]
    for name in COUNTS:
        if getattr(args, name) < 1:
            raise UserError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    rollout = args.num_envs * args.num_steps
    if args.total_timesteps < rollout or args.num_minibatches > rollout:
        raise UserError(f"a rollout of --num-envs x --num-steps = {rollout} steps needs --total-timesteps >= {rollout} and "
                        f"--num-minibatches <= {rollout}, got {args.total_timesteps} and {args.num_minibatches}")  # fmt: skip
    if args.num_demos is not None and args.num_demos < 2:
        raise UserError(f"--num-demos must be >= 2 (a ranking needs two demos), got {args.num_demos}")
    if args.num_demos is None and not (args.env in STAGES and 1 <= args.stage <= len(STAGES[args.env])):
        raise UserError(f"{args.env} has no stage {args.stage} (stages: {STAGES.get(args.env, 'none')}); "
                        "choose another --stage or give --num-demos N")  # fmt: skip
    num_train = args.num_demos or STAGES[args.env][args.stage - 1]
    if args.ctrl_cost < 0:
        raise UserError(f"--ctrl-cost must be >= 0, got {args.ctrl_cost}")
    if args.ranking == "noisy" and args.noise_swaps < 1:
        raise UserError("--ranking noisy needs --noise-swaps K >= 1")
    demos = load_demos(args.demos, args.env)
    if demos[0].obs.shape[1] != obs_dim:
        raise UserError(f"demo file '{args.demos}' has {demos[0].obs.shape[1]}-d observations, {args.env} has {obs_dim}")
    if num_train > len(demos):
        raise UserError(f"need {num_train} demos, but '{args.demos}' holds {len(demos)}; pass a smaller --num-demos "
                        "or stage, or make more with gen_demos_ppo.py --num-checkpoints")  # fmt: skip
    too_short = [d.checkpoint for d in demos[:num_train] if len(d.obs) < args.snippet_len]
    if args.snippet_mode == "window" and too_short:
        raise UserError(f"demos from checkpoints {too_short} are shorter than --snippet-len {args.snippet_len}")
    if args.reward_model is not None:
        load_reward_model(args.reward_model, args.env, obs_dim)
    if args.capture_video:
        check_renderer(make_env(args.env, render_mode="rgb_array"))
    return obs_dim, act_dim, num_train, demos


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


def make_run_dir(args):
    """runs/<run_name>: a new run refuses a folder that holds one, --resume needs it."""
    demo_set = f"s{args.stage}" if args.num_demos is None else f"n{args.num_demos}"
    run_name = args.run_name or f"{args.env}__trex__{demo_set}__{args.ranking}__{args.seed}__{int(time.time())}"
    run_dir = os.path.join("runs", run_name)
    if args.resume and not os.path.isdir(run_dir):
        raise UserError(f"--resume: no run folder {run_dir}; pass the --run-name of the run to continue")
    if not args.resume and os.path.exists(os.path.join(run_dir, "reward_model.pt")):
        raise UserError(f"{run_dir} already holds a run; pass --resume to continue it, or another --run-name")
    os.makedirs(run_dir, exist_ok=True)
    return run_dir


def save_reward_model(path, ensemble, env_id, obs_dim):
    saved = {"env": env_id, "obs_dim": obs_dim, "ensemble_size": len(ensemble.member_std), "state_dict": ensemble.state_dict()}
    save_atomic(path, lambda p: torch.save(saved, p))


def load_reward_model(path, env_id, obs_dim):
    if not os.path.exists(path):
        raise UserError(f"reward model '{path}' not found; train one with: python trex_mujoco.py --env {env_id} --reward-only")
    try:
        saved = torch.load(path, map_location="cpu", weights_only=True)
        ensemble = RewardEnsemble(saved["obs_dim"], saved["ensemble_size"])
        ensemble.load_state_dict(saved["state_dict"])
    except Exception as e:
        raise UserError(
            f"cannot read reward model '{path}' ({type(e).__name__}); it is corrupt or not a trex_mujoco.py reward_model.pt"
        ) from None
    if saved["env"] != env_id or saved["obs_dim"] != obs_dim:
        raise UserError(f"reward model '{path}' was learned for {saved['env']}, not {env_id}")
    return ensemble


def save_checkpoint(path, state, iteration, global_step):
    """state: name -> object with state_dict(); saved with the iteration, the step and the RNG states."""
    checkpoint = {name: x.state_dict() for name, x in state.items()}
    checkpoint |= {"iteration": iteration, "global_step": global_step}
    checkpoint |= {"torch_rng": torch.get_rng_state(), "numpy_rng": np.random.get_state()}
    save_atomic(path, lambda p: torch.save(checkpoint, p))


def load_checkpoint(path, state):
    """Restore what save_checkpoint saved, if the run folder holds it (only --resume reaches one that does); returns
    (first iteration, global step)."""
    if not os.path.exists(path):
        return 1, 0
    checkpoint = torch.load(path, map_location="cpu", weights_only=False)
    for name, x in state.items():
        x.load_state_dict(checkpoint[name])
    torch.set_rng_state(checkpoint["torch_rng"])
    np.random.set_state(checkpoint["numpy_rng"])
    print(f"resumed PPO at iteration {checkpoint['iteration'] + 1} (step {checkpoint['global_step']:,})")
    return checkpoint["iteration"] + 1, checkpoint["global_step"]


def save_policy(path, agent, obs_rms, env_id):
    """The policy together with its observation-normalisation statistics, which it cannot act without."""
    save_atomic(path, lambda p: torch.save({"env": env_id, "agent": agent.state_dict(), "obs_rms": obs_rms.state_dict()}, p))


def main():
    silence_settotalmass_warning()
    env = env_from_argv(sys.argv[1:], Args.env)
    args = tyro.cli(Args, default=Args(env=env, demos=os.path.join(REPO_DIR, "demos", f"{env}.npz")))
    try:
        run(args)
    except UserError as e:
        sys.exit(f"error: {e}")


if __name__ == "__main__":
    main()
