import contextlib
import importlib
import io
import os
import subprocess
import sys

import pytest

# The Atari scripts set this before numpy loads, since the frame resize is a matmul whose rounding follows the number of
# OpenBLAS threads (a few pixels in a game differ with two). Tests that replay demos in this process must match them.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def run_script(script, *args, cwd):
    """Run one of the repository's scripts as a user would; returns the CompletedProcess."""
    return subprocess.run(
        [sys.executable, os.path.join(REPO, script), *args], cwd=cwd, capture_output=True, text=True, timeout=300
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
