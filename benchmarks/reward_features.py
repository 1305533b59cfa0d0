"""Which observation dimensions a learned MuJoCo reward uses: for each ensemble member, the mean over the training
demo states of |d r_k / d s_i| * std(s_i) (gradient times the spread of the feature), as shares of their sum, and the
correlation of r_hat (the mean of the std-normalised members) with the forward velocity over those states.

    python benchmarks/reward_features.py runs/Hopper-v5__trex__s1__authors__1/reward_model.pt --env Hopper-v5
"""

import json
import os
import sys
from dataclasses import dataclass
from typing import Optional

import numpy as np
import torch
import tyro

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import trex_mujoco as tm  # noqa: E402

# Gymnasium's -v5 observation layouts: qpos without x, then qvel (x velocity first)
FEATURES = {
    "Hopper-v5": ["z", "angle", "thigh", "leg", "foot"] + ["x_vel", "z_vel", "angle_vel", "thigh_vel", "leg_vel", "foot_vel"],
    "HalfCheetah-v5": ["z", "angle", "bthigh", "bshin", "bfoot", "fthigh", "fshin", "ffoot"]
    + ["x_vel", "z_vel", "angle_vel", "bthigh_vel", "bshin_vel", "bfoot_vel", "fthigh_vel", "fshin_vel", "ffoot_vel"],
}


@dataclass
class Args:
    reward_model: tyro.conf.Positional[str] = "runs/reward_model.pt"
    """a trex_mujoco.py run's reward_model.pt"""
    env: str = "Hopper-v5"
    """the env it was learned for (Hopper-v5 or HalfCheetah-v5)"""
    demos: Optional[str] = None
    """demo file (None: the shipped demos/<env>.npz)"""
    stage: int = 1
    """the training demos of this paper stage give the states"""


def main():
    args = tyro.cli(Args)
    if args.env not in FEATURES:
        sys.exit(f"error: feature names are known for {', '.join(FEATURES)}, not {args.env}")
    try:
        demos = tm.load_demos(args.demos or os.path.join(tm.REPO_DIR, "demos", f"{args.env}.npz"), args.env)
        states = torch.as_tensor(
            np.concatenate([d.obs for d in demos[: tm.STAGES[args.env][args.stage - 1]]]), dtype=torch.float32
        )
        ensemble = tm.load_reward_model(args.reward_model, args.env, states.shape[1])
    except tm.UserError as e:
        sys.exit(f"error: {e}")
    x = states.clone().requires_grad_(True)
    member_r = ensemble(x)  # (K, N)
    shares = []
    for k in range(len(member_r)):
        (grad,) = torch.autograd.grad(member_r[k].sum(), x, retain_graph=True)
        saliency = (grad.abs() * states.std(0)).mean(0)
        shares.append((saliency / saliency.sum()).numpy())
    r_hat = (member_r.detach() / ensemble.member_std[:, None]).mean(0).numpy()
    names = FEATURES[args.env]
    share = np.mean(shares, 0)
    result = {
        "env": args.env,
        "reward_model": args.reward_model,
        "states": len(states),
        "share": {name: round(float(v), 3) for name, v in zip(names, share)},
        "share_positions": round(float(share[: names.index("x_vel")].sum()), 3),
        "share_x_vel": round(float(share[names.index("x_vel")]), 3),
        "share_other_velocities": round(float(share[names.index("x_vel") + 1 :].sum()), 3),
        "corr_r_hat_x_vel": round(float(np.corrcoef(r_hat, states[:, names.index("x_vel")].numpy())[0, 1]), 3),
        "command": "python " + " ".join(sys.argv),
    }
    print(json.dumps(result))


if __name__ == "__main__":
    main()
