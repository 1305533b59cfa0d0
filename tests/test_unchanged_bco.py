"""Guards bco.py's behaviour across refactors: tiny fixed-seed runs (MuJoCo and Atari, each with one BCO(alpha)
round after the demonstrations) must give the numbers recorded in tests/golden/bco.json from the code before the
refactor: the loaded demo arrays, the inverse model and policy weights, every TensorBoard scalar, and every number
of results.json but the times.

GOLDEN_RECORD=1 writes the golden file instead; GOLDEN_EXACT=1 asks for exact equality."""

import glob
import json
import os

import numpy as np
import torch
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

import bco
from conftest import REPO, run_script

GOLDEN = os.path.join(REPO, "tests", "golden", "bco.json")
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


def collect_run(run_dir, name, out):
    flat_numbers(json.loads(open(os.path.join(run_dir, "results.json")).read()), f"{name}.results", out)
    state = torch.load(os.path.join(run_dir, "policy.pt"), weights_only=False)
    for part in ("agent", "idm", "obs_rms"):
        for k, v in (state.get(part) or {}).items():
            out[f"{name}.policy.{part}.{k}"] = stats(v.numpy() if torch.is_tensor(v) else v)
    for events in sorted(glob.glob(os.path.join(run_dir, "events.out.tfevents.*"))):
        acc = EventAccumulator(events)
        acc.Reload()
        for tag in acc.Tags()["scalars"]:
            scalars = acc.Scalars(tag)
            out[f"{name}.tb.{tag}"] = [float(s.value) for s in scalars] + [float(s.step) for s in scalars]


def bco_run(tmp_path, name, *args):
    result = run_script("bco.py", *args, "--run-name", name, cwd=tmp_path)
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


def demo_numbers(demo, info):
    obs = demo.obs.reshape(len(demo.obs), -1).sum(1)
    actions = [] if demo.actions is None else demo.actions
    return stats(obs) + stats(demo.now) + stats(demo.first) + stats(actions) + [info[k] for k in sorted(info)]


def test_bco_outputs_are_unchanged(tiny_atari_demos, tmp_path, monkeypatch):
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    out = {}
    out["demos.hopper"] = demo_numbers(*bco.load_mujoco_demo(HOPPER, "Hopper-v5", 2))
    out["demos.atari"] = demo_numbers(*bco.load_atari_demos(str(tiny_atari_demos), "BreakoutNoFrameskip-v4"))

    mujoco = ["--env", "Hopper-v5", "--stage", "2", "--pre-steps", "2000", "--idm-steps", "1500", "--bc-steps", "300"]
    mujoco += ["--eval-episodes", "2", "--alpha", "0.5", "--iterations", "1", "--batch-size", "32"]
    collect_run(bco_run(tmp_path, "mujoco", *mujoco), "mujoco", out)
    atari = ["--env", "BreakoutNoFrameskip-v4", "--demos", str(tiny_atari_demos), "--pre-steps", "600"]
    atari += ["--idm-steps", "60", "--bc-steps", "2", "--eval-episodes", "1", "--alpha", "0.5", "--iterations", "1"]
    collect_run(bco_run(tmp_path, "atari", *atari), "atari", out)
    compare(out)
