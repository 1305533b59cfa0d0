import json
import os
import re

import numpy as np
import pytest
import torch

import gail
from conftest import REPO, run_main

HALFCHEETAH = os.path.join(REPO, "demos", "HalfCheetah-v5.npz")
HOPPER = os.path.join(REPO, "demos", "Hopper-v5.npz")
BREAKOUT_GAIL = os.path.join(REPO, "demos", "BreakoutNoFrameskip-v4_gail.npz")


def test_gail_reward_is_minus_log_one_minus_d_and_stays_finite():
    logits = torch.tensor([-200.0, -3.0, 0.0, 2.5, 40.0])

    class Fixed(torch.nn.Module):
        def forward(self, obs, actions):
            return logits

    reward = gail.gail_reward(Fixed(), torch.zeros(5, 1), torch.zeros(5, 1))
    np.testing.assert_allclose(reward[1:4].numpy(), -np.log(1 - 1 / (1 + np.exp(-logits[1:4].numpy()))), rtol=1e-5)
    assert torch.isfinite(reward).all() and reward[0] >= 0 and reward[-1] == pytest.approx(40.0)


def test_discriminator_separates_demos_from_a_random_policy():
    obs, actions, _ = gail.load_mujoco_demos(HALFCHEETAH, "HalfCheetah-v5", 1)
    env = gail.make_mujoco_env("HalfCheetah-v5")()
    env.action_space.seed(0)
    random_obs, random_act = [], []
    o, _ = env.reset(seed=0)
    for _ in range(3000):
        a = env.action_space.sample()
        random_obs.append(o)
        random_act.append(a)
        o, _, terminated, truncated, _ = env.step(a)
        if terminated or truncated:
            o, _ = env.reset()
    random_obs, random_act = np.asarray(random_obs, np.float32), np.asarray(random_act, np.float32)
    torch.manual_seed(0)
    disc = gail.Discriminator(False, obs.shape[1], actions.shape[1], obs.mean(0), obs.std(0) + 1e-6)
    optimizer = torch.optim.Adam(disc.parameters(), lr=3e-4)
    rng = np.random.default_rng(0)
    train_e, test_e = np.split(rng.permutation(len(obs)), [len(obs) // 2])
    train_p, test_p = np.split(rng.permutation(len(random_obs)), [len(random_obs) // 2])
    for _ in range(600):
        e, p = rng.choice(train_e, 128), rng.choice(train_p, 128)
        gail.disc_step(
            disc,
            optimizer,
            (torch.as_tensor(obs[e]), torch.as_tensor(actions[e])),
            (torch.as_tensor(random_obs[p]), torch.as_tensor(random_act[p])),
            gail.Args().disc_entropy_coef,
        )
    with torch.no_grad():
        acc_e = (disc(torch.as_tensor(obs[test_e]), torch.as_tensor(actions[test_e])) > 0).float().mean().item()
        acc_p = (disc(torch.as_tensor(random_obs[test_p]), torch.as_tensor(random_act[test_p])) < 0).float().mean().item()
    # the worst stage-1 demos come from near-random early checkpoints, so some demo pairs look random;
    # measured balanced accuracy 0.92 (chance 0.5)
    assert (acc_e + acc_p) / 2 > 0.85 and min(acc_e, acc_p) > 0.75, (acc_e, acc_p)


def test_tiny_mujoco_run(tiny_gail_mujoco_runs):
    _, first, resumed, resumed_stdout = tiny_gail_mujoco_runs  # 4 iterations of 512 steps, then --resume to 6
    results = json.loads((first / "results.json").read_text())
    assert results["algo"] == "gail" and results["num_demos"] == 9 and results["total_timesteps"] == 2048
    assert set(results["policy"]) >= {"episodes", "mean_return", "std_return", "mean_distance", "std_distance"}
    assert results["policy"]["episodes"] == 2 and len(results["policy"]["distances"]) == 2
    saved = torch.load(first / "policy.pt", weights_only=False)
    assert set(saved) == {"env", "agent", "obs_rms"} and saved["env"] == "Hopper-v5" and saved["obs_rms"] is not None
    checkpoint = torch.load(first / "checkpoint.pt", weights_only=False)
    assert checkpoint["iteration"] == 4 and checkpoint["global_step"] == 2048
    # --resume continues from checkpoint.pt: 2 more iterations of 512 steps to 3072
    assert "resumed at iteration 5 (step 2,048)" in resumed_stdout
    assert json.loads((resumed / "results.json").read_text())["total_timesteps"] == 3072
    assert torch.load(resumed / "checkpoint.pt", weights_only=False)["iteration"] == 6


def test_tiny_atari_run_on_games_of_one_checkpoint(tiny_gail_atari_run):
    demos, run_dir = tiny_gail_atari_run
    with np.load(demos) as f:
        assert f["episode_name"].tolist() == ["00003_g0", "00003_g1"] and set(f["episode_checkpoint"]) == {3}
    results = json.loads((run_dir / "results.json").read_text())
    assert results["algo"] == "gail" and results["num_demos"] == 2 and "best_episode" in results["policy"]
    assert results["total_timesteps"] == 256 and results["stage"] is None
    saved = torch.load(run_dir / "policy.pt", weights_only=False)
    assert set(saved) == {"env", "agent", "obs_rms"} and saved["obs_rms"] is None  # Atari agents have no obs_rms
    assert (run_dir / "checkpoint.pt").exists()


def test_capture_video_saves_the_first_evaluation_episode(tmp_path, monkeypatch):
    """--capture-video, headless (no DISPLAY): videos/<run>/eval-episode-0.webp holds the reset frame and one per step of
    the evaluation episode, every 3rd of them (Hopper renders at 125 fps); the policy of one PPO update falls in tens of
    steps. The progress line tells the time elapsed and left."""
    from PIL import Image

    monkeypatch.delenv("DISPLAY", raising=False)
    steps, saved, make, save = [], [], gail.make_mujoco_env, gail.save_video

    def counted(env_id, render_mode=None):  # the env that renders, the evaluation's, counts its steps
        env = make(env_id, render_mode)()
        if render_mode:
            step = env.step
            env.step = lambda action: (steps.append(action), step(action))[1]
        return lambda: env

    monkeypatch.setattr(gail, "make_mujoco_env", counted)
    monkeypatch.setattr(gail, "save_video", lambda p, frames, fps: (saved.append((len(frames), fps)), save(p, frames, fps)))
    tiny = ["--total-timesteps", "256", "--num-steps", "256", "--update-epochs", "1", "--disc-warmup", "1"]
    tiny += ["--eval-episodes", "1"]
    result = run_main("gail.py", "--env", "Hopper-v5", *tiny, "--capture-video", "--run-name", "v", cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    video = tmp_path / "videos" / "v" / "eval-episode-0.webp"
    assert steps and saved == [(len(steps) + 1, 125)]
    assert video.stat().st_size > 0 and Image.open(video).n_frames == len(range(0, len(steps) + 1, 3))
    assert re.search(r"GAIL iteration +1/1 .* \| elapsed \d+:\d\d:\d\d, left 0:00:00\n", result.stdout), result.stdout


def test_env_dependent_defaults_are_filled_before_parsing():
    assert gail.env_from_argv(["--seed", "2", "--env", "Hopper-v5"], "HalfCheetah-v5") == "Hopper-v5"
    assert gail.env_from_argv(["--env-id=BreakoutNoFrameskip-v4"], "HalfCheetah-v5") == "BreakoutNoFrameskip-v4"
    assert gail.env_from_argv(["--seed", "2"], "HalfCheetah-v5") == "HalfCheetah-v5"
    atari = gail.env_defaults("BreakoutNoFrameskip-v4")
    assert atari["demos"].endswith(os.path.join("demos", "BreakoutNoFrameskip-v4_gail.npz"))
    assert (atari["num_envs"], atari["num_steps"], atari["clip_coef"], atari["eval_episodes"]) == (9, 128, 0.1, 30)
    mujoco = gail.env_defaults("Hopper-v5")
    assert mujoco == {"demos": os.path.join(REPO, "demos", "Hopper-v5.npz")}  # the Args defaults are MuJoCo's
    args = gail.Args()
    assert (args.num_envs, args.num_steps, args.clip_coef, args.eval_episodes) == (1, 2048, 0.2, 5)
    assert gail.env_defaults("Walker3d-v9") == {}  # run() reports the unknown env


@pytest.mark.parametrize(
    "args, expected",
    [
        (["--demos", "nope.npz"], "demo file 'nope.npz' not found"),
        (["--env", "Hopper-v5", "--demos", HALFCHEETAH], "made for HalfCheetah-v5"),
        (["--env", "Hopper-v5", "--stage", "4"], "has no stage 4"),
        (["--env", "Walker3d-v9"], "unknown env"),
        (["--total-timesteps", "-1"], "--total-timesteps must be at least one rollout"),
        (["--env", "Hopper-v5", "--num-steps", "0"], "--num-steps must be at least 1, not 0"),
        (["--num-envs", "-2"], "--num-envs must be at least 1, not -2"),
        (["--num-minibatches", "0"], "--num-minibatches must be at least 1"),
        (["--num-minibatches", "4096"], "--num-minibatches must be at most the 2048 steps"),
        (["--update-epochs", "0"], "--update-epochs must be at least 1"),
        (["--disc-steps", "-5"], "--disc-steps must be at least 1"),
        (["--disc-warmup", "0"], "--disc-warmup must be at least 1"),
        (["--disc-batch-size", "0"], "--disc-batch-size must be at least 1"),
        (["--eval-episodes", "0"], "--eval-episodes must be at least 1"),
        (["--save-every", "0"], "--save-every must be at least 1"),
        (["--demos", "TEXT"], "is not a demo file (not an .npz archive)"),
        (["--run-name", "gone", "--resume"], "--resume: no run folder"),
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
    args += [] if "--run-name" in args else ["--run-name", "bad"]
    result = run_main("gail.py", *args, cwd=tmp_path)
    assert result.returncode == 1
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: ") and expected in lines[0], result.stderr
    assert not (tmp_path / "runs").exists()


def test_atari_gail_needs_the_demo_actions(tmp_path):
    np.savez(
        tmp_path / "frames.npz",
        frames=np.zeros((10, 84, 84), np.uint8),
        episode_ptr=[0, 10],
        episode_return=[1.0],
        episode_name=["x"],
        meta=json.dumps({"env_id": "BreakoutNoFrameskip-v4"}),
    )
    with pytest.raises(gail.UserError, match="GAIL needs the demo actions"):
        gail.load_atari_demos(str(tmp_path / "frames.npz"), "BreakoutNoFrameskip-v4")
