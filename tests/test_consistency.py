"""The scripts are self-contained, so some code and tables exist in several of them (CleanRL's design). These copies
must not drift apart: an env wrapper that differs between gen_demos_ppo.py and trex_atari.py would give T-REX other
frames than the demos were recorded with."""

import ast
import os

import pytest

from conftest import REPO

SCRIPTS = ("gen_demos_ppo.py", "trex_mujoco.py", "trex_atari.py", "bco.py", "gail.py")
# code that several scripts carry: the Atari env stack, the MuJoCo env options and stages, PPO's helpers, the input
# checks and file writing, the frame cache of replay-form Atari demo files
SHARED_CODE = (
    "NoopReset",
    "MaxAndSkip",
    "EpisodicLife",
    "FireReset",
    "WarpFrame",
    "area_resize_matrix",
    "RunningMeanStd",
    "layer_init",
    "env_from_argv",
    "silence_settotalmass_warning",
    "UserError",
    "save_atomic",
    "is_atari",
    "make_mujoco_env",
    "pearson",
    "spearman",
    "read_demo_file",
    "cached_replay",
    "write_results",
    "save_video",
    "elapsed_and_left",
)
SHARED_TABLES = ("ENV_KWARGS", "STAGES", "EVAL_SEED_OFFSET")


def top_level(script):
    """name -> source of each top-level def/class, and name -> value of each top-level constant assignment."""
    source = open(os.path.join(REPO, script)).read()
    tree = ast.parse(source)
    code, tables = {}, {}
    for node in tree.body:
        if isinstance(node, (ast.FunctionDef, ast.ClassDef)):
            code[node.name] = ast.get_source_segment(source, node)
        elif isinstance(node, ast.Assign) and len(node.targets) == 1 and isinstance(node.targets[0], ast.Name):
            try:
                tables[node.targets[0].id] = ast.literal_eval(node.value)
            except ValueError:
                pass
    return code, tables


PARSED = {script: top_level(script) for script in SCRIPTS}


@pytest.mark.parametrize("name", SHARED_CODE)
def test_shared_code_is_identical_in_every_script_that_has_it(name):
    copies = {script: code[name] for script, (code, _) in PARSED.items() if name in code}
    assert len(copies) >= 2, f"{name} is in {list(copies)} only: drop it from SHARED_CODE"
    first = next(iter(copies.values()))
    differing = [script for script, text in copies.items() if text != first]
    assert not differing, f"{name} differs between {next(iter(copies))} and {differing}"


@pytest.mark.parametrize("name", SHARED_TABLES)
def test_shared_tables_are_identical_in_every_script_that_has_them(name):
    copies = {script: tables[name] for script, (_, tables) in PARSED.items() if name in tables}
    assert len(copies) >= 2, f"{name} is in {list(copies)} only: drop it from SHARED_TABLES"
    first = next(iter(copies.values()))
    assert all(value == first for value in copies.values()), copies


def test_every_script_that_makes_mujoco_envs_carries_the_env_options():
    """A script without ENV_KWARGS would make the default Ant-v5 (105-d) and reject or misread the shipped demos."""
    for script in ("gen_demos_ppo.py", "trex_mujoco.py", "bco.py", "gail.py"):
        assert "ENV_KWARGS" in PARSED[script][1], script


def wrapper_chain(env):
    """The wrappers of an env, outermost first, with the settings that shape what the agent sees."""
    chain = []
    while hasattr(env, "env"):
        settings = {k: getattr(env, k) for k in ("noop_max", "skip", "stack_size") if hasattr(env, k)}
        chain.append((type(env).__name__, settings))
        env = env.env
    return chain


@pytest.mark.parametrize("training", [True, False])
def test_every_script_composes_the_same_atari_env(training):
    """The demos' frames (gen_demos_ppo.py), the frames T-REX, BCO and GAIL learn from, and the ones their policies act
    on must come from one env stack: the same wrappers in the same order, and the same first frames from one seed."""
    import bco
    import gail
    import gen_demos_ppo
    import trex_atari

    makers = {
        "gen_demos_ppo.py": gen_demos_ppo.make_atari_env,
        "trex_atari.py": trex_atari.make_env,
        "gail.py": gail.make_atari_env,
    }
    envs = {script: make("BreakoutNoFrameskip-v4", training)() for script, make in makers.items()}
    if not training:  # BCO plays and is evaluated on full games only
        envs["bco.py"] = bco.make_atari_env("BreakoutNoFrameskip-v4")()
    chains = {script: wrapper_chain(env) for script, env in envs.items()}
    assert len({str(chain) for chain in chains.values()}) == 1, chains
    assert ("EpisodicLife", {}) in chains["trex_atari.py"] if training else ("EpisodicLife", {}) not in chains["gail.py"]
    frames = {}
    for script, env in envs.items():
        obs, _ = env.reset(seed=3)
        for _ in range(20):
            obs, *_ = env.step(1)
        frames[script] = obs
        env.close()
    first = next(iter(frames.values()))
    assert all((f == first).all() for f in frames.values())
