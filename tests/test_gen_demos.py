import json
import os
import re
import shutil
import sys

import numpy as np
import pytest
import torch
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from conftest import run_main, run_script

TINY_PPO = ["--env", "Hopper-v5", "--num-steps", "256", "--num-minibatches", "4", "--min-demo-steps", "300"]
CLEANRL_TAGS = {
    "charts/learning_rate",
    "losses/value_loss",
    "losses/policy_loss",
    "losses/entropy",
    "losses/old_approx_kl",
    "losses/approx_kl",
    "losses/clipfrac",
    "losses/explained_variance",
    "charts/SPS",
    "charts/episodic_return",
}


def scalars(run_dir):
    events = EventAccumulator(str(run_dir))
    events.Reload()
    return {tag: [e.value for e in events.Scalars(tag)] for tag in events.Tags()["scalars"]}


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
        np.testing.assert_allclose(
            np.add.reduceat(f["rewards"].astype(np.float64), traj_ptr[:-1]), f["traj_return"], rtol=1e-4
        )
        np.testing.assert_allclose(f["x_position"][traj_ptr[1:] - 1], f["traj_distance"], rtol=1e-5)
        assert set(traj_ptr) <= set(ep_ptr)


def test_mujoco_run_folder_checkpoints_and_cleanrl_tags(tiny_demo_file):
    run_dir = tiny_demo_file.parent / "runs" / "gen_demos__HalfCheetah-v5__1"
    assert (run_dir / "checkpoint.pt").exists() and not (run_dir / "resume.pt").exists()
    state = torch.load(run_dir / "checkpoint.pt", weights_only=False)
    assert state["update"] == 12 and state["checkpoints"] == list(range(1, 13)) and len(state["trajectories"]) == 12
    snapshot = torch.load(run_dir / "checkpoints" / "update_00012.pt", weights_only=False)
    assert set(snapshot) >= {"env", "agent", "obs_rms"} and snapshot["env"] == "HalfCheetah-v5"
    assert snapshot["obs_rms"]["mean"].shape == (17,)
    values = scalars(run_dir)
    assert CLEANRL_TAGS | {"charts/episodic_length", "charts/episodic_distance"} <= set(values)
    assert all(len(values[tag]) == 12 for tag in ("losses/old_approx_kl", "losses/clipfrac", "losses/explained_variance"))
    # the learning rate anneals linearly from 3e-4 to 3e-4 / 12 over the 12 updates
    np.testing.assert_allclose(values["charts/learning_rate"], 3e-4 * (1 - np.arange(12) / 12), rtol=1e-6)


def test_seed_reproduces_and_schedule_does_not_change_training(tmp_path):
    """The rollouts use their own env and RNG: every 1st update, or every 2nd plus update 1 (the default
    --checkpoint-update-1), the same demos come out."""
    dense = run_script(
        "gen_demos_ppo.py",
        *TINY_PPO,
        "--checkpoint-every",
        "1",
        "--num-checkpoints",
        "4",
        "--out",
        str(tmp_path / "dense.npz"),
        cwd=tmp_path,
    )
    sparse = run_script(
        "gen_demos_ppo.py",
        *TINY_PPO,
        "--checkpoint-every",
        "2",
        "--num-checkpoints",
        "2",
        "--out",
        str(tmp_path / "sparse.npz"),
        cwd=tmp_path,
    )
    assert dense.returncode == 0 and sparse.returncode == 0, dense.stderr + sparse.stderr
    with np.load(tmp_path / "dense.npz") as d, np.load(tmp_path / "sparse.npz") as s:
        assert d["traj_checkpoint"].tolist() == [1, 2, 3, 4] and s["traj_checkpoint"].tolist() == [1, 2, 4]
        assert json.loads(str(s["meta"]))["checkpoint_update_1"] is True
        keep = np.concatenate([np.arange(d["traj_ptr"][i], d["traj_ptr"][i + 1]) for i in (0, 1, 3)])
        np.testing.assert_array_equal(d["obs"][keep], s["obs"])
        np.testing.assert_array_equal(d["traj_return"][[0, 1, 3]], s["traj_return"])
        assert len(d["episode_ptr"]) > len(d["traj_ptr"])  # early Hopper policies fall: several episodes per demo


def test_atari_demo_file_snapshots_and_cleanrl_tags(tiny_atari_demos):
    """--demo-updates 1 2 3 --extrapolation-updates 4 --extrapolation-episodes 2 (conftest)."""
    with np.load(tiny_atari_demos, allow_pickle=False) as f:
        meta = json.loads(str(f["meta"]))
        assert meta["form"] == "replay" and meta["demo_updates"] == [1, 2, 3] and meta["extrapolation_updates"] == [4]
        assert f["episode_checkpoint"].tolist() == [1, 2, 3, 4, 4]
        assert f["episode_name"].tolist() == ["00001", "00002", "00003", "00004", "00004_1"]
        assert f["episode_extrapolation"].tolist() == [False, False, False, True, True]
        assert f["episode_length"].tolist() == np.diff(f["episode_ptr"]).tolist()
    run_dir = tiny_atari_demos.parent / "runs" / "gen_demos__BreakoutNoFrameskip-v4__1"
    state = torch.load(run_dir / "checkpoint.pt", weights_only=False)
    assert state["update"] == 4 and len(state["episodes"]) == 5
    snapshot = torch.load(run_dir / "checkpoints" / "update_00003.pt", weights_only=False)
    assert snapshot["env"] == "BreakoutNoFrameskip-v4" and snapshot["obs_rms"] is None and snapshot["update"] == 3
    values = scalars(run_dir)
    assert CLEANRL_TAGS - {"charts/episodic_return"} <= set(values)  # 2 envs x 128 steps may end no game
    assert len(values["losses/clipfrac"]) == 4
    np.testing.assert_allclose(values["charts/learning_rate"], 2.5e-4 * (1 - np.arange(4) / 4), rtol=1e-6)


@pytest.mark.parametrize(
    "env, expected",
    [
        (
            "Hopper-v5",
            {
                "num-envs": "1",
                "num-steps": "2048",
                "learning-rate": "0.0003",
                "clip-coef": "0.2",
                "checkpoint-every": "5",
                "num-checkpoints": "40",
            },
        ),
        ("Ant-v5", {"checkpoint-every": "10", "num-checkpoints": "48"}),
        (
            "BreakoutNoFrameskip-v4",
            {
                "num-envs": "9",
                "num-steps": "128",
                "learning-rate": "0.00025",
                "clip-coef": "0.1",
                "ent-coef": "0.01",
                "num-minibatches": "4",
                "update-epochs": "4",
            },
        ),
        ("SeaquestNoFrameskip-v4", {"demo-updates": "10 15 20 25 30 35 40 45 50 55 60 65"}),
    ],
)
def test_help_shows_the_env_defaults(env, expected, tmp_path, monkeypatch):
    monkeypatch.setenv("COLUMNS", "400")
    result = run_main("gen_demos_ppo.py", "--env", env, "--help", cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    # one entry per option ("--name TYPE  doc (default: X)", over one or two lines); the last default is tyro's
    text = " ".join(line.strip("│ ") for line in result.stdout.splitlines())
    entries = re.split(r"\s(?=--[a-z0-9-]+ [A-Z\[{])", text)
    defaults = {
        e.split()[0][2:]: re.findall(r"\(default: ([^)]*)\)", e)[-1]
        for e in entries
        if e.startswith("--") and "(default: " in e
    }
    assert {option: defaults[option] for option in expected} == expected


def test_unknown_env_is_one_line_error(tmp_path):
    result = run_script("gen_demos_ppo.py", "--env", "Walker3d-v9", cwd=tmp_path)
    assert result.returncode != 0
    assert result.stderr.strip().splitlines()[-1].startswith("error: unknown env 'Walker3d-v9'")
    assert not (tmp_path / "demos").exists() and not (tmp_path / "runs").exists()


def test_resume_continues_from_the_last_checkpoint(tiny_gen_demos_mujoco_runs, tmp_path):
    work, first, _, resumed_stdout = tiny_gen_demos_mujoco_runs  # demos at updates 1, 2, 4, then --resume to 6
    assert (first / "checkpoint.pt").exists()
    with np.load(work / "first_m.npz") as f:
        first_obs, first_ptr = f["obs"], f["traj_ptr"]
    assert "resumed at update 5 with 3 demos" in resumed_stdout  # updates 1, 2, 4
    with np.load(work / "m.npz") as f:
        assert f["traj_checkpoint"].tolist() == [1, 2, 4, 6]
        np.testing.assert_array_equal(f["obs"][: first_ptr[-1]], first_obs)
    missing = run_main("gen_demos_ppo.py", *TINY_PPO, "--run-name", "nope", "--resume", cwd=tmp_path)
    assert missing.returncode == 1 and "no checkpoint runs/nope/checkpoint.pt" in missing.stderr
    # a --resume replaces its run's own demo file (m.npz, above), no other
    shutil.copytree(work / "runs" / "m", tmp_path / "runs" / "m")
    (tmp_path / "m.npz").write_bytes(b"another run's demos")
    other = run_main("gen_demos_ppo.py", "--env", "Hopper-v5", "--run-name", "m", "--out", "m.npz", "--resume", cwd=tmp_path)
    assert other.returncode == 1 and "m.npz exists; pass --out NEW.npz, or --overwrite" in other.stderr, other.stderr


@pytest.mark.parametrize(
    "args, out",
    [
        (["--env", "Hopper-v5"], "demos/Hopper-v5.npz"),
        (["--env", "Hopper-v5", "--out", "mine.npz"], "mine.npz"),
        (["--env", "BreakoutNoFrameskip-v4", "--rollout-from", "x.pt"], "demos/BreakoutNoFrameskip-v4_gail.npz"),
        (["--env", "VideoPinballNoFrameskip-v4", "--agc-dir", "agc"], "demos/VideoPinballNoFrameskip-v4_agc.npz"),
    ],
)
def test_an_existing_demo_file_is_kept_without_overwrite(tmp_path, args, out):
    """Every output mode refuses to replace its demo file in one line, before any run folder or output (the shipped
    demos/<env>.npz, when run from the repository root); --overwrite replaces it (test_capture_video_...)."""
    os.makedirs(tmp_path / "demos")
    (tmp_path / out).write_bytes(b"an earlier demo file")
    result = run_main("gen_demos_ppo.py", *args, cwd=tmp_path)
    assert result.returncode == 1
    lines = result.stderr.strip().splitlines()
    shipped = "" if "--out" in args else " (the shipped demos when run from the repository root)"
    assert lines == [f"error: {out} exists{shipped}; pass --out NEW.npz, or --overwrite to replace it"], result.stderr
    assert (tmp_path / out).read_bytes() == b"an earlier demo file" and not (tmp_path / "runs").exists()


def test_capture_video_records_the_last_checkpoints_first_episode_and_changes_no_demo(tmp_path, monkeypatch, capsys):
    """--capture-video, headless (no DISPLAY): videos/<run>/update_00002.webp holds the reset frame and one per step of
    the first episode of the last checkpoint's demo, every 3rd of them (Hopper renders at 125 fps); the demos are the
    same as without it. The second run replaces the first's demo file (--overwrite). Progress lines tell the time left."""
    from PIL import Image

    import gen_demos_ppo

    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("DISPLAY", raising=False)
    saved, save = [], gen_demos_ppo.save_video
    monkeypatch.setattr(gen_demos_ppo, "save_video", lambda p, f, fps: (saved.append((len(f), fps)), save(p, f, fps)))
    args = ["--env", "Hopper-v5", "--num-steps", "256", "--num-minibatches", "4", "--min-demo-steps", "100"]
    args += ["--checkpoint-every", "1", "--num-checkpoints", "2", "--out", "d.npz"]
    demos = []
    for extra in (["--run-name", "plain"], ["--run-name", "v", "--capture-video", "--overwrite"]):
        monkeypatch.setattr(sys, "argv", ["gen_demos_ppo.py", *args, *extra])
        gen_demos_ppo.main()
        with np.load(tmp_path / "d.npz") as f:
            demos.append({k: f[k] for k in f.files})
    plain, video = demos
    assert "--capture-video --overwrite" in str(video["meta"]) and sorted(plain) == sorted(video)
    assert all(np.array_equal(plain[k], video[k]) for k in plain if k != "meta")
    assert json.loads(str(plain["meta"])) | {"command": ""} == json.loads(str(video["meta"])) | {"command": ""}
    assert not (tmp_path / "videos" / "plain").exists() and os.listdir(tmp_path / "videos" / "v") == ["update_00002.webp"]
    start = video["traj_ptr"][1]  # the demo of update 2 (update 1's is the first), its first episode
    length = video["episode_ptr"][video["episode_ptr"] > start][0] - start
    assert saved == [(length + 1, 125)]
    assert Image.open(tmp_path / "videos" / "v" / "update_00002.webp").n_frames == len(range(0, length + 1, 3))
    assert re.search(r"update +2/2 .* \| elapsed \d+:\d\d:\d\d, left 0:00:00 \| demo 2:", capsys.readouterr().out)


def test_atari_resume_state_is_saved_between_demo_updates(tmp_path, monkeypatch):
    import gen_demos_ppo

    args = ["--env", "BreakoutNoFrameskip-v4", "--demo-updates", "5", "--extrapolation-updates", "6"]
    args += ["--extrapolation-episodes", "1", "--num-envs", "2", "--num-steps", "32", "--save-every", "2", "--run-name", "g"]

    def killed(*_args, **_kwargs):
        raise KeyboardInterrupt  # the run dies at its first demo update

    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(gen_demos_ppo, "rollout_atari_episode", killed)
    monkeypatch.setattr(sys, "argv", ["gen_demos_ppo.py", *args])
    with pytest.raises(KeyboardInterrupt):
        gen_demos_ppo.main()
    state = torch.load(tmp_path / "runs" / "g" / "checkpoint.pt", weights_only=False)
    assert state["update"] == 4 and state["episodes"] == []
    resumed = run_script("gen_demos_ppo.py", *args, "--out", str(tmp_path / "d.npz"), "--resume", cwd=tmp_path)
    assert resumed.returncode == 0, resumed.stderr
    assert "resumed at update 5 with 0 episodes" in resumed.stdout
    with np.load(tmp_path / "d.npz") as f:
        assert f["episode_checkpoint"].tolist() == [5, 6]


# ---- Atari Grand Challenge human demos (paper App. F) ----
def _agc_dataset(root, game, scores, frames=10):
    """A tiny dataset in the Atari Grand Challenge layout: trajectories/<game>/<id>.txt and screens/<game>/<id>/<n>.png.
    scores: {id: (final score, ends in a game over)}."""
    from PIL import Image

    rng = np.random.default_rng(0)
    for traj_id, (score, terminal) in scores.items():
        os.makedirs(root / "trajectories" / game, exist_ok=True)
        rows = [f"{n},0,{score if n == frames - 1 else 0},{terminal and n == frames - 1},0" for n in range(frames)]
        (root / "trajectories" / game / f"{traj_id}.txt").write_text(
            "id: x\nframe,reward,score,terminal,action\n" + "\n".join(rows) + "\n"
        )
        screens = root / "screens" / game / str(traj_id)
        os.makedirs(screens)
        for n in range(frames):
            Image.fromarray(rng.integers(0, 256, (210, 160, 3), dtype=np.uint8)).save(screens / f"{n}.png")


def test_agc_selection_and_frames_follow_the_paper(tmp_path):
    from PIL import Image

    import trex_atari as ta

    scores = {i: (10.0 * i, True) for i in range(1, 13)}
    scores.update({13: (5.0, False), 14: (30.0, True)})  # 13 never reached game over; 14 repeats 3's score
    _agc_dataset(tmp_path / "agc", "pinball", scores)
    out = tmp_path / "human.npz"
    env = "VideoPinballNoFrameskip-v4"
    result = run_script("gen_demos_ppo.py", "--env", env, "--agc-dir", str(tmp_path / "agc"), "--out", str(out), cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    demos = ta.load_demos(str(out), env)
    assert [d.name for d in demos] == [str(i) for i in range(1, 13)]  # 13 (no game over) and 14 (a repeated score) dropped
    assert [d.true_return for d in demos] == [10.0 * i for i in range(1, 13)]
    assert all(d.frames.shape == (2, 84, 84) for d in demos)  # 10 emulator frames: 2 agent steps of 4
    screens = tmp_path / "agc" / "screens" / "pinball" / "1"
    pair = np.maximum(*[np.asarray(Image.open(screens / f"{n}.png")) for n in (6, 7)])  # frames 4k+2, 4k+3 for k = 1
    np.testing.assert_array_equal(demos[0].frames[1], ta.WarpFrame(gym_screen_env()).observation(pair))


def gym_screen_env():
    import gymnasium as gym

    class Screen(gym.Env):
        observation_space = gym.spaces.Box(0, 255, (210, 160, 3), np.uint8)

    return Screen()


@pytest.mark.parametrize(
    "case, expected",
    [
        ("no dataset", "has no trajectories/pinball/ and screens/pinball/"),
        ("too few", "5 usable trajectories with distinct scores, the paper's selection needs 12"),
        ("bad header", "is not an Atari Grand Challenge trajectory"),
        ("missing screens", "the screens of this game are incomplete"),
        ("not an agc game", "the Atari Grand Challenge has no BreakoutNoFrameskip-v4"),
    ],
)
def test_bad_agc_dataset_is_one_clear_error(tmp_path, case, expected):
    root, env = tmp_path / "agc", "VideoPinballNoFrameskip-v4"
    if case != "no dataset":
        _agc_dataset(root, "pinball", {i: (float(i), True) for i in range(1, (6 if case == "too few" else 13))}, frames=8)
    if case == "bad header":
        (root / "trajectories" / "pinball" / "3.txt").write_text("id: x\nscore\n1\n")
    if case == "missing screens":
        os.remove(root / "screens" / "pinball" / "4" / "6.png")
    if case == "not an agc game":
        env = "BreakoutNoFrameskip-v4"
    result = run_main("gen_demos_ppo.py", "--env", env, "--agc-dir", str(root), "--out", str(tmp_path / "o.npz"), cwd=tmp_path)
    assert result.returncode == 1
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and expected in lines[0], result.stderr
    assert not (tmp_path / "o.npz").exists() and not (tmp_path / "o.npz.tmp").exists()


@pytest.mark.parametrize(
    "args, expected",
    [
        (["--num-steps", "-5"], "--num-steps must be 1 or more, not -5"),
        (["--num-envs", "0"], "--num-envs must be 1 or more, not 0"),
        (["--num-minibatches", "0"], "--num-minibatches must be 1 or more, not 0"),
        (["--num-steps", "8", "--num-minibatches", "9"], "--num-minibatches 9: more than the 8 steps of a batch"),
        (["--update-epochs", "0"], "--update-epochs must be 1 or more, not 0"),
        (["--checkpoint-every", "0"], "--checkpoint-every must be 1 or more, not 0"),
        (["--num-checkpoints", "-1"], "--num-checkpoints must be 1 or more, not -1"),
        (["--min-demo-steps", "0"], "--min-demo-steps must be 1 or more, not 0"),
        (["--env", "BreakoutNoFrameskip-v4", "--extrapolation-episodes", "0"], "--extrapolation-episodes must be 1 or more"),
        (["--env", "BreakoutNoFrameskip-v4", "--save-every", "0"], "--save-every must be 1 or more, not 0"),
        (["--env", "BreakoutNoFrameskip-v4", "--demo-updates", "0", "5"], "updates count from 1"),
        (["--env", "BreakoutNoFrameskip-v4", "--rollout-from", "x.pt", "--rollout-episodes", "0"], "--rollout-episodes must"),
        (["--env", "BreakoutNoFrameskip-v4", "--rollout-from", "text.pt"], "'text.pt' is not a policy checkpoint"),
        (["--env", "BreakoutNoFrameskip-v4", "--rollout-from", "nope.pt"], "checkpoint 'nope.pt' not found"),
        (["--rollout-from", "text.pt"], "--rollout-from and --agc-dir are for Atari"),
        (["--env", "CartPole-v1"], "'CartPole-v1' is neither a MuJoCo nor an Atari env"),
        (["--out", "folder"], "--out 'folder' is a folder"),
        (["--resume", "--run-name", "nope"], "--resume: no checkpoint runs/nope/checkpoint.pt"),
    ],
)
def test_bad_counts_and_paths_are_one_line_errors_before_any_output(tmp_path, monkeypatch, args, expected):
    """Every count and size is checked before a run folder or a demo file exists (sys.exit: exit status 1)."""
    import gen_demos_ppo

    monkeypatch.chdir(tmp_path)
    (tmp_path / "text.pt").write_text("not a checkpoint\n")
    (tmp_path / "folder").mkdir()
    monkeypatch.setattr(sys, "argv", ["gen_demos_ppo.py", *args])
    with pytest.raises(SystemExit) as exit_info:
        gen_demos_ppo.main()
    message = str(exit_info.value.code)
    assert message.startswith("error: ") and expected in message and "\n" not in message, message
    assert sorted(p.name for p in tmp_path.iterdir()) == ["folder", "text.pt"]
