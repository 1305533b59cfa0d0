import itertools
import json
import math
import os

import numpy as np
import pytest
import torch
import torch.nn as nn

import trex_mujoco as tm
from conftest import REPO, run_main, run_script

SHIPPED = {env: os.path.join(REPO, "demos", f"{env}.npz") for env in tm.STAGES}


def learn(demos, ranks, args):
    """tm.learn_reward with the settings of args, as tm.run calls it; returns the ensemble and its validation accuracies."""
    obs_flat, lengths, offsets, episodes = tm.flatten_demos(demos)
    rng = np.random.default_rng([args.seed, 99])
    val_pairs = tm.sample_pairs(
        lengths, offsets, episodes, ranks, args.num_val_pairs, args.snippet_len, args.snippet_mode, rng
    )
    sample = (lengths, offsets, episodes, ranks)
    rngs = [np.random.default_rng([args.seed, k]) for k in range(args.ensemble_size)]
    train_pairs = [tm.sample_pairs(*sample, args.num_pairs, args.snippet_len, args.snippet_mode, rng) for rng in rngs]
    ensemble = tm.learn_reward(
        obs_flat, train_pairs, val_pairs, _NullWriter(), args.seed, args.snippet_len, args.reward_steps,
        args.reward_batch_size, args.reward_lr, args.reward_l2,
    )  # fmt: skip
    return ensemble, tm.pair_accuracy(ensemble, obs_flat, val_pairs, args.snippet_len).tolist()


def tiny_run(total_timesteps=2048):
    return [
        "--reward-steps",
        "200",
        "--reward-batch-size",
        "16",
        "--num-pairs",
        "300",
        "--num-val-pairs",
        "100",
        "--ensemble-size",
        "2",
        "--total-timesteps",
        str(total_timesteps),
        "--num-steps",
        "1024",
        "--num-minibatches",
        "8",
        "--eval-episodes",
        "2",
        "--save-every",
        "1",
    ]


# ---- loss (paper eq. 3) ----
def test_loss_equals_hand_computed_values():
    returns_a = torch.tensor([1.0, 0.0, 5.0])
    returns_b = torch.tensor([2.0, 3.0, 5.0])
    label = torch.tensor([1, 0, 1])
    # -log(e^b / (e^a + e^b)) for label 1, -log(e^a / (e^a + e^b)) for label 0
    expected = [math.log(1 + math.exp(-1.0)), math.log(1 + math.exp(3.0)), math.log(2.0)]
    assert tm.trex_loss(returns_a, returns_b, label).item() == pytest.approx(np.mean(expected), rel=1e-6)


def test_snippet_returns_sum_each_members_reward_over_the_index_range():
    obs_flat = torch.arange(20, dtype=torch.float32)[:, None]
    ensemble = lambda o: o.squeeze(-1) * torch.tensor([[1.0], [2.0]])  # noqa: E731  member k sees batch k: r = s, r = 2s
    starts, lengths = np.array([[0, 5, 15], [0, 5, 15]]), np.array([[5, 5, 2], [5, 5, 2]])
    returns = tm.snippet_returns(ensemble, obs_flat, starts, lengths, 5)
    assert returns[0].tolist() == [sum(range(0, 5)), sum(range(5, 10)), 15 + 16]  # the short snippet is masked
    assert returns[1].tolist() == [2 * r for r in returns[0].tolist()]


# ---- pair sampler (paper §4) ----
def _flat_demos(episode_lengths):
    demos = [tm.Demo(np.zeros((sum(e), 1), np.float32), np.array(e), float(i), 0.0, i) for i, e in enumerate(episode_lengths)]
    _, lengths, offsets, episodes = tm.flatten_demos(demos)
    return lengths, offsets, episodes


def test_window_sampler_invariants():
    lengths, offsets, episodes = _flat_demos([[1000], [60], [1200], [50], [3000]])
    ranks = np.array([3, 0, 4, 1, 2])
    sa, la, sb, lb, label = tm.sample_pairs(lengths, offsets, episodes, ranks, 20000, 50, "window", np.random.default_rng(0))
    demo_of = lambda start: np.searchsorted(offsets, start, side="right") - 1  # noqa: E731
    a, b = demo_of(sa), demo_of(sb)
    assert np.all(a != b) and np.all(ranks[a] != ranks[b])
    assert np.all(la == 50) and np.all(lb == 50)
    assert np.all(sa + 50 <= offsets[a] + lengths[a]) and np.all(sb + 50 <= offsets[b] + lengths[b])
    assert np.array_equal(label, (ranks[b] > ranks[a]).astype(int))
    starts_in_0 = sa[a == 0] - offsets[0]
    assert np.all(sa[a == 3] == offsets[3]) and starts_in_0.min() < 10 and starts_in_0.max() > 940  # span the valid range
    assert 0.45 < label.mean() < 0.55


def test_episode_snippets_never_cross_a_reset_and_short_episodes_are_used_whole():
    episode_lengths = [[20, 15, 30, 25], [100, 45], [1000], [12] * 10]
    lengths, offsets, episodes = _flat_demos(episode_lengths)
    ranks = np.arange(4)
    sa, la, sb, lb, label = tm.sample_pairs(lengths, offsets, episodes, ranks, 20000, 40, "episode", np.random.default_rng(0))
    starts, snippet_lens = np.concatenate([sa, sb]), np.concatenate([la, lb])
    episode = np.searchsorted(episodes["start"], starts, side="right") - 1  # the episode each snippet starts in
    assert np.all(starts + snippet_lens <= episodes["start"][episode] + episodes["length"][episode])  # never crosses a reset
    assert np.array_equal(snippet_lens, np.minimum(episodes["length"][episode], 40))
    short = episodes["length"][episode] <= 40
    assert np.all(starts[short] == episodes["start"][episode][short])  # a short episode is used whole
    assert set(snippet_lens) == {12, 15, 20, 25, 30, 40}
    assert len(np.unique(episode)) == len(episodes["start"])  # every episode gets sampled


def test_unequal_snippet_lengths_pin_the_constant_in_r_hat():
    """Eq. 3 on snippets of equal length is blind to r_hat + c; unequal lengths (short whole episodes) are not."""
    r_a, r_b = torch.tensor([0.3, -0.2, 0.5, 0.1, 0.2, -0.4]), torch.tensor([0.4, 0.0, 0.2, 0.6, -0.1, 0.3])
    label = torch.tensor([1])

    def loss(c, len_a, len_b):
        return tm.trex_loss((r_a[:len_a] + c).sum()[None], (r_b[:len_b] + c).sum()[None], label).item()

    assert loss(0.0, 4, 4) == pytest.approx(loss(5.0, 4, 4), abs=1e-6) == pytest.approx(loss(-3.0, 4, 4), abs=1e-6)
    assert loss(1.0, 4, 6) < loss(0.0, 4, 6) < loss(-1.0, 4, 6)  # the longer-lived better snippet wants c > 0
    assert loss(1.0, 6, 4) > loss(0.0, 6, 4) > loss(-1.0, 6, 4)


# ---- ranking noise (paper §5.3) ----
def _demos(returns_and_checkpoints):
    return [tm.Demo(np.zeros((60, 1), np.float32), np.array([60]), r, 0.0, c) for r, c in returns_and_checkpoints]


def test_adjacent_swap_noise_reports_its_correctness():
    true_returns = np.sort(np.random.default_rng(1).normal(size=12))
    n_pairs = 12 * 11 / 2
    demos = _demos([(r, i) for i, r in enumerate(true_returns)])
    assert tm.rank_demos(demos, "gt", 0, None) == list(range(12))
    one_swap = tm.rank_demos(demos, "noisy", 1, np.random.default_rng(3))
    assert tm.total_order_correctness(one_swap, true_returns) == pytest.approx(1 - 1 / n_pairs)
    for seed in range(5):
        order = tm.rank_demos(demos, "noisy", 20, np.random.default_rng(seed))
        inversions = sum(true_returns[i] > true_returns[j] for i, j in itertools.combinations(order, 2))
        assert sorted(order) == list(range(12))
        assert tm.total_order_correctness(order, true_returns) == pytest.approx(1 - inversions / n_pairs)


def test_time_ranking_follows_checkpoints_not_returns():
    demos = _demos([(1.0, 30), (2.0, 10), (3.0, 20)])
    order = tm.rank_demos(demos, "time", 0, None)
    assert order == [1, 2, 0]
    assert tm.total_order_correctness(order, [d.true_return for d in demos]) == pytest.approx(1 / 3)


def test_hopper_time_order_is_its_true_order_at_stages_1_and_2_so_both_rankings_learn_the_same_reward_there():
    demos = tm.load_demos(SHIPPED["Hopper-v5"], "Hopper-v5")
    for n in tm.STAGES["Hopper-v5"][:2]:
        assert tm.rank_demos(demos[:n], "time", 0, None) == tm.rank_demos(demos[:n], "gt", 0, None) == list(range(n))
    assert tm.rank_demos(demos[:18], "time", 0, None) != list(range(18))  # stage 3: it is not


# ---- the stacked ensemble equals K separately trained nets ----
def test_stacked_ensemble_trains_like_separate_members():
    demos = tm.load_demos(SHIPPED["Hopper-v5"], "Hopper-v5")[:4]
    args = tm.Args(
        env="Hopper-v5",
        ensemble_size=3,
        reward_steps=6,
        num_pairs=40,
        num_val_pairs=10,
        reward_batch_size=8,
        snippet_mode="episode",
        snippet_len=40,
        seed=5,
    )
    initial = tm.RewardEnsemble(11, 3, seed=5)
    ensemble, _ = learn(demos, np.arange(4), args)
    obs_flat, lengths, offsets, episodes = tm.flatten_demos(demos)
    for k in range(3):  # member k alone: its own init, pairs, minibatches and Adam, no stacking
        layers = [nn.Linear(*w.shape[1:]) for w in initial.weights]
        with torch.no_grad():
            for layer, w, b in zip(layers, initial.weights, initial.biases):
                layer.weight.copy_(w[k].T)
                layer.bias.copy_(b[k, 0])
        net = nn.Sequential(layers[0], nn.ReLU(), layers[1], nn.ReLU(), layers[2])
        optimizer = torch.optim.Adam(net.parameters(), lr=args.reward_lr)
        pair_rng, mb_rng = np.random.default_rng([5, k]), np.random.default_rng([5, k, 1])
        sa, la, sb, lb, label = tm.sample_pairs(lengths, offsets, episodes, np.arange(4), 40, 40, "episode", pair_rng)
        for _ in range(6):
            mb = mb_rng.integers(40, size=8)
            ret = [
                torch.stack([net(obs_flat[s : s + n]).sum() for s, n in zip(start[mb], length[mb])])
                for start, length in ((sa, la), (sb, lb))
            ]
            l2 = sum((layer.weight**2).sum() for layer in layers)
            loss = tm.trex_loss(ret[0], ret[1], torch.as_tensor(label[mb])) + args.reward_l2 * l2
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
        diffs = []
        for layer, w, b in zip(layers, ensemble.weights, ensemble.biases):
            # Adam turns float noise in a near-zero gradient into a full lr step, so a few elements may differ by up
            # to steps * lr; a wrong init, pair or minibatch would move almost every element
            diffs += [(layer.weight.T - w[k]).detach().abs().flatten(), (layer.bias - b[k, 0]).detach().abs()]
        diff = torch.cat(diffs)
        assert (diff <= 2e-6).float().mean() >= 0.97 and diff.max() <= 6 * args.reward_lr + 1e-6


# ---- the RL reward (paper §5.1) ----
def _ensemble_with_std(std):
    ensemble = tm.RewardEnsemble(3, len(std), seed=0)
    ensemble.member_std.copy_(torch.tensor(std))
    return ensemble


@pytest.mark.parametrize("rl_reward", ["running_std", "authors"])
def test_rollout_reward_in_one_pass_equals_the_per_step_reward(rl_reward):
    """One batched pass over a rollout gives what one call per step (as the env steps) gives, running stats included."""
    ensemble = _ensemble_with_std([2.0, 0.5, 1.5])
    rng = np.random.default_rng(1)
    obs, action = rng.normal(size=(50, 2, 3)).astype(np.float32), rng.normal(size=(50, 2, 2))
    batched = tm.LearnedReward(ensemble, rl_reward, 0.1)(obs, action)
    per_step = tm.LearnedReward(ensemble, rl_reward, 0.1)
    stepwise = np.concatenate([per_step(obs[t : t + 1], action[t : t + 1]) for t in range(50)])
    # float32 matmuls sum in an order that depends on the batch size and the CPU (1.2e-7 apart on rewards of ~0.1 seen
    # on one machine); a running-stats error would be 1e-3 or more
    np.testing.assert_allclose(batched, stepwise, rtol=1e-5, atol=1e-6)


def test_running_std_rewards_follow_the_authors_wrapper():
    ensemble = _ensemble_with_std([1.0, 1.0])
    rng = np.random.default_rng(2)
    obs, action = rng.normal(size=(30, 1, 3)).astype(np.float32), np.zeros((30, 1, 2))
    with torch.no_grad():
        member_r = ensemble(torch.as_tensor(obs[:, 0])).numpy().T.astype(np.float64)  # (T, K)
    rms, normalised = tm.RunningMeanStd((2,)), []
    for r in member_r:  # VecTFPreferenceRewardNormalized: update with the step, divide by the running std, clip
        rms.update(r[None])
        normalised.append(np.clip(r / np.sqrt(rms.var + 1e-8), -10, 10))
    normalised = np.array(normalised)
    running = tm.LearnedReward(ensemble, "running_std", 0.0)(obs, action)[:, 0]
    authors = tm.LearnedReward(ensemble, "authors", 0.0)(obs, action)[:, 0]
    np.testing.assert_allclose(running, normalised.mean(1), rtol=1e-6)
    np.testing.assert_allclose(authors, normalised[:, -1] / 2, rtol=1e-6)  # the released code: the last member / K


def test_centred_reward_follows_drex_normalisation():
    """--centre-reward running: (r_k - running mean_k) / running std_k, clipped (D-REX's VecTFPreferenceRewardNormalizedV2);
    demos: the same with a fixed mean."""
    ensemble = _ensemble_with_std([1.0, 1.0])
    rng = np.random.default_rng(3)
    obs, action = rng.normal(2.0, 1.0, size=(30, 1, 3)).astype(np.float32), np.zeros((30, 1, 2))
    ensemble.biases[-1].data += 5.0  # a large offset in every member
    with torch.no_grad():
        member_r = ensemble(torch.as_tensor(obs[:, 0])).numpy().T.astype(np.float64)  # (T, K)
    rms, centred = tm.RunningMeanStd((2,)), []
    for r in member_r:
        rms.update(r[None])
        centred.append(np.clip((r - rms.mean) / np.sqrt(rms.var + 1e-8), -10, 10))
    reward = tm.LearnedReward(ensemble, "running_std", 0.0, centre="running")(obs, action)[:, 0]
    np.testing.assert_allclose(reward, np.array(centred).mean(1), rtol=1e-5, atol=1e-6)
    assert abs(reward[10:].mean()) < 0.5 < tm.LearnedReward(ensemble, "running_std", 0.0)(obs, action)[10:, 0].mean()
    # demos: a fixed offset, each member's mean on the given states; here the rollout's own states
    demo_mean, rms, fixed = member_r.mean(0), tm.RunningMeanStd((2,)), []
    for r in member_r:
        rms.update(r[None])
        fixed.append(np.clip((r - demo_mean) / np.sqrt(rms.var + 1e-8), -10, 10))
    reward = tm.LearnedReward(ensemble, "running_std", 0.0, "demos", obs[:, 0])(obs, action)[:, 0]
    np.testing.assert_allclose(reward, np.array(fixed).mean(1), rtol=1e-5, atol=1e-6)


def test_member_std_is_the_std_over_demo_states():
    demos = tm.load_demos(SHIPPED["HalfCheetah-v5"], "HalfCheetah-v5")[:3]
    args = tm.Args(ensemble_size=2, reward_steps=5, num_pairs=50, num_val_pairs=20)
    ensemble, _ = learn(demos, np.arange(3), args)
    obs = torch.as_tensor(np.concatenate([d.obs for d in demos]))
    with torch.no_grad():
        per_member = ensemble(obs)
    for k in range(2):
        assert ensemble.member_std[k].item() == pytest.approx(per_member[k].std().item(), rel=1e-5)
    np.testing.assert_allclose(
        tm.normalised_reward(ensemble, obs.numpy()), (per_member / ensemble.member_std[:, None]).mean(0)
    )


def test_running_mean_std_matches_numpy():
    data = np.random.default_rng(0).normal(3.0, 2.0, size=(1000, 4))
    rms = tm.RunningMeanStd((4,))
    for chunk in np.split(data, 10):
        rms.update(chunk)
    np.testing.assert_allclose(rms.mean, data.mean(0), rtol=1e-5)
    np.testing.assert_allclose(rms.var, data.var(0), rtol=1e-4)
    np.testing.assert_allclose(rms.normalize(data), np.clip((data - rms.mean) / np.sqrt(rms.var + 1e-8), -10, 10))


def test_running_mean_std_of_one_env_gives_the_same_bits_as_the_batch_formula():
    rng = np.random.default_rng(1)
    for shape in ((17,), ()):
        rms, mean, var, count = tm.RunningMeanStd(shape), np.zeros(shape), np.ones(shape), 1e-4
        for _ in range(500):
            x = rng.normal(2.0, 3.0, size=(1, *shape))
            rms.update(x)
            delta, total = x.mean(0) - mean, count + 1  # the parallel algorithm on a batch of one row
            mean, var = mean + delta / total, (var * count + x.var(0) + delta**2 * count / total) / total
            count = total
        assert np.array_equal(rms.mean, mean) and np.array_equal(rms.var, var) and rms.count == count


def test_make_env_applies_the_env_options():
    assert tm.make_env("Ant-v5")().observation_space.shape == (27,)  # Ant-v5 without contact forces


def _steps_until_done(env, seed):
    env.reset(seed=seed)
    env.action_space.seed(seed)
    for t in range(1, 2000):
        _, _, terminated, truncated, info = env.step(env.action_space.sample())
        if terminated or truncated:
            return t, terminated, env.unwrapped.is_healthy
    raise AssertionError("no episode end in 2,000 steps")


def test_fixed_horizon_runs_a_fallen_hopper_to_the_time_limit_and_leaves_halfcheetah_as_it_is():
    steps, terminated, healthy = _steps_until_done(tm.make_env("Hopper-v5")(), seed=0)
    assert steps < 100 and terminated and not healthy  # a random policy falls within a few dozen steps
    steps, terminated, healthy = _steps_until_done(tm.make_env("Hopper-v5", fixed_horizon=True)(), seed=0)
    assert steps == 1000 and not terminated and not healthy  # it lies fallen until the time limit
    for env_id in ("HalfCheetah-v5", "Ant-v5"):
        default, fixed = tm.make_env(env_id)(), tm.make_env(env_id, fixed_horizon=True)()
        off = {} if env_id == "HalfCheetah-v5" else {"terminate_when_unhealthy": False}  # HalfCheetah never terminates
        assert fixed.spec.kwargs == default.spec.kwargs | off


def test_help_shows_the_defaults_of_the_chosen_env(tmp_path):
    result = run_main("trex_mujoco.py", "--env", "Hopper-v5", "--help", cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    help_text = " ".join(result.stdout.split())
    assert "Hopper-v5.npz" in help_text and "HalfCheetah-v5.npz" not in help_text
    assert os.path.exists(os.path.join(tm.REPO_DIR, "demos", "Hopper-v5.npz"))


class _NullWriter:
    def add_scalar(self, *args, **kwargs):
        pass


# ---- learning quality and reproducibility on the shipped demos ----
def _small_reward(seed, steps):
    demos = tm.load_demos(SHIPPED["HalfCheetah-v5"], "HalfCheetah-v5")
    train = demos[: tm.STAGES["HalfCheetah-v5"][0]]
    args = tm.Args(seed=seed, ensemble_size=1, reward_steps=steps, num_pairs=2000, num_val_pairs=500)
    ensemble, val_acc = learn(train, np.arange(len(train)), args)
    return ensemble, val_acc, demos, len(train)


def test_reward_from_stage1_ranks_heldout_better_trajectories():
    ensemble, val_acc, demos, num_train = _small_reward(seed=1, steps=500)
    heldout = demos[num_train:]
    predicted = [tm.normalised_reward(ensemble, d.obs).sum() for d in heldout]
    rho = tm.spearman([d.true_return for d in heldout], predicted)
    assert val_acc[0] > 0.75
    assert rho >= 0.8, f"held-out Spearman {rho:.3f}"


def test_same_seed_gives_identical_reward_weights():
    first, _, _, _ = _small_reward(seed=3, steps=30)
    second, _, _, _ = _small_reward(seed=3, steps=30)
    other, _, _, _ = _small_reward(seed=4, steps=30)
    for key, value in first.state_dict().items():
        assert torch.equal(value, second.state_dict()[key]), key
    assert not torch.equal(first.weights[0], other.weights[0])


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
                [episode_returns[owner == i].mean() for i in range(len(traj_ptr) - 1)], f["traj_return"], rtol=1e-3
            )
            np.testing.assert_allclose(
                [f["x_position"][ep_ptr[1:] - 1][owner == i].mean() for i in range(len(traj_ptr) - 1)],
                f["traj_distance"],
                rtol=1e-4,
                atol=1e-4,
            )


# ---- bad input: one line, non-zero exit, nothing written ----
@pytest.mark.parametrize(
    "case",
    [
        "missing",
        "other_env",
        "other_env_options",
        "too_many",
        "corrupt",
        "unknown_env",
        "not_demo",
        "no_reward_model",
        "corrupt_reward_model",
        "snippet_len",
        "ctrl_cost",
        "text_file",
        "zero_demos",
        "negative_reward_steps",
        "short_run",
        "nonfinite",
    ],
)
def test_bad_input_gives_one_clear_line(case, tmp_path):
    corrupt = tmp_path / "corrupt.npz"
    corrupt.write_bytes(b"PK\x03\x04 this is not a zip archive")
    not_demo = tmp_path / "other.npz"
    np.savez(not_demo, x=np.zeros(3))
    text_file = tmp_path / "notes.txt"
    text_file.write_text("these are not demos\n")
    with_contact_forces = tmp_path / "ant105.npz"
    np.savez(
        with_contact_forces,
        **{k: np.zeros(1) for k in tm.DEMO_KEYS if k != "meta"},
        meta=np.asarray(json.dumps({"env_id": "Ant-v5", "env_kwargs": {}})),
    )
    if case == "nonfinite":  # the shipped Hopper demos with NaN observations
        with np.load(SHIPPED["Hopper-v5"]) as f:
            arrays = {k: f[k] for k in f.files}
        arrays["obs"][5:50] = np.nan
        np.savez(tmp_path / "nan.npz", **arrays)
    args, expected = {
        "nonfinite": (["--env", "Hopper-v5", "--demos", str(tmp_path / "nan.npz"), "--reward-only"], "NaN or inf) in obs;"),
        "missing": (["--demos", str(tmp_path / "nope.npz")], "python gen_demos_ppo.py --env HalfCheetah-v5"),
        "other_env": (["--env", "Hopper-v5", "--demos", SHIPPED["HalfCheetah-v5"]], "made for HalfCheetah-v5"),
        "other_env_options": (["--env", "Ant-v5", "--demos", str(with_contact_forces)], "made with env options {}"),
        "too_many": (["--num-demos", "500"], "need 500 demos"),
        "corrupt": (["--demos", str(corrupt)], "corrupt"),
        "unknown_env": (["--env", "Walker3d-v9"], "unknown env"),
        "not_demo": (["--demos", str(not_demo)], "not a demo file"),
        "no_reward_model": (["--reward-model", str(tmp_path / "nope.pt")], "not found"),
        "corrupt_reward_model": (["--reward-model", str(corrupt)], "cannot read reward model"),
        "snippet_len": (["--snippet-mode", "episode", "--snippet-len", "0"], "--snippet-len must be >= 1"),
        "ctrl_cost": (["--ctrl-cost", "-1"], "--ctrl-cost must be >= 0"),
        "text_file": (["--demos", str(text_file)], "is not a demo file (not an .npz archive)"),
        "zero_demos": (["--num-demos", "0"], "--num-demos must be >= 2"),
        "negative_reward_steps": (["--reward-steps", "-5"], "--reward-steps must be >= 1, got -5"),
        "short_run": (["--total-timesteps", "100"], "needs --total-timesteps >= 2048"),
    }[case]
    result = run_main("trex_mujoco.py", *args, "--run-name", "bad", cwd=tmp_path)
    assert result.returncode == 1
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: ") and expected in lines[0], result.stderr
    assert not (tmp_path / "runs").exists()


def test_bad_input_on_the_command_line_is_one_line_and_exit_status_1(tmp_path):
    result = run_script("trex_mujoco.py", "--demos", str(tmp_path / "nope.npz"), "--run-name", "bad", cwd=tmp_path)
    assert result.returncode == 1 and result.stderr.strip().splitlines() == [
        f"error: demo file '{tmp_path / 'nope.npz'}' not found; make one with: python gen_demos_ppo.py --env HalfCheetah-v5"
    ]
    assert not (tmp_path / "runs").exists()


@pytest.mark.parametrize("name", tm.COUNTS)
def test_every_count_below_one_is_refused(name):
    with pytest.raises(tm.UserError, match=f"--{name.replace('_', '-')} must be >= 1, got 0"):
        tm.check_inputs(tm.Args(**{name: 0}))


def test_stage_beyond_the_env_table_is_rejected():
    with pytest.raises(tm.UserError, match="has no stage 3"):
        tm.run(tm.Args(env="Ant-v5", stage=3))


@pytest.mark.parametrize("option", ["--snippet-mode", "--rl-reward", "--ranking"])
def test_unknown_choice_is_rejected_before_anything_is_written(option, tmp_path):
    result = run_main("trex_mujoco.py", option, "bogus", "--run-name", "bad", cwd=tmp_path)
    assert result.returncode != 0 and option in result.stderr and "bogus" in result.stderr
    assert not (tmp_path / "runs").exists()


# ---- end to end (< 60 s) ----
def test_tiny_end_to_end_run_writes_results_and_reloadable_artefacts(tmp_path, tiny_demo_file):
    result = run_script(
        "trex_mujoco.py", "--demos", str(tiny_demo_file), "--num-demos", "8", "--run-name", "tiny", *tiny_run(), cwd=tmp_path
    )
    assert result.returncode == 0, result.stderr
    run_dir = tmp_path / "runs" / "tiny"
    results = json.loads((run_dir / "results.json").read_text())
    for key in (
        "env",
        "algo",
        "seed",
        "stage",
        "num_demos",
        "ranking",
        "total_order_correctness",
        "demos",
        "reward",
        "policy",
        "total_timesteps",
        "wall_time_s",
        "command",
    ):
        assert key in results
    assert results["algo"] == "trex" and results["num_demos"] == 8 and results["total_timesteps"] == 2048
    assert results["ctrl_cost"] == 0.1  # the authors' weight
    assert results["cpu_time_s"] > 0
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
    again = tm.evaluate_policy(agent, obs_rms, "HalfCheetah-v5", 2, results["seed"] * 1000 + tm.EVAL_SEED_OFFSET)
    assert again["distances"] == pytest.approx(results["policy"]["distances"])

    # finished episodes reach TensorBoard, true and learned return side by side
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(run_dir)).Reload()
    assert len(events.Scalars("charts/episodic_return")) == 2
    assert len(events.Scalars("charts/learned_episodic_return")) == 2

    # a reward-only run on the saved ensemble gives the same predictions
    again = run_script(
        "trex_mujoco.py",
        "--demos",
        str(tiny_demo_file),
        "--num-demos",
        "8",
        "--run-name",
        "reuse",
        "--reward-only",
        "--reward-model",
        str(run_dir / "reward_model.pt"),
        cwd=tmp_path,
    )
    assert again.returncode == 0, again.stderr
    reused = json.loads((tmp_path / "runs" / "reuse" / "results.json").read_text())
    assert reused["policy"] is None
    assert [t["predicted_return"] for t in reused["reward"]["trajectories"]] == pytest.approx(
        [t["predicted_return"] for t in results["reward"]["trajectories"]], rel=1e-5
    )


def test_resume_continues_a_killed_run(tmp_path, tiny_demo_file):
    base = ["--demos", str(tiny_demo_file), "--num-demos", "8", "--run-name", "r"]
    first = run_script("trex_mujoco.py", *base, *tiny_run(), cwd=tmp_path)
    assert first.returncode == 0, first.stderr
    run_dir = tmp_path / "runs" / "r"
    (run_dir / "results.json").unlink()  # as if killed after its last checkpoint
    again = run_main("trex_mujoco.py", *base, *tiny_run(), cwd=tmp_path)
    assert again.returncode == 1 and "--resume" in again.stderr
    resumed = run_script("trex_mujoco.py", *base, *tiny_run(3072), "--resume", cwd=tmp_path)
    assert resumed.returncode == 0, resumed.stderr
    assert "resumed PPO at iteration 3" in resumed.stdout and "loaded reward ensemble" in resumed.stdout
    assert json.loads((run_dir / "results.json").read_text())["total_timesteps"] == 3072
