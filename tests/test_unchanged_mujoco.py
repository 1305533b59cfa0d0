"""trex_mujoco.py gives the same numbers as the recorded runs in tests/golden/mujoco.json: the reward weights, PPO's
losses and episode returns, the policy, and every number of results.json, on tiny fixed-seed runs over the shipped
demos. A refactor must leave them unchanged; a change of behaviour re-records them in its own commit
(`GOLDEN_RECORD=1 python -m pytest tests/test_unchanged_mujoco.py`). `GOLDEN_EXACT=1` compares bit for bit (the
same machine); otherwise as tests/golden_files.py's check_golden."""

import hashlib
import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

from conftest import REPO
from golden_files import check_golden, load_golden, record_golden

GOLDEN = os.path.join(REPO, "tests", "golden", "mujoco.json")
TINY = "--reward-steps 200 --reward-batch-size 16 --num-pairs 300 --num-val-pairs 100 --ensemble-size 2 --num-steps 1024 "
TINY += "--num-minibatches 8 --eval-episodes 2 --save-every 1"
RUNS = {  # name -> arguments
    "halfcheetah": f"--env HalfCheetah-v5 --stage 1 --total-timesteps 2048 {TINY}",
    "hopper_options": f"--env Hopper-v5 --stage 2 --ranking noisy --noise-swaps 2 --snippet-mode window --snippet-len 30 "
    f"--rl-reward running_std --bootstrap-truncated --init-logstd 0.5 --seed 3 --total-timesteps 1024 {TINY}",
    "loaded_reward": "--env HalfCheetah-v5 --stage 1 --reward-only --reward-model runs/halfcheetah/reward_model.pt",
}
TIMINGS = {"wall_time_s", "cpu_time_s", "phase_wall_time_s", "command", "args"}
STAGE_AND_SEED = {"halfcheetah": ("1", "1"), "hopper_options": ("2", "3"), "loaded_reward": ("1", "1")}
OFFSETS = ("random", "worst_demo", "best_demo")  # r_hat per state: benchmarks/reward_offset.py gives them


def run(name, cwd):
    env = dict(os.environ, OMP_NUM_THREADS="1")
    argv = [sys.executable, os.path.join(REPO, "trex_mujoco.py"), *RUNS[name].split(), "--run-name", name]
    result = subprocess.run(argv, cwd=cwd, env=env, capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr
    return os.path.join(cwd, "runs", name)


def offsets(name, run_dir):
    """benchmarks/reward_offset.py on the run's reward, as {f"{name}/reward/mean_reward_per_state_{key}": [value]}."""
    env_id = RUNS[name].split()[1]
    stage, seed = STAGE_AND_SEED[name]
    argv = [os.path.join(REPO, "benchmarks", "reward_offset.py"), os.path.join(run_dir, "reward_model.pt"), "--env", env_id]
    argv += ["--stage", stage, "--seed", seed]
    out = subprocess.run([sys.executable, *argv], env=dict(os.environ, OMP_NUM_THREADS="1"), capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout)
    return {f"{name}/reward/mean_reward_per_state_{key}": [result[f"mean_reward_per_state_{key}"]] for key in OFFSETS}


def flat_numbers(value, prefix, out):
    """Every number of a JSON value, keyed by its path."""
    if isinstance(value, dict):
        for k, v in value.items():
            flat_numbers(v, f"{prefix}/{k}", out)
    elif isinstance(value, list):
        for i, v in enumerate(value):
            flat_numbers(v, f"{prefix}/{i}", out)
    elif isinstance(value, (bool, int, float)):
        out[prefix] = [float(value)]


def tensors(state, prefix, out, hashes):
    for k, v in state.items():
        if isinstance(v, torch.Tensor) and v.is_floating_point():
            a = v.detach().double().numpy().ravel()
            out[f"{prefix}/{k}"] = [float(a.sum()), float(np.abs(a).sum()), *map(float, a[:4])]
            hashes[f"{prefix}/{k}"] = hashlib.sha256(v.detach().contiguous().numpy().tobytes()).hexdigest()


def outputs(workdir):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    numbers, hashes = {}, {}
    for name in RUNS:
        run_dir = run(name, workdir)
        results = json.load(open(os.path.join(run_dir, "results.json")))
        flat_numbers({k: v for k, v in results.items() if k not in TIMINGS}, name, numbers)
        numbers.update(offsets(name, run_dir))
        saved = torch.load(os.path.join(run_dir, "reward_model.pt"), weights_only=True)
        tensors(saved["state_dict"], f"{name}/reward_model", numbers, hashes)
        if results["policy"] is not None:
            tensors(
                torch.load(os.path.join(run_dir, "policy.pt"), weights_only=False)["agent"], f"{name}/policy", numbers, hashes
            )
        events = EventAccumulator(run_dir).Reload()
        for tag in events.Tags()["scalars"]:
            if tag != "charts/SPS":
                numbers[f"{name}/tb/{tag}"] = [e.value for e in events.Scalars(tag)]
    return numbers, hashes


def test_tiny_runs_give_the_recorded_numbers(tmp_path):
    numbers, hashes = outputs(str(tmp_path))
    if record_golden({"numbers": numbers, "sha256": hashes}, GOLDEN):
        pytest.skip("recorded the golden runs of " + GOLDEN)
    golden, same_cpu = load_golden(GOLDEN)
    check_golden(numbers, golden["numbers"], same_cpu)
    if os.environ.get("GOLDEN_EXACT"):
        assert hashes == golden["sha256"]
