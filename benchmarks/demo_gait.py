"""The gait of each trajectory of a MuJoCo demo file: its checkpoint, true return, forward distance, mean cos(root
tilt) (1: torso upright, -1: on its back) and mean forward velocity, ranked by return; then each paper stage's best
demo and the acceptance rules of docs/demos.md (upright: mean cos >= 0.5). The first rule: the best demo of every stage
upright, at least 80 % of all trajectories upright, and a trajectory beyond the last stage's best demo. The amended rule
(the paper's stages 1 and 2 crawl): the last stage's best demo upright, at least 80 % of the trajectories upright from
the first checkpoint whose demo is upright on, and a trajectory beyond the last stage's best demo.

    python benchmarks/demo_gait.py --env HalfCheetah-v5 --out docs/results/demo_gait/HalfCheetah-v5.json
    python benchmarks/demo_gait.py --env HalfCheetah-v5 --policies runs/*/policy.pt   # the gait of PPO policies instead
"""

import hashlib
import json
import os
import sys
from dataclasses import dataclass
from typing import Optional

import numpy as np
import tyro

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from table5_diagnose import load_policy, rollout  # noqa: E402

import trex_mujoco as tm  # noqa: E402

UPRIGHT_COS, UPRIGHT_SHARE = 0.5, 0.8
# Gymnasium -v5 observations: qpos without x (and y), then qvel; the index of the forward velocity qvel[0]
X_VEL = {"HalfCheetah-v5": 8, "Hopper-v5": 5, "Ant-v5": 13}


@dataclass
class Args:
    env: str = "HalfCheetah-v5"
    """HalfCheetah-v5, Hopper-v5 or Ant-v5"""
    demos: Optional[str] = None
    """demo file (None: the shipped demos/<env>.npz)"""
    out: Optional[str] = None
    """results.json to write (None: print only)"""
    policies: tuple[str, ...] = ()
    """trex_mujoco.py runs' policy.pt files: the gait of each one's evaluation rollouts (the seed and episode count of
    the results.json beside it) instead of the demo file's"""


def cos_tilt(env_id, obs):
    """cos of the angle between the torso's up axis and the world's: the root pitch of the planar walkers (obs[1]);
    Ant's torso quaternion (w, x, y, z) = obs[1:5] gives 1 - 2 (x^2 + y^2)."""
    if env_id == "Ant-v5":
        return 1.0 - 2.0 * (obs[:, 2] ** 2 + obs[:, 3] ** 2)
    return np.cos(obs[:, 1])


def policy_gait(env_id, path, episodes, seed):
    """Distance, mean cos tilt and forward velocity of a saved policy's evaluation rollouts."""
    episodes = rollout(*load_policy(path), env_id, episodes, seed)
    states = np.concatenate([ep["obs"] for ep in episodes])
    return {"policy": path, "distance": float(np.mean([ep["distance"] for ep in episodes])),
            "cos_tilt": float(cos_tilt(env_id, states).mean()),
            "forward_velocity": float(states[:, X_VEL[env_id]].mean())}  # fmt: skip


def main():
    args = tyro.cli(Args)
    if args.env not in X_VEL:
        sys.exit(f"error: gait is defined for {', '.join(X_VEL)}, not {args.env}")
    runs = [os.path.join(os.path.dirname(path), "results.json") for path in args.policies]
    for path, results in zip(args.policies, runs):
        if not (os.path.isfile(path) and os.path.isfile(results)):
            sys.exit(f"error: no policy file '{path}' with a results.json beside it; pass a trex_mujoco.py run's policy.pt")
    for path, results in zip(args.policies, runs):
        with open(results) as f:
            run = json.load(f)
        r = policy_gait(args.env, path, run["policy"]["episodes"], run["seed"] * 1000 + tm.EVAL_SEED_OFFSET)
        print(f"{path}  distance {r['distance']:6.1f}  cos {r['cos_tilt']:5.2f}  velocity {r['forward_velocity']:5.2f}")
    if args.policies:
        return
    path = args.demos or os.path.join(tm.REPO_DIR, "demos", f"{args.env}.npz")
    try:
        demos = tm.load_demos(path, args.env)  # ranked by true return, worst first
    except tm.UserError as e:
        sys.exit(f"error: {e}")
    if len(demos) < tm.STAGES[args.env][-1]:
        sys.exit(f"error: '{path}' has {len(demos)} trajectories; the paper's stages need {tm.STAGES[args.env][-1]}")
    rows = [
        {
            "checkpoint": int(d.checkpoint),
            "return": float(d.true_return),
            "distance": float(d.distance),
            "cos_tilt": float(cos_tilt(args.env, d.obs).mean()),
            "forward_velocity": float(d.obs[:, X_VEL[args.env]].mean()),
        }
        for d in demos
    ]
    for r in rows:
        print(
            f"checkpoint {r['checkpoint']:4d}  return {r['return']:8.1f}  distance {r['distance']:6.1f}  "
            f"cos {r['cos_tilt']:5.2f}  velocity {r['forward_velocity']:5.2f}"
        )
    upright = [r["cos_tilt"] >= UPRIGHT_COS for r in rows]
    stages = [{"size": n, **rows[n - 1], "upright": upright[n - 1]} for n in tm.STAGES[args.env]]
    last_best = rows[tm.STAGES[args.env][-1] - 1]["distance"]
    rule = {
        "best_demo_of_every_stage_upright": all(s["upright"] for s in stages),
        "upright_share": sum(upright) / len(rows),
        "best_trajectory_distance": max(r["distance"] for r in rows),
        "beyond_last_stage_best_demo": max(r["distance"] for r in rows) > last_best,
    }
    rule["passes"] = rule["best_demo_of_every_stage_upright"] and rule["upright_share"] >= UPRIGHT_SHARE
    rule["passes"] = bool(rule["passes"] and rule["beyond_last_stage_best_demo"])
    by_time = [u for _, u in sorted(zip([r["checkpoint"] for r in rows], upright), key=lambda cu: cu[0])]
    later = by_time[by_time.index(True) :] if any(by_time) else []
    amended = {
        "last_stage_best_demo_upright": stages[-1]["upright"],
        "upright_share_from_first_upright": sum(later) / len(later) if later else 0.0,
        "beyond_last_stage_best_demo": rule["beyond_last_stage_best_demo"],
    }
    amended["passes"] = bool(
        amended["last_stage_best_demo_upright"]
        and amended["upright_share_from_first_upright"] >= UPRIGHT_SHARE
        and amended["beyond_last_stage_best_demo"]
    )
    for k, s in enumerate(stages, 1):
        print(
            f"stage {k} (worst {s['size']}): best demo checkpoint {s['checkpoint']}, distance {s['distance']:.2f}, "
            f"cos {s['cos_tilt']:.2f}"
        )
    print(
        f"upright {sum(upright)}/{len(rows)} ({rule['upright_share']:.0%}); best trajectory "
        f"{rule['best_trajectory_distance']:.2f}; rule {'passes' if rule['passes'] else 'fails'}"
    )
    print(
        f"amended rule: last stage's best demo {'upright' if amended['last_stage_best_demo_upright'] else 'not upright'}, "
        f"upright {sum(later)}/{len(later)} ({amended['upright_share_from_first_upright']:.0%}) from the first upright "
        f"checkpoint on; {'passes' if amended['passes'] else 'fails'}"
    )
    if args.out:
        with open(path, "rb") as f:
            sha = hashlib.sha256(f.read()).hexdigest()
        result = {
            "command": "python " + " ".join(sys.argv),
            "env": args.env,
            "demos": os.path.relpath(path, tm.REPO_DIR),
            "demos_sha256": sha,
            "stages": stages,
            "rule": rule,
            "amended_rule": amended,
            "trajectories": rows,
        }
        os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
        with open(args.out + ".tmp", "w") as f:
            json.dump(result, f, indent=1)
        os.replace(args.out + ".tmp", args.out)


if __name__ == "__main__":
    main()
