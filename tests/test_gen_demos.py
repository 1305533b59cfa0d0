import json

import numpy as np

from conftest import run_script

TINY_PPO = ["--env", "Hopper-v5", "--num-steps", "256", "--num-minibatches", "4", "--min-demo-steps", "300"]


def test_demo_file_layout(tiny_demo_file):
    with np.load(tiny_demo_file, allow_pickle=False) as f:
        meta = json.loads(str(f["meta"]))
        traj_ptr, ep_ptr = f["traj_ptr"], f["episode_ptr"]
        assert meta["env_id"] == "HalfCheetah-v5" and meta["seed"] == 1 and "--num-checkpoints 12" in meta["command"]
        assert set(meta["versions"]) >= {"numpy", "torch", "gymnasium", "mujoco"}
        assert f["traj_checkpoint"].tolist() == list(range(1, 13))
        assert f["obs"].shape == (traj_ptr[-1], 17) and f["actions"].shape == (traj_ptr[-1], 6)
        assert f["obs"].dtype == np.float32 and np.abs(f["actions"]).max() <= 1.0
        assert np.all(np.diff(traj_ptr) >= 1000)  # full episodes until >= 1000 steps
        np.testing.assert_allclose(np.add.reduceat(f["rewards"].astype(np.float64), traj_ptr[:-1]), f["traj_return"], rtol=1e-4)
        np.testing.assert_allclose(f["x_position"][traj_ptr[1:] - 1], f["traj_distance"], rtol=1e-5)
        assert set(traj_ptr) <= set(ep_ptr)


def test_seed_reproduces_and_schedule_does_not_change_training(tmp_path):
    """The rollouts use their own env and RNG: every 1st or every 2nd update, the same demos come out."""
    dense = run_script("gen_demos_ppo.py", *TINY_PPO, "--checkpoint-every", "1", "--num-checkpoints", "4",
                       "--out", str(tmp_path / "dense.npz"), cwd=tmp_path)
    sparse = run_script("gen_demos_ppo.py", *TINY_PPO, "--checkpoint-every", "2", "--num-checkpoints", "2",
                        "--out", str(tmp_path / "sparse.npz"), cwd=tmp_path)
    assert dense.returncode == 0 and sparse.returncode == 0, dense.stderr + sparse.stderr
    with np.load(tmp_path / "dense.npz") as d, np.load(tmp_path / "sparse.npz") as s:
        assert d["traj_checkpoint"].tolist() == [1, 2, 3, 4] and s["traj_checkpoint"].tolist() == [2, 4]
        keep = np.concatenate([np.arange(d["traj_ptr"][i], d["traj_ptr"][i + 1]) for i in (1, 3)])
        np.testing.assert_array_equal(d["obs"][keep], s["obs"])
        np.testing.assert_array_equal(d["traj_return"][[1, 3]], s["traj_return"])
        assert len(d["episode_ptr"]) > len(d["traj_ptr"])  # early Hopper policies fall: several episodes per demo


def test_unknown_env_is_one_line_error(tmp_path):
    result = run_script("gen_demos_ppo.py", "--env", "Walker3d-v9", cwd=tmp_path)
    assert result.returncode != 0
    assert result.stderr.strip().splitlines()[-1].startswith("error: unknown env 'Walker3d-v9'")
    assert not (tmp_path / "demos").exists() and not (tmp_path / "runs").exists()


def test_resume_continues_from_the_last_checkpoint(tmp_path):
    common = [*TINY_PPO, "--checkpoint-every", "2", "--run-name", "g", "--out", str(tmp_path / "d.npz")]
    first = run_script("gen_demos_ppo.py", *common, "--num-checkpoints", "2", cwd=tmp_path)
    assert first.returncode == 0, first.stderr
    with np.load(tmp_path / "d.npz") as f:
        first_obs, first_ptr = f["obs"], f["traj_ptr"]
    resumed = run_script("gen_demos_ppo.py", *common, "--num-checkpoints", "3", "--resume", cwd=tmp_path)
    assert resumed.returncode == 0, resumed.stderr
    assert "resumed at update 5 with 2 demos" in resumed.stdout
    with np.load(tmp_path / "d.npz") as f:
        assert f["traj_checkpoint"].tolist() == [2, 4, 6]
        np.testing.assert_array_equal(f["obs"][: first_ptr[-1]], first_obs)
    missing = run_script("gen_demos_ppo.py", *TINY_PPO, "--run-name", "nope", "--resume", cwd=tmp_path)
    assert missing.returncode != 0 and "no checkpoint" in missing.stderr
