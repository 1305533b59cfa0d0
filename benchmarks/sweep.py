"""Run a grid of the repository's experiments (paper Table 5, the noise study of §5.3, the Atari games of Table 1 at
the paper's budget) here or as SLURM job arrays.

    python benchmarks/sweep.py table5 --workers 2                          # every Table 5 run, two at a time
    python benchmarks/sweep.py table5 --envs Hopper-v5 --stages 1 --dry-run  # only list the commands
    python benchmarks/sweep.py noise --slurm                               # sbatch job arrays, submitted if sbatch exists
    python docs/collect_results.py --table5 runs                           # the table, from the results.json files
    python benchmarks/sweep.py atari --games BreakoutNoFrameskip-v4 --workers 3   # 5e7 steps x 3 seeds, on a GPU
    python docs/collect_results.py --atari runs                            # Table 1: the best of the 3 seeds

Each run is one command line of a top-level script, writing runs/<run_name>/ under the current directory, as the
scripts do. A run that already has results.json is skipped and one with a checkpoint.pt continues with --resume, so
the same command finishes a sweep that was killed. As in the authors' experiments, the PPO seeds of a cell share one
reward ensemble per reward seed: a first wave learns the ensembles (trex_mujoco.py --reward-only), a second runs PPO
on them (--reward-model). Table 5 has 25 trials per cell (5 PPO seeds x 5 evaluation rollouts). The atari grid does
the same per game: one reward net, then 3 PPO seeds of trex_atari.py's default 5e7 agent steps on it, each scored over
30 games (paper Table 1 reports the best seed); trex_atari.py uses the GPU when there is one.
"""

import os
import shlex
import shutil
import subprocess
import sys
import time
from concurrent.futures import FIRST_COMPLETED, ThreadPoolExecutor, wait
from dataclasses import dataclass, field
from typing import Literal, Optional

import tyro

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
STAGES = {"HalfCheetah-v5": (1, 2, 3), "Hopper-v5": (1, 2, 3), "Ant-v5": (1, 2)}  # paper §5.1
ATARI_GAMES = [  # paper Table 1
    f"{game}NoFrameskip-v4"
    for game in ("BeamRider", "Breakout", "Enduro", "Hero", "Pong", "Qbert", "Seaquest", "SpaceInvaders")
]
# the files in a run folder from which each script continues with --resume (bco.py has no long phase to continue)
RESUME_FROM = {
    "trex_mujoco.py": ("checkpoint.pt", "reward_model.pt"),
    "trex_atari.py": ("checkpoint.pt", "reward_model.pt", "reward_checkpoint.pt"),
    "gail.py": ("checkpoint.pt",),
}


@dataclass
class Args:
    grid: tyro.conf.Positional[Literal["table5", "noise", "atari"]] = "table5"
    """table5: T-REX (true and, on stage 1, time-ordered ranking), BCO and GAIL in every cell of paper Table 5;
    noise: T-REX on --noise-env stage 1 with noisy rankings (paper §5.3); atari: T-REX on each of --games with
    trex_atari.py's defaults (the paper's 5e7 agent steps)"""
    envs: list[str] = field(default_factory=lambda: list(STAGES))
    """MuJoCo envs of the grid"""
    stages: list[int] = field(default_factory=lambda: [1, 2, 3])
    """paper stages of the grid (Ant-v5 has 1 and 2)"""
    reward_seeds: list[int] = field(default_factory=lambda: [1, 2])
    """table5: reward ensembles per stage-1 cell, to show the reward-seed variance (later stages: the first only);
    atari: the first only, one reward net per game"""
    ppo_seeds: list[int] = field(default_factory=lambda: [1, 2, 3, 4, 5])
    """table5: PPO seeds on each reward ensemble (paper: 5 PPO runs per cell; the time-ordered row: the first only)"""
    baseline_seeds: list[int] = field(default_factory=lambda: [1])
    """table5: BCO and GAIL seeds per cell"""
    noise_env: str = "Hopper-v5"
    """noise: the env of the noise study (paper §5.3: Hopper)"""
    games: list[str] = field(default_factory=lambda: list(ATARI_GAMES))
    """atari: the games, each needing demos/<game>.npz (paper Table 1's eight)"""
    atari_seeds: list[int] = field(default_factory=lambda: [1, 2, 3])
    """atari: PPO seeds on each game's reward net (paper Table 1: the best of 3 seeds, 30 games each)"""
    noise_seeds: list[int] = field(default_factory=lambda: [1, 2, 3])
    """noise: runs per noise level, each learning its own ensemble (the paper: 9 per level)"""
    noise_swaps: list[int] = field(default_factory=lambda: [0, 1, 4, 10, 20, 50])
    """noise: random adjacent swaps of the true order per level, 0 = the true order (on stage 1's 9 demos one swap
    leaves 35 of the 36 pairs right, 0.972; each run records its total order correctness in results.json)"""
    extra_args: str = ""
    """appended to every command, e.g. --extra-args="--total-timesteps 200000" for a quick pass over the grid (the "="
    lets the value start with --)"""
    workers: int = 1
    """runs at a time on this machine; each gets OMP_NUM_THREADS = CPUs // workers unless it is set"""
    dry_run: bool = False
    """print the commands (and, with --slurm, the sbatch scripts) and run nothing"""
    slurm: bool = False
    """write the grid as SLURM job arrays to runs/sweep_<grid>_<wave>.sbatch and submit them (when sbatch exists);
    the second wave, PPO on the learned rewards, starts after the first"""
    slurm_time: str = "08:00:00"
    """--time of each array task"""
    slurm_cpus: int = 2
    """--cpus-per-task of each array task"""
    sbatch_args: str = ""
    """more sbatch options for both waves, written into the scripts as #SBATCH lines; give them with "=", e.g.
    --sbatch-args="--partition=gpu --gres=gpu:1" """


@dataclass
class Run:
    name: str
    """run folder name under runs/"""
    argv: list[str]
    """script and its arguments"""
    needs: Optional[str] = None
    """the run whose reward_model.pt this one loads (it runs in the second wave)"""


def expand(args):
    """The grid as a list of Runs, those that learn a reward before those that load it."""
    extra = shlex.split(args.extra_args)
    runs = []
    if args.grid == "noise":
        env = args.noise_env
        for swaps in args.noise_swaps:
            ranking = ["--ranking", "noisy", "--noise-swaps", str(swaps)] if swaps else ["--ranking", "gt"]
            for seed in args.noise_seeds:
                argv = ["trex_mujoco.py", "--env", env, "--stage", "1", *ranking, "--seed", str(seed)]
                runs.append(Run(f"{env}__trex__s1__noisy{swaps}__{seed}", argv))
    elif args.grid == "atari":
        for env in args.games:
            reward_seed = args.reward_seeds[0]
            reward_argv = ["trex_atari.py", "--env", env, "--seed", str(reward_seed), "--reward-only"]
            reward = Run(f"{env}__trex__gt__r{reward_seed}", reward_argv)
            runs.append(reward)
            model = os.path.join("runs", reward.name, "reward_model.pt")
            for seed in args.atari_seeds:
                argv = ["trex_atari.py", "--env", env, "--seed", str(seed), "--reward-model", model]
                runs.append(Run(f"{reward.name}__ppo{seed}", argv, needs=reward.name))
    else:
        for env in args.envs:
            for stage in [s for s in args.stages if s in STAGES.get(env, (1, 2, 3))]:
                cell = ["--env", env, "--stage", str(stage)]
                for ranking in ("gt", "time") if stage == 1 else ("gt",):
                    reward_seeds = args.reward_seeds if stage == 1 and ranking == "gt" else args.reward_seeds[:1]
                    ppo_seeds = args.ppo_seeds if ranking == "gt" else args.ppo_seeds[:1]
                    for reward_seed in reward_seeds:
                        reward = Run(
                            f"{env}__trex__s{stage}__{ranking}__r{reward_seed}",
                            ["trex_mujoco.py", *cell, "--ranking", ranking, "--seed", str(reward_seed), "--reward-only"],
                        )
                        runs.append(reward)
                        for seed in ppo_seeds:
                            model = os.path.join("runs", reward.name, "reward_model.pt")
                            argv = [
                                "trex_mujoco.py",
                                *cell,
                                "--ranking",
                                ranking,
                                "--seed",
                                str(seed),
                                "--reward-model",
                                model,
                            ]
                            runs.append(Run(f"{reward.name}__ppo{seed}", argv, needs=reward.name))
                for algo in ("bco", "gail"):
                    for seed in args.baseline_seeds:
                        runs.append(Run(f"{env}__{algo}__s{stage}__{seed}", [f"{algo}.py", *cell, "--seed", str(seed)]))
    for run in runs:
        run.argv += ["--run-name", run.name, *extra]
    return sorted(runs, key=lambda run: run.needs is not None)


def status(run):
    """done (results.json exists), resume (a killed run left a file to continue from) or new."""
    folder = os.path.join("runs", run.name)
    if os.path.exists(os.path.join(folder, "results.json")):
        return "done"
    resumable = any(os.path.exists(os.path.join(folder, f)) for f in RESUME_FROM.get(run.argv[0], ()))
    return "resume" if resumable else "new"


def command(run, python=sys.executable):
    """The run's command line, with --resume when it continues a killed run."""
    resume = ["--resume"] if status(run) == "resume" else []
    return [python, os.path.join(REPO, run.argv[0]), *run.argv[1:], *resume]


def run_local(runs, workers):
    """Run what is not done, `workers` at a time, a run that loads a reward only once its reward run succeeded.
    Each run's output goes to runs/sweep_logs/<name>.log. Returns the names of the runs that failed."""
    os.makedirs(os.path.join("runs", "sweep_logs"), exist_ok=True)
    env = dict(os.environ)
    env.setdefault("OMP_NUM_THREADS", str(max(1, (os.cpu_count() or 1) // workers)))
    todo = [run for run in runs if status(run) != "done"]
    print(f"{len(runs)} runs: {len(runs) - len(todo)} done, {sum(status(r) == 'resume' for r in todo)} to resume")
    failed, finished, started = set(), 0, {}

    def execute(run):
        """The run's exit status and seconds from its start (a submitted run may wait for a free worker)."""
        start = time.time()
        with open(os.path.join("runs", "sweep_logs", f"{run.name}.log"), "a") as log:
            returncode = subprocess.run(command(run), stdout=log, stderr=subprocess.STDOUT, env=env).returncode
        return returncode, time.time() - start

    with ThreadPoolExecutor(workers) as pool:
        while todo or started:
            for run in [r for r in todo if r.needs is None or os.path.exists(os.path.join("runs", r.needs, "results.json"))]:
                todo.remove(run)
                started[pool.submit(execute, run)] = run
            for run in [r for r in todo if r.needs in failed]:
                todo.remove(run)
                failed.add(run.name)
                print(f"skipped {run.name}: its reward run {run.needs} failed")
            if not started:
                break
            done, _ = wait(started, return_when=FIRST_COMPLETED)
            for future in done:
                run = started.pop(future)
                finished += 1
                returncode, seconds = future.result()
                ok = returncode == 0
                if not ok:
                    failed.add(run.name)
                print(
                    f"[{finished}/{finished + len(started) + len(todo)}] {run.name}: "
                    f"{'done' if ok else 'FAILED, see runs/sweep_logs/' + run.name + '.log'} ({seconds:.0f} s)",
                    flush=True,
                )
    for run in todo:  # a reward run outside the grid that has not finished
        failed.add(run.name)
        print(f"skipped {run.name}: runs/{run.needs} has no results.json")
    return failed


def sbatch_script(runs, job_name, args, python="python"):
    """A SLURM job-array script, one task per run; a task skips a finished run and resumes a killed one."""
    lines = [
        "#!/bin/bash",
        f"#SBATCH --job-name={job_name}",
        f"#SBATCH --array=0-{len(runs) - 1}",
        f"#SBATCH --cpus-per-task={args.slurm_cpus}",
        f"#SBATCH --time={args.slurm_time}",
        f"#SBATCH --output={os.path.abspath(os.path.join('runs', 'sweep_logs'))}/%x_%a.out",
        *[f"#SBATCH {option}" for option in shlex.split(args.sbatch_args)],
        "# written by benchmarks/sweep.py; rerun it (or this script) to finish what a killed task left",
        "set -euo pipefail",
        f"cd {shlex.quote(os.getcwd())}",
        "export OMP_NUM_THREADS=${SLURM_CPUS_PER_TASK:-1}",
        "RUNS=(",
        *[f"  {shlex.quote(run.name)}" for run in runs],
        ")",
        "COMMANDS=(",
        *[f"  {shlex.quote(shlex.join([python, os.path.join(REPO, run.argv[0]), *run.argv[1:]]))}" for run in runs],
        ")",
        "RESUME_FROM=(",
        *[f"  {shlex.quote(' '.join(RESUME_FROM.get(run.argv[0], ())))}" for run in runs],
        ")",
        "run=${RUNS[$SLURM_ARRAY_TASK_ID]}",
        "cmd=${COMMANDS[$SLURM_ARRAY_TASK_ID]}",
        'if [ -f "runs/$run/results.json" ]; then echo "$run: done, skipped"; exit 0; fi',
        "for f in ${RESUME_FROM[$SLURM_ARRAY_TASK_ID]}; do",
        '  if [ -f "runs/$run/$f" ]; then cmd="$cmd --resume"; break; fi',
        "done",
        'echo "$cmd"',
        'eval "$cmd"',
    ]
    return "\n".join(lines) + "\n"


def submit_slurm(runs, args):
    """Write one array script per wave (rewards and baselines, then PPO on the learned rewards) and submit them with
    the second depending on the first; without sbatch, say how to submit them."""
    waves = [[run for run in runs if run.needs is None], [run for run in runs if run.needs is not None]]
    paths = []
    for wave, wave_runs in enumerate(waves, 1):
        if not wave_runs:
            continue
        script = sbatch_script(wave_runs, f"trex_{args.grid}_{wave}", args)
        path = os.path.join("runs", f"sweep_{args.grid}_{wave}.sbatch")
        if args.dry_run:
            print(f"# {path}\n{script}")
            continue
        os.makedirs(os.path.join("runs", "sweep_logs"), exist_ok=True)
        with open(path + ".tmp", "w") as f:
            f.write(script)
        os.replace(path + ".tmp", path)
        paths.append(path)
        print(f"wrote {path}: {len(wave_runs)} tasks")
    if args.dry_run:
        return
    if shutil.which("sbatch") is None:
        then = f" && sbatch --dependency=afterany:$jid {paths[1]}" if len(paths) > 1 else ""
        print(f"sbatch not found; on the cluster: jid=$(sbatch --parsable {paths[0]}){then}")
        return
    job_id = None
    for path in paths:
        dependency = [f"--dependency=afterany:{job_id}"] if job_id else []
        cmd = ["sbatch", "--parsable", *dependency, path]
        job_id = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout.strip().split(";")[0]
        print(f"submitted {path}: job {job_id}")


def main():
    args = tyro.cli(Args)
    unknown = [env for env in args.envs + [args.noise_env] if env not in STAGES]
    if unknown or args.workers < 1:
        sys.exit(f"error: unknown env {unknown[0]} (Table 5 has {', '.join(STAGES)})" if unknown else "error: --workers >= 1")
    no_demos = [game for game in args.games if not os.path.exists(os.path.join(REPO, "demos", f"{game}.npz"))]
    if args.grid == "atari" and no_demos:
        sys.exit(
            f"error: no demo file demos/{no_demos[0]}.npz ({len(no_demos)} of the games lack one); make it with "
            f"python gen_demos_ppo.py --env {no_demos[0]}, or choose --games from those in demos/"
        )
    runs = expand(args)
    if not runs:
        sys.exit("error: the grid is empty; check --envs and --stages")
    if args.slurm:
        submit_slurm(runs, args)
    elif args.dry_run:
        for run in runs:
            print(f"[{status(run)}] {shlex.join(command(run, 'python'))}")
    else:
        failed = run_local(runs, args.workers)
        if failed:
            sys.exit(f"error: {len(failed)} runs failed: {', '.join(sorted(failed))}")


if __name__ == "__main__":
    main()
