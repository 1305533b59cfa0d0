import json
import os

import numpy as np
import pytest

from conftest import REPO, run_script

HOPPER = os.path.join(REPO, "demos", "Hopper-v5.npz")
TINY = ["--pre-steps", "2000", "--idm-steps", "1500", "--bc-steps", "300", "--eval-episodes", "2"]


def _bco(tmp_path, name, *args):
    result = run_script("bco.py", *args, "--run-name", name, cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    return json.loads((tmp_path / "runs" / name / "results.json").read_text())


def test_inverse_model_beats_chance_and_demo_actions_are_not_used(tmp_path):
    """MuJoCo: uniform random actions in [-1, 1] have variance 1/3 per dimension; the inverse model must
    do far better on held-out random transitions. Scrambling the demo file's actions changes nothing
    but the (marked) report of the model's error on them."""
    with np.load(HOPPER) as f:
        data = {k: f[k] for k in f.files}
    data["actions"] = np.random.default_rng(0).uniform(-1, 1, data["actions"].shape).astype(np.float32)
    np.savez(tmp_path / "scrambled.npz", **data)
    real = _bco(tmp_path, "real", "--env", "Hopper-v5", *TINY)
    scrambled = _bco(tmp_path, "scrambled", "--env", "Hopper-v5", "--demos", str(tmp_path / "scrambled.npz"), *TINY)
    (round_real,), (round_scrambled,) = real["inverse_model"], scrambled["inverse_model"]
    assert round_real["idm_heldout_mse"] < 0.1 < 1 / 3
    assert real["policy"] == scrambled["policy"] and round_real["bc_loss"] == round_scrambled["bc_loss"]
    assert round_real["idm_demo_mse"] != round_scrambled["idm_demo_mse"]
    assert real["algo"] == "bco" and real["num_demos"] == 9 and real["demos"]["best_distance"] == pytest.approx(3.97, abs=0.01)
    assert set(real["policy"]) >= {"episodes", "mean_return", "std_return", "mean_distance", "std_distance"}


def test_tiny_atari_run_with_a_post_demonstration_round(tiny_atari_demos, tmp_path):
    # 2 BC steps keep the policy near uniform, so that it presses FIRE and the evaluation game ends soon
    results = _bco(tmp_path, "atari", "--env", "BreakoutNoFrameskip-v4", "--demos", str(tiny_atari_demos),
                   "--pre-steps", "600", "--idm-steps", "60", "--bc-steps", "2", "--eval-episodes", "1",
                   "--alpha", "0.5", "--iterations", "1")
    assert results["algo"] == "bco" and results["num_demos"] == 3 and len(results["inverse_model"]) == 2
    assert results["total_timesteps"] == 900 and "best_episode" in results["policy"]
    assert 0 <= results["inverse_model"][0]["idm_demo_accuracy"] <= 1


@pytest.mark.parametrize("args, expected", [
    (["--demos", "nope.npz"], "demo file 'nope.npz' not found"),
    (["--env", "Hopper-v5", "--demos", os.path.join(REPO, "demos", "HalfCheetah-v5.npz")], "made for HalfCheetah-v5"),
    (["--env", "Hopper-v5", "--stage", "4"], "has no stage 4"),
    (["--env", "Walker3d-v9"], "unknown env"),
])
def test_bad_input_gives_one_clear_line(tmp_path, args, expected):
    result = run_script("bco.py", *args, "--run-name", "bad", cwd=tmp_path)
    assert result.returncode != 0
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: ") and expected in lines[0], result.stderr
    assert not (tmp_path / "runs").exists()
