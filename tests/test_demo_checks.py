"""A broken demo file, a renderer that cannot start, or a trajectory outside the file is refused in one line before any
work, by every script that reads demo files or renders, with no run folder left (the cases of docs/demos.md's formats)."""

import json
import os

import numpy as np
import pytest

from conftest import REPO, run_main, run_script

HOPPER = os.path.join(REPO, "demos", "Hopper-v5.npz")
BREAKOUT = os.path.join(REPO, "demos", "BreakoutNoFrameskip-v4.npz")
TINY = ["--reward-only", "--reward-steps", "1"]  # trex_mujoco: a run that would start at once


def hopper_with(tmp_path, name, **change):
    """The shipped Hopper file with arrays changed (None: the key removed)."""
    with np.load(HOPPER) as f:
        arrays = {k: f[k] for k in f.files}
    for key, value in change.items():
        arrays.pop(key) if value is None else arrays.__setitem__(key, value)
    np.savez(tmp_path / name, **arrays)
    return str(tmp_path / name)


def mujoco_cases(tmp_path):
    """case -> (file, the words the one line must hold), built as issue #56's table says."""
    with np.load(HOPPER) as f:
        ptr, ret = f["traj_ptr"], f["traj_return"]
    past_end, swapped = ptr.copy(), ptr.copy()
    past_end[-1] += 500
    swapped[[3, 4]] = swapped[[4, 3]]
    n = int(ptr[-1])
    return {
        "last_pointer_past_the_end": (hopper_with(tmp_path, "a.npz", traj_ptr=past_end), f"traj_ptr must run from 0 to {n}"),
        "pointers_not_increasing": (
            hopper_with(tmp_path, "b.npz", traj_ptr=swapped),
            f"traj_ptr must increase, but entry 4 ({ptr[3]}) is not above entry 3 ({ptr[4]})",
        ),
        "a_return_missing": (hopper_with(tmp_path, "c.npz", traj_return=ret[:-1]), "traj_return is float64 (40,), expected"),
        "integer_observations": (hopper_with(tmp_path, "d.npz", obs=np.zeros((n, 11), np.int64)), "obs is int64"),
        "missing_key": (hopper_with(tmp_path, "e.npz", x_position=None), "missing x_position"),
        "missing_meta": (hopper_with(tmp_path, "f.npz", meta=None), "meta"),
        "meta_without_env": (
            hopper_with(tmp_path, "g.npz", meta=np.asarray(json.dumps({"seed": 1}))),
            "no meta with an env_id",
        ),
    }


def assert_one_line(result, expected, tmp_path):
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert result.returncode == 1, result.stderr
    assert len(lines) == 1 and lines[0].startswith("error: ") and expected in lines[0], result.stderr
    assert not (tmp_path / "runs").exists() and not (tmp_path / "videos").exists()


@pytest.mark.parametrize(
    "case",
    [
        "last_pointer_past_the_end",
        "pointers_not_increasing",
        "a_return_missing",
        "integer_observations",
        "missing_key",
        "missing_meta",
        "meta_without_env",
    ],
)
@pytest.mark.parametrize("script", ["trex_mujoco.py", "bco.py", "gail.py", "enjoy.py", "label_demos.py"])
def test_a_broken_mujoco_demo_file_is_refused_in_one_line(script, case, tmp_path):
    path, expected = mujoco_cases(tmp_path)[case]
    tool = script in ("enjoy.py", "label_demos.py")  # no --env: they read it from the file
    env = [] if tool else ["--env", "Hopper-v5", "--run-name", "bad"]
    extra = {"trex_mujoco.py": TINY, "bco.py": ["--iterations", "0"], "gail.py": ["--total-timesteps", "2048"]}
    result = run_main(script, *env, "--demos", path, *extra.get(script, []), cwd=tmp_path)
    assert_one_line(result, expected, tmp_path)
    assert not list(tmp_path.glob("*.clips"))
    if not tool:
        assert path in result.stderr.splitlines()[-1] and "gen_demos_ppo.py" in result.stderr


def atari_cases(tmp_path):
    """case -> (file, expected words): the shipped Breakout file broken, and a frames-form file without meta."""
    with np.load(BREAKOUT) as f:
        arrays = {k: f[k] for k in f.files}
    past_end, swapped = arrays["episode_ptr"].copy(), arrays["episode_ptr"].copy()
    past_end[-1] += 500
    swapped[[3, 4]] = swapped[[4, 3]]
    frames = {"frames": np.zeros((30, 84, 84), np.uint8), "episode_ptr": np.array([0, 10, 30])}
    frames |= {"episode_return": np.array([1.0, 2.0]), "episode_name": np.array(["a", "b"])}
    cases = {
        "past_the_end": ({**arrays, "episode_ptr": past_end}, "episode_ptr must run from 0 to"),
        "not_increasing": ({**arrays, "episode_ptr": swapped}, "episode_ptr must increase"),
        "a_seed_missing": ({**arrays, "episode_seed": arrays["episode_seed"][:-1]}, "episode_seed is int64 (62,)"),
        "frames_without_meta": (frames, "has no meta with an env_id"),
    }
    for case, (data, _) in cases.items():
        np.savez(tmp_path / f"{case}.npz", **data)
    return {case: (str(tmp_path / f"{case}.npz"), expected) for case, (_, expected) in cases.items()}


@pytest.mark.parametrize(
    "script, case",
    [
        (script, case)
        for script in ("trex_atari.py", "bco.py", "gail.py", "enjoy.py", "label_demos.py")
        for case in ("past_the_end", "not_increasing", "a_seed_missing", "frames_without_meta")
        if (script, case) != ("gail.py", "frames_without_meta")  # gail.py refuses any frames form: it needs the actions
    ],
)
def test_a_broken_atari_demo_file_is_refused_in_one_line(script, case, tmp_path):
    path, expected = atari_cases(tmp_path)[case]
    env = [] if script in ("enjoy.py", "label_demos.py") else ["--env", "BreakoutNoFrameskip-v4", "--run-name", "bad"]
    result = run_main(script, *env, "--demos", path, cwd=tmp_path)
    assert_one_line(result, expected, tmp_path)
    assert "None" not in result.stderr  # no "was made for None; pass --env None"


def test_every_shipped_demo_file_passes_the_structure_checks():
    import trex_atari as ta
    import trex_mujoco as tm

    for name in sorted(os.listdir(os.path.join(REPO, "demos"))):
        if name.endswith(".npz") and not name.endswith(".frames.npz"):
            with np.load(os.path.join(REPO, "demos", name)) as f:
                data = {k: f[k] for k in f.files}
            check = ta.atari_demo_problem if "NoFrameskip" in name else tm.mujoco_demo_problem
            assert check(data) is None, name


@pytest.mark.parametrize(
    "script, args, gl",
    [  # glfw in every script; OSMesa's failure (another exception) in one
        ("trex_mujoco.py", ["--env", "Hopper-v5", *TINY], "glfw"),
        ("trex_mujoco.py", ["--env", "Hopper-v5", *TINY], "osmesa"),
        ("bco.py", ["--env", "Hopper-v5", "--iterations", "0"], "glfw"),
        ("gail.py", ["--env", "Hopper-v5", "--total-timesteps", "2048"], "glfw"),
        ("gen_demos_ppo.py", ["--env", "Hopper-v5", "--out", "d.npz"], "glfw"),
        ("enjoy.py", ["--demos", HOPPER], "glfw"),
    ],
)
def test_a_renderer_that_cannot_start_stops_the_run_before_any_work(script, args, gl, tmp_path):
    """MUJOCO_GL=glfw without a display, or osmesa without OSMesa: one line naming MUJOCO_GL, before training."""
    env = {k: v for k, v in os.environ.items() if k != "DISPLAY"} | {"MUJOCO_GL": gl}
    video = [] if script == "enjoy.py" else ["--capture-video", "--run-name", "v"]
    result = run_script(script, *args, *video, cwd=tmp_path, env=env)
    assert_one_line(result, "cannot render a frame", tmp_path)
    assert f"with MUJOCO_GL={gl}; without a display, set MUJOCO_GL=egl" in result.stderr
    assert not (tmp_path / "d.npz").exists()


@pytest.mark.parametrize(
    "demos, trajectory, expected",
    [
        (os.path.join(REPO, "demos", "HalfCheetah-v5.npz"), "999", "--trajectory 999 is outside the file's 51 trajectories"),
        (HOPPER, "-42", "--trajectory -42 is outside the file's 41 trajectories; pass 0..40, or -41..-1"),
        (BREAKOUT, "63", "--trajectory 63 is outside the file's 63 trajectories; pass 0..62"),
    ],
)
def test_enjoy_refuses_a_trajectory_outside_the_file(demos, trajectory, expected, tmp_path):
    result = run_main("enjoy.py", "--demos", demos, "--trajectory", trajectory, cwd=tmp_path)
    assert_one_line(result, expected, tmp_path)
