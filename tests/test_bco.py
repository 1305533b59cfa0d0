import json
import os
import re

import numpy as np
import pytest
import torch

import bco
from conftest import REPO, run_main, run_script

HOPPER = os.path.join(REPO, "demos", "Hopper-v5.npz")
BREAKOUT_GAIL = os.path.join(REPO, "demos", "BreakoutNoFrameskip-v4_gail.npz")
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
    assert real["algo"] == "bco" and real["num_demos"] == 9 and real["demos"]["best_distance"] == pytest.approx(3.37, abs=0.01)
    assert set(real["policy"]) >= {"episodes", "mean_return", "std_return", "mean_distance", "std_distance"}
    assert real["policy"]["episodes"] == 2 and len(real["policy"]["distances"]) == 2
    assert real["args"]["demos"] == HOPPER  # the shipped demo file is the default
    policy = torch.load(tmp_path / "runs" / "real" / "policy.pt", weights_only=False)
    assert set(policy) == {"env", "agent", "obs_rms", "idm"} and policy["env"] == "Hopper-v5"
    assert policy["obs_rms"]["mean"].shape == policy["obs_rms"]["std"].shape == (11,)
    assert policy["agent"]["net.4.weight"].shape == (2 * 3, 256)  # mean and log-std of Hopper's 3 actions


def test_tiny_atari_run_with_a_post_demonstration_round(tiny_bco_atari_run):
    results = json.loads((tiny_bco_atari_run / "results.json").read_text())
    assert results["algo"] == "bco" and results["num_demos"] == 3 and len(results["inverse_model"]) == 2
    assert results["total_timesteps"] == 900 and "best_episode" in results["policy"]
    assert results["policy"]["episodes"] == 1 and len(results["policy"]["returns"]) == 1
    assert all("idm_demo_accuracy" in r and "idm_heldout_accuracy" in r for r in results["inverse_model"])
    policy = torch.load(tiny_bco_atari_run / "policy.pt", weights_only=False)
    assert set(policy) == {"env", "agent", "obs_rms", "idm"} and policy["obs_rms"] is None


def test_capture_video_saves_the_first_evaluation_episode(tmp_path, monkeypatch):
    """--capture-video, headless (no DISPLAY): videos/<run>/eval-episode-0.webp holds the reset frame and one per step of
    the evaluation episode, every 3rd of them (Hopper renders at 125 fps); a policy of 1 BC step falls in tens of steps.
    The progress lines tell the time elapsed and left."""
    from PIL import Image

    monkeypatch.delenv("DISPLAY", raising=False)
    steps, saved, make, save = [], [], bco.make_mujoco_env, bco.save_video

    def counted(env_id, render_mode=None):  # the env that renders, the evaluation's, counts its steps
        env = make(env_id, render_mode)()
        if render_mode:
            step = env.step
            env.step = lambda action: (steps.append(action), step(action))[1]
        return lambda: env

    monkeypatch.setattr(bco, "make_mujoco_env", counted)
    monkeypatch.setattr(bco, "save_video", lambda p, frames, fps: (saved.append((len(frames), fps)), save(p, frames, fps)))
    tiny = ["--pre-steps", "10", "--idm-steps", "1", "--bc-steps", "1", "--eval-episodes", "1"]
    result = run_main("bco.py", "--env", "Hopper-v5", *tiny, "--capture-video", "--run-name", "v", cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    video = tmp_path / "videos" / "v" / "eval-episode-0.webp"
    assert steps and saved == [(len(steps) + 1, 125)]
    assert video.stat().st_size > 0 and Image.open(video).n_frames == len(range(0, len(steps) + 1, 3))
    assert re.search(r"bc_round0 step +1/1 loss \S+ \| elapsed \d+:\d\d:\d\d, left 0:00:00\n", result.stdout), result.stdout


@pytest.mark.parametrize("env, episodes", [("Hopper-v5", "5"), ("BreakoutNoFrameskip-v4", "30")])
def test_help_shows_the_env_defaults(env, episodes, tmp_path, monkeypatch):
    monkeypatch.setenv("COLUMNS", "400")
    result = run_main("bco.py", "--env", env, "--help", cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    # tyro puts each option's help on the line below it once an option is long (--capture-video, --no-capture-video)
    text = " ".join(line.strip("│ ") for line in result.stdout.splitlines())
    assert re.search(rf"--eval-episodes INT .*?\(default: {episodes}\) --run-name", text), text
    assert f"(default: {os.path.join(REPO, 'demos', f'{env}.npz')}) --seed INT" in text


@pytest.mark.parametrize(
    "args, expected",
    [
        (["--demos", "nope.npz"], "demo file 'nope.npz' not found"),
        (["--env", "Hopper-v5", "--demos", os.path.join(REPO, "demos", "HalfCheetah-v5.npz")], "made for HalfCheetah-v5"),
        (["--env", "Hopper-v5", "--stage", "4"], "has no stage 4"),
        (["--env", "Walker3d-v9"], "unknown env"),
        (["--env", "Hopper-v5", "--eval-episodes", "0"], "--eval-episodes must be at least 1"),
        (["--pre-steps", "5"], "--pre-steps must be at least 10, not 5"),
        (["--idm-steps", "-5"], "--idm-steps must be at least 1, not -5"),
        (["--bc-steps", "0"], "--bc-steps must be at least 1"),
        (["--batch-size", "0"], "--batch-size must be at least 1"),
        (["--iterations", "-1"], "--iterations must be at least 0"),
        (["--iterations", "2"], "gives no policy steps per round"),  # --alpha 0
        (["--iterations", "1", "--alpha", "-0.5"], "gives no policy steps"),
        (["--demos", "TEXT"], "is not a demo file (not an .npz archive)"),
        (["--env", "Hopper-v5", "--demos", "NAN"], "demo file 'bad.npz' has non-finite values (NaN or inf) in obs;"),
        (["--env", "BreakoutNoFrameskip-v4", "--demos", "INF"], "has non-finite values (NaN or inf) in episode_return"),
    ],
)
def test_bad_input_gives_one_clear_line(tmp_path, args, expected):
    (tmp_path / "notes.txt").write_text("a text file, not a demo file\n")
    args = [str(tmp_path / "notes.txt") if a == "TEXT" else a for a in args]
    if "NAN" in args or "INF" in args:  # the shipped demos with one NaN observation, or one infinite score
        path, key, value = (HOPPER, "obs", np.nan) if "NAN" in args else (BREAKOUT_GAIL, "episode_return", np.inf)
        with np.load(path) as f:
            data = {k: f[k] for k in f.files}
        data[key].flat[7] = value
        np.savez(tmp_path / "bad.npz", **data)
        args = ["bad.npz" if a in ("NAN", "INF") else a for a in args]
    result = run_main("bco.py", *args, "--run-name", "bad", cwd=tmp_path)
    assert result.returncode == 1
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: ") and expected in lines[0], result.stderr
    assert not (tmp_path / "runs").exists()
