"""Print the lever table from benchmarks/table5_reward_curve.py's results.json files.

python benchmarks/table5_lever_table.py docs/results/table5_diagnosis/hc_s3_k1_*
"""

import json
import os
from dataclasses import dataclass

import tyro

KEYS = (
    "spearman_heldout",
    "pearson_heldout",
    "spearman_worst9",
    "corr_x_vel_train_states",
    "share_x_vel",
    "share_joint_velocities",
)


@dataclass
class Args:
    folders: tyro.conf.Positional[tuple[str, ...]] = ()
    """output folders of benchmarks/table5_reward_curve.py"""


def main():
    for folder in tyro.cli(Args).folders:
        d = json.load(open(os.path.join(folder, "results.json")))
        val_acc = d["reward_trex_mujoco"]["val_accuracy"]
        print(f"## {os.path.basename(folder)}  val acc {val_acc:.3f}  cpu {d['cpu_time_s']:.0f} s")
        print("| step | " + " | ".join(KEYS) + " |")
        for row in d["curve"]:
            m = row["mean"]
            print(f"| {row['step']} | " + " | ".join(f"{m[k]:.3f}" if k in m else "-" for k in KEYS) + " |")


if __name__ == "__main__":
    main()
