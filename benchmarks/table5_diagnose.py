"""Diagnose a T-REX MuJoCo run (paper Table 5, HalfCheetah stage 3): what the learned reward ranks, what it pays for,
and what it gives a PPO policy's own states against the demo states.

    python benchmarks/table5_diagnose.py runs/hc_s3_ppo1 --stage 3 --out docs/results/table5_diagnosis/hc_s3_ppo1

The run folder holds reward_model.pt and, when PPO ran, policy.pt. Reports, for two combinations of the ensemble's
members: "mean" (mean_k r_k / std_k, std_k over the training demo states: paper §5.1) and "last" (r_K / std_K: the
member the released code's RL reward returns, up to a positive factor), and for each member:
  (a) Spearman / Pearson of the predicted against the true return, training demos (the stage's worst N) and held out;
  (b) each feature's share of mean |d r/d s_i| * std(s_i) over the training demo states (benchmarks/reward_features.py)
      and corr(r_hat, x_vel) over the training and all demo states;
  (c) with policy.pt: a few stochastic episodes of the policy: r_hat per state on its states against the demo states,
      the learned against the true return per episode, and which features account for the gap
      E_policy[r_hat] - E_best demos[r_hat] (integrated gradients from the best demos' mean state, per feature; the
      parts sum to the gap) together with each feature's mean and std on the two state sets.
Writes <out>/results.json and PNGs.
"""

import json
import os
import sys
from dataclasses import dataclass
from typing import Optional

import matplotlib
import numpy as np
import torch
import tyro

matplotlib.use("Agg")
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import matplotlib.pyplot as plt  # noqa: E402
from reward_features import FEATURES  # noqa: E402
from reward_offset import random_policy_states  # noqa: E402

import trex_mujoco as tm  # noqa: E402

JOINT_VELOCITIES = ["bthigh_vel", "bshin_vel", "bfoot_vel", "fthigh_vel", "fshin_vel", "ffoot_vel"]


@dataclass
class Args:
    run_dir: tyro.conf.Positional[str] = "runs/hc_s3_ppo1"
    """a trex_mujoco.py run folder: reward_model.pt, and policy.pt if PPO ran"""
    env: str = "HalfCheetah-v5"
    demos: Optional[str] = None
    """demo file (None: the shipped demos/<env>.npz)"""
    stage: int = 3
    """the stage whose worst-N demos trained the reward"""
    episodes: int = 3
    """policy episodes to roll out"""
    seed: int = 1
    """policy rollout seed (env seeds seed * 1000 + 17 + episode, as trex_mujoco.py's evaluation)"""
    ppo_log: Optional[str] = None
    """the PPO run's stdout, for the learned / true return curve (None: skip)"""
    out: str = "docs/results/table5_diagnosis/run"
    """output folder"""


def combinations(member_r, member_std):
    """member_r (K, N) raw member outputs -> {name: (N,) r_hat}: mean, last and each member, in demo-std units."""
    z = member_r / member_std[:, None]
    out = {"mean": z.mean(0), "last": z[-1]}
    if len(z) > 1:
        out.update({f"member{k}": z[k] for k in range(len(z))})
    return out


def member_outputs(ensemble, obs):
    with torch.inference_mode():
        return ensemble(torch.as_tensor(obs, dtype=torch.float32))


def combination_fn(ensemble, name):
    """r_hat(s) of one combination as a differentiable function of a (N, obs_dim) tensor."""
    std = ensemble.member_std

    def f(x):
        z = ensemble(x) / std[:, None]
        if name == "mean":
            return z.mean(0)
        return z[-1] if name == "last" else z[int(name.removeprefix("member"))]

    return f


def ranking_metrics(r_hat_per_state, demos, num_train):
    """Predicted return per episode (as the demos' true_return) against the true return."""
    lengths = [len(d.obs) for d in demos]
    chunks = np.split(r_hat_per_state, np.cumsum(lengths)[:-1])
    pred = np.array([c.sum() / len(d.episode_lengths) for c, d in zip(chunks, demos)])
    true = np.array([d.true_return for d in demos])
    tr, ho = slice(0, num_train), slice(num_train, None)
    return {
        "spearman_train": tm.spearman(true[tr], pred[tr]),
        "pearson_train": tm.pearson(true[tr], pred[tr]),
        "spearman_heldout": tm.spearman(true[ho], pred[ho]),
        "pearson_heldout": tm.pearson(true[ho], pred[ho]),
        "spearman_all": tm.spearman(true, pred),
        "heldout_above_best_train": float((pred[ho] > pred[num_train - 1]).mean()),
        # the worst 9 demos: HalfCheetah's stage-1 set, the slow states that PPO starts from
        "spearman_worst9": tm.spearman(true[:9], pred[:9]),
    }, pred


def feature_shares(fn, states, names):
    """mean |d r/d s_i| * std(s_i) over states, as shares of their sum (benchmarks/reward_features.py)."""
    x = torch.as_tensor(states, dtype=torch.float32).clone().requires_grad_(True)
    (grad,) = torch.autograd.grad(fn(x).sum(), x)
    saliency = (grad.abs() * x.detach().std(0)).mean(0).numpy()
    share = saliency / saliency.sum()
    return {
        "share": {n: round(float(v), 4) for n, v in zip(names, share)},
        "share_positions": float(share[: names.index("x_vel")].sum()),
        "share_x_vel": float(share[names.index("x_vel")]),
        "share_joint_velocities": float(sum(share[names.index(n)] for n in JOINT_VELOCITIES if n in names)),
    }


def reward_report(ensemble, demos, num_train, names, share_states=6000, rng=None):
    """(a) and (b) for every combination; also the per-demo predicted returns of mean and last."""
    all_obs = np.concatenate([d.obs for d in demos])
    train_n = sum(len(d.obs) for d in demos[:num_train])
    x_col = names.index("x_vel")
    combos = combinations(member_outputs(ensemble, all_obs).numpy(), ensemble.member_std.numpy())
    rng = rng or np.random.default_rng(0)
    sub = all_obs[:train_n][rng.choice(train_n, min(share_states, train_n), replace=False)]
    report, preds = {}, {}
    for name, r in combos.items():
        m, pred = ranking_metrics(r, demos, num_train)
        m["corr_x_vel_train_states"] = tm.pearson(r[:train_n], all_obs[:train_n, x_col])
        m["corr_x_vel_all_demo_states"] = tm.pearson(r, all_obs[:, x_col])
        n9 = sum(len(d.obs) for d in demos[:9])
        m["corr_x_vel_worst9_states"] = tm.pearson(r[:n9], all_obs[:n9, x_col])
        m.update(feature_shares(combination_fn(ensemble, name), sub, names))
        report[name], preds[name] = m, pred
    return report, preds


def probe_report(ensemble, demos, num_train, names, env_id, seed):
    """Without a policy: r_hat on edited best-demo states (x_vel shifted, joint velocities scaled) and on random-policy
    states, in units of the per-state r_hat gap between the best and the worst training demo. Tells whether r_hat pays
    more for fast joints than for forward speed off the demo distribution."""
    best = np.concatenate([d.obs for d in demos[num_train - 3 : num_train]])
    train = np.concatenate([d.obs for d in demos[:num_train]])
    x_col = names.index("x_vel")
    joints = [names.index(n) for n in JOINT_VELOCITIES]
    std = ensemble.member_std.numpy()

    def r(obs):
        return {
            k: float(v.mean())
            for k, v in combinations(member_outputs(ensemble, obs).numpy(), std).items()
            if k in ("mean", "last")
        }

    base, worst = r(best), r(demos[0].obs)
    unit = {k: base[k] - worst[k] for k in base}
    edits = {}
    x_std = train[:, x_col].std()
    for name, fn in {
        "x_vel + 1 std (train states)": lambda o: o[:, x_col].__iadd__(x_std),
        "x_vel - 1 std": lambda o: o[:, x_col].__isub__(x_std),
        "x_vel = 0": lambda o: o[:, x_col].__imul__(0.0),
        "joint velocities x 1.5": lambda o: o.__setitem__((slice(None), joints), o[:, joints] * 1.5),
        "joint velocities x 2": lambda o: o.__setitem__((slice(None), joints), o[:, joints] * 2.0),
        "joint velocities x 0.5": lambda o: o.__setitem__((slice(None), joints), o[:, joints] * 0.5),
        "x_vel = 0 and joint velocities x 2": lambda o: (
            o[:, x_col].__imul__(0.0),
            o.__setitem__((slice(None), joints), o[:, joints] * 2.0),
        ),
        "joint velocities x 0": lambda o: o.__setitem__((slice(None), joints), 0.0),
        "x_vel = 0 and joint velocities x 0": lambda o: (o[:, x_col].__imul__(0.0), o.__setitem__((slice(None), joints), 0.0)),
    }.items():
        o = best.copy()
        fn(o)
        edits[name] = {k: (v - base[k]) / unit[k] for k, v in r(o).items()}
    rand = r(random_policy_states(env_id, 2000, seed))
    return {
        "unit_best3_minus_worst_demo_per_state": unit,
        "edits_of_best3_demo_states_in_units": edits,
        "random_policy_states_in_units_above_best3": {k: (rand[k] - base[k]) / unit[k] for k in rand},
    }


def load_policy(path):
    """A trex_mujoco.py policy.pt as (agent, obs_rms)."""
    saved = torch.load(path, map_location="cpu", weights_only=False)
    weights = saved["agent"]
    agent = tm.Agent(weights["actor_mean.0.weight"].shape[1], weights["actor_mean.4.weight"].shape[0])
    agent.load_state_dict(weights)
    obs_rms = tm.RunningMeanStd()
    obs_rms.load_state_dict(saved["obs_rms"])
    return agent, obs_rms


def rollout(agent, obs_rms, env_id, episodes, seed, mean_action=False):
    """Episodes as trex_mujoco.evaluate_policy rolls them out, stochastic (mean_action: the policy's mean action,
    without its Gaussian noise), keeping states, raw actions and rewards."""
    env = tm.make_env(env_id)()
    generator = torch.Generator().manual_seed(seed)
    out = []
    for ep in range(episodes):
        obs, _ = env.reset(seed=seed + ep)
        states, raw_actions, rewards, done = [], [], [], False
        while not done:
            with torch.inference_mode():
                mean = agent.actor_mean(torch.as_tensor(obs_rms.normalize(obs[None]), dtype=torch.float32))
                noise = 0.0 if mean_action else agent.actor_logstd.exp() * torch.randn(mean.shape, generator=generator)
                action = (mean + noise).numpy()[0]
            obs, reward, terminated, truncated, info = env.step(np.clip(action, env.action_space.low, env.action_space.high))
            states.append(obs)
            raw_actions.append(action)
            rewards.append(reward)
            done = terminated or truncated
        out.append(
            {
                "obs": np.asarray(states, np.float32),
                "raw_actions": np.asarray(raw_actions, np.float32),
                "rewards": np.asarray(rewards),
                "distance": float(info["x_position"]),
            }
        )
    env.close()
    return out


def integrated_gradient_gap(fn, policy_states, ref_states, names, steps=16):
    """Split E_policy[r] - E_ref[r] over the features: attr_i(s) = (s_i - mu_i) * mean gradient along mu -> s, mu the
    mean reference state; sum_i attr_i(s) = r(s) - r(mu), so the per-feature means' difference sums to the gap."""
    mu = torch.as_tensor(ref_states.mean(0), dtype=torch.float32)

    def attributions(states):
        s = torch.as_tensor(states, dtype=torch.float32)
        total = torch.zeros_like(s)
        for a in (np.arange(steps) + 0.5) / steps:
            x = (mu + a * (s - mu)).requires_grad_(True)
            (g,) = torch.autograd.grad(fn(x).sum(), x)
            total += g
        return ((s - mu) * total / steps).numpy()

    attr_pol, attr_ref = attributions(policy_states), attributions(ref_states)
    with torch.no_grad():
        gap = float(fn(torch.as_tensor(policy_states)).mean() - fn(torch.as_tensor(ref_states)).mean())
    parts = attr_pol.mean(0) - attr_ref.mean(0)
    order = np.argsort(-np.abs(parts))
    return {
        "gap": gap,
        "gap_sum_of_parts": float(parts.sum()),
        "parts": {names[i]: round(float(parts[i]), 4) for i in order},
    }


def policy_report(ensemble, agent, obs_rms, args, demos, num_train, names, ctrl_cost=0.1):
    eps = rollout(agent, obs_rms, args.env, args.episodes, args.seed * 1000 + tm.EVAL_SEED_OFFSET)
    pol = np.concatenate([e["obs"] for e in eps])
    x_col = names.index("x_vel")
    train_obs = np.concatenate([d.obs for d in demos[:num_train]])
    best = demos[num_train - 3 : num_train]  # the 3 best training demos
    best_obs = np.concatenate([d.obs for d in best])
    heldout_obs = np.concatenate([d.obs for d in demos[num_train:]])
    std = ensemble.member_std.numpy()
    sets = {
        "policy": pol,
        "train_demos": train_obs,
        "best3_train_demos": best_obs,
        "worst_demo": demos[0].obs,
        "heldout_demos": heldout_obs,
    }
    r = {k: combinations(member_outputs(ensemble, v).numpy(), std) for k, v in sets.items()}
    report = {"episodes": []}
    for e in eps:
        c = combinations(member_outputs(ensemble, e["obs"]).numpy(), std)
        ctrl = float(ctrl_cost * np.square(e["raw_actions"]).sum())
        report["episodes"].append(
            {
                "true_return": float(e["rewards"].sum()),
                "distance": e["distance"],
                "learned_return_mean": float(c["mean"].sum()),
                "learned_return_last": float(c["last"].sum()),
                "ctrl_penalty_raw_action": ctrl,
                "mean_abs_x_vel": float(np.abs(e["obs"][:, x_col]).mean()),
                "mean_x_vel": float(e["obs"][:, x_col].mean()),
            }
        )
    report["best_train_demo"] = {
        "true_return": demos[num_train - 1].true_return,
        "distance": demos[num_train - 1].distance,
        "learned_return_mean": float(r["best3_train_demos"]["mean"][-len(demos[num_train - 1].obs) :].sum()),
        "learned_return_last": float(r["best3_train_demos"]["last"][-len(demos[num_train - 1].obs) :].sum()),
    }
    report["r_hat_per_state"] = {
        combo: {
            k: {
                "mean": float(v[combo].mean()),
                "p10": float(np.percentile(v[combo], 10)),
                "p90": float(np.percentile(v[combo], 90)),
            }
            for k, v in r.items()
        }
        for combo in ("mean", "last")
    }
    report["policy_percentile_in_train_demo_r_hat"] = {
        combo: float((r["train_demos"][combo] < r["policy"][combo].mean()).mean()) for combo in ("mean", "last")
    }
    report["corr_r_hat_x_vel_policy_states"] = {
        combo: tm.pearson(r["policy"][combo], pol[:, x_col]) for combo in ("mean", "last")
    }
    true_pol = np.concatenate([e["rewards"] for e in eps])
    report["corr_r_hat_true_reward_policy_states"] = {
        combo: tm.pearson(r["policy"][combo], true_pol) for combo in ("mean", "last")
    }
    report["feature_stats"] = {
        n: {
            "policy_mean": float(pol[:, i].mean()),
            "policy_std": float(pol[:, i].std()),
            "best3_mean": float(best_obs[:, i].mean()),
            "best3_std": float(best_obs[:, i].std()),
        }
        for i, n in enumerate(names)
    }
    report["gap_vs_best3_train_demos"] = {
        combo: integrated_gradient_gap(combination_fn(ensemble, combo), pol, best_obs, names) for combo in ("mean", "last")
    }
    report["policy_feature_shares_mean"] = feature_shares(combination_fn(ensemble, "mean"), pol, names)
    return report, eps, r


def parse_ppo_log(path):
    """trex_mujoco.py's PPO progress lines -> (step, true, learned, distance) arrays."""
    rows = []
    for line in open(path, errors="replace").read().replace("\r", "\n").splitlines():
        if line.startswith("PPO iteration") and "true return" in line:
            parts = line.replace(",", "").split()
            step = int(parts[parts.index("step") + 1])
            true = float(parts[parts.index("true") + 2])
            learned = float(parts[parts.index("learned") + 1])
            dist = float(parts[parts.index("distance") + 1])
            rows.append((step, true, learned, dist))
    return np.array(rows)


def main():
    args = tyro.cli(Args)
    tm.silence_settotalmass_warning()
    torch.set_num_threads(1)
    os.makedirs(args.out, exist_ok=True)
    names = FEATURES[args.env]
    demos = tm.load_demos(args.demos or os.path.join(tm.REPO_DIR, "demos", f"{args.env}.npz"), args.env)
    num_train = tm.STAGES[args.env][args.stage - 1]
    obs_dim = demos[0].obs.shape[1]
    ensemble = tm.load_reward_model(os.path.join(args.run_dir, "reward_model.pt"), args.env, obs_dim)
    reward, preds = reward_report(ensemble, demos, num_train, names)
    reward["probe"] = probe_report(ensemble, demos, num_train, names, args.env, args.seed * 1000 + tm.EVAL_SEED_OFFSET)
    results = {
        "run_dir": args.run_dir,
        "env": args.env,
        "stage": args.stage,
        "num_train": num_train,
        "num_demos": len(demos),
        "ensemble_size": len(ensemble.member_std),
        "reward": reward,
        "command": "python " + " ".join(sys.argv),
    }
    true = np.array([d.true_return for d in demos])
    fig, ax = plt.subplots(figsize=(6, 4.5))
    policy_path = os.path.join(args.run_dir, "policy.pt")
    if os.path.exists(policy_path):
        agent, obs_rms = load_policy(policy_path)
        pol, eps, r_sets = policy_report(ensemble, agent, obs_rms, args, demos, num_train, names)
        results["policy"] = pol
        ax.scatter(
            [e["true_return"] for e in pol["episodes"]],
            [e["learned_return_mean"] for e in pol["episodes"]],
            marker="*",
            s=120,
            c="k",
            label="PPO policy episodes",
        )
        # per-state r_hat histograms
        fig2, axes = plt.subplots(1, 2, figsize=(10, 3.8))
        for a, combo in zip(axes, ("mean", "last")):
            for k, c in (
                ("policy", "k"),
                ("best3_train_demos", "tab:red"),
                ("worst_demo", "tab:gray"),
                ("heldout_demos", "tab:blue"),
            ):
                a.hist(r_sets[k][combo], bins=60, density=True, histtype="step", color=c, label=k)
            a.set_title(f"r_hat per state ({combo})")
            a.set_xlabel("r_hat (demo-std units)")
        axes[0].legend(fontsize=7)
        fig2.tight_layout()
        fig2.savefig(os.path.join(args.out, "r_hat_per_state.png"), dpi=100)
        plt.close(fig2)
        # the gap split over features
        fig3, axes = plt.subplots(1, 2, figsize=(11, 3.8))
        for a, combo in zip(axes, ("mean", "last")):
            parts = pol["gap_vs_best3_train_demos"][combo]["parts"]
            a.barh(list(parts)[::-1], list(parts.values())[::-1])
            a.set_title(
                f"E_policy r_hat - E_best demos r_hat = {pol['gap_vs_best3_train_demos'][combo]['gap']:.2f} ({combo})",
                fontsize=8,
            )
        fig3.tight_layout()
        fig3.savefig(os.path.join(args.out, "gap_features.png"), dpi=100)
        plt.close(fig3)
    ax.scatter(true[num_train:], preds["mean"][num_train:], c="tab:blue", s=18, label="held out demos")
    ax.scatter(true[:num_train], preds["mean"][:num_train], c="tab:red", s=18, label=f"training demos (stage {args.stage})")
    ax.set_xlabel("true return")
    ax.set_ylabel("learned return (mean_k r_k/std_k, summed)")
    ax.legend(fontsize=8)
    ax.set_title(f"{os.path.basename(args.run_dir)}: held-out Spearman {reward['mean']['spearman_heldout']:.2f}", fontsize=9)
    fig.tight_layout()
    fig.savefig(os.path.join(args.out, "learned_vs_true.png"), dpi=100)
    plt.close(fig)
    if args.ppo_log:
        rows = parse_ppo_log(args.ppo_log)
        if len(rows):
            results["ppo_curve"] = {
                "step": rows[:, 0].tolist(),
                "true_return": rows[:, 1].tolist(),
                "learned_return_rl": rows[:, 2].tolist(),
                "distance": rows[:, 3].tolist(),
            }
            fig4, a = plt.subplots(figsize=(6, 3.8))
            a.plot(rows[:, 0], rows[:, 1], label="true return")
            a2 = a.twinx()
            a2.plot(rows[:, 0], rows[:, 2], c="tab:orange", label="learned (RL reward)")
            a.set_xlabel("PPO step")
            a.set_ylabel("true return")
            a2.set_ylabel("learned return (RL reward)")
            fig4.legend(fontsize=8)
            fig4.tight_layout()
            fig4.savefig(os.path.join(args.out, "ppo_curve.png"), dpi=100)
            plt.close(fig4)
    with open(os.path.join(args.out, "results.json"), "w") as f:
        json.dump(results, f, indent=2)
    m = reward["mean"]
    print(
        f"mean: Spearman train {m['spearman_train']:.3f} held out {m['spearman_heldout']:.3f}, corr x_vel "
        f"{m['corr_x_vel_train_states']:.3f}, share x_vel {m['share_x_vel']:.3f}, joints {m['share_joint_velocities']:.3f}"
    )
    print(f"results: {os.path.join(args.out, 'results.json')}")


if __name__ == "__main__":
    main()
