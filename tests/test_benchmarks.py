import importlib.util
import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest

from conftest import REPO, run_script

spec = importlib.util.spec_from_file_location("sweep", os.path.join(REPO, "benchmarks", "sweep.py"))
sweep = importlib.util.module_from_spec(spec)
spec.loader.exec_module(sweep)


def _arg(run, flag):
    return run.argv[run.argv.index(flag) + 1] if flag in run.argv else None


# ---- grid expansion ----
def test_table5_grid_has_every_cell_and_ppo_seeds_reuse_a_reward_of_the_same_cell():
    runs = sweep.expand(sweep.Args())
    names = [run.name for run in runs]
    assert len(names) == len(set(names))
    cells = {(_arg(r, "--env"), int(_arg(r, "--stage"))) for r in runs}
    assert cells == {(env, stage) for env, stages in sweep.STAGES.items() for stage in stages}  # 8 cells, no Ant stage 3
    by_name = {run.name: run for run in runs}
    for i, run in enumerate(runs):
        if run.needs is None:
            continue
        reward = by_name[run.needs]
        assert runs.index(reward) < i and "--reward-only" in reward.argv
        assert _arg(run, "--reward-model") == os.path.join("runs", reward.name, "reward_model.pt")
        for flag in ("--env", "--stage", "--ranking"):
            assert _arg(run, flag) == _arg(reward, flag)
    ppo = [r for r in runs if r.needs]
    # stage 1: 2 reward seeds x 5 PPO seeds (true ranking) + 1 x 1 (time-ordered); other stages 1 x 5
    for env, stages in sweep.STAGES.items():
        for stage in stages:
            cell = [r for r in ppo if _arg(r, "--env") == env and _arg(r, "--stage") == str(stage)]
            assert len(cell) == (11 if stage == 1 else 5)
            assert {_arg(r, "--ranking") for r in cell} == ({"gt", "time"} if stage == 1 else {"gt"})
    baselines = [r for r in runs if r.argv[0] in ("bco.py", "gail.py")]
    assert len(baselines) == 2 * 8 and all(r.needs is None for r in baselines)


def test_noise_grid_levels_and_extra_args():
    runs = sweep.expand(sweep.Args(grid="noise", extra_args="--total-timesteps 1000"))
    assert len(runs) == 6 * 3 and all(r.needs is None and _arg(r, "--env") == "Hopper-v5" for r in runs)
    level0 = [r for r in runs if "noisy0" in r.name]
    assert all(_arg(r, "--ranking") == "gt" and "--noise-swaps" not in r.argv for r in level0)
    swaps = sorted({int(_arg(r, "--noise-swaps")) for r in runs if _arg(r, "--ranking") == "noisy"})
    assert swaps == [1, 4, 10, 20, 50]
    assert all(r.argv[-2:] == ["--total-timesteps", "1000"] for r in runs)


def test_atari_grid_runs_three_ppo_seeds_on_one_reward_per_game_and_needs_the_demo_files(tmp_path):
    runs = sweep.expand(sweep.Args(grid="atari", games=["BreakoutNoFrameskip-v4", "PongNoFrameskip-v4"]))
    rewards = [r for r in runs if r.needs is None]
    assert [r.name for r in rewards] == ["BreakoutNoFrameskip-v4__trex__gt__r1", "PongNoFrameskip-v4__trex__gt__r1"]
    assert all(r.argv[0] == "trex_atari.py" and "--reward-only" in r.argv for r in rewards)
    for reward in rewards:
        ppo = [r for r in runs if r.needs == reward.name]
        assert sorted(_arg(r, "--seed") for r in ppo) == ["1", "2", "3"]  # paper Table 1: best of 3 seeds
        assert {_arg(r, "--reward-model") for r in ppo} == {os.path.join("runs", reward.name, "reward_model.pt")}
        assert all(_arg(r, "--env") == _arg(reward, "--env") and "--total-timesteps" not in r.argv for r in ppo)
    # a game that ships no demo file (Ms. Pac-Man is only an Atari Grand Challenge game, whose file is <env>_agc.npz)
    result = run_script("benchmarks/sweep.py", "atari", "--games", "MsPacmanNoFrameskip-v4", "--dry-run", cwd=tmp_path)
    assert result.returncode == 1 and result.stderr.strip().splitlines() == [
        "error: no demo file demos/MsPacmanNoFrameskip-v4.npz (1 of the games lack one); make it with python "
        "gen_demos_ppo.py --env MsPacmanNoFrameskip-v4, or choose --games from those in demos/"
    ]


# ---- skip and resume ----
def test_finished_runs_are_skipped_and_killed_ones_resume(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    trex, bco = sweep.Run("a", ["trex_mujoco.py"]), sweep.Run("b", ["bco.py"])
    assert sweep.status(trex) == sweep.status(bco) == "new"
    os.makedirs("runs/a")
    open("runs/a/reward_model.pt", "w").close()  # killed after reward learning, before PPO's first checkpoint
    assert sweep.status(trex) == "resume" and sweep.command(trex)[-1] == "--resume"
    os.makedirs("runs/b")
    open("runs/b/checkpoint.pt", "w").close()
    assert sweep.status(bco) == "new" and "--resume" not in sweep.command(bco)  # bco.py has no --resume
    open("runs/a/results.json", "w").close()
    assert sweep.status(trex) == "done"
    atari = sweep.Run("c", ["trex_atari.py"])
    os.makedirs("runs/c")
    open("runs/c/reward_checkpoint.pt", "w").close()  # killed while learning its reward net
    assert sweep.status(atari) == "resume" and sweep.command(atari)[-1] == "--resume"


FAKE_RUN = """
import json, os, sys
name = sys.argv[sys.argv.index("--run-name") + 1]
with open(os.path.join("runs", "order.txt"), "a") as f:
    f.write(name + "\\n")
if name.startswith("bad"):
    sys.exit(1)
os.makedirs(os.path.join("runs", name), exist_ok=True)
json.dump({"argv": sys.argv[1:]}, open(os.path.join("runs", name, "results.json"), "w"))
"""


def test_local_runner_orders_waves_skips_done_and_the_dependents_of_a_failed_reward(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    fake = tmp_path / "fake.py"
    fake.write_text(FAKE_RUN)
    monkeypatch.setattr(sweep, "command", lambda run: [sys.executable, str(fake), *run.argv[1:]])
    runs = [
        sweep.Run("r1", ["trex_mujoco.py", "--run-name", "r1"]),
        sweep.Run("bad", ["trex_mujoco.py", "--run-name", "bad"]),
        sweep.Run("r1__ppo1", ["trex_mujoco.py", "--run-name", "r1__ppo1"], needs="r1"),
        sweep.Run("bad__ppo1", ["trex_mujoco.py", "--run-name", "bad__ppo1"], needs="bad"),
    ]
    assert sweep.run_local(runs, workers=2) == {"bad", "bad__ppo1"}
    order = (tmp_path / "runs" / "order.txt").read_text().split()
    assert sorted(order) == ["bad", "r1", "r1__ppo1"] and order.index("r1__ppo1") > order.index("r1")
    assert sweep.run_local(runs, workers=2) == {"bad", "bad__ppo1"}  # again: only the failed reward reruns
    assert (tmp_path / "runs" / "order.txt").read_text().split() == order + ["bad"]


# ---- SLURM ----
@pytest.mark.parametrize("left", ["nothing", "checkpoint", "results"])
def test_sbatch_task_runs_resumes_or_skips_its_command(tmp_path, monkeypatch, left):
    monkeypatch.chdir(tmp_path)
    runs = [r for r in sweep.expand(sweep.Args(envs=["Hopper-v5"], stages=[2], ppo_seeds=[1])) if r.needs is None]
    script = sweep.sbatch_script(runs, "trex_table5_1", sweep.Args(), python="fakepython")
    assert "#SBATCH --array=0-2" in script and "#SBATCH --job-name=trex_table5_1" in script
    (tmp_path / "fakepython").write_text('#!/bin/bash\necho "ran: $*" > "$PWD/ran.txt"\n')
    os.chmod(tmp_path / "fakepython", 0o755)
    run = runs[0]  # trex_mujoco.py --reward-only
    os.makedirs(f"runs/{run.name}")
    if left != "nothing":
        open(f"runs/{run.name}/{'checkpoint.pt' if left == 'checkpoint' else 'results.json'}", "w").close()
    env = dict(os.environ, SLURM_ARRAY_TASK_ID="0", PATH=f"{tmp_path}:{os.environ['PATH']}")
    result = subprocess.run(["bash", "-c", script], env=env, capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    if left == "results":
        assert "done, skipped" in result.stdout and not (tmp_path / "ran.txt").exists()
    else:
        ran = (tmp_path / "ran.txt").read_text().split()
        assert ran[1] == os.path.join(REPO, "trex_mujoco.py")
        assert ran[2:] == run.argv[1:] + (["--resume"] if left == "checkpoint" else [])


def test_slurm_writes_two_waves_and_says_how_to_submit_without_sbatch(tmp_path):
    env = dict(os.environ, PATH=os.path.dirname(sys.executable))  # no sbatch on PATH
    result = subprocess.run(
        [sys.executable, os.path.join(REPO, "benchmarks", "sweep.py"), "table5", "--envs", "Ant-v5", "--slurm"]
        + ["--sbatch-args=--partition=cpu --account=lab", "--extra-args=--total-timesteps 1000"],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
    )
    assert result.returncode == 0, result.stderr
    first, second = (tmp_path / "runs" / f"sweep_table5_{w}.sbatch" for w in (1, 2))
    assert "#SBATCH --array=0-7" in first.read_text()  # Ant: 3 + 1 rewards (stage 1: 2 + time-ordered), 4 baselines
    assert "#SBATCH --array=0-15" in second.read_text()  # 5 + 5 + 1 PPO runs at stage 1, 5 at stage 2
    assert "sbatch --dependency=afterany:$jid" in result.stdout
    for script, tasks in ((first.read_text(), 8), (second.read_text(), 16)):  # options as #SBATCH lines, extra args on each
        assert "#SBATCH --partition=cpu\n#SBATCH --account=lab\n" in script
        assert script.count("--total-timesteps 1000") == tasks


def test_unknown_env_is_one_clear_error(tmp_path):
    result = run_script("benchmarks/sweep.py", "table5", "--envs", "Walker2d-v5", cwd=tmp_path)
    assert result.returncode == 1
    assert result.stderr.strip().splitlines() == [
        "error: unknown env Walker2d-v5 (Table 5 has HalfCheetah-v5, Hopper-v5, Ant-v5)"
    ]
    assert not (tmp_path / "runs").exists()


# ---- the table (docs/collect_results.py --table5) ----
def _results(folder, name, **fields):
    os.makedirs(folder / name)
    base = {"env": "Hopper-v5", "stage": 1, "algo": "trex", "ranking": "gt", "demos": {"best_distance": 2.0}}
    base["args"] = {"seed": 1, "run_name": name, "ctrl_cost": 0.1}
    base["reward"] = {"val_accuracy": 0.9, "spearman_all": 0.5, "spearman_heldout": 0.5, "mean_reward_per_state_random": 0.1}
    base["seed"] = fields.get("args", base["args"]).get("seed", 1)
    (folder / name / "results.json").write_text(json.dumps({**base, **fields}))


def test_table5_pools_every_rollout_of_a_cell_and_refuses_mixed_configurations(tmp_path):
    _results(tmp_path, "reward", policy=None)  # a --reward-only run: no trials
    _results(tmp_path, "a", policy={"distances": [1.0, 3.0]})
    _results(tmp_path, "b", policy={"distances": [5.0, 7.0]}, args={"seed": 2, "run_name": "b", "ctrl_cost": 0.1})
    _results(tmp_path, "bco", algo="bco", policy={"distances": [1.0]}, args={})
    result = run_script("docs/collect_results.py", "--table5", str(tmp_path), cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    rows = {line.split(" | ")[0].strip("| "): line for line in result.stdout.splitlines()}
    assert "4.00 (2.24), n=4, 2.0×" in rows["T-REX"] and "1.00 (0.00), n=1, 0.5×" in rows["BCO"]
    assert "T-REX beats the best demo in 1 of the 1 cells it ran in (paper: 7 of 8)" in result.stdout
    assert "| T-REX, paper | 15.13 (4.1×) |" in result.stdout
    # run folders can be given one by one; the demo file's path may differ, its trajectories may not
    other = tmp_path / "other"
    _results(other, "d", policy={"distances": [4.0]}, args={"seed": 4, "run_name": "d", "ctrl_cost": 0.1, "demos": "x.npz"})
    result = run_script("docs/collect_results.py", "--table5", str(tmp_path), str(other / "d"), cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    assert "4.00 (2.00), n=5, 2.0×" in result.stdout
    assert "(they stand still, fall or go back): Hopper-v5 stage 1 3 / 0 / 0" in result.stdout  # a: 2.0 = best demo
    _results(other, "f", policy={"distances": [0.0]}, args={"seed": 5, "run_name": "f", "ctrl_cost": 0.1})
    _results(other, "g", policy={"distances": [1.5]}, args={"seed": 6, "run_name": "g", "ctrl_cost": 0.1})
    # a run that predates --init-logstd pools with one at its default, 0
    _results(other, "h", policy={"distances": [4.0]}, args={"seed": 7, "run_name": "h", "ctrl_cost": 0.1, "init_logstd": 0.0})
    result = run_script("docs/collect_results.py", "--table5", str(tmp_path), str(other), cwd=tmp_path)
    assert "(they stand still, fall or go back): Hopper-v5 stage 1 4 / 1 / 1" in result.stdout
    logstd = {"seed": 8, "run_name": "i", "ctrl_cost": 0.1, "init_logstd": 0.5}
    _results(tmp_path / "logstd", "i", policy={"distances": [4.0]}, args=logstd)
    result = run_script("docs/collect_results.py", "--table5", str(tmp_path), str(tmp_path / "logstd" / "i"), cwd=tmp_path)
    assert result.returncode == 1 and "differ in --init-logstd:" in result.stderr
    _results(other, "e", algo="bco", policy={"distances": [1.0]}, args={}, demos={"best_distance": 3.0})
    result = run_script("docs/collect_results.py", "--table5", str(tmp_path), str(other / "e"), cwd=tmp_path)
    assert result.returncode == 1 and "learned from other demos than an earlier run of its cell" in result.stderr
    _results(tmp_path, "c", policy={"distances": [1.0]}, args={"seed": 3, "run_name": "c", "ctrl_cost": 0.5})
    result = run_script("docs/collect_results.py", "--table5", str(tmp_path), cwd=tmp_path)
    assert result.returncode == 1 and "differ in --ctrl-cost" in result.stderr


def test_ablation_rows_follow_the_spec_leave_reused_rewards_out_of_the_mean_and_refuse_mixed_configurations(tmp_path):
    def trex(name, distance, seed, **args):
        policy = {"mean_distance": distance, "std_distance": 0.5, "mean_return": 100.0}
        reward = {"val_accuracy": 0.95, "spearman_heldout": 0.9}
        _results(tmp_path, name, policy=policy, reward=reward, seed=seed, args={"seed": seed, "ctrl_cost": 0.1, **args})

    trex("a1", 4.0, 1)
    trex("a2", 8.0, 2)
    trex("a2_ppo3", 2.0, 3, reward_model="runs/a2/reward_model.pt")  # PPO seed 3 on a2's reward
    trex("b1", 1.0, 1, ctrl_cost=0.5)
    spec = tmp_path / "spec.json"
    spec.write_text(json.dumps({"Hopper-v5": [["A", "x", ["a1", "a2", "a2_ppo3"]], ["B", "y", ["b1", "b2"]]]}))
    result = run_script("docs/collect_results.py", "--ablation", str(spec), str(tmp_path), cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    assert "| A | x | 3 (PPO seed 3 on the reward of `a2`) | 2.00 ± 0.50 | 2.00 | **1.00×** |" in result.stdout
    assert "- A; x: mean ratio **3.00×** over 2 reward seeds (2.00, 4.00)" in result.stdout  # best demo 2.0
    assert "| B | y | — | not finished |" in result.stdout
    assert "- B; y: mean ratio **0.50×** over 1 reward seed (0.50)" in result.stdout
    assert "**Hopper-v5 stage 1 (paper 15.13 against 3.70, 4.1×)**" in result.stdout
    spec.write_text(json.dumps({"Hopper-v5": [["A", "x", ["a1", "b1"]]]}))
    result = run_script("docs/collect_results.py", "--ablation", str(spec), str(tmp_path), cwd=tmp_path)
    assert result.returncode == 1 and "b1 and a1 (one row of" in result.stderr and "differ in --ctrl-cost" in result.stderr
    spec.write_text("{not json")
    result = run_script("docs/collect_results.py", "--ablation", str(spec), str(tmp_path), cwd=tmp_path)
    assert result.returncode == 1 and "cannot read the ablation spec" in result.stderr


# ---- benchmarks/reward_offset.py ----
def test_reward_offset_scores_a_saved_policy_on_its_own_states(tmp_path):
    import torch

    import trex_mujoco as tm

    tm.save_reward_model(str(tmp_path / "reward_model.pt"), tm.RewardEnsemble(11, 2, seed=0), "Hopper-v5", 11)
    agent, obs_rms = tm.Agent(11, 3), tm.RunningMeanStd((11,))
    with torch.no_grad():  # a policy whose actions are 0 up to 1e-9: its states must be the zero-action states
        agent.actor_mean[-1].weight.zero_()
        agent.actor_mean[-1].bias.zero_()
        agent.actor_logstd.fill_(-20.0)
    tm.save_policy(str(tmp_path / "policy.pt"), agent, obs_rms, "Hopper-v5")
    args = ["--env", "Hopper-v5", "--steps", "300", "--policy", str(tmp_path / "policy.pt")]
    result = run_script("benchmarks/reward_offset.py", str(tmp_path / "reward_model.pt"), *args, cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    out = json.loads(result.stdout)
    assert out["mean_reward_per_state_policy"] == pytest.approx(out["mean_reward_per_state_zero_action"], rel=1e-5)
    assert out["mean_reward_per_state_policy"] != pytest.approx(out["mean_reward_per_state_random"], rel=1e-3)
    assert out["mean_episode_length_policy_fixed_horizon"] is None  # 300 steps: no 1,000-step episode ended
    assert 0.9 < out["fallen_share_fixed_horizon_random"] <= 1.0  # a random policy falls within a few dozen steps


# ---- benchmarks/reward_features.py ----
def test_reward_features_finds_the_one_feature_a_reward_reads(tmp_path):
    import torch

    import trex_mujoco as tm

    ensemble = tm.RewardEnsemble(11, 2, seed=0)
    with torch.no_grad():
        ensemble.weights[0][:, :5] = 0.0  # Hopper: r_k reads only the velocities ...
        ensemble.weights[0][:, 6:] = 0.0  # ... and of those only x_vel (index 5)
    path = tmp_path / "reward_model.pt"
    tm.save_reward_model(str(path), ensemble, "Hopper-v5", 11)
    result = run_script("benchmarks/reward_features.py", str(path), "--env", "Hopper-v5", cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    features = json.loads(result.stdout)
    assert features["share_x_vel"] == 1.0 and features["share_positions"] == 0.0
    assert abs(features["corr_r_hat_x_vel"]) > 0.5


def test_table5_lists_each_reward_ensemble_with_the_ppo_runs_on_it(tmp_path):
    rw = {"val_accuracy": 0.95, "spearman_all": 0.9, "spearman_heldout": 0.8}
    _results(tmp_path, "r1", policy=None, reward=rw, cpu_time_s=1200.0)  # --reward-only
    for seed, d in ((2, 4.0), (1, 1.0)):  # PPO runs on it: their own evaluation of the reward is not shown
        args = {"seed": seed, "run_name": f"p{seed}", "ctrl_cost": 0.1, "reward_model": "runs/r1/reward_model.pt"}
        policy = {"distances": [d], "mean_distance": d}
        _results(tmp_path, f"p{seed}", policy=policy, reward={**rw, "val_accuracy": 0.5}, cpu_time_s=600.0, args=args)
    _results(tmp_path, "full", policy={"distances": [3.0], "mean_distance": 3.0}, reward=rw)
    result = run_script("docs/collect_results.py", "--table5", str(tmp_path), cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    assert "| Hopper-v5 stage 1, gt | full | 0.950 | 0.90 / 0.80 | 3.00 (1.5×) | — (full run) |" in result.stdout
    assert (
        "| Hopper-v5 stage 1, gt | r1 | 0.950 | 0.90 / 0.80 | 1.00 (0.5×), 4.00 (2.0×) | 20 min; 10 min, 10 min |"
        in result.stdout
    )


def test_noise_study_groups_runs_by_level_and_refuses_mixed_configurations(tmp_path):
    _results(tmp_path, "g1", policy={"mean_distance": 4.0, "mean_return": 900.0}, noise_swaps=0, total_order_correctness=1.0)
    _results(tmp_path, "g2", policy={"mean_distance": 6.0, "mean_return": 1200.0}, noise_swaps=0, total_order_correctness=1.0)
    for i, (c, d) in enumerate([(0.9, 2.0), (0.8, 1.0)]):
        policy = {"mean_distance": d, "mean_return": 100.0 * d}
        _results(tmp_path, f"n{i}", ranking="noisy", noise_swaps=4, total_order_correctness=c, policy=policy)
    _results(tmp_path, "bco", algo="bco", policy={"mean_distance": 9.0})
    out = tmp_path / "noise.png"
    result = run_script("docs/collect_results.py", "--noise", str(tmp_path), str(out), cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    assert "| Hopper-v5 | 1 | 0 | 2 | 1.000 | 5.00 ± 1.96 |" in result.stdout  # 1.96 * std(4, 6) / sqrt(2)
    assert "| Hopper-v5 | 1 | 4 | 2 | 0.850 | 1.50 ± 0.98 |" in result.stdout
    assert "| n1 | 4 | 0.800 | 0.500 | +0.10 | 1.00 | 100 |" in result.stdout
    assert out.exists()
    # a run with other options than the rest is refused, not mixed into a level
    args = {"seed": 3, "run_name": "n3", "ctrl_cost": 0.1, "snippet_len": 50, "noise_swaps": 4}
    _results(
        tmp_path, "n3", ranking="noisy", noise_swaps=4, total_order_correctness=0.9, policy={"mean_distance": 1.0}, args=args
    )
    result = run_script("docs/collect_results.py", "--noise", str(tmp_path), str(out), cwd=tmp_path)
    assert result.returncode == 1 and "differ in --snippet-len" in result.stderr, result.stderr


def test_atari_table_reports_each_seed_and_the_best_per_game_and_budget(tmp_path):
    def atari(name, seed, score, steps=50_000_000, policy=True):
        os.makedirs(tmp_path / name)
        r = {"env": "BreakoutNoFrameskip-v4", "algo": "trex", "seed": seed, "total_timesteps": steps}
        r["demos"] = {"best_return": 29.0, "mean_return": 11.75}
        r["policy"] = {"mean_return": score, "episodes": 30} if policy else None
        (tmp_path / name / "results.json").write_text(json.dumps(r))

    atari("reward", 1, 0.0, steps=0, policy=False)  # a --reward-only run: no row
    for seed, score in ((1, 40.0), (2, 250.5), (3, 12.0)):
        atari(f"ppo{seed}", seed, score)
    atari("short", 1, 11.5, steps=2_000_000)
    result = run_script("docs/collect_results.py", "--atari", str(tmp_path), cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    rows = [line for line in result.stdout.splitlines() if line.startswith("| BreakoutNoFrameskip-v4")]
    assert rows == [
        "| BreakoutNoFrameskip-v4 | 2,000,000 | 1: 11.5 (30) | 11.5 | 29 / 11.8 | 32 / 14.5, 221.3 |",
        "| BreakoutNoFrameskip-v4 | 50,000,000 | 1: 40.0 (30), 2: 250.5 (30), 3: 12.0 (30) | 250.5 | 29 / 11.8 "
        "| 32 / 14.5, 221.3 |",
    ]


def test_atari_rewards_table_names_each_net_and_skips_ppo_runs(tmp_path):
    import matplotlib.pyplot as plt
    import numpy as np

    def run(name, model, spearman, color, reward_only=True):
        os.makedirs(tmp_path / name)
        lengths = (10, 30, 20, 50, 40)  # Spearman with the scores 0..4: all 0.8, the demos (0..2) 0.5, held out (3, 4) -1
        trajs = [
            {"true_return": s, "predicted_return": -s, "mean_predicted_reward": s / 10, "length": n, "demo": s < 3}
            for s, n in enumerate(lengths)
        ]
        rw = {"val_accuracy": 0.9, "trajectories": trajs}
        for part in ("all", "demos", "heldout"):
            rw[f"spearman_{part}"], rw[f"spearman_{part}_per_state"] = -spearman, spearman
        r = {"env": "PongNoFrameskip-v4", "algo": "trex", "seed": 1, "reward": rw}
        r["args"] = {"reward_only": reward_only, "reward_model": model}
        (tmp_path / name / "results.json").write_text(json.dumps(r))
        plt.imsave(tmp_path / name / "attention.png", np.full((8, 8, 3), color, np.float32))

    red, green, blue = (1, 0, 0), (0, 1, 0), (0, 0, 1)  # each run's attention.png: one colour
    run("ours", None, 0.5, red)
    run("authors", "reference/icml2019_trex/pong_progress_masking.params", 1.0, green)
    run("ppo", "runs/ours/reward_model.pt", 0.0, blue, reward_only=False)  # PPO on a net: not a reward row
    out = tmp_path / "fig.png"
    result = run_script("docs/collect_results.py", "--atari-rewards", str(tmp_path), str(out), cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    rows = [line for line in result.stdout.splitlines() if line.startswith("| Pong")]
    assert rows == [
        "| Pong | ours, seed 1 | 0.900 | -0.50 / -0.50 / -0.50 | 0.50 / 0.50 / 0.50 | 0.80 / 0.50 / -1.00 |",
        "| Pong | the authors' | 0.900 | -1.00 / -1.00 / -1.00 | 1.00 / 1.00 / 1.00 | 0.80 / 0.50 / -1.00 |",
    ]
    assert out.stat().st_size > 0
    grid = plt.imread(tmp_path / "atari_attention.png")[:, :, :3]  # one row (Pong): ours, then the authors'

    def shows(image, color):
        return bool((np.abs(image - np.array(color)).max(-1) < 0.1).any())

    left, right = grid[:, : grid.shape[1] // 2], grid[:, grid.shape[1] // 2 :]
    assert shows(left, red) and not shows(left, green) and shows(right, green) and not shows(right, red)
    assert not shows(grid, blue)  # the PPO run's map is left out


def test_atari_curves_are_means_per_window_of_the_games_the_run_went_on_from_and_print_side_by_side(tmp_path):
    from torch.utils.tensorboard import SummaryWriter

    spec = importlib.util.spec_from_file_location("collect", os.path.join(REPO, "docs", "collect_results.py"))
    collect = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(collect)
    writer = SummaryWriter(str(tmp_path / "events"))
    # a run stopped after step 160k and resumed from a checkpoint at 120k: its games from 140k on replace the first copy's
    for step, score in ((50_000, 1.0), (150_000, 100.0), (160_000, 100.0), (140_000, 3.0), (170_000, 5.0), (350_000, 7.0)):
        writer.add_scalar("charts/episodic_return", score, step)
    writer.close()
    events = collect.EventAccumulator(str(tmp_path / "events")).Reload()
    assert collect.mean_per_window(events, "charts/episodic_return", 100_000) == [1.0, 4.0, None, 7.0]

    def run(name, trex, true_reward_run, true_reward_run_name):
        os.makedirs(tmp_path / name)
        curves = {"window": 100_000, "trex": trex, "true_reward_run": true_reward_run}
        curves["true_reward_run_name"] = true_reward_run_name
        (tmp_path / name / "learning_curve.json").write_text(json.dumps(curves))

    run("ours", {"true_score": [1.0, 4.0, None, 7.0], "learned_return": [10.0, 20.0, None, 30.0]}, {}, None)
    run("authors", {"true_score": [2.0, 6.0]}, {"true_score": [3.0, 9.0, 12.0]}, "ppo")
    run("long", {"true_score": [0.0]}, {"true_score": [3.0, 9.0, 12.0]}, "ppo")  # the same PPO run, shown once
    result = run_script("docs/collect_results.py", "--atari-curves", "ours", "authors", "long", cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    assert result.stdout.splitlines() == [
        "| agent steps | ours: true score | ours: learned return | authors: true score "
        "| ppo (PPO on the true score): true score | long: true score |",
        "|---|---|---|---|---|---|",
        "| 0–0.1M | 1.0 | 10.0 | 2.0 | 3.0 | 0.0 |",
        "| 0.1–0.2M | 4.0 | 20.0 | 6.0 | 9.0 |  |",
        "| 0.2–0.3M | — | — |  | 12.0 |  |",
        "| 0.3–0.4M | 7.0 | 30.0 |  |  |  |",
    ]
    missing = run_script("docs/collect_results.py", "--atari-curves", "ours", "nowhere", cwd=tmp_path)
    assert missing.returncode != 0 and "nowhere/learning_curve.json not found" in missing.stderr


# ---- benchmarks/atari_stack_padding.py ----
def test_stack_padding_scores_life_starts_with_zeros_and_with_the_first_frame_repeated(tiny_atari_demos, monkeypatch, capsys):
    import torch

    spec = importlib.util.spec_from_file_location("padding", os.path.join(REPO, "benchmarks", "atari_stack_padding.py"))
    padding = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(padding)

    class DarkOldestFrame(torch.nn.Module):  # r_hat = -10 x mean brightness of the oldest frame: 0 on a zero frame
        def forward(self, x):
            return -10.0 * x[:, 0].mean((1, 2))

    monkeypatch.setattr(padding.ta, "load_reward_model", lambda *a: DarkOldestFrame())
    monkeypatch.setattr(sys, "argv", ["atari_stack_padding.py", "net.pt", "--demos", str(tiny_atari_demos)])
    padding.main()
    out = json.loads(capsys.readouterr().out)
    assert out["games"] == 5 and out["life_starts"] == 5 * 5  # Breakout: 5 lives in each full game
    zero, repeated = out["life_start_zero_padded"], out["life_start_first_frame_repeated"]
    assert zero[:3] == [0.5, 0.5, 0.5] and zero[3] == repeated[3]  # 3, 2, 1 zero frames, then none
    assert max(repeated) < 0.5 and out["per_life_lost_zero_padded"] > out["per_life_lost_first_frame_repeated"]


def test_reward_along_game_windows_cover_each_replayed_game_and_reach_its_recorded_score(
    tiny_atari_demos, tmp_path, monkeypatch
):
    import numpy as np
    import torch

    spec = importlib.util.spec_from_file_location("along", os.path.join(REPO, "benchmarks", "atari_reward_along_game.py"))
    along = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(along)

    class Brightness(torch.nn.Module):  # r_hat = mean brightness of the newest frame, >= 1 if Breakout's score rows show
        def forward(self, x):
            return x[:, -1, :10].sum((1, 2)) * 1000 + x[:, -1].mean((1, 2))

    monkeypatch.setattr(along.ta, "load_reward_model", lambda *a: Brightness())
    out = tmp_path / "along.json"
    along.main(along.Args(env="BreakoutNoFrameskip-v4", demos=str(tiny_atari_demos), episodes=5, window=40, out=str(out)))
    report = json.loads(out.read_text())["episodes"]
    with np.load(tiny_atari_demos) as f:
        recorded = dict(zip(f["episode_name"], f["episode_return"]))
        lengths = dict(zip(f["episode_name"], np.diff(f["episode_ptr"])))
    assert [e["score"] for e in report] == sorted(recorded.values(), reverse=True)
    assert sum(e["held_out"] for e in report) == 2
    for episode in report:
        windows = episode["windows"]
        assert episode["score"] == recorded[episode["episode"]] == windows[-1]["score"][1]
        assert windows[0]["steps"][0] == 0 and windows[-1]["steps"][1] == lengths[episode["episode"]]  # o_0..o_T
        assert all(a["steps"][1] + 1 == b["steps"][0] for a, b in zip(windows, windows[1:]))
        assert all(0 < w["mean_r_hat"] < 1 for w in windows)  # the game's mask applied
    missing = run_script("benchmarks/atari_reward_along_game.py", "--demos", str(tmp_path / "none.npz"), cwd=tmp_path)
    assert missing.returncode != 0 and "not found" in missing.stderr.strip().splitlines()[-1]


def test_atari_demo_table_has_a_row_per_paper_game_with_each_shipped_file_beside_the_authors_scores(tmp_path):
    result = run_script("docs/collect_results.py", "--atari-demos", cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    rows = {line.split(" | ")[0].strip("| "): line for line in result.stdout.splitlines()[2:]}
    games = ("BeamRider", "Breakout", "Enduro", "Hero", "Pong", "Qbert", "Seaquest", "SpaceInvaders")
    assert sorted(rows) == [f"{g}NoFrameskip-v4" for g in games]
    for env, row in rows.items():  # a game without a shipped file still shows the authors' scores
        shipped = os.path.exists(os.path.join(REPO, "demos", f"{env}.npz"))
        assert ("no demo file yet" in row) != shipped and row.count("..") == (3 if shipped else 1)
    # shipped Breakout: demos 0..29 (mean 11.75), 51 extrapolation games; the authors' label CSV: 0..32, mean 14.5
    assert (
        rows["BreakoutNoFrameskip-v4"]
        == "| BreakoutNoFrameskip-v4 | 0..29, 11.8 | 6..44, 20.1 (51) | 0..32, 14.5 | 32, 14.5 |"
    )


def test_mujoco_speed_reads_cleanrls_last_sps_line_of_the_same_step_count(tmp_path, monkeypatch):
    spec = importlib.util.spec_from_file_location("mujoco_sps", os.path.join(REPO, "benchmarks", "mujoco_ppo_sps.py"))
    mujoco_sps = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mujoco_sps)
    fake = tmp_path / "ppo_continuous_action.py"
    fake.write_text(
        "import sys\n"
        "assert sys.argv[1:] == ['--env-id', 'Hopper-v5', '--total-timesteps', '6144'], sys.argv\n"
        "print('SPS: 900')\nprint('global_step=2048, episodic_return=[3.]')\nprint('SPS: 1234')\n"
    )
    assert mujoco_sps.cleanrl_sps(mujoco_sps.Args(env="Hopper-v5", iterations=3, cleanrl=str(fake))) == 1234.0


def test_cleanrl_diff_flags_an_added_line_without_a_marker_and_accepts_marked_blocks(tmp_path):
    spec = importlib.util.spec_from_file_location("cleanrl_diff", os.path.join(REPO, "benchmarks", "cleanrl_diff.py"))
    cleanrl_diff = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(cleanrl_diff)
    theirs = "for iteration in range(1, args.num_iterations + 1):\n    x = f(args.batch_size)\n    y = g(x).to(device)\n"
    ours = (
        "for iteration in range(1, num_iterations + 1):\n    x = f(batch_size)\n    y = g(x)\n"
        "    z = h(y)  # T-REX: the learned reward\n    # resume: a block under one marker\n    w = 1\n    v = 2\n\n"
        "    if w:  # log:\n        print(w)\n    u = 3\n"
    )
    (tmp_path / "theirs.py").write_text(theirs)
    (tmp_path / "ours.py").write_text(ours)
    [block_theirs] = cleanrl_diff.loop_blocks(str(tmp_path / "theirs.py"))
    [block_ours] = cleanrl_diff.loop_blocks(str(tmp_path / "ours.py"))
    added, removed, unmarked = cleanrl_diff.compare(block_ours, block_theirs)
    # local names for CleanRL's run-time sizes and a CPU-only .to(device) are no differences; u = 3 is the one unmarked
    assert (added, removed, unmarked) == (7, 0, ["u = 3"])  # the marker comment counts as an added line


# ---- benchmarks/table5_settings.py ----
def test_table5_settings_gives_every_cell_two_or_more_runs_from_the_committed_results(tmp_path):
    result = run_script("benchmarks/table5_settings.py", "--out", str(tmp_path / "settings.json"), cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    rows = {row["setting"]: row["cells"] for row in json.load(open(tmp_path / "settings.json"))["rows"]}
    assert all(len(cell["runs"]) >= 2 for cells in rows.values() for cell in cells.values())
    default = rows["the default: L2 0.01, the authors' RL reward"]  # the README's Table 5 row, as ratios to the best demo
    assert [round(default[c]["ratio"], 2) for c in ("HalfCheetah s1", "HalfCheetah s2", "HalfCheetah s3")] == [1.8, 0.86, 0.11]
    assert "| the default: L2 0.01, the authors' RL reward | 1.80× (44.79, 38.67, 35.79) |" in result.stdout


def test_table5_settings_refuses_a_cell_whose_runs_differ_in_an_option(monkeypatch):
    spec = importlib.util.spec_from_file_location("settings", os.path.join(REPO, "benchmarks", "table5_settings.py"))
    settings = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(settings)
    mixed = ["table5_diagnosis/hc_s2_default_authors_seed1", "table5_diagnosis/hc_s2_default_ctrl0.03_seed2"]
    monkeypatch.setattr(settings, "SETTINGS", {"mixed": {"HalfCheetah s2": mixed}})
    monkeypatch.setattr(sys, "argv", ["table5_settings.py"])
    with pytest.raises(SystemExit, match="differ in --ctrl-cost"):
        settings.main()


def test_demo_gait_finds_a_flipped_stage_best_demo_and_fails_the_rule(tmp_path):
    import numpy as np

    src = os.path.join(REPO, "demos", "Hopper-v5.npz")
    result = run_script("benchmarks/demo_gait.py", "--env", "Hopper-v5", "--out", str(tmp_path / "ok.json"), cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    ok = json.loads((tmp_path / "ok.json").read_text())
    assert ok["rule"]["passes"] and [s["size"] for s in ok["stages"]] == [9, 12, 18]
    assert len(ok["trajectories"]) == 41 and all(r["cos_tilt"] >= 0.5 for r in ok["trajectories"])
    with np.load(src) as f:
        arrays = {k: f[k] for k in f.files}
    best1 = np.argsort(arrays["traj_return"])[8]  # the best demo of stage 1 (the worst 9) ...
    start, end = arrays["traj_ptr"][best1], arrays["traj_ptr"][best1 + 1]
    arrays["obs"][start:end, 1] = np.pi  # ... now on its back all along
    np.savez(tmp_path / "flipped.npz", **arrays)
    result = run_script(
        "benchmarks/demo_gait.py", "--env", "Hopper-v5", "--demos", "flipped.npz", "--out", "flipped.json", cwd=tmp_path
    )
    assert result.returncode == 0, result.stderr
    flipped = json.loads((tmp_path / "flipped.json").read_text())
    assert flipped["stages"][0]["cos_tilt"] == -1.0 and not flipped["stages"][0]["upright"]
    assert not flipped["rule"]["best_demo_of_every_stage_upright"] and not flipped["rule"]["passes"]
    assert flipped["rule"]["upright_share"] == 40 / 41 and flipped["demos_sha256"] != ok["demos_sha256"]


def test_demo_gait_of_policies_replays_their_evaluation_and_tells_a_crawl_on_the_back_from_an_upright_run(tmp_path):
    folder = os.path.join(REPO, "docs", "results", "halfcheetah_seed2")
    runs = {"HalfCheetah-v5__trex__s1__gt__1": False, "HalfCheetah-v5__trex__s2__gt__2": True}  # seeds 1 and 2: upright?
    policies = [os.path.join(folder, run, "policy.pt") for run in runs]
    result = run_script("benchmarks/demo_gait.py", "--policies", *policies, cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    for line, (run, upright) in zip(result.stdout.splitlines(), runs.items(), strict=True):
        distance, cos = (float(line.split(word)[1].split()[0]) for word in (" distance ", " cos "))
        with open(os.path.join(folder, run, "results.json")) as f:
            assert distance == pytest.approx(json.load(f)["policy"]["mean_distance"], abs=0.05)  # printed to 0.1
        assert (cos >= 0.5) == upright and abs(cos) > 0.9
    shutil.copy(policies[0], tmp_path / "policy.pt")  # no results.json beside it: no seed to replay
    result = run_script("benchmarks/demo_gait.py", "--policies", policies[1], "policy.pt", cwd=tmp_path)
    assert result.returncode == 1 and result.stdout == "" and "no policy file 'policy.pt' with a results.json" in result.stderr


def test_policy_visualization_draws_a_strip_per_stage_demo_policy_and_other_demo(tmp_path):
    from PIL import Image

    import trex_mujoco as tm

    policy = tmp_path / "untrained" / "policy.pt"
    policy.parent.mkdir()
    tm.save_policy(str(policy), tm.Agent(11, 3), tm.RunningMeanStd((11,)), "Hopper-v5")
    hopper = os.path.join(REPO, "demos", "Hopper-v5.npz")
    size = ["--width", "64", "--height", "48", "--frames", "3"]
    args = ["--env", "Hopper-v5", "--policies", str(policy), "--other-demos", hopper, "--other-trajectory", "0", *size]
    result = run_script("benchmarks/policy_visualization.py", *args, "--out", "fig.png", cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    # 3 stages' best demos, stage 1's policy, the other file's worst demo; each a caption bar of 18 px over 48 px frames
    assert Image.open(tmp_path / "fig.png").size == (3 * 64, 5 * (18 + 48))
    result = run_script("benchmarks/policy_visualization.py", "--policies", str(policy), cwd=tmp_path)  # HalfCheetah's
    assert result.returncode == 1 and result.stderr.strip().endswith("is not a HalfCheetah-v5 policy")
    assert not (tmp_path / "policy_visualization.png").exists()


def test_table5_best_with_gt_reward_is_the_demonstrators_best_trajectory_of_the_runs_demo_file(tmp_path):
    with np.load(os.path.join(REPO, "demos", "Hopper-v5.npz")) as f:
        stage1_best = float(f["traj_distance"][np.argsort(f["traj_return"], kind="stable")[:9]].max())
    _results(tmp_path / "shipped", "a", policy={"distances": [1.0]}, demos={"best_distance": stage1_best})
    _results(tmp_path / "other", "b", policy={"distances": [1.0]})  # best demo 2.0: another demo file
    rows = []
    for folder in ("shipped", "other"):
        result = run_script("docs/collect_results.py", "--table5", str(tmp_path / folder), cwd=tmp_path)
        assert result.returncode == 0, result.stderr
        rows += [line for line in result.stdout.splitlines() if line.startswith("| best w/ GT reward")]
    assert rows[0].endswith("| 13.83 (276k) / 15.94 |") and rows[1].endswith("| — / 15.94 |")


# ---- benchmarks/select_by_learned_return.py ----
def test_select_by_learned_return_chooses_the_committed_hop_over_a_dive_on_their_reward_and_names_a_bad_folder(tmp_path):
    levers = os.path.join(REPO, "docs", "results", "hopper_levers")
    hop, dive = (os.path.join(levers, f"Hopper-v5__trex__s1__gt__r1__ppo1{lever}") for lever in ("", "__centre"))
    reward = ["--reward-model", os.path.join(levers, "Hopper-v5__trex__s1__gt__r1", "reward_model.pt"), "--episodes", "2"]
    result = run_script("benchmarks/select_by_learned_return.py", dive, hop, *reward, cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    *rows, choice = [json.loads(line) for line in result.stdout.splitlines()]
    assert choice["chosen"] == hop and choice["chose_the_farthest"] and choice["k"] == 2
    assert rows[1]["learned_return"] > 3 * rows[0]["learned_return"] and rows[0]["mean_episode_length"] < 200  # a dive
    result = run_script("benchmarks/select_by_learned_return.py", hop, str(tmp_path), *reward, cwd=tmp_path)
    assert result.returncode == 1 and result.stderr.strip().splitlines()[-1].startswith(f"error: {tmp_path} has no results")


def test_select_by_learned_return_mean_action_keeps_the_hop_up_and_prefers_it_to_a_stand(tmp_path):
    hop = os.path.join(REPO, "docs", "results", "hopper_levers", "Hopper-v5__trex__s1__gt__r1__ppo1")
    stand = os.path.join(REPO, "docs", "results", "hopper_optimiser", "Hopper-v5__trex__s1__gt__r1__ppo11")
    reward = os.path.join(REPO, "docs", "results", "hopper_levers", "Hopper-v5__trex__s1__gt__r1", "reward_model.pt")
    args = [stand, hop, "--reward-model", reward, "--mean-action"]
    result = run_script("benchmarks/select_by_learned_return.py", *args, cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    stand_row, hop_row, choice = [json.loads(line) for line in result.stdout.splitlines()]
    # without its noise the hop stays up for the whole 1,000 steps and r_hat rates it above the stand
    assert hop_row["mean_episode_length"] == 1000 and hop_row["learned_return"] > 1.1 * stand_row["learned_return"]
    assert choice["chosen"] == hop and choice["mean_action"]
