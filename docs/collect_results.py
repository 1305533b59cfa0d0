"""Copy finished runs into docs/results/ and print their table rows.

    python docs/collect_results.py runs/HalfCheetah-v5__trex__s1__gt__1 runs/Hopper-v5__trex__s1__gt__1
    python docs/collect_results.py runs/BreakoutNoFrameskip-v4__trex__gt__1 \
        --true-reward-run runs/gen_demos__BreakoutNoFrameskip-v4__1
    python docs/collect_results.py --table5 runs docs/results   # paper Table 5 from every run folder in them
    python docs/collect_results.py --ablation                     # the MuJoCo ablation (docs/results/mujoco_ablation.json)
    python docs/collect_results.py --noise runs noise_study.png   # the noise study (paper §5.3): distance vs correctness
    python docs/collect_results.py --atari runs                   # paper Table 1: T-REX's best seed per game
    python docs/collect_results.py --atari-curves docs/results/<run> ...  # their learning_curve.json per 100k steps
    python docs/collect_results.py --atari-demos                  # each shipped Atari demo file beside the authors'
    python docs/collect_results.py --atari-rewards docs/results atari_extrapolation.png   # each game's nets (Fig. 4);
        # also atari_attention.png beside it, every run's attention maps (App. G)

For each run: results.json and extrapolation.png (Atari: also attention.png) are copied, and
learning_curve.png is drawn from the TensorBoard events (MuJoCo: true forward distance, Atari: true
full-game score; beside it the learned return of the training episodes and, with --true-reward-run,
the demonstrator's PPO on the true reward); MuJoCo also return_curve.png, the true return beside the learned
return. Atari also writes learning_curve.json, the same curves as means per 100k agent steps, which --atari-curves
prints side by side for several runs. An Atari run whose PPO is still going gets its curve so far
and a row marked "in progress".
"""

import csv
import itertools
import json
import os
import shutil
import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator  # noqa: E402

# paper Table 5 (forward distance, mean of 25 trials) per (env, stage): best demo, T-REX, T-REX (time-ordered), BCO, GAIL
PAPER = {
    ("HalfCheetah-v5", 1): (12.52, 46.90, 51.39, 7.71, 7.39),
    ("HalfCheetah-v5", 2): (44.98, 61.56, 54.90, 23.59, 8.42),
    ("HalfCheetah-v5", 3): (89.87, 143.40, 154.67, 57.13, 26.28),
    ("Hopper-v5", 1): (3.70, 15.13, 10.66, 3.52, 8.09),
    ("Hopper-v5", 2): (5.40, 10.10, 11.41, 4.41, 10.99),
    ("Hopper-v5", 3): (7.95, 15.80, 11.17, 4.58, 12.63),
    ("Ant-v5", 1): (1.56, 4.93, 5.55, 1.06, 0.95),
    ("Ant-v5", 2): (54.64, 7.34, 1.28, 26.56, 5.84),
}
METHODS = ("T-REX", "T-REX (time-ordered)", "BCO", "GAIL")  # in PAPER's order after the best demo
STAGE_SIZES = {"HalfCheetah-v5": (9, 12, 24), "Hopper-v5": (9, 12, 18), "Ant-v5": (12, 40)}  # paper §5.1
PAPER_GT = {"HalfCheetah-v5": 199.11, "Hopper-v5": 15.94, "Ant-v5": 182.23}  # paper Table 5, "Best w/ GT Reward"
STILL = 1.5  # a MuJoCo run that stands still or falls moves less far forward (Hopper's dives: about 1.1)
CURVE_WINDOW = 100_000  # an Atari run's learning_curve.json: its training games' means per this many agent steps


# paper Table 1 (Atari score): best demo, average demo, T-REX (the best of 3 seeds, 30 games each)
PAPER_ATARI = {
    "BeamRiderNoFrameskip-v4": (1332, 686.0, 3335.7),
    "BreakoutNoFrameskip-v4": (32, 14.5, 221.3),
    "EnduroNoFrameskip-v4": (84, 39.8, 586.8),
    "HeroNoFrameskip-v4": (13235, 6742.0, 0.0),
    "PongNoFrameskip-v4": (-6, -15.6, -2.0),
    "QbertNoFrameskip-v4": (800, 627.0, 32345.8),
    "SeaquestNoFrameskip-v4": (600, 373.3, 747.3),
    "SpaceInvadersNoFrameskip-v4": (600, 332.9, 1032.5),
}


def smooth(values, window=10):
    return np.convolve(values, np.ones(window) / window, mode="valid") if len(values) >= window else np.asarray(values)


def without_replayed(series):
    """A resumed run logs again the steps after its last checkpoint; keep the copy the run went on from."""
    kept = []
    for event in series:
        while kept and kept[-1].step > event.step:
            kept.pop()
        kept.append(event)
    return kept


def plot_learning_curve(events, true_tag, true_label, best_demo, title, path, true_reward_events=None):
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax2 = ax.twinx()
    curves = [
        (events, true_tag, ax, dict(c="tab:blue", label=f"T-REX: {true_label}")),
        (events, "charts/learned_episodic_return", ax2, dict(c="tab:gray", alpha=0.45, lw=0.8, label="T-REX: learned return")),
    ]
    if true_reward_events:
        curves.append((true_reward_events, true_tag, ax, dict(c="tab:green", alpha=0.8, label="PPO on the true score")))
    for source, tag, axis, style in curves:
        series = without_replayed(source.Scalars(tag))
        steps, values = [e.step for e in series], smooth([e.value for e in series])
        axis.plot(steps[len(steps) - len(values) :], values, **style)
    ax.axhline(best_demo, c="tab:red", ls="--", label="best demo")
    ax.set_xlabel("PPO steps")
    ax.set_ylabel(true_label)
    ax2.set_ylabel("learned return")
    handles = ax.get_legend_handles_labels()[0] + ax2.get_legend_handles_labels()[0]
    ax.legend(handles=handles, loc="best", fontsize=8)
    ax.set_title(title + " (10-episode moving average)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def mean_per_window(events, tag, window=500_000):
    """Mean of a per-game tag over the training games in each window of agent steps (None where no game ended)."""
    series = without_replayed(events.Scalars(tag))
    steps, values = np.array([e.step for e in series]), np.array([e.value for e in series])
    means = [values[(steps > a) & (steps <= a + window)] for a in range(0, int(steps.max()), window)]
    return [round(float(m.mean()), 2) if len(m) else None for m in means]


def shown(means):
    """Window means as one line of text, "—" for a window in which no game ended."""
    return ", ".join("—" if m is None else f"{m:.1f}" for m in means)


def load_events(run_dir):
    """Every scalar point of a run's TensorBoard events (the default keeps a random 10,000 per tag)."""
    return EventAccumulator(run_dir, size_guidance={"scalars": 0}).Reload()


def collect_atari(run_dir, out, true_reward_run):
    """Atari T-REX: paper Table 1 reports the mean score of the final policy (Breakout 221.3, best demo 32)."""
    for f in ("results.json", "extrapolation.png", "attention.png"):
        if os.path.exists(os.path.join(run_dir, f)) and not os.path.samefile(run_dir, out):
            shutil.copy(os.path.join(run_dir, f), out)
    r = json.load(open(os.path.join(run_dir, "results.json")))
    events = load_events(run_dir)
    rw, p = r["reward"], r["policy"]
    policy = "not run"
    if "charts/episodic_return" in events.Tags()["scalars"]:
        true_reward_events = load_events(true_reward_run) if true_reward_run else None
        plot_learning_curve(
            events,
            "charts/episodic_return",
            "true game score",
            r["demos"]["best_return"],
            f"{r['env']}, seed {r['seed']}",
            os.path.join(out, "learning_curve.png"),
            true_reward_events,
        )
        true_reward_run_name = os.path.basename(os.path.normpath(true_reward_run)) if true_reward_run else None
        curves = {"window": CURVE_WINDOW, "trex": {}, "true_reward_run": {}, "true_reward_run_name": true_reward_run_name}
        for key, source in (("trex", events), ("true_reward_run", true_reward_events)):
            for name, tag in (("true_score", "charts/episodic_return"), ("learned_return", "charts/learned_episodic_return")):
                if source and tag in source.Tags()["scalars"]:
                    curves[key][name] = mean_per_window(source, tag, CURVE_WINDOW)
        with open(os.path.join(out, "learning_curve.json.tmp"), "w") as f:
            json.dump(curves, f, indent=1)
        os.replace(os.path.join(out, "learning_curve.json.tmp"), os.path.join(out, "learning_curve.json"))
        print(
            "training games, mean per 500k agent steps: "
            f"T-REX score {shown(mean_per_window(events, 'charts/episodic_return'))}"
            f", learned return {shown(mean_per_window(events, 'charts/learned_episodic_return'))}"
            + (
                f"; PPO on the true score: score {shown(mean_per_window(true_reward_events, 'charts/episodic_return'))}"
                if true_reward_events
                else ""
            )
        )
        last = [e.value for e in without_replayed(events.Scalars("charts/episodic_return"))[-50:]]
        policy = f"in progress: {events.Scalars('charts/SPS')[-1].step:,} steps, last 50 training games {np.mean(last):.1f}"
    if p:
        policy = f"{p['mean_return']:.1f} ± {p['std_return']:.1f} (best game {p['best_episode']:g})"
    spearman = [
        " / ".join(
            "n/a" if rw[f"spearman_{part}{suffix}"] is None else f"{rw[f'spearman_{part}{suffix}']:.3f}"
            for part in ("all", "demos", "heldout")
        )
        for suffix in ("", "_per_state")
    ]
    print(
        f"| {r['env']} | {r['seed']} | {r['demos']['best_return']:g} | {policy} | {rw['val_accuracy']:.3f} "
        f"| {spearman[0]} | {spearman[1]} |"
    )


def atari_curves(run_dirs):
    """Each run's learning_curve.json side by side: the training games' true score and learned return per window."""
    if not run_dirs:
        sys.exit("error: --atari-curves needs run folders, e.g. docs/results/BreakoutNoFrameskip-v4__trex__gt__prefix__1")
    columns, true_reward_runs = [], set()
    for run_dir in run_dirs:
        path = os.path.join(run_dir, "learning_curve.json")
        if not os.path.exists(path):
            sys.exit(f"error: {path} not found; run `python docs/collect_results.py runs/<run>` on the run first")
        curves = json.load(open(path))
        name = os.path.basename(os.path.normpath(run_dir))
        true_reward_run = curves["true_reward_run_name"]
        for key, label in (("trex", name), ("true_reward_run", f"{true_reward_run} (PPO on the true score)")):
            if key == "true_reward_run" and true_reward_run in true_reward_runs:
                continue  # collected beside several runs, shown once
            for curve, values in curves[key].items():
                columns.append((f"{label}: {curve.replace('_', ' ')}", values))
        true_reward_runs.add(true_reward_run)
    window = curves["window"]
    rows = max(len(values) for _, values in columns)
    print("| agent steps | " + " | ".join(label for label, _ in columns) + " |")
    print("|---" * (len(columns) + 1) + "|")
    for i in range(rows):
        cells = [shown(values[i : i + 1]) if i < len(values) else "" for _, values in columns]
        print(f"| {i * window / 1e6:g}–{(i + 1) * window / 1e6:g}M | " + " | ".join(cells) + " |")


def run_folders(folders):
    """Every run folder (one with a results.json) given, or directly inside one given, in name order."""
    found = []
    for folder in folders:
        if os.path.exists(os.path.join(folder, "results.json")):
            found.append(os.path.normpath(folder))
        else:
            found += [
                os.path.join(folder, n) for n in os.listdir(folder) if os.path.exists(os.path.join(folder, n, "results.json"))
            ]
    return sorted(found, key=os.path.basename)


# results.json args that may differ between the runs of one Table 5 cell
PER_RUN_ARGS = {"seed", "run_name", "reward_model", "resume", "ranking", "reward_only", "capture_video"}


def run_config(r):
    """A T-REX run's options but the per-run ones, with its demos' trajectories in place of the file's path and the
    control-penalty weight it used (early runs recorded None for "the env's weight"), and the initial log-std."""
    config = {k: v for k, v in r["args"].items() if k not in PER_RUN_ARGS}
    config["demos"] = r["demos"]
    config["ctrl_cost"] = r.get("ctrl_cost", config.get("ctrl_cost"))
    config.setdefault("init_logstd", 0.0)  # the runs that predate --init-logstd used its default
    return config


def require_one_config(configs, key, name, config, group, advice, missing_differs=True):
    """A group's runs (configs[key] holds its first) must share their options, else one line and exit 1. With
    missing_differs False, an option that one of the two runs lacks (a run predating it) is not compared."""
    first_name, first = configs.setdefault(key, (name, config))
    keys = config.keys() | first.keys() if missing_differs else config.keys() & first.keys()
    differ = sorted(k for k in keys if config.get(k) != first.get(k))
    if differ:
        flags = ", ".join("--" + k.replace("_", "-") for k in differ)
        sys.exit(f"error: {name} and {first_name} ({group}) differ in {flags}: {advice}")


def table5(folders):
    """Paper Table 5 from results.json files alone: per cell, the mean (std) forward distance over every evaluation
    rollout of every run (paper: 5 PPO runs x 5 rollouts), with the number of trials, beside the paper's numbers."""
    trials, run_means = {}, {}  # (method, env, stage) -> distances, and each run's mean distance
    best_demo, configs = {}, {}
    ensembles, trex_runs = {}, {}  # (env, stage, ranking, reward run) -> its PPO runs; run name -> results
    for run_dir in run_folders(folders):
        name = os.path.basename(run_dir)
        r = json.load(open(os.path.join(run_dir, "results.json")))
        if r.get("algo") == "trex":
            trex_runs[name] = r
        if r.get("policy") is None or r.get("stage") is None or "NoFrameskip" in r["env"]:
            continue  # reward-only runs, --num-demos runs, Atari
        method = {"bco": "BCO", "gail": "GAIL"}.get(
            r["algo"], {"gt": "T-REX", "time": "T-REX (time-ordered)"}.get(r.get("ranking"))
        )
        if method is None:
            continue  # noisy rankings belong to the noise study
        trials.setdefault((method, r["env"], r["stage"]), []).extend(r["policy"]["distances"])
        run_means.setdefault((method, r["env"], r["stage"]), []).append(np.mean(r["policy"]["distances"]))
        first_demo = best_demo.setdefault((r["env"], r["stage"]), r["demos"]["best_distance"])
        if r["demos"]["best_distance"] != first_demo:
            sys.exit(
                f"error: {name} ({r['env']} stage {r['stage']}) learned from other demos than an earlier run of its cell "
                f"(best demo distance {r['demos']['best_distance']:.2f}, not {first_demo:.2f}): pass runs on one demo file"
            )
        if r["algo"] == "trex":  # one T-REX configuration per cell: only the per-run options may differ
            cell = (r["env"], r["stage"])
            group = f"T-REX, {r['env']} stage {r['stage']}"
            require_one_config(configs, cell, name, run_config(r), group, "pass folders of one configuration")
            model = r["args"].get("reward_model")  # a full run learned its own reward
            reward = os.path.basename(os.path.dirname(model)) if model else name
            ensembles.setdefault((r["env"], r["stage"], r["ranking"], reward), []).append(r)
    cells = sorted(best_demo, key=lambda cell: (list(PAPER).index(cell) if cell in PAPER else len(PAPER), cell))
    print("| method | " + " | ".join(f"{env} stage {stage}" for env, stage in cells) + " |")
    print("|---" * (len(cells) + 1) + "|")
    print(
        "| best demo (ours / paper) | "
        + " | ".join(f"{best_demo[c]:.2f} / {PAPER.get(c, (float('nan'),))[0]:.2f}" for c in cells)
        + " |"
    )
    gt = {cell: best_with_gt_reward(*cell, best_demo[cell]) for cell in cells}
    print(
        "| best w/ GT reward: the demonstrator's best trajectory, at its PPO steps (ours / paper) | "
        + " | ".join(f"{gt[c]} / {PAPER_GT.get(c[0], float('nan')):.2f}" for c in cells)
        + " |"
    )
    for i, method in enumerate(METHODS):
        row = []
        for cell in cells:
            d = trials.get((method, *cell))
            row.append(
                "—" if d is None else f"{np.mean(d):.2f} ({np.std(d):.2f}), n={len(d)}, {np.mean(d) / best_demo[cell]:.1f}×"
            )
        print(f"| {method} | " + " | ".join(row) + " |")
        paper = [f"{PAPER[c][i + 1]:.2f} ({PAPER[c][i + 1] / PAPER[c][0]:.1f}×)" if c in PAPER else "—" for c in cells]
        print(f"| {method}, paper | " + " | ".join(paper) + " |")
    ran = [c for c in cells if ("T-REX", *c) in trials]
    beats = [c for c in ran if np.mean(trials[("T-REX", *c)]) > best_demo[c]]
    paper_beats = [c for c, row in PAPER.items() if row[1] > row[0]]  # every cell but Ant stage 2
    print(f"\nT-REX beats the best demo in {len(beats)} of the {len(ran)} cells it ran in (paper: {len(paper_beats)} of 8)")
    split = [
        f"{env} stage {stage}{m[5:]} {sum(d >= best_demo[(env, stage)] for d in runs)} / "
        f"{sum(STILL <= d < best_demo[(env, stage)] for d in runs)} / {sum(d < STILL for d in runs)}"
        for (m, env, stage), runs in sorted(run_means.items(), key=lambda item: item[0][1:])
        if "T-REX" in m
    ]
    print(
        f"\nT-REX runs by mean distance, past the best demo / forward but short of it / under {STILL} forward "
        "(they stand still, fall or go back): " + "; ".join(split)
    )

    def cpu(r):
        return f"{r['cpu_time_s'] / 60:.0f} min" if r and r.get("cpu_time_s") else "—"

    print(
        "\n| cell | reward run | val accuracy | Spearman, all / held out "
        "| PPO runs on it: distance (ratio to the best demo) | CPU time: reward, each PPO run |"
    )
    print("|---" * 6 + "|")
    for (env, stage, ranking, reward), runs in sorted(
        ensembles.items(), key=lambda item: (cells.index(item[0][:2]), item[0][2] != "gt", item[0][3])
    ):
        runs.sort(key=lambda r: r["seed"])
        rw = trex_runs.get(reward, runs[0])["reward"]  # the reward run's own evaluation where it was given
        distances = [np.mean(r["policy"]["distances"]) for r in runs]
        distances = ", ".join(f"{d:.2f} ({d / best_demo[(env, stage)]:.1f}×)" for d in distances)
        full_run = runs[0]["args"].get("reward_model") is None
        cost = "— (full run)" if full_run else f"{cpu(trex_runs.get(reward))}; " + ", ".join(cpu(r) for r in runs)
        print(
            f"| {env} stage {stage}, {ranking} | {reward} | {rw['val_accuracy']:.3f} "
            f"| {rw['spearman_all']:.2f} / {rw['spearman_heldout']:.2f} | {distances} | {cost} |"
        )


def best_with_gt_reward(env, stage, best_demo):
    """The shipped demo file's best trajectory (PPO on the true reward), as "distance (PPO steps of its checkpoint)"
    (gen_demos_ppo.py's MuJoCo PPO: 2,048 steps an update); "—" where the cell's runs learned from another file (its
    best demo differs)."""
    path = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "demos", f"{env}.npz")
    if not os.path.exists(path) or env not in STAGE_SIZES:
        return "—"
    with np.load(path) as f:
        distance, returns, checkpoint = f["traj_distance"], f["traj_return"], f["traj_checkpoint"]
    if not np.isclose(distance[np.argsort(returns, kind="stable")[: STAGE_SIZES[env][stage - 1]]].max(), best_demo):
        return "—"
    best = int(np.argmax(distance))
    return f"{distance[best]:.2f} ({int(checkpoint[best]) * 2048 / 1000:.0f}k)"


def ablation(spec_path, folders):
    """The MuJoCo ablation tables (docs/results/README.md) from results.json files alone. The spec file names the rows:
    {env: [[demos label, RL-reward label, [run name, ...]], ...]}. A row's runs must share every option but the per-run
    ones; a run on a reward that an earlier run of its row learned or used is shown but left out of the row's mean."""
    try:
        spec = json.load(open(spec_path))
    except (OSError, ValueError) as e:
        sys.exit(
            f"error: cannot read the ablation spec {spec_path} ({e}): pass a JSON file like docs/results/mujoco_ablation.json"
        )
    found = {os.path.basename(d): d for d in run_folders(folders)}
    for env, rows in spec.items():
        paper_demo, paper_trex = PAPER.get((env, 1), (float("nan"),) * 5)[:2]
        print(f"**{env} stage 1 (paper {paper_trex:.2f} against {paper_demo:.2f}, {paper_trex / paper_demo:.1f}×)**\n")
        print(
            "| demos, snippets | RL reward, control penalty | seed | distance | best demo | ratio to best demo | true return "
            "| val acc | Spearman held out | mean r̂ per state: random / worst / best demo | run |"
        )
        print("|---" * 11 + "|")
        means = []
        for demos_label, rl_label, names in rows:
            ratios, rewards, configs = [], set(), {}
            for name in names:
                if name not in found:
                    print(f"| {demos_label} | {rl_label} | — | not finished | | | | | | | `{name}` |")
                    continue
                r = json.load(open(os.path.join(found[name], "results.json")))
                group, advice = f"one row of {spec_path}", "give each configuration its own row"
                require_one_config(configs, "row", name, run_config(r), group, advice, missing_differs=False)
                reward = r["args"].get("reward_model")
                reward = os.path.basename(os.path.dirname(reward)) if reward else name
                p, d, rw = r["policy"], r["demos"], r["reward"]
                ratio = p["mean_distance"] / d["best_distance"]
                seed = str(r["seed"])
                if reward in rewards:
                    seed += f" (PPO seed {r['seed']} on the reward of `{reward}`)"
                else:
                    ratios.append(ratio)
                rewards |= {reward, name}
                offset = (
                    " / ".join(f"{rw[f'mean_reward_per_state_{k}']:+.2f}" for k in ("random", "worst_demo", "best_demo"))
                    if "mean_reward_per_state_random" in rw
                    else "—"
                )
                print(
                    f"| {demos_label} | {rl_label} | {seed} | {p['mean_distance']:.2f} ± {p['std_distance']:.2f} "
                    f"| {d['best_distance']:.2f} | **{ratio:.2f}×** | {p['mean_return']:.0f} | {rw['val_accuracy']:.3f} "
                    f"| {rw['spearman_heldout']:.3f} | {offset} | `{name}` |"
                )
            if ratios:
                means.append(
                    f"- {demos_label}; {rl_label}: mean ratio **{np.mean(ratios):.2f}×** over {len(ratios)} reward "
                    f"seed{'s' * (len(ratios) > 1)} ({', '.join(f'{x:.2f}' for x in ratios)})"
                )
        print("\n" + "\n".join(means) + "\n")


def noise_study(folders, out):
    """Paper §5.3, Fig. 5 (left): T-REX distance against total order correctness, one point per noise level (--noise-swaps;
    the true ranking is level 0) with the mean over its runs and a 95 % interval, beside every run; then a row per run
    with its reward's held-out Spearman and r_hat per state on a random policy's states."""
    each = []  # (env, stage, swaps, seed, run name, results)
    configs = {}  # (env, stage) -> (first run's name, its options but the per-run ones and the noise level)
    for run_dir in run_folders(folders):
        r = json.load(open(os.path.join(run_dir, "results.json")))
        if r.get("algo") == "trex" and r.get("policy") and r.get("ranking") in ("gt", "noisy"):
            config = run_config(r)
            config.pop("noise_swaps", None)
            group, advice = f"{r['env']} stage {r['stage']}", "pass runs that differ only in seed and noise"
            require_one_config(configs, (r["env"], r["stage"]), os.path.basename(run_dir), config, group, advice)
            swaps = r["noise_swaps"] if r["ranking"] == "noisy" else 0
            each.append((r["env"], r["stage"], swaps, r["seed"], os.path.basename(run_dir), r))
    if not each:
        sys.exit("error: no finished T-REX runs with --ranking gt or noisy in " + ", ".join(folders))
    levels = {}  # (env, stage, swaps) -> [(correctness, mean distance)]
    for env, stage, swaps, _, _, r in each:
        levels.setdefault((env, stage, swaps), []).append((r["total_order_correctness"], r["policy"]["mean_distance"]))
    fig, ax = plt.subplots(figsize=(6, 4))
    print("| env | stage | swaps | runs | total order correctness (mean) | distance: mean ± 95 % interval |")
    print("|---|---|---|---|---|---|")
    for (env, stage, swaps), runs in sorted(levels.items()):
        correctness, distance = np.array(runs).T
        half = 1.96 * distance.std(ddof=1) / np.sqrt(len(runs)) if len(runs) > 1 else float("nan")
        interval = "one run" if np.isnan(half) else f"± {half:.2f}"
        print(f"| {env} | {stage} | {swaps} | {len(runs)} | {correctness.mean():.3f} | {distance.mean():.2f} {interval} |")
        first = not ax.collections
        ax.scatter(correctness, distance, color="0.7", s=12, label="each run" if first else None)
        yerr = 0 if np.isnan(half) else half
        label = "mean of a level, 95 % interval" if first else None
        ax.errorbar(correctness.mean(), distance.mean(), yerr=yerr, fmt="o", color="C0", capsize=3, label=label)
    print(
        "\n| run | swaps | total order correctness | Spearman held out | r̂ per state on random-policy states "
        "| distance | true return |"
    )
    print("|---" * 7 + "|")
    for *_, name, r in sorted(each, key=lambda run: run[:4]):
        rw, p = r["reward"], r["policy"]
        print(
            f"| {name} | {r.get('noise_swaps') or 0} | {r['total_order_correctness']:.3f} | {rw['spearman_heldout']:.3f} "
            f"| {rw.get('mean_reward_per_state_random', np.nan):+.2f} | {p['mean_distance']:.2f} | {p['mean_return']:.0f} |"
        )
    for best in sorted({r["demos"]["best_distance"] for *_, r in each}):
        ax.axhline(best, color="C3", linestyle="--", label=f"best demo ({best:.2f})")
    ax.set_xlabel("total order correctness")
    ax.set_ylabel("forward distance")
    ax.set_title("T-REX under ranking noise")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out, dpi=100)
    plt.close(fig)
    print(f"wrote {out}")


def atari_table(folders):
    """Paper Table 1 from results.json files alone: per game and PPO budget, each seed's mean score over its evaluation
    games and the best of them (the paper reports the best of 3 seeds), beside our demos and the paper's numbers."""
    games = {}  # (env, agent steps) -> [(seed, mean score)], demos
    for run_dir in run_folders(folders):
        r = json.load(open(os.path.join(run_dir, "results.json")))
        if r.get("algo") == "trex" and r.get("policy") and "NoFrameskip" in r.get("env", ""):
            entry = games.setdefault((r["env"], r["total_timesteps"]), ([], r["demos"]))
            entry[0].append((r["seed"], r["policy"]["mean_return"], r["policy"]["episodes"]))
    if not games:
        sys.exit("error: no finished Atari T-REX runs (results.json with a policy) in " + ", ".join(folders))
    print(
        "| game | agent steps | seeds: mean score (games) | T-REX, best seed | best / average demo "
        "| paper: best / average demo, T-REX |"
    )
    print("|---|---|---|---|---|---|")
    for (env, steps), (seeds, demos) in sorted(games.items()):
        per_seed = ", ".join(f"{seed}: {score:.1f} ({n})" for seed, score, n in sorted(seeds))
        paper = PAPER_ATARI.get(env)
        paper_cell = "—" if paper is None else f"{paper[0]:g} / {paper[1]:g}, {paper[2]:g}"
        print(
            f"| {env} | {steps:,} | {per_seed} | {max(score for _, score, _ in seeds):.1f} "
            f"| {demos['best_return']:g} / {demos['mean_return']:.1f} | {paper_cell} |"
        )


def spearman(x, y):
    """Spearman's rho, ties sharing their mean rank."""

    def ranks(v):
        v = np.asarray(v, dtype=float)
        r = np.empty(len(v))
        r[np.argsort(v, kind="stable")] = np.arange(len(v))
        for value in np.unique(v):
            r[v == value] = r[v == value].mean()
        return r

    return float(np.corrcoef(ranks(x), ranks(y))[0, 1])


def atari_rewards(folders, out):
    """Every game's --reward-only runs (our net, the authors' net): validation accuracy and Spearman with the true score
    of the summed r_hat and of the mean r_hat per state, beside that of the game length alone (the pair loss leaves a
    constant in r_hat open, and the summed r_hat carries it times the length), and one figure of both against the true
    score (paper Fig. 4), each net's values min-max scaled to [0, 1] so that the two nets share the axes."""
    runs, attention = {}, {}  # env -> [(net, results)]; (env, net) -> the run's attention.png
    for run_dir in run_folders(folders):
        r = json.load(open(os.path.join(run_dir, "results.json")))
        if r.get("algo") == "trex" and "NoFrameskip" in r.get("env", "") and r["args"].get("reward_only"):
            model = r["args"].get("reward_model") or ""
            net = "the authors'" if "icml2019_trex" in model else f"ours, seed {r['seed']}"
            runs.setdefault(r["env"], []).append((net, r))
            if os.path.exists(os.path.join(run_dir, "attention.png")):
                attention[(r["env"], net)] = os.path.join(run_dir, "attention.png")
    if not runs:
        sys.exit("error: no Atari --reward-only runs (results.json) in " + ", ".join(folders))
    print(
        "| game | reward net | val accuracy | Spearman, summed r̂: all / demos / held out | mean r̂ per state: the same "
        "| game length: the same |"
    )
    print("|---|---|---|---|---|---|")
    fig, axes = plt.subplots(len(runs), 2, figsize=(8, 2.6 * len(runs)), squeeze=False)
    for row, (env, nets) in enumerate(sorted(runs.items())):
        for net, r in sorted(nets, key=lambda n: n[0] == "the authors'"):
            color = "C1" if net == "the authors'" else "C0"
            rw = r["reward"]
            cells = [
                " / ".join(f"{rw[f'spearman_{part}{suffix}']:.2f}" for part in ("all", "demos", "heldout"))
                for suffix in ("", "_per_state")
            ]
            trajs = rw["trajectories"]
            true = np.array([t["true_return"] for t in trajs])
            demo = np.array([t["demo"] for t in trajs])
            length = np.array([t["length"] for t in trajs])
            by_length = " / ".join(f"{spearman(length[m], true[m]):.2f}" for m in (demo | ~demo, demo, ~demo))
            game = env.split("NoFrameskip")[0]
            print(f"| {game} | {net} | {rw['val_accuracy']:.3f} | {cells[0]} | {cells[1]} | {by_length} |")
            for ax, key in zip(axes[row], ("predicted_return", "mean_predicted_reward")):
                y = np.array([t[key] for t in trajs])
                y = (y - y.min()) / max(y.max() - y.min(), 1e-12)
                ax.scatter(true[demo], y[demo], color=color, s=14, label=f"{net}: demos")
                ax.scatter(true[~demo], y[~demo], facecolors="none", edgecolors=color, s=14, label=f"{net}: held out")
        axes[row][0].set_ylabel(f"{env.split('NoFrameskip')[0]}\nscaled r̂")
        axes[row][0].set_title("summed r̂ (predicted return)", fontsize=9)
        axes[row][1].set_title("mean r̂ per state", fontsize=9)
        axes[row][1].legend(fontsize=6)
    for ax in axes[-1]:
        ax.set_xlabel("true game score")
    fig.tight_layout()
    fig.savefig(out, dpi=90)
    plt.close(fig)
    print(f"wrote {out}")
    if attention:  # paper App. G: each net's attention maps, a row per game
        envs, nets = sorted({e for e, _ in attention}), sorted({n for _, n in attention}, key=lambda n: n == "the authors'")
        fig, axes = plt.subplots(len(envs), len(nets), figsize=(6 * len(nets), 3.4 * len(envs)), squeeze=False)
        for (row, env), (col, net) in itertools.product(enumerate(envs), enumerate(nets)):
            ax = axes[row][col]
            ax.axis("off")
            if (env, net) in attention:
                ax.imshow(plt.imread(attention[(env, net)]))
                ax.set_title(f"{env.split('NoFrameskip')[0]}, {net} net", fontsize=10)
        attention_out = os.path.join(os.path.dirname(out), "atari_attention.png")
        fig.tight_layout()
        fig.savefig(attention_out, dpi=90)
        plt.close(fig)
        print(f"wrote {attention_out}")


def atari_demo_table():
    """A row per paper game: its shipped demo file's scores (the 12 demos, the held-out extrapolation set), or "no demo
    file yet", beside the authors' demo scores per checkpoint (the scoreA/scoreB columns of their label CSV) and paper
    Table 1's best and average demo."""
    repo = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    print(
        "| game | our 12 demos: range, mean | our extrapolation set: range, mean (games) "
        "| the authors' 12 demos: range, mean | paper Table 1: best, average demo |"
    )
    print("|---|---|---|---|---|")
    for env, paper in PAPER_ATARI.items():
        path = os.path.join(repo, "demos", f"{env}.npz")
        ours = "no demo file yet | —"
        if os.path.exists(path):
            with np.load(path) as f:
                scores, held_out = f["episode_return"], f["episode_extrapolation"]
            demos, extra = scores[~held_out], scores[held_out]
            ours = (
                f"{demos.min():g}..{demos.max():g}, {demos.mean():.1f} | "
                f"{extra.min():g}..{extra.max():g}, {extra.mean():.1f} ({len(extra)})"
            )
        game = env.split("NoFrameskip")[0].lower()
        labels = os.path.join(repo, "reference", "icml2019_trex", f"{game}_human_rankings.csv")
        authors = {}
        for row in csv.DictReader(open(labels)):
            authors[row["A"]], authors[row["B"]] = float(row["scoreA"]), float(row["scoreB"])
        a = np.array(list(authors.values()))
        print(f"| {env} | {ours} | {a.min():g}..{a.max():g}, {a.mean():.1f} | {paper[0]:g}, {paper[1]:g} |")


def main(argv):
    if argv[:1] == ["--table5"]:
        table5(argv[1:] or ["runs"])
        return
    if argv[:1] == ["--ablation"]:  # default: the spec and the run folders in docs/results
        results = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results")
        ablation(argv[1] if len(argv) > 1 else os.path.join(results, "mujoco_ablation.json"), argv[2:] or [results])
        return
    if argv[:1] == ["--atari-curves"]:
        atari_curves(argv[1:])
        return
    if argv[:1] == ["--atari-demos"]:
        atari_demo_table()
        return
    if argv[:1] == ["--atari-rewards"]:
        folders = [a for a in argv[1:] if not a.endswith(".png")] or ["runs"]
        atari_rewards(folders, next((a for a in argv[1:] if a.endswith(".png")), "atari_extrapolation.png"))
        return
    if argv[:1] == ["--atari"]:
        atari_table(argv[1:] or ["runs"])
        return
    if argv[:1] == ["--noise"]:
        folders = [a for a in argv[1:] if not a.endswith(".png")] or ["runs"]
        noise_study(folders, next((a for a in argv[1:] if a.endswith(".png")), "noise_study.png"))
        return
    true_reward_run = None
    if "--true-reward-run" in argv:  # Atari: draw PPO on the true reward (gen_demos_ppo.py's run) beside T-REX
        i = argv.index("--true-reward-run")
        true_reward_run, run_dirs = argv[i + 1], argv[:i] + argv[i + 2 :]
    else:
        run_dirs = argv
    if any("NoFrameskip" in os.path.basename(os.path.normpath(d)) for d in run_dirs):
        print(
            "| game | seed | best demo | T-REX score (30 games) | val acc | Spearman of summed r_hat: all / demos / "
            "held out | the same, mean r_hat per state |"
        )
        print("|---|---|---|---|---|---|---|")
        for run_dir in run_dirs:
            out = os.path.join(
                os.path.dirname(os.path.abspath(__file__)), "results", os.path.basename(os.path.normpath(run_dir))
            )
            os.makedirs(out, exist_ok=True)
            collect_atari(run_dir, out, true_reward_run)
        return
    print(
        "| env | stage | seed | best demo distance (ours / paper) | T-REX distance (ours / paper) "
        "| ratio to best demo (ours / paper) | T-REX true return | val acc | Spearman all / held out |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for run_dir in run_dirs:
        name = os.path.basename(os.path.normpath(run_dir))
        out = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results", name)
        os.makedirs(out, exist_ok=True)
        for f in ("results.json", "extrapolation.png"):
            if not os.path.samefile(run_dir, out):  # a folder already in docs/results: only the tables
                shutil.copy(os.path.join(run_dir, f), out)
        r = json.load(open(os.path.join(run_dir, "results.json")))
        events = load_events(run_dir)
        title = f"{r['env']} stage {r['stage']}, seed {r['seed']}"
        for tag, label, best, png in (
            ("charts/episodic_distance", "forward distance", r["demos"]["best_distance"], "learning_curve.png"),
            ("charts/episodic_return", "true return", r["demos"]["best_return"], "return_curve.png"),
        ):
            plot_learning_curve(events, tag, label, best, title, os.path.join(out, png))
        paper_demo, paper_trex = PAPER.get((r["env"], r["stage"]), (float("nan"),) * 5)[:2]
        p, d = r["policy"], r["demos"]
        print(
            f"| {r['env']} | {r['stage']} | {r['seed']} | {d['best_distance']:.2f} / {paper_demo:.2f} "
            f"| {p['mean_distance']:.2f} ± {p['std_distance']:.2f} / {paper_trex:.2f} "
            f"| {p['mean_distance'] / d['best_distance']:.1f}× / {paper_trex / paper_demo:.1f}× "
            f"| {p['mean_return']:.0f} (best demo {d['best_return']:.0f}) | {r['reward']['val_accuracy']:.3f} "
            f"| {r['reward']['spearman_all']:.3f} / {r['reward']['spearman_heldout']:.3f} |"
        )


if __name__ == "__main__":
    main(sys.argv[1:])
