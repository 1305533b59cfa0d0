"""Copy finished runs into docs/results/ and print their table rows.

    python docs/collect_results.py runs/HalfCheetah-v5__trex__s1__gt__1 runs/Hopper-v5__trex__s1__gt__1

For each run: results.json and extrapolation.png are copied, and learning_curve.png is drawn from the
TensorBoard events (true forward distance and learned return of the training episodes).
"""
import json
import os
import shutil
import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator  # noqa: E402

# paper Table 5 (forward distance): best demo and T-REX, per (env, stage)
PAPER = {("HalfCheetah-v5", 1): (12.52, 46.90), ("HalfCheetah-v5", 2): (44.98, 61.56), ("HalfCheetah-v5", 3): (89.87, 143.40),
         ("Hopper-v5", 1): (3.70, 15.13), ("Hopper-v5", 2): (5.40, 10.10), ("Hopper-v5", 3): (7.95, 15.80),
         ("Ant-v5", 1): (1.56, 4.93), ("Ant-v5", 2): (54.64, 7.34)}


def smooth(values, window=10):
    return np.convolve(values, np.ones(window) / window, mode="valid") if len(values) >= window else np.asarray(values)


def main(run_dirs):
    print("| env | stage | seed | best demo distance (ours / paper) | T-REX distance (ours / paper) | ratio to best demo (ours / paper) "
          "| T-REX true return | val acc | Spearman all / held out |")
    print("|---|---|---|---|---|---|---|---|---|")
    for run_dir in run_dirs:
        name = os.path.basename(os.path.normpath(run_dir))
        out = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results", name)
        os.makedirs(out, exist_ok=True)
        for f in ("results.json", "extrapolation.png"):
            shutil.copy(os.path.join(run_dir, f), out)
        r = json.load(open(os.path.join(run_dir, "results.json")))
        events = EventAccumulator(run_dir).Reload()
        distance = events.Scalars("charts/episodic_distance")
        learned = events.Scalars("charts/learned_episodic_return")
        fig, ax = plt.subplots(figsize=(6, 3.5))
        steps = [e.step for e in distance]
        ax.plot(steps[len(steps) - len(smooth([e.value for e in distance])):], smooth([e.value for e in distance]),
                c="tab:blue", label="true forward distance")
        ax.axhline(r["demos"]["best_distance"], c="tab:red", ls="--", label="best demo distance")
        ax.set_xlabel("PPO steps")
        ax.set_ylabel("forward distance")
        ax2 = ax.twinx()
        ax2.plot(steps[len(steps) - len(smooth([e.value for e in learned])):], smooth([e.value for e in learned]),
                 c="tab:gray", alpha=0.6, label="learned return")
        ax2.set_ylabel("learned return")
        handles = ax.get_legend_handles_labels()[0] + ax2.get_legend_handles_labels()[0]
        ax.legend(handles=handles, loc="lower right", fontsize=8)
        ax.set_title(f"{r['env']} stage {r['stage']}, seed {r['seed']} (10-episode moving average)")
        fig.tight_layout()
        fig.savefig(os.path.join(out, "learning_curve.png"), dpi=110)
        plt.close(fig)
        paper_demo, paper_trex = PAPER.get((r["env"], r["stage"]), (float("nan"), float("nan")))
        p, d = r["policy"], r["demos"]
        print(f"| {r['env']} | {r['stage']} | {r['seed']} | {d['best_distance']:.2f} / {paper_demo:.2f} "
              f"| {p['mean_distance']:.2f} ± {p['std_distance']:.2f} / {paper_trex:.2f} "
              f"| {p['mean_distance'] / d['best_distance']:.1f}× / {paper_trex / paper_demo:.1f}× "
              f"| {p['mean_return']:.0f} (best demo {d['best_return']:.0f}) | {r['reward']['val_accuracy']:.3f} "
              f"| {r['reward']['spearman_all']:.3f} / {r['reward']['spearman_heldout']:.3f} |")


if __name__ == "__main__":
    main(sys.argv[1:])
