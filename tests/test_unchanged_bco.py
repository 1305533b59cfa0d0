"""Guards bco.py's behaviour across refactors: tiny fixed-seed runs (MuJoCo and Atari, each with one BCO(alpha)
round after the demonstrations) must give the numbers recorded in tests/golden/bco.json from the code before the
refactor: the loaded demo arrays, the inverse model and policy weights, every TensorBoard scalar, and every number
of results.json but the times.

GOLDEN_RECORD=1 writes the golden file instead; GOLDEN_EXACT=1 asks for exact equality."""

import json
import os

import torch

import bco
from conftest import REPO
from golden_files import compare_golden, flat_numbers, script_run, stats, tb_scalars

GOLDEN = os.path.join(REPO, "tests", "golden", "bco.json")
HOPPER = os.path.join(REPO, "demos", "Hopper-v5.npz")


def collect_run(run_dir, name, out):
    flat_numbers(json.loads(open(os.path.join(run_dir, "results.json")).read()), f"{name}.results", out)
    state = torch.load(os.path.join(run_dir, "policy.pt"), weights_only=False)
    for part in ("agent", "idm", "obs_rms"):
        for k, v in (state.get(part) or {}).items():
            out[f"{name}.policy.{part}.{k}"] = stats(v.numpy() if torch.is_tensor(v) else v)
    tb_scalars(run_dir, name, out)


def demo_numbers(demo, info):
    obs = demo.obs.reshape(len(demo.obs), -1).sum(1)
    actions = [] if demo.actions is None else demo.actions
    return stats(obs) + stats(demo.now) + stats(demo.first) + stats(actions) + [info[k] for k in sorted(info)]


def test_bco_outputs_are_unchanged(tiny_atari_demos, tiny_bco_atari_run, tmp_path, monkeypatch):
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    out = {}
    out["demos.hopper"] = demo_numbers(*bco.load_mujoco_demo(HOPPER, "Hopper-v5", 2))
    out["demos.atari"] = demo_numbers(*bco.load_atari_demos(str(tiny_atari_demos), "BreakoutNoFrameskip-v4"))

    mujoco = ["--env", "Hopper-v5", "--stage", "2", "--pre-steps", "2000", "--idm-steps", "1500", "--bc-steps", "300"]
    mujoco += ["--eval-episodes", "2", "--alpha", "0.5", "--iterations", "1", "--batch-size", "32"]
    collect_run(script_run("bco.py", tmp_path, "mujoco", *mujoco), "mujoco", out)
    collect_run(str(tiny_bco_atari_run), "atari", out)  # one BCO(0.5) round on tiny_atari_demos (conftest.py)
    compare_golden(out, GOLDEN)
