import csv
import functools
import importlib.util
import json
import os
import re
import types

import gymnasium as gym
import numpy as np
import pytest
import torch
from PIL import Image
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

import trex_atari as ta
from conftest import REPO, run_main, run_script

# the authors' published reward nets and human labels (github.com/hiwonjoon/ICML2019-TREX, MIT), shipped in the repo
REFERENCE = os.path.join(REPO, "reference", "icml2019_trex")
AUTHORS_PARAMS = os.path.join(REFERENCE, "breakout_progress_masking.params")
HUMAN_LABELS = os.path.join(REFERENCE, "breakout_human_rankings.csv")
SHIPPED = os.path.join(REPO, "demos", "BreakoutNoFrameskip-v4.npz")
ENV = "BreakoutNoFrameskip-v4"


def _benchmark(name):
    """A benchmarks/ script, imported as a module."""
    spec = importlib.util.spec_from_file_location(name, os.path.join(REPO, "benchmarks", f"{name}.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


ALE = _benchmark("atari_ale_vector_env")


# ---- preprocessing (paper §5.2 "Experimental Setup", App. D: score and lives masked) ----
def _breakout_stacks(*ram_edits):
    """Real Breakout stacks of the same 4 frames of one game, one per dict of console RAM edits made just before
    them (77: score, BCD; 57: lives; 101: the ball's height): all else on screen is the same."""
    env = ta.WarpFrame(gym.make(ENV))
    env.reset(seed=0)
    for action in [1] * 5 + [0] * 30:  # serve, then let the ball fly
        env.step(action)
    ale = env.unwrapped.ale
    state = ale.cloneState()
    stacks = []
    for ram in ram_edits:
        ale.restoreState(state)
        for address, value in ram.items():
            ale.setRAM(address, value)
        stacks.append(np.stack([env.step(0)[0] for _ in range(4)]))
    env.close()
    return np.stack(stacks)


def test_mask_hides_the_score_and_lives_of_real_breakout_frames_and_nothing_else():
    # as played; score 12 and 2 lives instead of 0 and 5; the ball moved up to just under the top wall
    stacks = _breakout_stacks({}, {77: 0x12, 57: 2}, {101: 20})
    plain, scored, ball_high = stacks
    top, bottom = ta.MASKS["Breakout"]
    score_rows = np.flatnonzero((plain != scored).any((0, 2)))
    assert len(score_rows) and score_rows.max() < top  # the new score and lives show, inside the masked rows
    ball_rows = np.flatnonzero((plain != ball_high).any((0, 2)))
    assert len(ball_rows) and ball_rows.min() >= top  # the ball, even at its highest, outside them
    x = ta.preprocess(stacks, ta.MASKS["Breakout"], "cpu")
    assert torch.equal(x[0], x[1]) and not torch.equal(x[0], x[2])
    assert torch.equal(x[:, :, top:], torch.as_tensor(stacks[:, :, top:]).float() / 255.0)  # the game itself untouched
    torch.manual_seed(0)
    net = ta.RewardNet()
    with torch.no_grad():
        masked = net(x)
        unmasked = net(ta.preprocess(stacks, (0, 0), "cpu"))
    assert masked[0] == masked[1] and unmasked[0] != unmasked[1]  # r_hat cannot read the score, unless unmasked
    assert masked[0] != masked[2]  # but sees the ball


def test_preprocess_scales_and_zeroes_the_masked_rows_of_all_frames():
    stacks = np.random.default_rng(0).integers(1, 256, (3, 4, 84, 84), dtype=np.uint8)
    x = ta.preprocess(stacks, ta.MASKS["Seaquest"], "cpu").numpy()
    assert np.all(x[:, :, :12] == 0) and np.all(x[:, :, 84 - 16 :] == 0)
    np.testing.assert_allclose(x[:, :, 12:68], stacks[:, :, 12:68] / 255.0, rtol=1e-6)


def test_area_resize_averages_boxes():
    w = ta.area_resize_matrix(210, 84)
    np.testing.assert_allclose(w.sum(1), 1.0, rtol=1e-6)  # a constant image stays constant
    image = np.random.default_rng(1).random((168, 160)).astype(np.float32)
    halves = ta.area_resize_matrix(168, 84) @ image @ ta.area_resize_matrix(160, 80).T
    np.testing.assert_allclose(halves, image.reshape(84, 2, 80, 2).mean((1, 3)), rtol=1e-5)


def test_stack_indices_pad_with_the_first_frame():
    assert ta.stack_indices([0, 2, 7]).tolist() == [[0, 0, 0, 0], [0, 0, 1, 2], [4, 5, 6, 7]]


# ---- pair sampler (paper §5.2 progress prior; App. D Enduro) ----
def _fake_demos(scores, lengths):
    return [
        ta.Demo(f"{50 * (i + 1):05d}", float(s), np.zeros((n, 84, 84), np.uint8), False)
        for i, (s, n) in enumerate(zip(scores, lengths))
    ]


def test_sampler_invariants_progress_prior_lengths_labels():
    demos = _fake_demos([0, 2, 2, 5, 9], [300, 120, 400, 260, 500])
    pairs = ta.ranked_pairs_by_score(demos)
    assert (1, 2) not in pairs and (2, 1) not in pairs  # equal scores give no pair
    lengths = np.array([len(d.frames) for d in demos])
    a, b, labels = ta.sample_pairs(lengths, pairs, 2000, (50, 100), False, np.random.default_rng(0))
    assert 0.4 < labels.mean() < 0.6
    for sa, sb, label in zip(a, b, labels):
        worse, better = (sa, sb) if label == 1 else (sb, sa)
        assert demos[worse[0]].true_return < demos[better[0]].true_return
        assert worse[1] <= better[1]  # progress prior: the better snippet starts no earlier
        assert worse[2] == better[2] and 25 <= worse[2] <= 50 and worse[3] == better[3] == 2
        for demo, start, count, stride in (sa, sb):
            assert start + stride * (count - 1) < lengths[demo]


def test_enduro_sampler_uses_whole_downsampled_trajectories():
    demos = _fake_demos([1, 3, 8], [900, 1000, 1200])
    lengths = np.array([len(d.frames) for d in demos])
    a, b, labels = ta.sample_pairs(lengths, ta.ranked_pairs_by_score(demos), 500, (50, 100), True, np.random.default_rng(0))
    assert set(a[:, 3]) == {3, 4, 5, 6} and np.all(a[:, 3] == b[:, 3])  # one shared stride
    assert set(a[:, 1]) == set(range(6))  # crops 0..5, each side on its own
    for demo, start, count, stride in np.concatenate([a, b]):
        assert count == len(range(start, lengths[demo], stride))


def test_loss_is_bradley_terry_cross_entropy():
    ra, rb = torch.tensor([1.0, -2.0]), torch.tensor([3.0, -1.0])
    expected = -(np.log(np.exp(3) / (np.exp(1) + np.exp(3))) + np.log(np.exp(-2) / (np.exp(-2) + np.exp(-1)))) / 2
    assert ta.trex_loss(ra, rb, torch.tensor([1, 0])).item() == pytest.approx(expected, rel=1e-6)


# ---- human preferences (paper §5.3 and App. F "Human rankings": the authors' Mechanical Turk labels) ----
@pytest.mark.skipif(not os.path.exists(HUMAN_LABELS), reason="reference label file absent")
def test_reference_preferences_parse_with_their_labels():
    with open(HUMAN_LABELS) as f:
        rows = list(csv.DictReader(f))
    scores = {row[n]: float(row[f"score{n}"]) for row in rows for n in "AB"}  # the authors' demos, as the CSV scores them
    demos = [
        ta.Demo(f"{50 * (i + 1):05d}", scores.get(f"{50 * (i + 1):05d}", 0.0), np.zeros((200, 84, 84), np.uint8), False)
        for i in range(12)
    ]
    pairs = ta.read_preferences(HUMAN_LABELS, demos)
    assert len(pairs) == len(rows) == 59
    names = [d.name for d in demos]
    prefers_b = [names[better] == row["B"] for (worse, better), row in zip(pairs, rows)]
    assert np.mean(prefers_b) == pytest.approx(0.881, abs=5e-4)
    assert all((row["label"] == "1") == p for row, p in zip(rows, prefers_b))


@pytest.mark.parametrize(
    "content, expected",
    [
        ("A,B,label\n00050,00100,2\n", "line 2: expected A,B,label with label 0 or 1"),
        ("A,B,label\n00050\n", "line 2"),
        ("A,B,label\n00050,00999,1\n", "demo '00999' is not in the demo file"),
        ("X,Y,Z\n", "line 1: expected a header"),
    ],
)
def test_bad_preferences_are_one_clear_error(tmp_path, content, expected):
    path = tmp_path / "labels.csv"
    path.write_text(content)
    with pytest.raises(ta.UserError, match=expected):
        ta.read_preferences(str(path), _fake_demos([0, 1], [100, 100]))


@pytest.mark.skipif(not (os.path.exists(HUMAN_LABELS) and os.path.exists(SHIPPED)), reason="reference labels or demos absent")
def test_labels_of_other_trajectories_with_the_same_names_are_refused():
    """The authors' Breakout labels name demos 00050..00600 as ours do, but their scoreA/scoreB are of the authors'
    demos (their 00200 scored 14, ours 7): the shipped demos must not be trained on them."""
    with np.load(SHIPPED) as f:
        names, scores, held = f["episode_name"], f["episode_return"], f["episode_extrapolation"]
    demos = [
        ta.Demo(str(n), float(s), np.zeros((1, 84, 84), np.uint8), False) for n, s, h in zip(names, scores, held) if not h
    ]
    with pytest.raises(
        ta.UserError, match="line 2: demo 00200 scored 14 by the CSV but 7 in the demo file: the labels describe other"
    ):
        ta.read_preferences(HUMAN_LABELS, demos)


def test_preferences_saved_by_a_spreadsheet_with_a_bom_are_read(tmp_path):
    path = tmp_path / "labels.csv"
    path.write_bytes("A,B,label,scoreA,scoreB\r\n00050,00100,1,0,1\r\n00100,00050,0,1,0\r\n".encode("utf-8-sig"))
    assert path.read_bytes().startswith(b"\xef\xbb\xbf")
    assert ta.read_preferences(str(path), _fake_demos([0, 1], [100, 100])) == [(0, 1), (0, 1)]


# ---- the authors' published reward (their Breakout reward net, trained as in paper §5.2) ----
@pytest.mark.skipif(not os.path.exists(AUTHORS_PARAMS), reason="reference reward file absent")
def test_authors_reward_loads_strictly(tmp_path):
    net = ta.load_reward_model(AUTHORS_PARAMS, ENV, "cpu")
    assert sum(p.numel() for p in net.parameters()) == 64_513
    state = torch.load(AUTHORS_PARAMS, map_location="cpu", weights_only=True)
    state["extra.weight"] = torch.zeros(1)
    torch.save(state, tmp_path / "bad.params")
    with pytest.raises(ta.UserError, match="conv1..conv4, fc1, fc2"):
        ta.load_reward_model(str(tmp_path / "bad.params"), ENV, "cpu")


def test_per_state_ranking_is_free_of_the_constant_that_pairs_leave_open():
    """Two rewards that differ by a constant train identically on equal-length pairs. On games that get
    longer as they score more, the summed return flips with the constant's sign; the mean per state not."""

    class BrightnessPlus(torch.nn.Module):
        def __init__(self, c):
            super().__init__()
            self.c = c

        def forward(self, x):
            return x.mean((1, 2, 3)) + self.c

    demos = [ta.Demo(f"{i:05d}", float(i), np.full((20 + 10 * i, 84, 84), 20 * i, np.uint8), i >= 3) for i in range(6)]
    metrics = {}
    for c in (-1.0, 1.0):
        metrics[c], _ = ta.evaluate_reward(BrightnessPlus(c), demos, ta.MASKS["Breakout"], "cpu")
    assert metrics[-1.0]["spearman_all"] == pytest.approx(-1.0) and metrics[1.0]["spearman_all"] == pytest.approx(1.0)
    for c in (-1.0, 1.0):
        assert metrics[c]["spearman_all_per_state"] == pytest.approx(1.0)
        assert metrics[c]["spearman_heldout_per_state"] == pytest.approx(1.0)


@pytest.mark.skipif(
    not (os.path.exists(AUTHORS_PARAMS) and os.path.exists(SHIPPED)),
    reason="reference reward or shipped Breakout demos absent",
)
def test_authors_reward_rises_with_the_score_of_shipped_demos():
    """The authors' Breakout reward, on our preprocessing, rises as bricks go and ranks the
    shipped games (12 demos + 51 extrapolation games) by score. Measured: Spearman(score, mean r_hat per
    state) 0.83; within each scoring game Spearman(t, r_t) min 0.95, median 0.99. Its summed return
    ranks them backwards (-0.71): r_hat is negative per state (-4.78 .. -0.33), longer games score more, and the
    equal-length pairs it was trained on leave that constant free (README, "Predicted returns on Atari")."""
    net = ta.load_reward_model(AUTHORS_PARAMS, ENV, "cpu")
    demos = ta.load_demos(SHIPPED, ENV)
    assert len(demos) == 63 and sum(d.extrapolation for d in demos) == 51
    rewards = [ta.per_state_rewards(net, d.frames, ta.MASKS["Breakout"], "cpu") for d in demos]
    assert ta.spearman([d.true_return for d in demos], [r.mean() for r in rewards]) >= 0.75
    rise = [ta.spearman(np.arange(len(r)), r) for r, d in zip(rewards, demos) if d.true_return > 0]
    assert np.median(rise) >= 0.95 and min(rise) >= 0.9


# ---- demo files: replay, cache, frames form, divergence ----
SHIPPED_ATARI = sorted(
    f for f in os.listdir(os.path.join(REPO, "demos")) if "NoFrameskip-v4" in f and not f.endswith(".frames.npz")
)


# replay runs at about 700 agent steps/s on one free core (Seaquest's last 3 games, 3,276 steps in 4.8 s): a whole file
# takes a minute or more, so only the Breakout files, whose frames other tests load anyway, are replayed whole
WHOLE_FILE_REPLAY = ("BreakoutNoFrameskip-v4.npz", "BreakoutNoFrameskip-v4_gail.npz")


@functools.cache
def replay_shipped(name, e):
    """Episode e of a shipped replay-form file, replayed from scratch: (frames, score); cached, so that the two tests
    below replay a file's last game once."""
    with np.load(os.path.join(REPO, "demos", name)) as f:
        ptr, seeds, actions = f["episode_ptr"], f["episode_seed"], f["actions"]
    frames, rewards = ta.replay_episode(name.split("_")[0].removesuffix(".npz"), seeds[e], actions[ptr[e] : ptr[e + 1]])
    return frames, rewards.sum()


@pytest.mark.parametrize("name", SHIPPED_ATARI)
def test_every_shipped_atari_demo_file_replays_to_its_recorded_scores(name):
    """Each game of a shipped replay-form file regenerates its recorded score: the first and the last game here from
    scratch, and, for the Breakout files, every game through load_demos (which replays the file, or reads the frames a
    replay cached beside it)."""
    env_id = name.split("_")[0].removesuffix(".npz")
    path = os.path.join(REPO, "demos", name)
    with np.load(path) as f:
        ptr, scores = f["episode_ptr"], f["episode_return"]
    for e in (0, len(scores) - 1):
        frames, score = replay_shipped(name, e)
        assert score == scores[e] and len(frames) == ptr[e + 1] - ptr[e] + 1
    if name in WHOLE_FILE_REPLAY:
        demos = ta.load_demos(path, env_id)
        assert sorted(d.true_return for d in demos) == sorted(scores.tolist())


@pytest.mark.parametrize("name", [n for n in SHIPPED_ATARI if "_" not in n])
def test_each_shipped_game_has_a_mask_that_hides_rows_with_content(name):
    """The game's MASKS entry zeroes its rows in every frame of a stack, and those rows show something (score,
    lives, ...) in the game's real frames (the file's last game); the rest of the screen is untouched."""
    env_id = name.removesuffix(".npz")
    top, bottom = ta.MASKS[ta.game_of(env_id)]
    with np.load(os.path.join(REPO, "demos", name)) as f:
        frames = replay_shipped(name, len(f["episode_return"]) - 1)[0]
    stacks = frames[ta.stack_indices(np.arange(len(frames)))]
    x = ta.preprocess(stacks, (top, bottom), "cpu")
    hidden = np.concatenate([stacks[:, :, :top], stacks[:, :, 84 - bottom :]], axis=2)
    assert hidden.size and (hidden != hidden[:1]).any()  # the masked rows change during the game
    assert not x[:, :, :top].any() and not x[:, :, 84 - bottom :].any()
    assert torch.equal(x[:, :, top : 84 - bottom], torch.as_tensor(stacks[:, :, top : 84 - bottom]).float() / 255.0)


def test_replay_reproduces_the_recorded_scores_and_caches(tiny_atari_demos, tmp_path):
    path = tmp_path / "demos.npz"
    path.write_bytes(open(tiny_atari_demos, "rb").read())
    demos = ta.load_demos(str(path), ENV)
    assert (tmp_path / "demos.frames.npz").exists()
    with np.load(path) as f:
        assert sorted(d.name for d in demos) == sorted(f["episode_name"].tolist())
        lengths = dict(zip(f["episode_name"].tolist(), f["episode_length"].tolist()))
    assert all(len(d.frames) == lengths[d.name] + 1 and d.frames.dtype == np.uint8 for d in demos)
    again = ta.load_demos(str(path), ENV)  # from the cache
    assert all(np.array_equal(x.frames, y.frames) for x, y in zip(demos, again))
    demo_scores = [d.true_return for d in demos if not d.extrapolation]
    assert demo_scores == sorted(demo_scores) and [d.extrapolation for d in demos] == [False] * 3 + [True] * 2


def test_a_frame_cache_that_cannot_be_written_leaves_no_partial_file(tiny_atari_demos, tmp_path, monkeypatch, capsys):
    path = tmp_path / "demos.npz"
    path.write_bytes(open(tiny_atari_demos, "rb").read())

    def disk_full(f, **arrays):
        f.write(b"half a cache")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(ta.np, "savez_compressed", disk_full)
    demos = ta.load_demos(str(path), ENV)
    assert len(demos) == 5 and "note: could not cache the replayed frames" in capsys.readouterr().out
    assert sorted(os.listdir(tmp_path)) == ["demos.npz"]


def test_replay_that_diverges_is_one_clear_error(tiny_atari_demos, tmp_path):
    with np.load(tiny_atari_demos) as f:
        data = {k: f[k] for k in f.files}
    data["episode_return"] = data["episode_return"] + 1
    np.savez(tmp_path / "wrong.npz", **data)
    with pytest.raises(ta.UserError, match="replay of episode .* gave score .* the file says"):
        ta.load_demos(str(tmp_path / "wrong.npz"), ENV)


def test_frames_form_loads_like_the_replay(tiny_atari_demos, tmp_path):
    demos = ta.load_demos(str(tiny_atari_demos), ENV)
    np.savez(
        tmp_path / "own.npz",
        frames=np.concatenate([d.frames for d in demos]),
        episode_ptr=np.cumsum([0] + [len(d.frames) for d in demos]),
        episode_return=[d.true_return for d in demos],
        episode_name=[d.name for d in demos],
        episode_extrapolation=[d.extrapolation for d in demos],
        meta=json.dumps({"env_id": ENV}),
    )
    own = ta.load_demos(str(tmp_path / "own.npz"), ENV)
    assert [d.name for d in own] == [d.name for d in demos]
    assert all(np.array_equal(x.frames, y.frames) for x, y in zip(own, demos))


def test_gen_demos_atari_file_layout(tiny_atari_demos):
    with np.load(tiny_atari_demos, allow_pickle=False) as f:
        meta = json.loads(str(f["meta"]))
        assert meta["env_id"] == ENV and meta["form"] == "replay" and "ale_py" in meta["versions"]
        assert f["episode_name"].tolist() == ["00001", "00002", "00003", "00004", "00004_1"]
        assert f["episode_extrapolation"].tolist() == [False, False, False, True, True]
        assert f["actions"].dtype == np.uint8 and f["episode_ptr"][-1] == len(f["actions"])
        assert np.array_equal(np.diff(f["episode_ptr"]), f["episode_length"])


# ---- the script as a user runs it ----
def test_env_dependent_defaults_are_filled_before_parsing(capsys, monkeypatch):
    breakout = ta.parse_args([])
    assert (breakout.enduro_mode, breakout.num_pairs, breakout.reward_steps) == (False, 6000, 30_000)
    assert breakout.demos == os.path.join(REPO, "demos", f"{ENV}.npz")
    enduro = ta.parse_args(["--env", "EnduroNoFrameskip-v4"])
    assert (enduro.enduro_mode, enduro.num_pairs, enduro.reward_steps) == (True, 2000, 10_000)
    assert enduro.demos == os.path.join(REPO, "demos", "EnduroNoFrameskip-v4.npz")
    assert ta.parse_args(["--env-id=EnduroNoFrameskip-v4", "--no-enduro-mode"]).num_pairs == 6000
    forced = ta.parse_args(["--enduro-mode", "--reward-steps", "7"])
    assert (forced.enduro_mode, forced.num_pairs, forced.reward_steps) == (True, 2000, 7)
    monkeypatch.setenv("COLUMNS", "250")  # one line per option
    with pytest.raises(SystemExit):
        ta.parse_args(["--env", "EnduroNoFrameskip-v4", "--help"])
    help_text = capsys.readouterr().out
    assert re.search(r"--num-pairs INT .*\(default: 2000\)", help_text)
    assert re.search(r"--reward-steps INT .*\(default: 10000\)", help_text)


@pytest.mark.parametrize("content", [None, b"not a torch file"])
def test_a_reward_model_that_fails_to_load_leaves_no_run_folder(tiny_atari_demos, tmp_path, monkeypatch, content):
    model = tmp_path / "model.pt"
    if content is not None:
        model.write_bytes(content)
    monkeypatch.chdir(tmp_path)
    args = ta.Args(demos=str(tiny_atari_demos), reward_model=str(model), reward_only=True, run_name="bad")
    with pytest.raises(ta.UserError, match="not found" if content is None else "cannot load reward model"):
        ta.run(args)
    assert not (tmp_path / "runs").exists()


@pytest.mark.parametrize(
    "args, expected",
    [
        (["--env", "Hopper-v5"], "is not an Atari env"),
        (["--env", "Pacman3000-v9"], "unknown env"),
        (["--env", "AsterixNoFrameskip-v4", "--demos", "nope.npz"], "demo file 'nope.npz' not found"),
        (["--total-timesteps", "2000", "--anneal-timesteps", "1000"], "--anneal-timesteps 1000 is below"),
        # checked before the demos are replayed, so a mistyped --run-name fails at once
        (["--demos", "nope.npz", "--resume"], "--resume: no run folder runs/bad"),
        (["--demos", "notes.txt"], "'notes.txt' is not a demo file"),
        (["--reward-steps", "-5"], "--reward-steps is -5; it is a count, pass 1 or more"),
        (["--total-timesteps", "-1"], "--total-timesteps is -1; it is a count"),
        (["--num-pairs", "0"], "--num-pairs is 0"),
        (["--num-val-pairs", "0"], "--num-val-pairs is 0"),
        (["--reward-batch-size", "0"], "--reward-batch-size is 0"),
        (["--num-envs", "0"], "--num-envs is 0"),
        (["--num-steps", "-3"], "--num-steps is -3"),
        (["--num-minibatches", "0"], "--num-minibatches is 0"),
        (["--update-epochs", "0"], "--update-epochs is 0"),
        (["--eval-episodes", "0"], "--eval-episodes is 0"),
        (["--save-every", "0"], "--save-every is 0"),
        (["--min-snippet-len", "0"], "--min-snippet-len is 0"),
        (["--max-snippet-len", "50"], "need 1 <= --min-snippet-len < --max-snippet-len"),
        (["--total-timesteps", "100"], "one PPO update is --num-envs x --num-steps = 1152 agent steps"),
        (["--num-minibatches", "5000"], "--num-minibatches at most that"),
        (
            ["--demos", "nan.npz"],
            "demo file 'nan.npz' has non-finite values (NaN or inf) in episode_return; regenerate it: python gen_demos_ppo.py",
        ),
        (
            ["--demos", "own.npz", "--preferences", "labels.csv"],
            "'labels.csv' line 3: 6 fields, the header has 5; remove the extra field",
        ),
    ],
)
def test_bad_input_gives_one_clear_line(tmp_path, args, expected):
    (tmp_path / "notes.txt").write_text("not a demo file, just notes\n")
    for name, scores in (("own.npz", [0.0, 1.0]), ("nan.npz", [np.nan, 1.0])):  # frames form: 2 demos of 3 frames
        meta = json.dumps({"env_id": ENV})
        frames, ptr = np.zeros((6, 84, 84), np.uint8), [0, 3, 6]
        np.savez(tmp_path / name, frames=frames, episode_ptr=ptr, episode_return=scores, episode_name=["1", "2"], meta=meta)
    (tmp_path / "labels.csv").write_text("A,B,label,scoreA,scoreB\n1,2,1,0,1\n2,1,0,1,0,9\n")
    result = run_main("trex_atari.py", *args, "--run-name", "bad", cwd=tmp_path)
    assert result.returncode == 1
    lines = [line for line in result.stderr.splitlines() if line.strip() and not line.startswith(("A.L.E", "[Powered"))]
    assert lines[-1].startswith("error: ") and expected in lines[-1], result.stderr
    if "Asterix" in args[1]:
        assert lines[0].startswith("warning: no score mask for Asterix")
    assert "pickle" not in result.stderr
    assert not (tmp_path / "runs").exists()


def test_capture_video_saves_the_first_evaluation_game_one_frame_a_step(tmp_path, monkeypatch):
    """A fresh agent's games: the video holds the 210x160 screen after the first game's reset and after each of its steps,
    at 15 steps a second (the console's 60 frames/s, 4 a step); WebP shows a repeated frame as one of longer duration.
    Without a video path the env does not render."""
    made, make_env = [], ta.make_env

    def counted(*args, **kwargs):  # the evaluation env, with the length of each game
        env = gym.wrappers.RecordEpisodeStatistics(make_env(*args, **kwargs)())
        made.append(env)
        return lambda: env

    monkeypatch.setattr(ta, "make_env", counted)
    torch.manual_seed(0)
    agent = ta.Agent(types.SimpleNamespace(single_action_space=gym.spaces.Discrete(4)))
    path = tmp_path / "videos" / "run" / "eval-episode-0.webp"
    ta.evaluate_policy(agent, ENV, 2, 17, "cpu", str(path))
    video, ends = Image.open(path), []
    for i in range(video.n_frames):
        video.seek(i)
        video.load()
        ends.append(video.info["timestamp"] + video.info["duration"])
    length = made[0].length_queue[0]
    assert path.stat().st_size > 0 and video.size == (160, 210) and os.listdir(path.parent) == [path.name]
    assert ends[-1] == pytest.approx(1000 * (length + 1) / 15, abs=1) and 1 < video.n_frames <= length + 1
    ta.evaluate_policy(agent, ENV, 1, 17, "cpu")
    assert made[0].render_mode == "rgb_array" and made[1].render_mode is None


# ---- PPO on the learned reward (paper §5.2) ----
def test_rollout_rewards_equal_the_per_step_sigmoid_of_r_hat():
    torch.manual_seed(0)
    net, mask = ta.RewardNet().eval(), ta.MASKS["Breakout"]
    frames = torch.randint(0, 256, (3, 100, 4, 84, 84), dtype=torch.uint8)  # 300 stacks: two passes of 256 and 44
    batched = ta.rollout_rewards(net, frames, mask, torch.device("cpu"))
    with torch.no_grad():
        per_step = torch.stack([torch.sigmoid(net(ta.preprocess(frames[t], mask, torch.device("cpu")))) for t in range(3)])
    assert batched.shape == (3, 100)
    torch.testing.assert_close(batched, per_step, rtol=0, atol=1e-6)


class ConstantReward(torch.nn.Module):
    def forward(self, x):
        return torch.zeros(len(x))


@pytest.mark.parametrize("make_envs", [ta.make_vector_env, ALE.AleVectorGames], ids=["gymnasium", "ale"])
def test_each_game_is_logged_with_its_own_learned_return_and_a_schedule_prefix_anneals_partly(tmp_path, make_envs):
    """r_hat = 0 gives sigmoid(0) = 1/2 a step, so every logged game's learned return is half its length. The 4 updates
    are the first quarter of a 16-update schedule (--anneal-timesteps)."""
    args = ta.Args(env=ENV, total_timesteps=1024, anneal_timesteps=4096, num_envs=2, num_steps=128, save_every=10**9)
    writer = ta.SummaryWriter(str(tmp_path))
    ta.train_ppo(ConstantReward(), ta.MASKS["Breakout"], args, torch.device("cpu"), str(tmp_path), writer, make_envs)
    writer.close()
    events = EventAccumulator(str(tmp_path)).Reload()
    learned = events.Scalars("charts/learned_episodic_return")
    lengths = events.Scalars("charts/episodic_length")
    assert len(learned) == len(lengths) == len(events.Scalars("charts/episodic_return")) >= 2
    assert [e.step for e in learned] == [e.step for e in lengths]
    assert [e.value for e in learned] == [0.5 * e.value for e in lengths]
    lr = [e.value for e in events.Scalars("charts/learning_rate")]
    np.testing.assert_allclose(lr, args.learning_rate * (1 - np.arange(4) / 16), rtol=1e-6)


def test_ale_vector_env_ends_an_episode_at_a_lost_life_and_reports_each_game_with_its_true_score():
    envs = ALE.AleVectorGames(ENV, 2)
    _, info = envs.reset(seed=0)
    lives, score, rng = info["lives"].copy(), np.zeros(2), np.random.default_rng(0)
    life_losses, games = 0, []
    while len(games) < 2:
        obs, reward, terminations, truncations, info = envs.step(rng.integers(0, envs.single_action_space.n, 2))
        score += reward
        over = info.get("final_info", {}).get("_game_return", np.zeros(2, bool))
        for i in range(2):
            if over[i]:
                assert terminations[i] or truncations[i]
                games.append(info["final_info"]["game_return"][i])
                assert games[-1] == score[i]
                score[i] = 0
            elif terminations[i]:  # a lost life: the game goes on, its next state is the final one
                assert info["lives"][i] == lives[i] - 1
                np.testing.assert_array_equal(info["final_obs"][i], obs[i])
                life_losses += 1
        lives = info["lives"].copy()
    assert life_losses >= 4 * len(games)  # Breakout: 5 lives a game


def test_ale_vector_env_plays_the_same_game_as_our_stack_with_nearly_the_same_frames():
    """Both without no-op and FIRE starts, so that the emulators stay in step; ale-py grays before the max-pool."""
    ours = ta.FrameStackObservation(ta.WarpFrame(ta.MaxAndSkip(gym.make(ENV))), 4)
    native = ALE.AtariVectorEnv(ALE.rom_name(ENV), 1, noop_max=0, use_fire_reset=False, reward_clipping=False, num_threads=1)
    ours.reset(seed=0)
    native.reset(seed=0)
    rng, differing, score = np.random.default_rng(0), [], 0.0
    for t in range(150):
        action = int(rng.integers(4))
        obs, reward, terminated, _, _ = ours.step(action)
        obs_native, reward_native, terminated_native, _, _ = native.step(np.array([action]))
        assert (reward, terminated) == (reward_native[0], terminated_native[0])
        score += reward
        if t >= 3:  # at a reset our stack repeats the first frame, ale-py pads with zeros
            differing.append((np.asarray(obs) != obs_native[0]).mean())
    assert score > 0 and 0 < np.mean(differing) < 0.01


def test_tiny_end_to_end_run(tiny_atari_demos, tiny_trex_atari_run, tmp_path):
    run_dir = tiny_trex_atari_run  # 40 reward steps, one PPO update of 2 envs x 128 steps, one evaluation game
    results = json.loads((run_dir / "results.json").read_text())
    assert results["algo"] == "trex" and results["env"] == ENV and results["num_demos"] == 3
    assert set(results) >= {"env", "algo", "seed", "policy", "total_timesteps", "wall_time_s", "command", "args"}
    assert results["cpu_time_s"] > 0
    assert set(results["policy"]) >= {"episodes", "mean_return", "std_return", "returns"}
    assert set(results["reward"]) >= {
        "val_accuracy",
        "pearson_all",
        "spearman_all",
        "pearson_heldout",
        "spearman_heldout",
        "spearman_all_per_state",
        "spearman_heldout_per_state",
    }
    assert results["policy"]["episodes"] == 1 and "best_episode" in results["policy"]
    assert results["total_timesteps"] == 256 and results["demos"]["best_return"] == max(
        t["true_return"] for t in results["reward"]["trajectories"] if t["demo"]
    )
    for name in ("extrapolation.png", "attention.png", "reward_model.pt", "policy.pt", "checkpoint.pt"):
        assert (run_dir / name).stat().st_size > 0
    policy = torch.load(run_dir / "policy.pt", map_location="cpu", weights_only=True)
    assert set(policy) == {"env", "agent", "obs_rms"} and policy["env"] == ENV and policy["obs_rms"] is None
    ta.Agent(types.SimpleNamespace(single_action_space=gym.spaces.Discrete(4))).load_state_dict(policy["agent"])  # strict
    events = EventAccumulator(str(run_dir))
    events.Reload()
    tags = set(events.Tags()["scalars"])
    assert tags >= {
        "charts/learning_rate",
        "charts/SPS",
        "losses/value_loss",
        "losses/policy_loss",
        "losses/entropy",
        "losses/old_approx_kl",
        "losses/approx_kl",
        "losses/clipfrac",
        "losses/explained_variance",
    }
    assert [e.step for e in events.Scalars("losses/clipfrac")] == [256]  # one PPO update of 2 envs x 128 steps
    reused = run_script(
        "trex_atari.py",
        "--demos",
        str(tiny_atari_demos),
        "--reward-model",
        str(run_dir / "reward_model.pt"),
        "--reward-only",
        "--num-val-pairs",
        "20",
        "--no-attention-maps",
        "--run-name",
        "reuse",
        cwd=tmp_path,
    )
    assert reused.returncode == 0, reused.stderr
    again = json.loads((tmp_path / "runs" / "reuse" / "results.json").read_text())
    assert again["policy"] is None
    assert again["reward"]["trajectories"] == results["reward"]["trajectories"]  # the same net, reloaded


def test_phase_times_benchmark_times_each_phase_of_an_unchanged_run(tiny_atari_demos, tmp_path):
    argv = ["--demos", str(tiny_atari_demos), "--num-pairs", "10", "--num-val-pairs", "5", "--reward-steps", "5"]
    argv += ["--total-timesteps", "128", "--num-envs", "2", "--num-steps", "64", "--eval-episodes", "1", "--no-attention-maps"]
    result = run_script("benchmarks/atari_phase_times.py", *argv, "--run-name", "timed", cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    times = json.loads((tmp_path / "runs" / "timed" / "phase_times.json").read_text())
    assert list(times) == ["demos", "reward", "reward_evaluation", "ppo", "policy_evaluation"]
    results = json.loads((tmp_path / "runs" / "timed" / "results.json").read_text())
    assert all(t > 0 for t in times.values()) and sum(times.values()) <= results["wall_time_s"]


def test_resume_continues_ppo_from_its_checkpoint(tiny_atari_demos, tmp_path):
    common = [
        "--demos",
        str(tiny_atari_demos),
        "--num-pairs",
        "20",
        "--num-val-pairs",
        "10",
        "--reward-steps",
        "10",
        "--num-envs",
        "2",
        "--num-steps",
        "64",
        "--eval-episodes",
        "1",
        "--save-every",
        "1",
        "--no-attention-maps",
        "--run-name",
        "r",
    ]
    first = run_script("trex_atari.py", *common, "--total-timesteps", "256", cwd=tmp_path)
    assert first.returncode == 0, first.stderr
    model = (tmp_path / "runs" / "r" / "reward_model.pt").read_bytes()
    resumed = run_script("trex_atari.py", *common, "--total-timesteps", "384", "--resume", cwd=tmp_path)
    assert resumed.returncode == 0, resumed.stderr
    assert "resumed PPO at update 3" in resumed.stdout and "loaded reward net from runs/r/reward_model.pt" in resumed.stdout
    assert json.loads((tmp_path / "runs" / "r" / "results.json").read_text())["total_timesteps"] == 384
    assert (tmp_path / "runs" / "r" / "reward_model.pt").read_bytes() == model  # reward learning not repeated
    again = run_main("trex_atari.py", *common, "--total-timesteps", "256", cwd=tmp_path)
    assert again.returncode == 1 and "already holds a run" in again.stderr


def test_reward_learning_killed_midway_resumes_to_the_same_net(tiny_atari_demos, tmp_path, monkeypatch):
    """A kill after step 3 of 5 (checkpoints every 2 steps, 3 pairs an epoch, so the resumed steps start a new epoch's
    order) and a second call on the checkpoint give the net of an uninterrupted run, bit for bit; without --resume the
    run folder that holds the checkpoint is refused."""
    monkeypatch.setattr(ta, "REWARD_LOG_EVERY", 2)
    argv = ["--demos", str(tiny_atari_demos), "--num-pairs", "3", "--reward-steps", "5"]
    args = ta.parse_args(argv)
    demos = [d for d in ta.load_demos(args.demos, ENV) if not d.extrapolation]
    ranked, frames = ta.ranked_pairs_by_score(demos), [d.frames for d in demos]
    lengths = np.array([len(f) for f in frames])
    val = ta.sample_pairs(lengths, ranked, 4, (50, 100), False, np.random.default_rng(0))
    train = ta.sample_pairs(lengths, ranked, args.num_pairs, (50, 100), False, np.random.default_rng([args.seed, 1]))
    writer = ta.SummaryWriter(str(tmp_path / "tb"))
    tail = (args.seed, args.reward_steps, args.reward_batch_size, args.reward_lr)
    learn = functools.partial(ta.learn_reward, frames, train, val, ta.MASKS["Breakout"], "cpu", writer, *tail)
    torch.manual_seed(1)
    straight, straight_acc = learn(str(tmp_path / "a.pt"))

    real_loss, calls = ta.trex_loss, []

    def killed_at_step_4(*a):
        calls.append(1)
        if len(calls) == 4:
            raise KeyboardInterrupt
        return real_loss(*a)

    monkeypatch.setattr(ta, "trex_loss", killed_at_step_4)
    torch.manual_seed(1)
    with pytest.raises(KeyboardInterrupt):
        learn(str(tmp_path / "b.pt"))
    monkeypatch.setattr(ta, "trex_loss", real_loss)
    assert torch.load(tmp_path / "b.pt", weights_only=False)["step"] == 2
    torch.manual_seed(2)  # the resumed net's initial weights are replaced by the checkpoint's
    resumed, resumed_acc = learn(str(tmp_path / "b.pt"))
    writer.close()
    assert resumed_acc == straight_acc
    assert all(torch.equal(x, y) for x, y in zip(straight.state_dict().values(), resumed.state_dict().values()))

    monkeypatch.chdir(tmp_path)
    (tmp_path / "runs" / "killed").mkdir(parents=True)
    (tmp_path / "runs" / "killed" / "reward_checkpoint.pt").write_bytes(b"")
    with pytest.raises(ta.UserError, match="already holds a run; pass --resume"):
        ta.run(ta.parse_args(["--demos", args.demos, "--run-name", "killed"]))
