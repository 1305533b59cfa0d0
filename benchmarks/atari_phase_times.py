"""Wall-clock seconds of each phase of one trex_atari.py run: demos (reading or replaying the demo file), reward
(learning or loading the reward net), reward_evaluation (metrics and figures), ppo and policy_evaluation. It takes
trex_atari.py's command line, runs it unchanged with its phases timed, and writes the times beside results.json as
phase_times.json (the phase_wall_time_s that results.json held up to commit 2306ac2).

    python benchmarks/atari_phase_times.py --env BreakoutNoFrameskip-v4 --reward-only
"""

import functools
import json
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import trex_atari as ta  # noqa: E402

PHASES = {
    "load_demos": "demos",
    "learn_reward": "reward",
    "load_reward_model": "reward",
    "pair_accuracy": "reward",
    "evaluate_reward": "reward_evaluation",
    "plot_extrapolation": "reward_evaluation",
    "plot_attention": "reward_evaluation",
    "save_figure": "reward_evaluation",
    "train_ppo": "ppo",
    "evaluate_policy": "policy_evaluation",
}


def timed(times, phase, fn, outer):
    """fn, its time added to times[phase]; outer lists the timed calls under way, so that a call made inside another
    (pair_accuracy inside learn_reward) counts once, in the outer one."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        if outer:
            return fn(*args, **kwargs)
        outer.append(phase)
        start = time.time()
        try:
            return fn(*args, **kwargs)
        finally:
            times[phase] = times.get(phase, 0.0) + time.time() - start
            outer.pop()

    return wrapper


def main():
    times, run_dir, outer = {}, [], []
    for name, phase in PHASES.items():
        setattr(ta, name, timed(times, phase, getattr(ta, name), outer))
    check_args = ta.check_args
    ta.check_args = lambda args, folder, *paths: (run_dir.append(folder), check_args(args, folder, *paths))
    ta.main()
    path = os.path.join(run_dir[0], "phase_times.json")
    ta.save_atomic(path, lambda p: open(p, "w").write(json.dumps(times, indent=2)))
    print(f"phase times (s): {json.dumps({k: round(v, 1) for k, v in times.items()})} -> {path}")


if __name__ == "__main__":
    main()
