"""Guards gen_demos_ppo.py's behaviour on fixed-seed tiny runs against tests/golden/gen_demos.json, recorded from the
code before a refactor: the arrays of every demo file it writes (MuJoCo, MuJoCo resumed, Atari, Atari resumed,
--rollout-from, --agc-dir), their meta (without the command line), the PPO losses and other TensorBoard scalars
(not SPS), and the weights of the saved policies.

GOLDEN_RECORD writes the golden file instead of comparing. GOLDEN_EXACT=1 compares exactly, and also the sha256 of
every array (byte-identical demo files); otherwise as tests/golden_files.py's check_golden."""

import hashlib
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest
import torch
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from conftest import REPO
from golden_files import check_golden, load_golden, record_golden

GOLDEN = os.path.join(REPO, "tests", "golden", "gen_demos.json")
ATARI = ["--env", "BreakoutNoFrameskip-v4", "--demo-updates", "1", "2", "--extrapolation-episodes", "2"]
ATARI += ["--num-envs", "2", "--num-steps", "32", "--save-every", "1", "--run-name", "a", "--out", "a.npz"]


def run(cwd, *args):
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    result = subprocess.run(
        [sys.executable, os.path.join(REPO, "gen_demos_ppo.py"), *args],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 0, result.stderr


def sha256(array):
    return hashlib.sha256(f"{array.dtype.str}{array.shape}".encode() + np.ascontiguousarray(array).tobytes()).hexdigest()


def collect_npz(path, name, values, hashes, big=("frames",)):
    with np.load(path, allow_pickle=False) as f:
        values[f"{name}/keys"] = list(f.files)
        for key in f.files:
            array = f[key]
            if key == "meta":  # the command holds the script's path: the tree it ran in is left out
                array = np.asarray(str(array).replace(os.path.join(REPO, ""), ""))
                values[f"{name}/meta"] = str(array)
            hashes[f"{name}/{key}"] = sha256(array)
            if key == "meta":
                continue
            if array.dtype.kind == "U":
                values[f"{name}/{key}"] = array.tolist()
            elif key in big:
                flat = array.reshape(len(array), -1).astype(np.float64)
                values[f"{name}/{key}/row_sum"] = flat.sum(1).tolist()
                values[f"{name}/{key}/row_weighted"] = (flat * np.arange(1, flat.shape[1] + 1)).sum(1).tolist()
            else:
                values[f"{name}/{key}"] = array.astype(np.float64).ravel().tolist()


def collect_run(run_dir, name, values, hashes):
    events = EventAccumulator(str(run_dir), size_guidance={"scalars": 0})
    events.Reload()
    for tag in events.Tags()["scalars"]:
        if tag != "charts/SPS":
            scalars = events.Scalars(tag)
            values[f"{name}/tb/{tag}"] = [e.value for e in scalars]
            values[f"{name}/tb/{tag}/step"] = [float(e.step) for e in scalars]
    paths = [os.path.join(run_dir, "checkpoint.pt")]
    paths += sorted(os.path.join(run_dir, "checkpoints", p) for p in os.listdir(os.path.join(run_dir, "checkpoints")))
    for path in paths:
        state = torch.load(path, map_location="cpu", weights_only=False)
        label = f"{name}/{os.path.basename(path)}"
        values[f"{label}/update"] = [float(state["update"]), float(state["global_step"])]
        for key, tensor in state["agent"].items():
            weights = tensor.double().numpy()  # numpy's sums: the same whatever torch's thread count
            values[f"{label}/agent/{key}"] = [float(weights.sum()), float(np.abs(weights).sum())]
            hashes[f"{label}/agent/{key}"] = sha256(tensor.numpy())


def agc_dataset(root, frames=10):
    """A tiny dataset in the Atari Grand Challenge layout (trajectories/pinball/<id>.txt, screens/pinball/<id>/<n>.png):
    13 game-over trajectories (one repeats a score) and one without a game over."""
    from PIL import Image

    rng = np.random.default_rng(0)
    scores = {i: (10.0 * i, True) for i in range(1, 13)}
    scores.update({13: (5.0, False), 14: (30.0, True)})
    for traj_id, (score, terminal) in scores.items():
        os.makedirs(os.path.join(root, "trajectories", "pinball"), exist_ok=True)
        rows = [f"{n},0,{score if n == frames - 1 else 0},{terminal and n == frames - 1},0" for n in range(frames)]
        with open(os.path.join(root, "trajectories", "pinball", f"{traj_id}.txt"), "w") as f:
            f.write("id: x\nframe,reward,score,terminal,action\n" + "\n".join(rows) + "\n")
        screens = os.path.join(root, "screens", "pinball", str(traj_id))
        os.makedirs(screens)
        for n in range(frames):
            Image.fromarray(rng.integers(0, 256, (210, 160, 3), dtype=np.uint8)).save(os.path.join(screens, f"{n}.png"))


@pytest.fixture(scope="module")
def outputs(tmp_path_factory, tiny_gen_demos_mujoco_runs):
    work = str(tmp_path_factory.mktemp("unchanged_gen_demos"))
    values, hashes = {}, {}
    mujoco_work, first, resumed, _ = tiny_gen_demos_mujoco_runs  # updates 1, 2, 4, then --resume to 5, 6 (conftest.py)
    collect_npz(os.path.join(mujoco_work, "first_m.npz"), "mujoco", values, hashes)
    collect_run(str(first), "mujoco", values, hashes)
    collect_npz(os.path.join(mujoco_work, "m.npz"), "mujoco_resumed", values, hashes)
    collect_run(str(resumed), "mujoco_resumed", values, hashes)
    run(work, *ATARI, "--extrapolation-updates", "3")
    collect_npz(os.path.join(work, "a.npz"), "atari", values, hashes)
    shutil.copytree(os.path.join(work, "runs", "a"), os.path.join(work, "a_first"))
    collect_run(os.path.join(work, "a_first"), "atari", values, hashes)
    run(work, *ATARI, "--extrapolation-updates", "3", "4", "--resume")  # update 4
    collect_npz(os.path.join(work, "a.npz"), "atari_resumed", values, hashes)
    collect_run(os.path.join(work, "runs", "a"), "atari_resumed", values, hashes)
    checkpoint = os.path.join("a_first", "checkpoints", "update_00002.pt")
    run(work, "--env", "BreakoutNoFrameskip-v4", "--rollout-from", checkpoint, "--rollout-episodes", "2", "--out", "g.npz")
    collect_npz(os.path.join(work, "g.npz"), "rollout_from", values, hashes)
    agc_dataset(os.path.join(work, "agc"))
    run(work, "--env", "VideoPinballNoFrameskip-v4", "--agc-dir", "agc", "--out", "h.npz")
    collect_npz(os.path.join(work, "h.npz"), "agc", values, hashes)
    return values, hashes


def test_outputs_match_the_golden_file(outputs):
    values, hashes = outputs
    if record_golden({"values": values, "sha256": hashes}, GOLDEN):
        pytest.skip(f"recorded the golden runs of {GOLDEN}")
    golden, same_cpu = load_golden(GOLDEN)
    assert sorted(values) == sorted(golden["values"])
    texts = [k for k, v in golden["values"].items() if isinstance(v, str) or (v and isinstance(v[0], str))]
    assert [k for k in texts if values[k] != golden["values"][k]] == []
    numbers = {k: v for k, v in golden["values"].items() if k not in texts}
    check_golden({k: values[k] for k in numbers}, numbers, same_cpu)
    if os.environ.get("GOLDEN_EXACT") == "1":
        assert [name for name in golden["sha256"] if hashes.get(name) != golden["sha256"][name]] == []
