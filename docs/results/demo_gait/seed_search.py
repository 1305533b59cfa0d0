"""The HalfCheetah demonstrator seed search of docs/demos.md, as it ran (from the repository root of a clone):

    python docs/results/demo_gait/seed_search.py 3

For each seed from the first argument to 8: `gen_demos_ppo.py --env HalfCheetah-v5 --seed S` with its default schedule.
The demo of each of the first 12 checkpoints (updates 1, 5, ..., 55) is played again from its saved policy, exactly as
the run plays it into the file (gen_demos_ppo.rollout_checkpoint, seed S * 100000 + update); if the 12th is still on its
back (mean cos(root angle) < 0), the run is stopped. Otherwise it runs to the end and benchmarks/demo_gait.py judges the
file. One JSON line per seed is appended to logs/seeds.jsonl; the search stops at the first file that passes.
"""

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import torch

sys.path.insert(0, os.getcwd())
import gen_demos_ppo as g  # noqa: E402

EARLY = [1] + list(range(5, 56, 5))  # the first 12 checkpoints (and update 1)


def cos_at(run, seed, update):
    state = torch.load(f"runs/{run}/checkpoints/update_{update:05d}.pt", weights_only=False)
    agent = g.Agent(17, 6)
    agent.load_state_dict(state["agent"])
    rms = g.RunningMeanStd((17,))
    rms.mean, rms.var = np.asarray(state["obs_rms"]["mean"]), np.asarray(state["obs_rms"]["var"])
    demo = g.rollout_checkpoint(agent, rms, "HalfCheetah-v5", seed * 100_000 + update, 1000)
    return float(np.cos(demo["obs"][:, 1]).mean()), float(demo["distance"])


def main():
    os.makedirs("logs", exist_ok=True)
    for seed in range(int(sys.argv[1]), 9):
        run, out = f"gen_demos__HalfCheetah-v5__{seed}", f"demos/HalfCheetah-v5_seed{seed}.npz"
        argv = [sys.executable, "gen_demos_ppo.py", "--env", "HalfCheetah-v5", "--seed", str(seed), "--out", out]
        with open(f"logs/seed{seed}.log", "w") as log:
            proc = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, env=dict(os.environ, OMP_NUM_THREADS="1"))
            early = {}
            while proc.poll() is None:
                time.sleep(10)
                for u in EARLY:
                    if u not in early and os.path.exists(f"runs/{run}/checkpoints/update_{u:05d}.pt"):
                        time.sleep(1)  # written atomically; let the run go on
                        early[u] = cos_at(run, seed, u)
                if 55 in early and early[55][0] < 0:
                    proc.send_signal(signal.SIGTERM)
                    proc.wait()
                    break
        record = {"seed": seed, "first_12_checkpoints": {str(u): {"cos": c, "distance": d} for u, (c, d) in early.items()}}
        if proc.returncode == 0 and os.path.exists(out):
            gait_path = f"logs/gait_seed{seed}.json"
            subprocess.run(
                [sys.executable, "benchmarks/demo_gait.py", "--env", "HalfCheetah-v5", "--demos", out, "--out", gait_path]
            )
            with open(gait_path) as f:
                gait = json.load(f)
            record.update(status="passes" if gait["rule"]["passes"] else "fails", rule=gait["rule"], stages=gait["stages"])
        else:
            record.update(status="dropped at update 55 (on its back)")
        with open("logs/seeds.jsonl", "a") as f:
            f.write(json.dumps(record) + "\n")
        if record["status"] == "passes":
            break


if __name__ == "__main__":
    main()
