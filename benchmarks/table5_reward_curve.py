"""Reward-side levers without PPO: learn a reward exactly as trex_mujoco.py does (its learn_reward, the same
options and seeds, so the saved reward_model.pt is the one `trex_mujoco.py --reward-only` would save) and record, at
chosen Adam steps, the held-out Spearman, corr(r_hat, x_vel) over the demo states and the x_vel / joint-velocity shares,
for the ensemble mean, the released last member and each member. At the end also trex_mujoco.evaluate_reward's metrics.

    python benchmarks/table5_reward_curve.py --out docs/results/table5_diagnosis/hc_s3_r1 -- \
        --env HalfCheetah-v5 --stage 3 --seed 1 --run-name hc_s3_r1

Everything after `--` is trex_mujoco.py's own options (--reward-only is implied).
"""

import json
import os
import sys
import time
from dataclasses import dataclass

import numpy as np
import torch
import tyro

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from reward_features import FEATURES  # noqa: E402
from table5_diagnose import reward_report  # noqa: E402

import trex_mujoco as tm  # noqa: E402


@dataclass
class CurveArgs:
    out: str = "docs/results/table5_diagnosis/run"
    """output folder (results.json, extrapolation.png)"""


EVAL_STEPS = (500, 1000, 2000, 3000, 4000, 5000, 6000, 8000, 10000, 15000, 20000)


class Probe:
    """A SummaryWriter stand-in for learn_reward: at the eval steps it scores the ensemble being trained."""

    def __init__(self, holder, demos, num_train, train_obs, names, eval_steps):
        self.holder, self.demos, self.num_train, self.train_obs = holder, demos, num_train, train_obs
        self.names, self.eval_steps, self.curve = names, set(eval_steps), []

    def add_scalar(self, tag, value, step):
        if tag != "reward/loss_member0" or step not in self.eval_steps:
            return
        ensemble = self.holder[-1]
        saved_std = ensemble.member_std.clone()
        with torch.inference_mode():  # std_k over the training demo states, as learn_reward sets it at the end
            ensemble.member_std.copy_(ensemble(self.train_obs).std(1))
        report, _ = reward_report(ensemble, self.demos, self.num_train, self.names, share_states=3000)
        ensemble.member_std.copy_(saved_std)
        keep = (
            "spearman_train",
            "spearman_heldout",
            "pearson_heldout",
            "spearman_all",
            "heldout_above_best_train",
            "corr_x_vel_train_states",
            "corr_x_vel_all_demo_states",
            "spearman_worst9",
            "corr_x_vel_worst9_states",
            "share_x_vel",
            "share_joint_velocities",
        )
        row = {"step": step, **{c: {k: round(m[k], 4) for k in keep} for c, m in report.items()}}
        self.curve.append(row)
        print(
            f"\n[curve] step {step}: mean held-out Spearman {row['mean']['spearman_heldout']:.3f} corr x_vel "
            f"{row['mean']['corr_x_vel_train_states']:.3f} | last {row['last']['spearman_heldout']:.3f} "
            f"{row['last']['corr_x_vel_train_states']:.3f}",
            flush=True,
        )

    def add_figure(self, *a, **k):
        pass


def parse_args(argv=None):
    """(output folder, trex_mujoco.Args): the options before `--` are this script's, those after it trex_mujoco.py's."""
    argv = sys.argv[1:] if argv is None else argv
    split = argv.index("--") if "--" in argv else len(argv)
    out = tyro.cli(CurveArgs, args=argv[:split]).out
    tm_argv = argv[split + 1 :]
    env = tm.env_from_argv(tm_argv, tm.Args.env)
    default = tm.Args(env=env, demos=os.path.join(tm.REPO_DIR, "demos", f"{env}.npz"))
    return out, tyro.cli(tm.Args, args=tm_argv, default=default)


def main():
    out, args = parse_args()
    args.reward_only = True
    tm.silence_settotalmass_warning()
    torch.set_flush_denormal(True)
    t0, cpu0 = time.time(), time.process_time()
    obs_dim, _, num_train, demos = tm.check_inputs(args)
    train_demos = demos[:num_train]
    order = tm.rank_demos(train_demos, args.ranking, args.noise_swaps, np.random.default_rng([args.seed, 98]))
    ranks = np.empty(num_train, np.int64)
    ranks[order] = np.arange(num_train)

    holder = []

    class Spy(tm.RewardEnsemble):
        def __init__(self, *a, **k):
            super().__init__(*a, **k)
            holder.append(self)

    tm.RewardEnsemble = Spy
    train_obs = torch.as_tensor(np.concatenate([d.obs for d in train_demos]))
    probe = Probe(holder, demos, num_train, train_obs, FEATURES[args.env], EVAL_STEPS)
    obs_flat, lengths, offsets, episodes = tm.flatten_demos(train_demos)
    rng = np.random.default_rng([args.seed, 99])  # the validation pairs of trex_mujoco.run
    val_pairs = tm.sample_pairs(
        lengths, offsets, episodes, ranks, args.num_val_pairs, args.snippet_len, args.snippet_mode, rng
    )
    a = args
    rngs = [np.random.default_rng([a.seed, k]) for k in range(a.ensemble_size)]  # the training pairs of trex_mujoco.run
    sample = (lengths, offsets, episodes, ranks)
    train_pairs = [tm.sample_pairs(*sample, a.num_pairs, a.snippet_len, a.snippet_mode, rng) for rng in rngs]
    ensemble = tm.learn_reward(
        obs_flat, train_pairs, val_pairs, probe, a.seed, a.snippet_len, a.reward_steps, a.reward_batch_size, a.reward_lr,
        a.reward_l2,
    )  # fmt: skip
    val_acc = tm.pair_accuracy(ensemble, obs_flat, val_pairs, args.snippet_len).tolist()
    tm.RewardEnsemble = Spy.__mro__[1]
    run_dir = os.path.join("runs", args.run_name or f"curve_{int(time.time())}")
    os.makedirs(run_dir, exist_ok=True)
    os.makedirs(out, exist_ok=True)
    tm.save_reward_model(os.path.join(run_dir, "reward_model.pt"), ensemble, args.env, obs_dim)
    metrics = tm.evaluate_reward(ensemble, demos, num_train, val_acc, out, probe, args.env, args.ranking)
    metrics.pop("trajectories")
    final, _ = reward_report(ensemble, demos, num_train, FEATURES[args.env])
    results = {
        "reward_trex_mujoco": metrics,
        "reward_final": final,
        "curve": probe.curve,
        "args": {k: v for k, v in vars(args).items()},
        "run_dir": run_dir,
        "wall_time_s": time.time() - t0,
        "cpu_time_s": time.process_time() - cpu0,
        "command": "python " + " ".join(sys.argv),
    }
    with open(os.path.join(out, "results.json"), "w") as f:
        json.dump(results, f, indent=2)
    print(f"val acc {metrics['val_accuracy']:.4f} spearman held out {metrics['spearman_heldout']:.4f}; results: {out}")


if __name__ == "__main__":
    main()
