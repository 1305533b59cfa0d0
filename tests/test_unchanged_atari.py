"""Guards trex_atari.py's behaviour across refactors: tiny fixed-seed runs on a small Breakout demo file (ground-truth
ranking with PPO and the attention maps, Enduro mode, a preferences CSV, PPO on ale-py's vector env with a schedule
prefix) must give the numbers recorded in tests/golden/atari.json from the code before the refactor: the loaded demo
frames, the reward-net and policy weights, every TensorBoard scalar but SPS, every number of results.json but the
times, and the pixels of the two figures.

GOLDEN_RECORD=1 writes the golden file instead; GOLDEN_EXACT=1 asks for exact equality."""

import json
import os

import matplotlib.pyplot as plt
import numpy as np
import torch

import trex_atari as ta
from conftest import REPO
from golden_files import compare_golden, flat_numbers, script_run, stats, tb_scalars

GOLDEN = os.path.join(REPO, "tests", "golden", "atari.json")
ALE_VARIANT = os.path.join(REPO, "benchmarks", "atari_ale_vector_env.py")  # --vector-env ale before the refactor


def collect_run(run_dir, name, out):
    flat_numbers(json.loads(open(os.path.join(run_dir, "results.json")).read()), f"{name}.results", out)
    for k, v in torch.load(os.path.join(run_dir, "reward_model.pt"), weights_only=True)["state_dict"].items():
        out[f"{name}.reward_net.{k}"] = stats(v.numpy())
    if os.path.exists(os.path.join(run_dir, "policy.pt")):
        for k, v in torch.load(os.path.join(run_dir, "policy.pt"), weights_only=True)["agent"].items():
            out[f"{name}.agent.{k}"] = stats(v.numpy())
    for figure in ("extrapolation.png", "attention.png"):
        if os.path.exists(os.path.join(run_dir, figure)):
            out[f"{name}.{figure}"] = stats(plt.imread(os.path.join(run_dir, figure)))
    tb_scalars(run_dir, name, out)


def test_tiny_atari_runs_give_the_recorded_numbers(tiny_atari_demos, tiny_trex_atari_run, tmp_path, monkeypatch):
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    demos_path = str(tmp_path / "demos.npz")
    with open(tiny_atari_demos, "rb") as src, open(demos_path, "wb") as dst:
        dst.write(src.read())
    out = {}
    common = ["--demos", demos_path, "--num-envs", "2", "--eval-episodes", "1"]
    gt = str(tiny_trex_atari_run)  # 40 pairs and reward steps, PPO 256 steps (conftest.py), on tiny_atari_demos
    collect_run(gt, "gt", out)
    enduro = ["--enduro-mode", "--num-pairs", "20", "--num-val-pairs", "10", "--reward-steps", "20"]
    enduro += ["--reward-batch-size", "2", "--reward-only", "--no-attention-maps"]
    collect_run(script_run("trex_atari.py", tmp_path, "enduro", *common, *enduro), "enduro", out)
    # the demos as the enduro run replayed them (its frames cache): it resizes frames with one OpenBLAS thread, which this
    # process, where numpy was loaded first, cannot promise (a few pixels round the other way with more threads)
    for d in ta.load_demos(demos_path, "BreakoutNoFrameskip-v4"):
        out[f"demos.{d.name}"] = [d.true_return, float(d.extrapolation)] + d.frames.sum((1, 2), dtype=np.int64).tolist()
    labels = tmp_path / "labels.csv"
    labels.write_text("A,B,label\n00001,00002,1\n00003,00002,1\n00001,00003,0\n")
    prefs = ["--preferences", str(labels), "--seed", "3", "--min-snippet-len", "10", "--max-snippet-len", "30"]
    rewards = ["--num-pairs", "30", "--num-val-pairs", "10", "--reward-steps", "30", "--reward-only", "--no-attention-maps"]
    collect_run(script_run("trex_atari.py", tmp_path, "prefs", *common, *prefs, *rewards), "prefs", out)
    ale = [*common, "--reward-model", os.path.join(gt, "reward_model.pt"), "--no-attention-maps", "--save-every", "1"]
    ale += ["--total-timesteps", "256", "--anneal-timesteps", "1024", "--num-steps", "64", "--num-val-pairs", "20"]
    if os.path.exists(ALE_VARIANT):
        ale_dir = script_run(ALE_VARIANT, tmp_path, "ale", *ale)
    else:
        ale_dir = script_run("trex_atari.py", tmp_path, "ale", *ale, "--vector-env", "ale")
    collect_run(ale_dir, "ale", out)
    compare_golden(out, GOLDEN)
