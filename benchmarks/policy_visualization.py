"""The paper's policy-visualization figure (App. "Policy visualization"): for each stage of a MuJoCo env, a strip of
frames at fixed intervals of the stage's best demo, above one of the T-REX policy learned on that stage; optionally a
last strip of another demo file's trajectory (e.g. an earlier demonstrator). Drawn by enjoy.py's functions.

    python benchmarks/policy_visualization.py --policies S1/policy.pt S2/policy.pt S3/policy.pt \\
        --other-demos old.npz --other-label "the earlier demonstrator" --out docs/results/halfcheetah_policy_visualization.png
"""

import os
import sys
from dataclasses import dataclass, replace
from typing import Optional

import numpy as np
import tyro
from PIL import Image

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import enjoy  # noqa: E402
import trex_mujoco as tm  # noqa: E402


@dataclass
class Args:
    env: str = "HalfCheetah-v5"
    """a MuJoCo env of trex_mujoco.STAGES"""
    demos: Optional[str] = None
    """the demo file the policies learned from (None: the shipped demos/<env>.npz)"""
    policies: tuple[str, ...] = ()
    """one T-REX policy.pt per stage, in stage order (none: the demos only)"""
    other_demos: Optional[str] = None
    """another demo file, drawn last"""
    other_trajectory: int = -1
    """its trajectory by rank of true return (-1: its best)"""
    other_label: str = "another demonstrator"
    """the caption's prefix for it"""
    frames: int = 6
    """frames per strip"""
    width: int = 320
    """frame width"""
    height: int = 240
    """frame height"""
    out: str = "policy_visualization.png"
    """the PNG"""


def main():
    args = tyro.cli(Args)
    tm.silence_settotalmass_warning()
    stages = tm.STAGES.get(args.env)
    demos = args.demos or os.path.join(tm.REPO_DIR, "demos", f"{args.env}.npz")
    if stages is None or len(args.policies) > len(stages):
        sys.exit(f"error: give at most one policy per stage of {args.env} ({len(stages or ())} stages)")
    draw = enjoy.Args(width=args.width, height=args.height)
    rows = []
    try:
        policies = [enjoy.load_policy(path) for path in args.policies]
        if wrong := [path for path, state in zip(args.policies, policies) if state["env"] != args.env]:
            raise tm.UserError(f"'{wrong[0]}' is not a {args.env} policy")
        for k, size in enumerate(stages, 1):
            clip = enjoy.play_demo(demos, args.env, replace(draw, trajectory=size - 1))
            rows.append(clip._replace(caption=f"stage {k}, best demo ({clip.caption.removeprefix('demo of ')})"))
            if k <= len(args.policies):
                clip = enjoy.play_policy(args.policies[k - 1], policies[k - 1], draw)
                rows.append(clip._replace(caption=f"stage {k}, T-REX policy ({clip.caption.split(': ', 1)[1]})"))
        if args.other_demos:
            clip = enjoy.play_demo(args.other_demos, args.env, replace(draw, trajectory=args.other_trajectory))
            rows.append(clip._replace(caption=f"{args.other_label}: {clip.caption}"))
    except tm.UserError as e:
        sys.exit(f"error: {e}")
    image = Image.fromarray(np.asarray(enjoy.frame_strip(rows, args.frames)))
    tm.save_atomic(args.out, lambda p: image.save(p, "PNG"))
    print(f"{args.out}: {len(rows)} strips, {image.width}x{image.height}")


if __name__ == "__main__":
    main()
