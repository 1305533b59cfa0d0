import os

import numpy as np
import pytest
from PIL import Image

import trex_mujoco as tm
from conftest import REPO, run_main

HOPPER_DEMOS = os.path.join(REPO, "demos", "Hopper-v5.npz")


@pytest.fixture
def hopper_policy(tmp_path):
    """An untrained Hopper policy saved as trex_mujoco.py saves one (it falls within tens of steps)."""
    path = tmp_path / "runs" / "untrained" / "policy.pt"
    path.parent.mkdir(parents=True)
    tm.save_policy(str(path), tm.Agent(11, 3), tm.RunningMeanStd((11,)), "Hopper-v5")
    return path


def test_strip_has_a_captioned_row_per_clip_and_the_animation_a_frame_per_step(tmp_path, hopper_policy):
    size = ["--width", "64", "--height", "48", "--strip-frames", "3", "--max-steps", "9"]
    args = ["--policy", str(hopper_policy), "--demos", HOPPER_DEMOS, "--trajectory", "8", *size]
    result = run_main("enjoy.py", *args, "--out", "both.webp", "--strip", "both.png", cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    bar = 10 + 8  # the caption bar: font size 10 at this width, 4 px above and below
    strip = Image.open(tmp_path / "both.png")
    assert strip.size == (3 * 64, 2 * (bar + 48))  # demo above policy, 3 frames each
    pixels = np.asarray(strip.convert("RGB"))
    assert pixels[: bar - 4].min() < 128 and pixels[bar:].std() > 10  # a caption in black, then a drawn scene
    animation = Image.open(tmp_path / "both.webp")
    assert animation.size == (2 * 64, bar + 48)  # demo beside policy
    # the demo's first 10 states (9 steps); Hopper renders at 125 frames/s, kept every 3rd frame (<= 50/s)
    assert animation.n_frames == len(range(0, 10, 3))


def test_a_demo_alone_draws_its_states_and_differs_by_trajectory(tmp_path):
    size = ["--width", "64", "--height", "48", "--strip-frames", "2", "--max-steps", "30"]
    for k in ("0", "-1"):
        result = run_main("enjoy.py", "--demos", HOPPER_DEMOS, "--trajectory", k, *size, "--strip", f"{k}.png", cwd=tmp_path)
        assert result.returncode == 0, result.stderr
        assert Image.open(tmp_path / f"{k}.png").size == (2 * 64, 18 + 48)
        assert (tmp_path / "videos" / "Hopper-v5.webp").stat().st_size > 0
    worst, best = (np.asarray(Image.open(tmp_path / f"{k}.png").convert("RGB")) for k in ("0", "-1"))
    assert np.abs(worst.astype(int) - best).mean() > 1  # other states, another picture


@pytest.mark.parametrize("case", ["nothing", "missing", "mixed_envs", "not_a_policy"])
def test_bad_input_gives_one_clear_line(case, tmp_path, hopper_policy):
    (tmp_path / "notes.pt").write_text("not a policy\n")
    args, expected = {
        "nothing": ([], "nothing to draw"),
        "missing": (["--policy", "nope.pt"], "'nope.pt' not found"),
        "mixed_envs": (
            ["--policy", str(hopper_policy), "--demos", os.path.join(REPO, "demos", "HalfCheetah-v5.npz")],
            "different envs: HalfCheetah-v5, Hopper-v5",
        ),
        "not_a_policy": (["--policy", "notes.pt"], "cannot read 'notes.pt' as a saved policy"),
    }[case]
    result = run_main("enjoy.py", *args, cwd=tmp_path)
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert result.returncode == 1 and len(lines) == 1 and lines[0].startswith("error: ") and expected in lines[0], lines
    assert not (tmp_path / "videos").exists()


def test_an_atari_policy_beside_a_replayed_demo_game(tmp_path):
    from types import SimpleNamespace

    import gymnasium as gym
    import torch

    import trex_atari as ta

    path = tmp_path / "runs" / "untrained" / "policy.pt"
    path.parent.mkdir(parents=True)
    agent = ta.Agent(SimpleNamespace(single_action_space=gym.spaces.Discrete(4)))
    torch.save({"env": "BreakoutNoFrameskip-v4", "agent": agent.state_dict(), "obs_rms": None}, path)
    demos = os.path.join(REPO, "demos", "BreakoutNoFrameskip-v4.npz")
    args = ["--policy", str(path), "--demos", demos, "--trajectory", "11", "--max-steps", "4", "--strip-frames", "2"]
    result = run_main("enjoy.py", *args, "--strip", "atari.png", cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    assert Image.open(tmp_path / "atari.png").size == (2 * 160, 2 * (18 + 210))  # the colour screen, demo above policy
    assert Image.open(tmp_path / "videos" / "untrained.webp").size == (2 * 160, 18 + 210)
