"""r_hat of one reward on another run's policy states, against that reward's own best training demos:

python benchmarks/table5_cross_reward.py runs/hc_s1_k1_default 1 runs/hc_s3_ppo1 [out.json]"""

import json
import os
import sys
from dataclasses import dataclass
from typing import Optional

import numpy as np
import torch
import tyro

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import table5_diagnose as td  # noqa: E402

import trex_mujoco as tm  # noqa: E402


@dataclass
class Args:
    reward_dir: tyro.conf.Positional[str] = "runs/hc_s1_k1_default"
    """run folder of the reward (its reward_model.pt)"""
    stage: tyro.conf.Positional[int] = 1
    """the paper stage that reward learned from (its best 3 training demos are the reference)"""
    policy_dir: tyro.conf.Positional[str] = "runs/hc_s3_ppo1"
    """run folder of the policy (its policy.pt)"""
    out: tyro.conf.Positional[Optional[str]] = None
    """also write the result to this JSON file"""


def main():
    args = tyro.cli(Args)
    reward_dir, stage, policy_dir = args.reward_dir, args.stage, args.policy_dir
    torch.set_num_threads(1)
    demos = tm.load_demos(os.path.join(tm.REPO_DIR, "demos", "HalfCheetah-v5.npz"), "HalfCheetah-v5")
    n = tm.STAGES["HalfCheetah-v5"][stage - 1]
    ens = tm.load_reward_model(os.path.join(reward_dir, "reward_model.pt"), "HalfCheetah-v5", 17)
    agent, rms = td.load_policy(os.path.join(policy_dir, "policy.pt"))
    pol = np.concatenate([e["obs"] for e in td.rollout(agent, rms, "HalfCheetah-v5", 2, 1017)])
    std = ens.member_std.numpy()

    def r(o):
        return float(td.combinations(td.member_outputs(ens, o).numpy(), std)["mean"].mean())

    best3 = np.concatenate([d.obs for d in demos[n - 3 : n]])
    out = {
        "reward": reward_dir,
        "stage": stage,
        "policy": policy_dir,
        "r_hat_policy_states": r(pol),
        "r_hat_best3_train_demos": r(best3),
        "r_hat_worst_demo": r(demos[0].obs),
        "command": "python " + " ".join(sys.argv),
    }
    print(json.dumps(out))
    if args.out:
        json.dump(out, open(args.out, "w"), indent=2)


if __name__ == "__main__":
    main()
