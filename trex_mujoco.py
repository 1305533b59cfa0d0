"""T-REX on MuJoCo (Brown, Goo, Nagarajan, Niekum, ICML 2019, §4 and §5.1).

Ranked suboptimal demos -> random snippet pairs -> an ensemble of reward nets trained with the
Bradley-Terry loss (eq. 3) -> PPO on the learned reward -> the policy's forward distance.

    python trex_mujoco.py --env HalfCheetah-v5 --stage 1

Every number follows SPEC.md §2, "Use" column. Where it differs from the authors' released code:
the RL reward is the real ensemble mean (the released code used only the last member / 5), the
control penalty is each env's own Gym weight (the released code used 0.1 for all), and each member
trains on 5,000 pairs of length 50 (the released code: 10,000 pairs of length <= 40).
"""
import json
import os
import random
import sys
import time
from dataclasses import dataclass
from typing import Annotated, Literal, Optional

import gymnasium as gym
from gymnasium.envs.mujoco import MujocoEnv
import matplotlib
import mujoco

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
import torch.nn as nn  # noqa: E402
import torch.nn.functional as F  # noqa: E402
import torch.optim as optim  # noqa: E402
import tyro  # noqa: E402
from torch.utils.tensorboard import SummaryWriter  # noqa: E402

# Paper §5.1: each stage is the worst N trajectories by true return.
# Env options that differ from Gymnasium's defaults, the same as gen_demos_ppo.py's: Ant-v5 without the
# 78 contact-force values (27-d observation). A demo file records the options it was made with.
ENV_KWARGS = {"Ant-v5": {"include_cfrc_ext_in_observation": False}}
STAGES = {"HalfCheetah-v5": (9, 12, 24), "Hopper-v5": (9, 12, 18), "Ant-v5": (12, 40)}
DEMO_KEYS = ("obs", "actions", "rewards", "x_position", "traj_ptr", "episode_ptr", "traj_checkpoint",
             "traj_return", "traj_distance", "meta")


@dataclass
class Args:
    env: Annotated[str, tyro.conf.arg(aliases=["--env-id"])] = "HalfCheetah-v5"
    """Gymnasium MuJoCo env id"""
    stage: int = 1
    """paper stage: the worst N demos by true return (HalfCheetah 9/12/24, Hopper 9/12/18, Ant 12/40)"""
    num_demos: Optional[int] = None
    """use the worst N demos instead of a stage"""
    demos: Optional[str] = None
    """demo file from gen_demos_ppo.py; None: the shipped demos/<env>.npz"""
    ranking: Literal["gt", "time", "noisy"] = "gt"
    """rank demos by true return, by checkpoint (time-ordered, paper §5.3), or by true return with noise"""
    noise_swaps: int = 0
    """--ranking noisy: number of random adjacent swaps applied to the true order (SPEC §6)"""
    seed: int = 1
    """seed of pair sampling, reward nets, PPO and evaluation"""

    # reward learning (paper §5.1, SPEC §2)
    ensemble_size: int = 5
    """reward nets, each trained on its own random pairs"""
    num_pairs: int = 5000
    """training snippet pairs per ensemble member"""
    num_val_pairs: int = 1000
    """held-out validation pairs per ensemble member"""
    snippet_len: int = 50
    """length of each partial trajectory"""
    reward_steps: int = 10000
    """Adam steps per ensemble member"""
    reward_batch_size: int = 64
    """snippet pairs per Adam step"""
    reward_lr: float = 1e-4
    """Adam learning rate of the reward nets"""
    reward_l2: float = 0.01
    """weight of the L2 penalty sum ||W||^2 over weight matrices (authors' code)"""
    reward_only: bool = False
    """stop after reward learning and its evaluation"""
    reward_model: Optional[str] = None
    """reuse a saved reward ensemble (a run's reward_model.pt) and skip reward learning"""
    ctrl_cost: Optional[float] = None
    """control penalty weight c in r = mean_k r_k/std_k - c*sum(a^2); None: the env's Gym ctrl_cost_weight"""

    # PPO on the learned reward (SPEC §2: Baselines / CleanRL ppo_continuous_action defaults)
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
    vf_coef: float = 0.5
    """value loss weight"""
    max_grad_norm: float = 0.5
    """gradient clipping"""
    bootstrap_truncated: bool = False
    """bootstrap the value at time-limit truncation (the paper's code treated it as termination)"""

    eval_episodes: int = 5
    """stochastic rollouts of the final policy (paper: 5 per run)"""
    run_name: Optional[str] = None
    """folder under runs/; None: <env>__trex__s<stage>__<ranking>__<seed>__<unix time>"""
    save_every: int = 10
    """PPO updates between resume checkpoints"""
    resume: bool = False
    """continue the run in runs/<run_name> from its last checkpoint"""
    capture_video: bool = False
    """save a GIF of the first evaluation episode to runs/<run_name>/videos/"""


class UserError(Exception):
    """Bad input: reported as one line, exit status 2."""


def save_atomic(path, save_fn):
    """Write through a temp name so that a killed run never leaves a half-written file."""
    tmp = path + ".tmp"
    save_fn(tmp)
    os.replace(tmp, path)


def silence_settotalmass_warning():
    """mujoco 4 warns about Gymnasium's XML attribute 'settotalmass' on every model load and writes each
    warning to MUJOCO_LOG.TXT in the working directory; drop that one message, keep all others."""
    mujoco.set_mju_user_warning(lambda msg: None if "settotalmass" in msg else print(f"MuJoCo warning: {msg}", file=sys.stderr))


def make_env(env_id, render_mode=None):
    # no ClipAction wrapper: the scripts clip actions themselves, so that the control penalty and the
    # demo files see the action the env applied
    def thunk():
        return gym.make(env_id, render_mode=render_mode, **ENV_KWARGS.get(env_id, {}))

    return thunk


# ---- Demonstrations and their ranking (paper §5.1, §5.3) ----
@dataclass
class Demo:
    """One trajectory with everything known about it, kept together (SPEC §8)."""
    obs: np.ndarray  # (T, obs_dim) float32, all episodes of one checkpoint back to back
    true_return: float  # mean episode return
    distance: float  # mean final x position
    checkpoint: int  # PPO update that produced it
    num_episodes: int


def load_demos(path, env_id):
    """Read a gen_demos_ppo.py file; list of Demo sorted worst -> best by true return."""
    if not os.path.exists(path):
        raise UserError(f"demo file '{path}' not found; make one with: python gen_demos_ppo.py --env {env_id}")
    try:
        with np.load(path, allow_pickle=False) as f:
            missing = [k for k in DEMO_KEYS if k not in f.files]
            if missing:
                raise UserError(f"'{path}' is not a demo file (missing {', '.join(missing)}); "
                                f"make one with: python gen_demos_ppo.py --env {env_id}")
            data = {k: f[k] for k in ("obs", "traj_ptr", "episode_ptr", "traj_checkpoint", "traj_return",
                                      "traj_distance", "meta")}
        meta = json.loads(str(data["meta"]))
    except UserError:
        raise
    except Exception as e:
        raise UserError(f"cannot read demo file '{path}' ({type(e).__name__}: {e}); it is corrupt or not a "
                        f"demo file; regenerate it with: python gen_demos_ppo.py --env {env_id}") from None
    if meta.get("env_id") != env_id:
        raise UserError(f"demo file '{path}' was made for {meta.get('env_id')}, not {env_id}; pass --env "
                        f"{meta.get('env_id')} or a demo file for {env_id}")
    if meta.get("env_kwargs", {}) != ENV_KWARGS.get(env_id, {}):
        raise UserError(f"demo file '{path}' was made with env options {meta.get('env_kwargs', {})}, this script "
                        f"uses {ENV_KWARGS.get(env_id, {})}; regenerate it with: python gen_demos_ppo.py --env {env_id}")
    traj_ptr, episode_ptr = data["traj_ptr"], data["episode_ptr"]
    demos = []
    for i in range(len(traj_ptr) - 1):
        start, end = traj_ptr[i], traj_ptr[i + 1]
        demos.append(Demo(obs=data["obs"][start:end], true_return=float(data["traj_return"][i]),
                          distance=float(data["traj_distance"][i]), checkpoint=int(data["traj_checkpoint"][i]),
                          num_episodes=int(np.sum((episode_ptr[:-1] >= start) & (episode_ptr[:-1] < end)))))
    return sorted(demos, key=lambda d: d.true_return)


def rank_demos(demos, ranking, noise_swaps, rng):
    """Order the training demos worst -> best as the demonstrator would rank them.
    Returns the permutation (indices into `demos`, which is sorted by true return)."""
    if ranking == "time":
        return sorted(range(len(demos)), key=lambda i: demos[i].checkpoint)
    order = list(range(len(demos)))
    if ranking == "noisy":
        for _ in range(noise_swaps):  # SPEC §6: random adjacent swaps of the true order
            i = int(rng.integers(len(order) - 1))
            order[i], order[i + 1] = order[i + 1], order[i]
    return order


def total_order_correctness(order, true_returns):
    """Fraction of the C(n,2) pairs whose ranked order matches the true-return order (paper §5.3)."""
    n = len(order)
    agree = sum(true_returns[order[a]] < true_returns[order[b]] for a in range(n) for b in range(a + 1, n))
    return agree / (n * (n - 1) / 2)


# ---- Pair sampler (paper §4: partial trajectories, labels from the trajectory ranking) ----
def sample_pairs(lengths, ranks, num_pairs, snippet_len, rng):
    """Random pairs of distinct demos with independent random snippet starts.
    Returns int arrays (demo_a, start_a, demo_b, start_b, label); label = 1 if demo_b ranks higher."""
    n = len(lengths)
    demo_a = rng.integers(n, size=num_pairs)
    demo_b = (demo_a + rng.integers(1, n, size=num_pairs)) % n  # never the same demo, so never equal rank
    start_a = rng.integers(lengths[demo_a] - snippet_len + 1)
    start_b = rng.integers(lengths[demo_b] - snippet_len + 1)
    label = (ranks[demo_b] > ranks[demo_a]).astype(np.int64)
    return demo_a, start_a, demo_b, start_b, label


# ---- Reward net and ensemble (SPEC §2: 3 FC layers of 256, init N(0, 0.02^2)) ----
class RewardNet(nn.Module):
    def __init__(self, obs_dim):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(obs_dim, 256), nn.ReLU(), nn.Linear(256, 256), nn.ReLU(), nn.Linear(256, 1))
        for layer in self.net:
            if isinstance(layer, nn.Linear):
                nn.init.normal_(layer.weight, std=0.02)
                nn.init.zeros_(layer.bias)

    def forward(self, obs):
        return self.net(obs).squeeze(-1)

    def l2(self):
        return sum((layer.weight**2).sum() for layer in self.net if isinstance(layer, nn.Linear))


class RewardEnsemble(nn.Module):
    """r(s) = mean_k r_k(s) / std_k (paper §5.1); std_k is fixed after training, over the demo states."""

    def __init__(self, members):
        super().__init__()
        self.members = nn.ModuleList(members)
        self.register_buffer("member_std", torch.ones(len(members)))

    def forward(self, obs):
        return torch.stack([m(obs) for m in self.members], -1).div(self.member_std).mean(-1)


def trex_loss(returns_a, returns_b, label):
    """Paper eq. 3 (Bradley-Terry): cross-entropy with the snippets' predicted returns as logits."""
    return F.cross_entropy(torch.stack([returns_a, returns_b], 1), label)


def snippet_returns(net, obs_flat, starts, snippet_len):
    """Sum of predicted rewards over each snippet; snippets are index ranges into obs_flat."""
    idx = torch.as_tensor(starts)[:, None] + torch.arange(snippet_len)
    return net(obs_flat[idx]).sum(-1)


def pair_accuracy(net, obs_flat, pairs, offsets, snippet_len):
    demo_a, start_a, demo_b, start_b, label = pairs
    with torch.no_grad():
        ret_a = snippet_returns(net, obs_flat, offsets[demo_a] + start_a, snippet_len)
        ret_b = snippet_returns(net, obs_flat, offsets[demo_b] + start_b, snippet_len)
    return ((ret_b > ret_a).long() == torch.as_tensor(label)).float().mean().item()


def train_reward_member(net, obs_flat, offsets, train_pairs, val_pairs, args, member, writer):
    """Adam on minibatches of snippet pairs (paper §5.1), L2 on the weights (authors' code)."""
    optimizer = optim.Adam(net.parameters(), lr=args.reward_lr)
    demo_a, start_a, demo_b, start_b, label = train_pairs
    rng = np.random.default_rng([args.seed, member, 1])
    for step in range(1, args.reward_steps + 1):
        mb = rng.integers(len(label), size=args.reward_batch_size)
        ret_a = snippet_returns(net, obs_flat, offsets[demo_a[mb]] + start_a[mb], args.snippet_len)
        ret_b = snippet_returns(net, obs_flat, offsets[demo_b[mb]] + start_b[mb], args.snippet_len)
        loss = trex_loss(ret_a, ret_b, torch.as_tensor(label[mb])) + args.reward_l2 * net.l2()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        if step % 500 == 0 or step == args.reward_steps:
            val_acc = pair_accuracy(net, obs_flat, val_pairs, offsets, args.snippet_len)
            writer.add_scalar(f"reward/loss_member{member}", loss.item(), step)
            writer.add_scalar(f"reward/val_accuracy_member{member}", val_acc, step)
            print(f"\rreward net {member + 1}/{args.ensemble_size} step {step:6d}/{args.reward_steps} "
                  f"loss {loss.item():.4f} val acc {val_acc:.3f}", end="", flush=True)
    print()
    return pair_accuracy(net, obs_flat, val_pairs, offsets, args.snippet_len)


def flatten_demos(demos):
    """All demo states in one tensor; a snippet is then an index range (no copies, SPEC §8)."""
    lengths = np.array([len(d.obs) for d in demos])
    offsets = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    return torch.as_tensor(np.concatenate([d.obs for d in demos])), lengths, offsets


def learn_reward(train_demos, ranks, obs_dim, args, writer):
    """Reward inference (paper §4): each member on its own random pairs; returns the ensemble with its
    normalisation constants and the members' validation accuracies."""
    obs_flat, lengths, offsets = flatten_demos(train_demos)
    members, val_accuracies = [], []
    for k in range(args.ensemble_size):
        torch.manual_seed(args.seed * 1000 + k)
        net = RewardNet(obs_dim)
        pair_rng = np.random.default_rng([args.seed, k])
        train_pairs = sample_pairs(lengths, ranks, args.num_pairs, args.snippet_len, pair_rng)
        val_pairs = sample_pairs(lengths, ranks, args.num_val_pairs, args.snippet_len, pair_rng)
        val_accuracies.append(train_reward_member(net, obs_flat, offsets, train_pairs, val_pairs, args, k, writer))
        members.append(net)
    ensemble = RewardEnsemble(members)
    with torch.no_grad():
        ensemble.member_std.copy_(torch.stack([m(obs_flat) for m in members]).std(1))
    return ensemble, val_accuracies


def save_reward_model(path, ensemble, env_id, obs_dim):
    save_atomic(path, lambda p: torch.save({"env": env_id, "obs_dim": obs_dim, "ensemble_size": len(ensemble.members),
                                            "state_dict": ensemble.state_dict()}, p))


def load_reward_model(path, env_id, obs_dim):
    if not os.path.exists(path):
        raise UserError(f"reward model '{path}' not found; train one with: python trex_mujoco.py --env {env_id} --reward-only")
    try:
        saved = torch.load(path, map_location="cpu", weights_only=True)
        ensemble = RewardEnsemble([RewardNet(saved["obs_dim"]) for _ in range(saved["ensemble_size"])])
        ensemble.load_state_dict(saved["state_dict"])
    except Exception as e:
        raise UserError(f"cannot read reward model '{path}' ({type(e).__name__}); it is corrupt or not a "
                        f"trex_mujoco.py reward_model.pt") from None
    if saved["env"] != env_id or saved["obs_dim"] != obs_dim:
        raise UserError(f"reward model '{path}' was learned for {saved['env']}, not {env_id}")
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


def predicted_returns(ensemble, demos):
    """Predicted return per episode, comparable with Demo.true_return (a mean episode return)."""
    with torch.no_grad():
        return np.array([ensemble(torch.as_tensor(d.obs)).sum().item() / d.num_episodes for d in demos])


def evaluate_reward(ensemble, demos, num_train, val_accuracies, run_dir, writer, env_id, train_label):
    """Predicted vs true return over every trajectory in the demo file; the first num_train are the
    training demos (the worst N), the rest are held out (all better than the best training demo)."""
    true = np.array([d.true_return for d in demos])
    pred = predicted_returns(ensemble, demos)
    heldout = slice(num_train, None)
    metrics = {
        "val_accuracy": float(np.mean(val_accuracies)) if val_accuracies else None,
        "val_accuracy_members": [float(a) for a in val_accuracies],
        "pearson_all": pearson(true, pred),
        "spearman_all": spearman(true, pred),
        "pearson_heldout": pearson(true[heldout], pred[heldout]) if len(demos) - num_train > 1 else None,
        "spearman_heldout": spearman(true[heldout], pred[heldout]) if len(demos) - num_train > 1 else None,
        "trajectories": [{"checkpoint": d.checkpoint, "true_return": d.true_return, "predicted_return": float(p),
                          "distance": d.distance, "demo": i < num_train} for i, (d, p) in enumerate(zip(demos, pred))],
    }
    # Fig. 3: predictions rescaled to the true returns' range
    scaled = (pred - pred.min()) / (pred.max() - pred.min() + 1e-12) * (true.max() - true.min()) + true.min()
    fig, ax = plt.subplots(figsize=(5, 4.5))
    ax.plot([true.min(), true.max()], [true.min(), true.max()], "k--", lw=1, label="perfect")
    ax.scatter(true[heldout], scaled[heldout], c="tab:blue", s=22, label="held out (better)")
    ax.scatter(true[:num_train], scaled[:num_train], c="tab:red", s=22, label=f"demos ({train_label})")
    ax.set_xlabel("ground-truth return")
    ax.set_ylabel("predicted return (rescaled)")
    ax.set_title(f"{env_id}: Spearman {metrics['spearman_all']:.2f}, held out {metrics['spearman_heldout'] or float('nan'):.2f}")
    ax.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    save_atomic(os.path.join(run_dir, "extrapolation.png"), lambda p: fig.savefig(p, dpi=110, format="png"))
    writer.add_figure("reward/extrapolation", fig)
    plt.close(fig)
    for key in ("val_accuracy", "pearson_all", "spearman_all", "pearson_heldout", "spearman_heldout"):
        if metrics[key] is not None:
            writer.add_scalar(f"reward/{key}", metrics[key], 0)
    return metrics


# ---- PPO on the learned reward (paper §5.1 "Reinforcement learning") ----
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


def learned_reward(ensemble, next_obs, action, ctrl_cost):
    """Paper §5.1: ensemble mean of std-normalised members plus the Gym control penalty -c*sum(a^2)."""
    with torch.no_grad():
        r = ensemble(torch.as_tensor(next_obs, dtype=torch.float32)).numpy()
    return r - ctrl_cost * np.square(action).sum(-1)


def train_ppo(ensemble, ctrl_cost, obs_dim, act_dim, args, run_dir, writer):
    envs = gym.vector.SyncVectorEnv([make_env(args.env) for _ in range(args.num_envs)],
                                    autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)
    act_low, act_high = envs.single_action_space.low, envs.single_action_space.high
    batch_size = args.num_envs * args.num_steps
    minibatch_size = batch_size // args.num_minibatches
    num_updates = args.total_timesteps // batch_size
    agent = Agent(obs_dim, act_dim)
    optimizer = optim.Adam(agent.parameters(), lr=args.learning_rate, eps=1e-5)
    obs_rms, return_rms = RunningMeanStd((obs_dim,)), RunningMeanStd(())
    first_update, global_step = 1, 0
    ckpt_path = os.path.join(run_dir, "ppo_checkpoint.pt")
    if args.resume and os.path.exists(ckpt_path):
        ckpt = torch.load(ckpt_path, map_location="cpu", weights_only=False)
        agent.load_state_dict(ckpt["agent"])
        optimizer.load_state_dict(ckpt["optimizer"])
        obs_rms.load_state_dict(ckpt["obs_rms"])
        return_rms.load_state_dict(ckpt["return_rms"])
        first_update, global_step = ckpt["update"] + 1, ckpt["global_step"]
        torch.set_rng_state(ckpt["torch_rng"])
        np.random.set_state(ckpt["numpy_rng"])
        print(f"resumed PPO at update {first_update} (step {global_step:,})")

    obs_buf = torch.zeros((args.num_steps, args.num_envs, obs_dim))
    act_buf = torch.zeros((args.num_steps, args.num_envs, act_dim))
    logp_buf = torch.zeros((args.num_steps, args.num_envs))
    rew_buf = torch.zeros((args.num_steps, args.num_envs))
    done_buf = torch.zeros((args.num_steps, args.num_envs))
    val_buf = torch.zeros((args.num_steps, args.num_envs))

    # a resumed run starts fresh episodes: MuJoCo env state is not checkpointed
    raw_obs, _ = envs.reset(seed=args.seed + first_update)
    if first_update == 1:
        obs_rms.update(raw_obs)
    next_obs = torch.as_tensor(obs_rms.normalize(raw_obs), dtype=torch.float32)
    next_done = torch.zeros(args.num_envs)
    discounted_return = np.zeros(args.num_envs)
    true_ep_return, learned_ep_return = np.zeros(args.num_envs), np.zeros(args.num_envs)
    ep_length = np.zeros(args.num_envs, np.int64)
    recent_true, recent_learned, recent_distance = [], [], []
    start_time = time.time()

    for update in range(first_update, num_updates + 1):
        optimizer.param_groups[0]["lr"] = (1.0 - (update - 1.0) / num_updates) * args.learning_rate
        for step in range(args.num_steps):
            global_step += args.num_envs
            obs_buf[step], done_buf[step] = next_obs, next_done
            with torch.no_grad():
                action, logprob, _, value = agent.get_action_and_value(next_obs)
            val_buf[step], act_buf[step], logp_buf[step] = value.flatten(), action, logprob
            applied_action = np.clip(action.numpy(), act_low, act_high)
            raw_obs, true_reward, terminated, truncated, infos = envs.step(applied_action)
            done = terminated | truncated
            # r(s_{t+1}): the observation reached by the step; on a reset step that is final_obs
            reached_obs = raw_obs.copy()
            for i in np.flatnonzero(done):
                reached_obs[i] = infos["final_obs"][i]
            reward = learned_reward(ensemble, reached_obs, applied_action, ctrl_cost)
            true_ep_return += true_reward
            learned_ep_return += reward
            ep_length += 1
            # reward normalisation by the running std of the discounted return (VecNormalize)
            discounted_return = discounted_return * args.gamma + reward
            return_rms.update(discounted_return)
            norm_reward = np.clip(reward / np.sqrt(return_rms.var + 1e-8), -10, 10)
            if args.bootstrap_truncated:
                for i in np.flatnonzero(truncated & ~terminated):
                    final = torch.as_tensor(obs_rms.normalize(reached_obs[i][None]), dtype=torch.float32)
                    with torch.no_grad():
                        norm_reward[i] += args.gamma * agent.get_value(final).item()
            rew_buf[step] = torch.as_tensor(norm_reward, dtype=torch.float32)
            discounted_return[done] = 0.0
            obs_rms.update(raw_obs)
            next_obs = torch.as_tensor(obs_rms.normalize(raw_obs), dtype=torch.float32)
            next_done = torch.as_tensor(done, dtype=torch.float32)
            for i in np.flatnonzero(done):
                distance = infos["final_info"]["x_position"][i]
                writer.add_scalar("charts/episodic_return", true_ep_return[i], global_step)
                writer.add_scalar("charts/learned_episodic_return", learned_ep_return[i], global_step)
                writer.add_scalar("charts/episodic_distance", distance, global_step)
                writer.add_scalar("charts/episodic_length", ep_length[i], global_step)
                recent_true.append(true_ep_return[i])
                recent_learned.append(learned_ep_return[i])
                recent_distance.append(distance)
                true_ep_return[i], learned_ep_return[i], ep_length[i] = 0.0, 0.0, 0

        # GAE; truncation counts as termination unless --bootstrap-truncated (SPEC §8)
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
        sps = int((global_step - (first_update - 1) * batch_size) / (time.time() - start_time))
        writer.add_scalar("charts/learning_rate", optimizer.param_groups[0]["lr"], global_step)
        writer.add_scalar("losses/value_loss", v_loss.item(), global_step)
        writer.add_scalar("losses/policy_loss", pg_loss.item(), global_step)
        writer.add_scalar("losses/entropy", entropy_loss.item(), global_step)
        writer.add_scalar("losses/approx_kl", approx_kl.item(), global_step)
        writer.add_scalar("charts/SPS", sps, global_step)
        if recent_true:
            print(f"PPO update {update:4d}/{num_updates} step {global_step:9,d} SPS {sps:5d} | last episodes: "
                  f"true return {np.mean(recent_true):8.1f} learned {np.mean(recent_learned):8.1f} "
                  f"distance {np.mean(recent_distance):7.2f}", flush=True)
            recent_true, recent_learned, recent_distance = [], [], []
        if update % args.save_every == 0 or update == num_updates:
            state = {"agent": agent.state_dict(), "optimizer": optimizer.state_dict(), "obs_rms": obs_rms.state_dict(),
                     "return_rms": return_rms.state_dict(), "update": update, "global_step": global_step,
                     "torch_rng": torch.get_rng_state(), "numpy_rng": np.random.get_state()}
            save_atomic(ckpt_path, lambda p: torch.save(state, p))
    envs.close()
    return agent, obs_rms, global_step


def save_policy(path, agent, obs_rms, env_id):
    """The policy together with its observation-normalisation statistics (SPEC §8)."""
    save_atomic(path, lambda p: torch.save({"env": env_id, "agent": agent.state_dict(), "obs_rms": obs_rms.state_dict()}, p))


# ---- Policy evaluation (paper §5.1: forward distance = final x position, 5 stochastic rollouts) ----
def evaluate_policy(agent, obs_rms, env_id, episodes, seed, video_path=None):
    env = make_env(env_id, render_mode="rgb_array" if video_path else None)()
    returns, distances, frames = [], [], []
    generator = torch.Generator().manual_seed(seed)
    for ep in range(episodes):
        obs, _ = env.reset(seed=seed + ep)
        done, ep_return = False, 0.0
        while not done:
            with torch.no_grad():
                mean = agent.actor_mean(torch.as_tensor(obs_rms.normalize(obs[None]), dtype=torch.float32))
                action = (mean + agent.actor_logstd.exp() * torch.randn(mean.shape, generator=generator)).numpy()[0]
            obs, reward, terminated, truncated, info = env.step(np.clip(action, env.action_space.low, env.action_space.high))
            ep_return += reward
            done = terminated or truncated
            if video_path and ep == 0:
                frames.append(env.render())
        returns.append(ep_return)
        distances.append(float(info["x_position"]))
    env.close()
    if video_path:
        from PIL import Image  # ships with matplotlib

        os.makedirs(os.path.dirname(video_path), exist_ok=True)
        images = [Image.fromarray(f) for f in frames[::2]]
        save_atomic(video_path, lambda p: images[0].save(p, format="GIF", save_all=True, append_images=images[1:], duration=40))
    return {"episodes": episodes, "mean_return": float(np.mean(returns)), "std_return": float(np.std(returns)),
            "mean_distance": float(np.mean(distances)), "std_distance": float(np.std(distances)),
            "returns": [float(r) for r in returns], "distances": distances}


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
        raise UserError(f"unknown env '{args.env}'; use a Gymnasium MuJoCo id such as HalfCheetah-v5, Hopper-v5, Ant-v5")
    probe = make_env(args.env)()
    if not isinstance(probe.unwrapped, MujocoEnv):
        raise UserError(f"'{args.env}' is not a MuJoCo env; trex_mujoco.py runs HalfCheetah-v5, Hopper-v5, Ant-v5 "
                        f"and other MuJoCo ids")
    obs_dim, act_dim = probe.observation_space.shape[0], probe.action_space.shape[0]
    ctrl_cost = args.ctrl_cost if args.ctrl_cost is not None else float(getattr(probe.unwrapped, "_ctrl_cost_weight", 0.0))
    probe.close()

    if args.num_demos is not None:
        num_train = args.num_demos
    elif args.env in STAGES and 1 <= args.stage <= len(STAGES[args.env]):
        num_train = STAGES[args.env][args.stage - 1]
    else:
        raise UserError(f"{args.env} has no stage {args.stage} (stages: {STAGES.get(args.env, 'none')}); "
                        f"choose another --stage or give --num-demos N")
    demo_path = args.demos or os.path.join(os.path.dirname(os.path.abspath(__file__)), "demos", f"{args.env}.npz")
    demos = load_demos(demo_path, args.env)
    if demos[0].obs.shape[1] != obs_dim:
        raise UserError(f"demo file '{demo_path}' has {demos[0].obs.shape[1]}-d observations, {args.env} has {obs_dim}")
    if not 2 <= num_train <= len(demos):
        raise UserError(f"need {num_train} demos, but '{demo_path}' holds {len(demos)}; pass a smaller --num-demos "
                        f"or stage, or make more with gen_demos_ppo.py --num-checkpoints")
    too_short = [d.checkpoint for d in demos[:num_train] if len(d.obs) < args.snippet_len]
    if too_short:
        raise UserError(f"demos from checkpoints {too_short} are shorter than --snippet-len {args.snippet_len}")
    if args.ranking == "noisy" and args.noise_swaps < 1:
        raise UserError("--ranking noisy needs --noise-swaps K >= 1")

    demo_set = f"s{args.stage}" if args.num_demos is None else f"n{args.num_demos}"
    run_name = args.run_name or f"{args.env}__trex__{demo_set}__{args.ranking}__{args.seed}__{int(time.time())}"
    run_dir = os.path.join("runs", run_name)
    if args.resume and not os.path.isdir(run_dir):
        raise UserError(f"--resume: no run folder {run_dir}; pass the --run-name of the run to continue")
    if not args.resume and os.path.exists(os.path.join(run_dir, "reward_model.pt")):
        raise UserError(f"{run_dir} already holds a run; pass --resume to continue it, or another --run-name")
    os.makedirs(run_dir, exist_ok=True)
    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    torch.set_num_threads(1)
    torch.set_flush_denormal(True)  # the L2-decayed reward nets produce subnormals that slow CPU matmuls ~3x

    train_demos = demos[:num_train]
    true_returns = np.array([d.true_return for d in train_demos])
    order = rank_demos(train_demos, args.ranking, args.noise_swaps, np.random.default_rng([args.seed, 98]))
    ranks = np.empty(num_train, np.int64)
    ranks[order] = np.arange(num_train)  # ranks[i] = position of train_demos[i] in the ranking
    correctness = total_order_correctness(order, true_returns)
    print(f"{args.env}: {num_train} demos (of {len(demos)}), best return {true_returns.max():.1f}, best distance "
          f"{max(d.distance for d in train_demos):.2f}; ranking '{args.ranking}', total order correctness {correctness:.3f}")

    writer = SummaryWriter(run_dir)
    writer.add_text("hyperparameters", "|param|value|\n|-|-|\n" + "\n".join(f"|{k}|{v}|" for k, v in vars(args).items()))
    reward_path = os.path.join(run_dir, "reward_model.pt")
    reward_source = args.reward_model or (reward_path if args.resume and os.path.exists(reward_path) else None)
    if reward_source is None:
        ensemble, val_accuracies = learn_reward(train_demos, ranks, obs_dim, args, writer)
        save_reward_model(reward_path, ensemble, args.env, obs_dim)
    else:
        ensemble = load_reward_model(reward_source, args.env, obs_dim)
        print(f"loaded reward ensemble from {reward_source}")
        obs_flat, lengths, offsets = flatten_demos(train_demos)
        val_pairs = sample_pairs(lengths, ranks, args.num_val_pairs, args.snippet_len, np.random.default_rng([args.seed, 99]))
        val_accuracies = [pair_accuracy(ensemble, obs_flat, val_pairs, offsets, args.snippet_len)]
        if reward_source != reward_path:
            save_reward_model(reward_path, ensemble, args.env, obs_dim)
    reward_metrics = evaluate_reward(ensemble, demos, num_train, val_accuracies, run_dir, writer, args.env, args.ranking)
    heldout_rho = reward_metrics["spearman_heldout"]
    print(f"reward: val accuracy {reward_metrics['val_accuracy']:.3f} | Spearman all {reward_metrics['spearman_all']:.3f}, "
          f"held out {'n/a' if heldout_rho is None else f'{heldout_rho:.3f}'} | Pearson all {reward_metrics['pearson_all']:.3f}")

    policy_metrics, total_steps = None, 0
    if not args.reward_only:
        agent, obs_rms, total_steps = train_ppo(ensemble, ctrl_cost, obs_dim, act_dim, args, run_dir, writer)
        save_policy(os.path.join(run_dir, "policy.pt"), agent, obs_rms, args.env)
        video = os.path.join(run_dir, "videos", "eval.gif") if args.capture_video else None
        if video:
            os.environ.setdefault("MUJOCO_GL", "egl")
        policy_metrics = evaluate_policy(agent, obs_rms, args.env, args.eval_episodes, args.seed * 1000 + 17, video)
        writer.add_scalar("eval/mean_distance", policy_metrics["mean_distance"], total_steps)
        writer.add_scalar("eval/mean_return", policy_metrics["mean_return"], total_steps)
        print(f"policy: distance {policy_metrics['mean_distance']:.2f} +- {policy_metrics['std_distance']:.2f}, "
              f"return {policy_metrics['mean_return']:.1f} (best demo distance {max(d.distance for d in train_demos):.2f})")

    results = {
        "env": args.env, "algo": "trex", "seed": args.seed, "stage": args.stage if args.num_demos is None else None,
        "num_demos": num_train, "ranking": args.ranking, "noise_swaps": args.noise_swaps,
        "total_order_correctness": correctness,
        "demos": {"best_return": float(true_returns.max()), "mean_return": float(true_returns.mean()),
                  "best_distance": float(max(d.distance for d in train_demos)),
                  "mean_distance": float(np.mean([d.distance for d in train_demos]))},
        "reward": reward_metrics, "policy": policy_metrics, "ctrl_cost": ctrl_cost,
        "total_timesteps": total_steps, "wall_time_s": time.time() - t0, "command": command,
        "args": vars(args),
    }
    save_atomic(os.path.join(run_dir, "results.json"), lambda p: open(p, "w").write(json.dumps(results, indent=2)))
    writer.close()
    print(f"results: {os.path.join(run_dir, 'results.json')}")


if __name__ == "__main__":
    main()
