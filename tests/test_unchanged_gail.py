"""Guards gail.py's behaviour across refactors: tiny fixed-seed runs (MuJoCo with one and with two envs, a --resume
continuation, Atari on games of one checkpoint) must give the numbers recorded in
tests/golden/gail.json from the code before the refactor: the loaded demo arrays, the discriminator and agent
weights, every TensorBoard scalar but SPS, and every number of results.json but the times.

GOLDEN_RECORD=1 writes the golden file instead; GOLDEN_EXACT=1 asks for exact equality."""

import json
import os

import torch

import gail
from conftest import REPO
from golden_files import compare_golden, flat_numbers, script_run, stats, tb_scalars

GOLDEN = os.path.join(REPO, "tests", "golden", "gail.json")
HOPPER = os.path.join(REPO, "demos", "Hopper-v5.npz")


def collect_run(run_dir, name, out, seen_events):
    flat_numbers(json.loads(open(os.path.join(run_dir, "results.json")).read()), f"{name}.results", out)
    for file in ("policy.pt", "checkpoint.pt"):
        state = torch.load(os.path.join(run_dir, file), weights_only=False)
        for part in ("agent", "disc", "obs_rms", "return_rms"):
            for k, v in (state.get(part) or {}).items():
                out[f"{name}.{file}.{part}.{k}"] = stats(v.numpy() if torch.is_tensor(v) else v)
        if "iteration" in state:
            out[f"{name}.{file}.steps"] = [float(state["iteration"]), float(state["global_step"])]
    tb_scalars(run_dir, name, out, seen_events)


def test_gail_outputs_are_unchanged(tiny_gail_mujoco_runs, tiny_gail_atari_run, tmp_path, monkeypatch):
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    out, seen = {}, set()
    obs, actions, info = gail.load_mujoco_demos(HOPPER, "Hopper-v5", 1)
    out["demos.hopper"] = stats(obs) + stats(actions) + [info[k] for k in sorted(info)]

    _, first, resumed, _ = tiny_gail_mujoco_runs  # 2048 steps, then --resume to 3072 (conftest.py)
    collect_run(str(first), "mujoco", out, seen)
    collect_run(str(resumed), "resumed", out, seen)
    tiny = ["--env", "Hopper-v5", "--num-steps", "512", "--disc-warmup", "10", "--eval-episodes", "2"]
    envs2 = ["--disc-steps", "3", "--seed", "2", "--num-envs", "2", "--num-minibatches", "8", "--disc-entropy-coef", "0.01"]
    collect_run(script_run("gail.py", tmp_path, "envs2", *tiny, *envs2, "--total-timesteps", "2048"), "envs2", out, seen)

    demos, run_dir = tiny_gail_atari_run  # 2 games of one checkpoint, one PPO update of 2 x 128 steps (conftest.py)
    obs, actions, info = gail.load_atari_demos(str(demos), "BreakoutNoFrameskip-v4")
    out["demos.atari"] = stats(obs.reshape(len(obs), -1).sum(1)) + stats(actions) + [info[k] for k in sorted(info)]
    collect_run(str(run_dir), "atari", out, seen)
    compare_golden(out, GOLDEN)
