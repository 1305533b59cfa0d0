"""Guards gail.py's behaviour across refactors: tiny fixed-seed runs (MuJoCo with one and with two envs, a --resume
continuation, Atari on games of one checkpoint) must give the numbers recorded in
tests/golden/gail.json from the code before the refactor: the loaded demo arrays, the discriminator and agent
weights, every TensorBoard scalar but SPS, and every number of results.json but the times.

GOLDEN_RECORD=1 writes the golden file instead; GOLDEN_EXACT=1 asks for exact equality."""

import glob
import json
import os

import numpy as np
import torch
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

import gail
from conftest import REPO, run_script

GOLDEN = os.path.join(REPO, "tests", "golden", "gail.json")
HOPPER = os.path.join(REPO, "demos", "Hopper-v5.npz")
SKIP_RESULTS = {"wall_time_s", "cpu_time_s", "command", "args"}


def stats(x):
    """Size, sum, absolute sum and position-weighted sum of an array: any changed value or order shows."""
    x = np.asarray(x, np.float64).ravel()
    return [float(len(x)), float(x.sum()), float(np.abs(x).sum()), float((x * np.arange(1, len(x) + 1)).sum())]


def flat_numbers(value, prefix, out):
    if isinstance(value, dict):
        for k, v in value.items():
            if k not in SKIP_RESULTS:
                flat_numbers(v, f"{prefix}.{k}", out)
    elif isinstance(value, (list, tuple)):
        for i, v in enumerate(value):
            flat_numbers(v, f"{prefix}[{i}]", out)
    elif isinstance(value, bool) or value is None:
        out[prefix] = [float(bool(value)), float(value is None)]
    elif isinstance(value, (int, float)):
        out[prefix] = [float(value)]


def collect_run(run_dir, name, out, seen_events):
    flat_numbers(json.loads(open(os.path.join(run_dir, "results.json")).read()), f"{name}.results", out)
    for file in ("policy.pt", "checkpoint.pt"):
        state = torch.load(os.path.join(run_dir, file), weights_only=False)
        for part in ("agent", "disc", "obs_rms", "return_rms"):
            for k, v in (state.get(part) or {}).items():
                out[f"{name}.{file}.{part}.{k}"] = stats(v.numpy() if torch.is_tensor(v) else v)
        if "iteration" in state:
            out[f"{name}.{file}.steps"] = [float(state["iteration"]), float(state["global_step"])]
    for events in sorted(glob.glob(os.path.join(run_dir, "events.out.tfevents.*"))):
        if events in seen_events:
            continue
        seen_events.add(events)
        acc = EventAccumulator(events)
        acc.Reload()
        for tag in acc.Tags()["scalars"]:
            if tag != "charts/SPS":
                scalars = acc.Scalars(tag)
                out[f"{name}.tb.{tag}"] = [float(s.value) for s in scalars] + [float(s.step) for s in scalars]


def gail_run(tmp_path, name, *args):
    result = run_script("gail.py", *args, "--run-name", name, cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    return str(tmp_path / "runs" / name)


def compare(out):
    if os.environ.get("GOLDEN_RECORD"):
        os.makedirs(os.path.dirname(GOLDEN), exist_ok=True)
        with open(GOLDEN + ".tmp", "w") as f:
            json.dump(out, f, indent=0, sort_keys=True)
        os.replace(GOLDEN + ".tmp", GOLDEN)
        return
    golden = json.load(open(GOLDEN))
    assert sorted(out) == sorted(golden), set(out) ^ set(golden)
    for key, value in golden.items():
        if os.environ.get("GOLDEN_EXACT"):
            assert out[key] == value, key
        else:
            np.testing.assert_allclose(out[key], value, rtol=1e-5, atol=1e-6, err_msg=key)


def test_gail_outputs_are_unchanged(tiny_atari_demos, tmp_path, monkeypatch):
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    out, seen = {}, set()
    obs, actions, info = gail.load_mujoco_demos(HOPPER, "Hopper-v5", 1)
    out["demos.hopper"] = stats(obs) + stats(actions) + [info[k] for k in sorted(info)]

    tiny = ["--env", "Hopper-v5", "--num-steps", "512", "--disc-warmup", "10", "--eval-episodes", "2"]
    run_dir = gail_run(tmp_path, "mujoco", *tiny, "--total-timesteps", "2048")
    collect_run(run_dir, "mujoco", out, seen)
    gail_run(tmp_path, "mujoco", *tiny, "--total-timesteps", "3072", "--resume")
    collect_run(run_dir, "resumed", out, seen)
    envs2 = ["--disc-steps", "3", "--seed", "2", "--num-envs", "2", "--num-minibatches", "8", "--disc-entropy-coef", "0.01"]
    collect_run(gail_run(tmp_path, "envs2", *tiny, *envs2, "--total-timesteps", "2048"), "envs2", out, seen)

    checkpoint = tiny_atari_demos.parent / "runs" / "gen_demos__BreakoutNoFrameskip-v4__1" / "checkpoints" / "update_00003.pt"
    made = run_script(
        "gen_demos_ppo.py",
        *("--env", "BreakoutNoFrameskip-v4", "--rollout-from", str(checkpoint), "--rollout-episodes", "2"),
        *("--out", str(tmp_path / "gail.npz")),
        cwd=tmp_path,
    )
    assert made.returncode == 0, made.stderr
    obs, actions, info = gail.load_atari_demos(str(tmp_path / "gail.npz"), "BreakoutNoFrameskip-v4")
    out["demos.atari"] = stats(obs.reshape(len(obs), -1).sum(1)) + stats(actions) + [info[k] for k in sorted(info)]
    atari = ["--env", "BreakoutNoFrameskip-v4", "--demos", str(tmp_path / "gail.npz"), "--total-timesteps", "256"]
    atari += ["--num-envs", "2", "--num-steps", "128", "--disc-warmup", "3", "--eval-episodes", "1"]
    collect_run(gail_run(tmp_path, "atari", *atari), "atari", out, seen)
    compare(out)
