import contextlib
import importlib
import io
import os
import shutil
import subprocess
import sys

import pytest

# The Atari scripts set this before numpy loads, since the frame resize is a matmul whose rounding follows the number of
# OpenBLAS threads (a few pixels in a game differ with two). Tests that replay demos in this process must match them.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def run_script(script, *args, cwd, env=None):
    """Run one of the repository's scripts as a user would; returns the CompletedProcess."""
    return subprocess.run(
        [sys.executable, os.path.join(REPO, script), *args], cwd=cwd, capture_output=True, text=True, timeout=300, env=env
    )


class _Utf8StringIO(io.StringIO):
    encoding = "utf-8"  # as a pipe's: tyro's help then draws its boxes as it does for run_script


def run_main(script, *args, cwd):
    """Run a script's main() in this process, as `python <script> args` in cwd would run it: its exit status, stdout and
    stderr as a CompletedProcess. No interpreter start-up and no imports, so a fraction of run_script's time: for checks
    that end before any work (bad input, --help)."""
    module = importlib.import_module(os.path.basename(script).removesuffix(".py"))
    out, err, code = _Utf8StringIO(), _Utf8StringIO(), 0
    argv, old_cwd = sys.argv, os.getcwd()
    sys.argv = [os.path.join(REPO, script), *args]
    os.chdir(cwd)
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            module.main()
    except SystemExit as e:  # sys.exit("message") prints the message and exits with status 1, as Python does
        code = e.code if isinstance(e.code, int) else int(e.code is not None)
        err.write("" if isinstance(e.code, int) or e.code is None else f"{e.code}\n")
    finally:
        sys.argv = argv
        os.chdir(old_cwd)
    return subprocess.CompletedProcess([script, *args], code, out.getvalue(), err.getvalue())


@pytest.fixture(scope="session")
def tiny_demo_file(tmp_path_factory):
    """A small HalfCheetah demo file made by gen_demos_ppo.py itself (12 checkpoints, short PPO)."""
    workdir = tmp_path_factory.mktemp("gen")
    path = workdir / "tiny.npz"
    result = run_script(
        "gen_demos_ppo.py",
        "--env",
        "HalfCheetah-v5",
        "--checkpoint-every",
        "1",
        "--num-checkpoints",
        "12",
        "--num-steps",
        "256",
        "--num-minibatches",
        "4",
        "--out",
        str(path),
        cwd=workdir,
    )
    assert result.returncode == 0, result.stderr
    return path


@pytest.fixture(scope="session")
def tiny_atari_demos(tmp_path_factory):
    """A small Breakout demo file (replay form) made by gen_demos_ppo.py: 3 demos, 2 extrapolation games."""
    workdir = tmp_path_factory.mktemp("gen_atari")
    path = workdir / "breakout.npz"
    result = run_script(
        "gen_demos_ppo.py",
        "--env",
        "BreakoutNoFrameskip-v4",
        "--demo-updates",
        "1",
        "2",
        "3",
        "--extrapolation-updates",
        "4",
        "--extrapolation-episodes",
        "2",
        "--num-envs",
        "2",
        "--num-steps",
        "32",
        "--out",
        str(path),
        cwd=workdir,
    )
    assert result.returncode == 0, result.stderr
    return path


# Tiny runs that an end-to-end test and a golden-file test (tests/test_unchanged_*.py) both read, and neither changes:
# each runs once per session.
def _run_once(tmp_path_factory, script, name, *args):
    cwd = tmp_path_factory.mktemp(name)
    result = run_script(script, *args, "--run-name", name, cwd=cwd, env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert result.returncode == 0, result.stderr
    return cwd / "runs" / name


@pytest.fixture(scope="session")
def tiny_trex_atari_run(tmp_path_factory, tiny_atari_demos):
    """trex_atari.py on the tiny Breakout demos: 40 pairs, 40 reward steps, one PPO update of 2 envs x 128 steps, one
    evaluation game; returns the run folder."""
    args = ["--demos", str(tiny_atari_demos), "--num-envs", "2", "--eval-episodes", "1", "--total-timesteps", "256"]
    args += ["--num-steps", "128", "--num-pairs", "40", "--num-val-pairs", "20", "--reward-steps", "40"]
    return _run_once(tmp_path_factory, "trex_atari.py", "tiny", *args)


@pytest.fixture(scope="session")
def tiny_bco_atari_run(tmp_path_factory, tiny_atari_demos):
    """bco.py on the tiny Breakout demos with one BCO(0.5) round; 2 BC steps keep the policy near uniform, so that it
    presses FIRE and the evaluation game ends soon. Returns the run folder."""
    args = ["--env", "BreakoutNoFrameskip-v4", "--demos", str(tiny_atari_demos), "--pre-steps", "600", "--idm-steps", "60"]
    args += ["--bc-steps", "2", "--eval-episodes", "1", "--alpha", "0.5", "--iterations", "1"]
    return _run_once(tmp_path_factory, "bco.py", "atari", *args)


@pytest.fixture(scope="session")
def tiny_gail_atari_run(tmp_path_factory, tiny_atari_demos):
    """gail.py on 2 games of one checkpoint of the tiny demos' PPO (gen_demos_ppo.py --rollout-from), one PPO update of
    2 envs x 128 steps; returns (the demo file, the run folder)."""
    work = tmp_path_factory.mktemp("gail_demos")
    checkpoint = tiny_atari_demos.parent / "runs" / "gen_demos__BreakoutNoFrameskip-v4__1" / "checkpoints" / "update_00003.pt"
    made = run_script(
        "gen_demos_ppo.py",
        *("--env", "BreakoutNoFrameskip-v4", "--rollout-from", str(checkpoint), "--rollout-episodes", "2"),
        *("--out", str(work / "gail.npz")),
        cwd=work,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
    )
    assert made.returncode == 0, made.stderr
    args = ["--env", "BreakoutNoFrameskip-v4", "--demos", str(work / "gail.npz"), "--total-timesteps", "256"]
    args += ["--num-envs", "2", "--num-steps", "128", "--disc-warmup", "3", "--eval-episodes", "1"]
    return work / "gail.npz", _run_once(tmp_path_factory, "gail.py", "atari", *args)


def _run_then_resume(tmp_path_factory, script, name, first, resumed):
    """The run `script first` (its --run-name is name), a copy of its folder and of the demo files it wrote, then the
    run `script resumed` (a --resume of it). Returns (work folder, the copy of the first run's folder, the resumed run's
    folder, the resumed run's stdout)."""
    work = tmp_path_factory.mktemp(name)
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    result = run_script(script, *first, cwd=work, env=env)
    assert result.returncode == 0, result.stderr
    shutil.copytree(work / "runs" / name, work / "first")
    for demo_file in work.glob("*.npz"):
        shutil.copy(demo_file, work / f"first_{demo_file.name}")
    result = run_script(script, *resumed, cwd=work, env=env)
    assert result.returncode == 0, result.stderr
    return work, work / "first", work / "runs" / name, result.stdout


@pytest.fixture(scope="session")
def tiny_gail_mujoco_runs(tmp_path_factory):
    """gail.py on Hopper-v5 for 4 PPO iterations of 512 steps, then --resume to 6; returns _run_then_resume's tuple."""
    tiny = ["--env", "Hopper-v5", "--num-steps", "512", "--disc-warmup", "10", "--eval-episodes", "2"]
    first = [*tiny, "--total-timesteps", "2048", "--run-name", "mujoco"]
    resumed = [*tiny, "--total-timesteps", "3072", "--resume", "--run-name", "mujoco"]
    return _run_then_resume(tmp_path_factory, "gail.py", "mujoco", first, resumed)


@pytest.fixture(scope="session")
def tiny_gen_demos_mujoco_runs(tmp_path_factory):
    """gen_demos_ppo.py on Hopper-v5 (256-step updates), demos at updates 1, 2, 4 into m.npz, then --resume to 6; returns
    _run_then_resume's tuple (the first run's demo file is copied as first_m.npz)."""
    tiny = ["--env", "Hopper-v5", "--num-steps", "256", "--num-minibatches", "4", "--min-demo-steps", "100"]
    tiny += ["--checkpoint-every", "2", "--run-name", "m", "--out", "m.npz"]
    first, resumed = [*tiny, "--num-checkpoints", "2"], [*tiny, "--num-checkpoints", "3", "--resume"]
    return _run_then_resume(tmp_path_factory, "gen_demos_ppo.py", "m", first, resumed)
