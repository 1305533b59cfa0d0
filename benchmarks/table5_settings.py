"""Every setting run through PPO on Table 5's HalfCheetah stages (and Hopper stage 1), from the committed results.json
files: per cell the mean forward distance over its runs (5 rollouts each), its ratio to the best demo, and each run.

    python benchmarks/table5_settings.py --out docs/results/table5_diagnosis/settings.json
"""

import json
import os
import sys
from dataclasses import dataclass
from typing import Optional

import numpy as np
import tyro

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(REPO, "docs"))
from collect_results import require_one_config, run_config  # noqa: E402

RESULTS = os.path.join(REPO, "docs", "results")
D = "table5_diagnosis/"
S1 = "HalfCheetah-v5__trex__s1__"
HOP = "Hopper-v5__trex__s1__"
CELLS = ("HalfCheetah s1", "HalfCheetah s2", "HalfCheetah s3", "Hopper s1")
# setting -> cell -> run folders (or results files) under docs/results; each run is one PPO seed
SETTINGS = {
    "the default: L2 0.01, the authors' RL reward": {
        "HalfCheetah s1": [f"{S1}authors__{s}" for s in (1, 2, 3)],
        "HalfCheetah s2": [f"table5/HalfCheetah-v5__trex__s2__gt__r1__ppo{s}" for s in (1, 2, 3)],
        "HalfCheetah s3": [f"table5/HalfCheetah-v5__trex__s3__gt__r1__ppo{s}" for s in (1, 2, 3)],
        "Hopper s1": [f"{HOP}authors__{s}" for s in (1, 2, 3, 4, 5)],
    },
    "the default, its stage-2 ensemble learned again on a second machine": {
        "HalfCheetah s2": [f"{D}hc_s2_default_authors_seed{s}" for s in (1, 2)],
    },
    "L2 0.01, the ensemble's mean (`--rl-reward running_std`)": {
        "HalfCheetah s1": [f"{S1}episode_u1_runningstd_raw0.1__{s}" for s in (1, 2, 3)],
        "HalfCheetah s2": [f"{D}hc_s2_default_rs_seed{s}" for s in (1, 2)],
        "HalfCheetah s3": [f"{D}hc_s3_default_rs_seed{s}" for s in (1, 2)],
        "Hopper s1": [f"{HOP}episode_u1_runningstd_raw0.1__{s}" for s in (1, 2, 3, 4)] + [f"{D}hop_s1_default_rs_seed5"],
    },
    "L2 0.01, the authors' RL reward, `--ctrl-cost 0.03`": {
        "HalfCheetah s2": [f"{D}hc_s2_default_ctrl0.03_seed{s}" for s in (1, 2)],
    },
    "L2 0.01, the authors' RL reward, `--ent-coef 0.01`": {
        "HalfCheetah s3": [f"{D}hc_s3_default_ent0.01_seed{s}" for s in (1, 2)],
    },
    "L2 0.1 (`--reward-l2 0.1`), the authors' RL reward": {
        "HalfCheetah s1": [f"{D}hc_s1_l2x10_authors_seed{s}" for s in (1, 2)],
        "HalfCheetah s2": [f"{D}hc_s2_l2x10_full_seed{s}" for s in (1, 2)],
        "HalfCheetah s3": [f"{D}hc_s3_l2x10_full_seed{s}" for s in (1, 2)],
    },
    "L2 0.1, the ensemble's mean": {
        "HalfCheetah s1": [f"{D}hc_s1_l2x10_running_std_seed1", f"{D}hc_s1_l2x10_rs_seed2"],
        "HalfCheetah s2": [f"{D}hc_s2_l2x10_rs_seed{s}" for s in (1, 2)],
        "HalfCheetah s3": [f"{D}hc_s3_l2x10_rs_seed{s}" for s in (1, 2)],
    },
    "one net, 2,000 steps, L2 0.1 (`--ctrl-cost 0.5`: the authors' RL reward up to a factor)": {
        "HalfCheetah s3": [f"{D}hc_s3_l2x10_ppo{s}_results.json" for s in (1, 2)],
    },
}


@dataclass
class Args:
    out: Optional[str] = None
    """write the table as JSON here (None: print only)"""


def load(path):
    path = os.path.join(RESULTS, path)
    with open(path if path.endswith(".json") else os.path.join(path, "results.json")) as f:
        return json.load(f)


def main():
    args = tyro.cli(Args)
    rows = []
    print("| setting | " + " | ".join(CELLS) + " |\n|---|" + "---|" * len(CELLS))
    for setting, cells in SETTINGS.items():
        row = {"setting": setting, "cells": {}}
        for cell, runs in cells.items():
            results, configs = [load(run) for run in runs], {}
            for run, r in zip(runs, results):
                require_one_config(configs, cell, run, run_config(r), f"{setting}, {cell}", "fix SETTINGS", False)
            distances = [r["policy"]["mean_distance"] for r in results]
            best = results[0]["demos"]["best_distance"]
            row["cells"][cell] = {"runs": runs, "seeds": [r["seed"] for r in results], "distances": distances,
                                  "best_demo_distance": best, "ratio": float(np.mean(distances) / best)}  # fmt: skip
        rows.append(row)
        text = []
        for cell in CELLS:
            c = row["cells"].get(cell)
            text.append("—" if c is None else f"{c['ratio']:.2f}× ({', '.join(f'{d:.2f}' for d in c['distances'])})")
        print(f"| {setting} | " + " | ".join(text) + " |")
    if args.out:
        with open(args.out + ".tmp", "w") as f:
            json.dump({"command": "python benchmarks/table5_settings.py --out " + args.out, "rows": rows}, f, indent=1)
        os.replace(args.out + ".tmp", args.out)


if __name__ == "__main__":
    main()
