import itertools
import json
import math
import os

import numpy as np
import pytest
import torch

import trex_mujoco as tm
from conftest import REPO, run_script

SHIPPED = {env: os.path.join(REPO, "demos", f"{env}.npz") for env in tm.STAGES}


def tiny_run(total_timesteps=2048):
    return ["--reward-steps", "200", "--reward-batch-size", "16", "--num-pairs", "300", "--num-val-pairs", "100",
            "--ensemble-size", "2", "--total-timesteps", str(total_timesteps), "--num-steps", "1024", "--num-minibatches", "8",
            "--eval-episodes", "2", "--save-every", "1"]


# ---- loss (paper eq. 3) ----
def test_loss_equals_hand_computed_values():
    returns_a = torch.tensor([1.0, 0.0, 5.0])
    returns_b = torch.tensor([2.0, 3.0, 5.0])
    label = torch.tensor([1, 0, 1])
    # -log(e^b / (e^a + e^b)) for label 1, -log(e^a / (e^a + e^b)) for label 0
    expected = [math.log(1 + math.exp(-1.0)), math.log(1 + math.exp(3.0)), math.log(2.0)]
    assert tm.trex_loss(returns_a, returns_b, label).item() == pytest.approx(np.mean(expected), rel=1e-6)


def test_snippet_returns_sum_the_reward_over_the_index_range():
    obs_flat = torch.arange(20, dtype=torch.float32)[:, None]
    returns = tm.snippet_returns(lambda o: o.squeeze(-1), obs_flat, np.array([0, 5, 15]), 5)
    assert returns.tolist() == [sum(range(0, 5)), sum(range(5, 10)), sum(range(15, 20))]


# ---- pair sampler (paper §4) ----
def test_sampler_invariants():
    rng = np.random.default_rng(0)
    lengths = np.array([1000, 60, 1200, 50, 3000])
    ranks = np.array([3, 0, 4, 1, 2])
    a, sa, b, sb, label = tm.sample_pairs(lengths, ranks, 20000, 50, rng)
    assert np.all(a != b) and np.all(ranks[a] != ranks[b])
    assert np.all(sa >= 0) and np.all(sb >= 0)
    assert np.all(sa + 50 <= lengths[a]) and np.all(sb + 50 <= lengths[b])
    assert np.array_equal(label, (ranks[b] > ranks[a]).astype(int))
    assert sa[a == 3].max() == 0 and sa[a == 0].min() < 10 and sa[a == 0].max() > 940  # starts span the valid range
    assert 0.45 < label.mean() < 0.55


# ---- ranking noise (paper §5.3, SPEC §6) ----
def test_adjacent_swap_noise_reports_its_correctness():
    true_returns = np.sort(np.random.default_rng(1).normal(size=12))
    n_pairs = 12 * 11 / 2
    demos = [tm.Demo(np.zeros((60, 1), np.float32), r, 0.0, i, 1) for i, r in enumerate(true_returns)]
    assert tm.rank_demos(demos, "gt", 0, None) == list(range(12))
    one_swap = tm.rank_demos(demos, "noisy", 1, np.random.default_rng(3))
    assert tm.total_order_correctness(one_swap, true_returns) == pytest.approx(1 - 1 / n_pairs)
    for seed in range(5):
        order = tm.rank_demos(demos, "noisy", 20, np.random.default_rng(seed))
        inversions = sum(true_returns[i] > true_returns[j] for i, j in itertools.combinations(order, 2))
        assert sorted(order) == list(range(12))
        assert tm.total_order_correctness(order, true_returns) == pytest.approx(1 - inversions / n_pairs)


def test_time_ranking_follows_checkpoints_not_returns():
    demos = [tm.Demo(np.zeros((60, 1), np.float32), r, 0.0, c, 1) for r, c in [(1.0, 30), (2.0, 10), (3.0, 20)]]
    order = tm.rank_demos(demos, "time", 0, None)
    assert order == [1, 2, 0]
    assert tm.total_order_correctness(order, [d.true_return for d in demos]) == pytest.approx(1 / 3)


# ---- normalisation and control penalty (paper §5.1) ----
def test_ensemble_mean_of_std_normalised_members_minus_ctrl_penalty():
    torch.manual_seed(0)
    members = [tm.RewardNet(3), tm.RewardNet(3)]
    ensemble = tm.RewardEnsemble(members)
    ensemble.member_std.copy_(torch.tensor([2.0, 0.5]))
    obs = np.random.default_rng(0).normal(size=(4, 3)).astype(np.float32)
    action = np.array([[1.0, -1.0], [0.5, 0.0], [0.0, 0.0], [-0.2, 0.3]])
    with torch.no_grad():
        r0, r1 = (m(torch.as_tensor(obs)).numpy() for m in members)
    expected = (r0 / 2.0 + r1 / 0.5) / 2 - 0.1 * np.array([2.0, 0.25, 0.0, 0.13])
    np.testing.assert_allclose(tm.learned_reward(ensemble, obs, action, 0.1), expected, rtol=1e-5, atol=1e-7)


def test_member_std_is_the_std_over_demo_states():
    demos = tm.load_demos(SHIPPED["HalfCheetah-v5"], "HalfCheetah-v5")[:3]
    ranks = np.arange(3)
    args = tm.Args(ensemble_size=2, reward_steps=5, num_pairs=50, num_val_pairs=20)
    ensemble, _ = tm.learn_reward(demos, ranks, 17, args, _NullWriter())
    obs = torch.as_tensor(np.concatenate([d.obs for d in demos]))
    for k, member in enumerate(ensemble.members):
        assert ensemble.member_std[k].item() == pytest.approx(member(obs).std().item(), rel=1e-5)
        with torch.no_grad():
            assert (member(obs) / ensemble.member_std[k]).std().item() == pytest.approx(1.0, rel=1e-4)


def test_running_mean_std_matches_numpy():
    data = np.random.default_rng(0).normal(3.0, 2.0, size=(1000, 4))
    rms = tm.RunningMeanStd((4,))
    for chunk in np.split(data, 10):
        rms.update(chunk)
    np.testing.assert_allclose(rms.mean, data.mean(0), rtol=1e-5)
    np.testing.assert_allclose(rms.var, data.var(0), rtol=1e-4)
    np.testing.assert_allclose(rms.normalize(data), np.clip((data - rms.mean) / np.sqrt(rms.var + 1e-8), -10, 10))


def test_both_scripts_make_the_same_envs():
    import gen_demos_ppo

    assert tm.ENV_KWARGS == gen_demos_ppo.ENV_KWARGS
    assert tm.make_env("Ant-v5")().observation_space.shape == (27,)  # Ant-v5 without contact forces


def test_ctrl_cost_defaults_to_each_envs_gym_weight():
    import gymnasium as gym

    assert {env: gym.make(env).unwrapped._ctrl_cost_weight for env in tm.STAGES} == {
        "HalfCheetah-v5": 0.1, "Hopper-v5": 1e-3, "Ant-v5": 0.5}


class _NullWriter:
    def add_scalar(self, *args, **kwargs):
        pass


# ---- learning quality and reproducibility on the shipped demos ----
def _small_reward(seed, steps):
    demos = tm.load_demos(SHIPPED["HalfCheetah-v5"], "HalfCheetah-v5")
    train = demos[: tm.STAGES["HalfCheetah-v5"][0]]
    args = tm.Args(seed=seed, ensemble_size=1, reward_steps=steps, num_pairs=2000, num_val_pairs=500)
    ensemble, val_acc = tm.learn_reward(train, np.arange(len(train)), 17, args, _NullWriter())
    return ensemble, val_acc, demos, len(train)


def test_reward_from_stage1_ranks_heldout_better_trajectories():
    ensemble, val_acc, demos, num_train = _small_reward(seed=1, steps=500)
    heldout = demos[num_train:]
    predicted = tm.predicted_returns(ensemble, heldout)
    rho = tm.spearman([d.true_return for d in heldout], predicted)
    assert val_acc[0] > 0.75
    assert rho >= 0.8, f"held-out Spearman {rho:.3f}"


def test_same_seed_gives_identical_reward_weights():
    first, _, _, _ = _small_reward(seed=3, steps=30)
    second, _, _, _ = _small_reward(seed=3, steps=30)
    other, _, _, _ = _small_reward(seed=4, steps=30)
    for key, value in first.state_dict().items():
        assert torch.equal(value, second.state_dict()[key]), key
    assert not torch.equal(first.members[0].net[0].weight, other.members[0].net[0].weight)


def test_spearman_and_pearson():
    assert tm.spearman([1, 2, 3, 4], [10, 20, 30, 400]) == pytest.approx(1.0)
    assert tm.spearman([1, 2, 3, 4], [4, 3, 2, 1]) == pytest.approx(-1.0)
    assert tm.pearson([1, 2, 3], [2, 4, 6]) == pytest.approx(1.0)


# ---- shipped demo files (issue #2, deliverable 3) ----
PAPER_BEST_DISTANCE = {"HalfCheetah-v5": (12.52, 44.98, 89.87), "Hopper-v5": (3.70, 5.40, 7.95), "Ant-v5": (1.56, 54.64)}


@pytest.mark.parametrize("env", sorted(tm.STAGES))
def test_shipped_demos_match_paper_stage_qualities(env):
    demos = tm.load_demos(SHIPPED[env], env)
    for n, paper in zip(tm.STAGES[env], PAPER_BEST_DISTANCE[env]):
        best = max(d.distance for d in demos[:n])
        assert paper / 2 <= best <= paper * 2, f"{env} worst {n}: best distance {best:.2f} vs paper {paper}"
    last = tm.STAGES[env][-1]
    assert len(demos) > last and demos[-1].true_return > demos[last - 1].true_return
    assert all(len(d.obs) >= 1000 for d in demos)


def test_shipped_demo_files_are_small_and_self_describing():
    shipped = {env: path for env, path in SHIPPED.items() if os.path.exists(path)}
    assert set(shipped) == set(tm.STAGES)
    assert sum(os.path.getsize(p) for p in shipped.values()) <= 15_000_000
    for env, path in shipped.items():
        with np.load(path, allow_pickle=False) as f:
            meta = json.loads(str(f["meta"]))
            assert meta["env_id"] == env and meta["command"].startswith("python gen_demos_ppo.py")
            assert meta.get("env_kwargs", {}) == tm.ENV_KWARGS.get(env, {})
            assert f["obs"].shape[1] == tm.make_env(env)().observation_space.shape[0]
            assert np.abs(f["actions"]).max() <= 1.0  # the applied (clipped) action
            ep_ptr, traj_ptr = f["episode_ptr"], f["traj_ptr"]
            assert set(traj_ptr) <= set(ep_ptr)  # trajectories are whole episodes
            episode_returns = np.add.reduceat(f["rewards"].astype(np.float64), ep_ptr[:-1])
            owner = np.searchsorted(traj_ptr, ep_ptr[:-1], side="right") - 1
            np.testing.assert_allclose(
                [episode_returns[owner == i].mean() for i in range(len(traj_ptr) - 1)], f["traj_return"], rtol=1e-3)
            np.testing.assert_allclose(
                [f["x_position"][ep_ptr[1:] - 1][owner == i].mean() for i in range(len(traj_ptr) - 1)],
                f["traj_distance"], rtol=1e-4, atol=1e-4)


# ---- bad input: one line, non-zero exit, nothing written ----
@pytest.mark.parametrize("case", ["missing", "other_env", "other_env_options", "too_many", "corrupt", "unknown_env",
                                  "not_demo"])
def test_bad_input_gives_one_clear_line(case, tmp_path):
    corrupt = tmp_path / "corrupt.npz"
    corrupt.write_bytes(b"PK\x03\x04 this is not a zip archive")
    not_demo = tmp_path / "other.npz"
    np.savez(not_demo, x=np.zeros(3))
    with_contact_forces = tmp_path / "ant105.npz"
    np.savez(with_contact_forces, **{k: np.zeros(1) for k in tm.DEMO_KEYS if k != "meta"},
             meta=np.asarray(json.dumps({"env_id": "Ant-v5", "env_kwargs": {}})))
    args, expected = {
        "missing": (["--demos", str(tmp_path / "nope.npz")], "python gen_demos_ppo.py --env HalfCheetah-v5"),
        "other_env": (["--env", "Hopper-v5", "--demos", SHIPPED["HalfCheetah-v5"]], "made for HalfCheetah-v5"),
        "other_env_options": (["--env", "Ant-v5", "--demos", str(with_contact_forces)], "made with env options {}"),
        "too_many": (["--num-demos", "500"], "need 500 demos"),
        "corrupt": (["--demos", str(corrupt)], "corrupt"),
        "unknown_env": (["--env", "Walker3d-v9"], "unknown env"),
        "not_demo": (["--demos", str(not_demo)], "not a demo file"),
    }[case]
    result = run_script("trex_mujoco.py", *args, "--run-name", "bad", cwd=tmp_path)
    assert result.returncode != 0
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: ") and expected in lines[0], result.stderr
    assert not (tmp_path / "runs").exists()


def test_stage_beyond_the_env_table_is_rejected():
    with pytest.raises(tm.UserError, match="has no stage 3"):
        tm.run(tm.Args(env="Ant-v5", stage=3))


# ---- end to end (< 60 s) ----
def test_tiny_end_to_end_run_writes_results_and_reloadable_artefacts(tmp_path, tiny_demo_file):
    result = run_script("trex_mujoco.py", "--demos", str(tiny_demo_file), "--num-demos", "8", "--run-name", "tiny",
                        *tiny_run(), cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    run_dir = tmp_path / "runs" / "tiny"
    results = json.loads((run_dir / "results.json").read_text())
    for key in ("env", "algo", "seed", "stage", "num_demos", "ranking", "total_order_correctness", "demos", "reward",
                "policy", "total_timesteps", "wall_time_s", "command"):
        assert key in results
    assert results["algo"] == "trex" and results["num_demos"] == 8 and results["total_timesteps"] == 2048
    assert results["ctrl_cost"] == 0.1  # HalfCheetah's own Gym weight
    assert set(results["reward"]) >= {"val_accuracy", "pearson_all", "spearman_all", "pearson_heldout", "spearman_heldout"}
    assert set(results["policy"]) >= {"episodes", "mean_return", "std_return", "mean_distance", "std_distance"}
    assert (run_dir / "extrapolation.png").stat().st_size > 1000
    assert [t["demo"] for t in results["reward"]["trajectories"]] == [True] * 8 + [False] * 4

    # the policy reloads with its observation statistics and reproduces the evaluation
    saved = torch.load(run_dir / "policy.pt", weights_only=False)
    agent = tm.Agent(17, 6)
    agent.load_state_dict(saved["agent"])
    obs_rms = tm.RunningMeanStd((17,))
    obs_rms.load_state_dict(saved["obs_rms"])
    again = tm.evaluate_policy(agent, obs_rms, "HalfCheetah-v5", 2, results["seed"] * 1000 + 17)
    assert again["distances"] == pytest.approx(results["policy"]["distances"])

    # finished episodes reach TensorBoard, true and learned return side by side
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(run_dir)).Reload()
    assert len(events.Scalars("charts/episodic_return")) == 2
    assert len(events.Scalars("charts/learned_episodic_return")) == 2

    # a reward-only run on the saved ensemble gives the same predictions
    again = run_script("trex_mujoco.py", "--demos", str(tiny_demo_file), "--num-demos", "8", "--run-name", "reuse",
                       "--reward-only", "--reward-model", str(run_dir / "reward_model.pt"), cwd=tmp_path)
    assert again.returncode == 0, again.stderr
    reused = json.loads((tmp_path / "runs" / "reuse" / "results.json").read_text())
    assert reused["policy"] is None
    assert [t["predicted_return"] for t in reused["reward"]["trajectories"]] == pytest.approx(
        [t["predicted_return"] for t in results["reward"]["trajectories"]], rel=1e-5)


def test_resume_continues_a_killed_run(tmp_path, tiny_demo_file):
    base = ["--demos", str(tiny_demo_file), "--num-demos", "8", "--run-name", "r"]
    first = run_script("trex_mujoco.py", *base, *tiny_run(), cwd=tmp_path)
    assert first.returncode == 0, first.stderr
    run_dir = tmp_path / "runs" / "r"
    (run_dir / "results.json").unlink()  # as if killed after its last checkpoint
    again = run_script("trex_mujoco.py", *base, *tiny_run(), cwd=tmp_path)
    assert again.returncode != 0 and "--resume" in again.stderr
    resumed = run_script("trex_mujoco.py", *base, *tiny_run(3072), "--resume", cwd=tmp_path)
    assert resumed.returncode == 0, resumed.stderr
    assert "resumed PPO at update 3" in resumed.stdout and "loaded reward ensemble" in resumed.stdout
    assert json.loads((run_dir / "results.json").read_text())["total_timesteps"] == 3072
