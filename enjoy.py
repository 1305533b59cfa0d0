"""Watch an agent without training (CleanRL's enjoy.py idea): one episode of a saved policy, or one trajectory of a demo
file, as a looping animated WebP and, with --strip, a PNG strip of frames at fixed intervals. Given both, the demo is
drawn beside the policy (and above it in the strip), as in the paper's policy-visualization figure (App. "Policy
visualization").

    python enjoy.py --policy runs/RUN/policy.pt                  # trex_mujoco.py, trex_atari.py, bco.py or gail.py
    python enjoy.py --demos demos/HalfCheetah-v5.npz --trajectory 8 --policy runs/RUN/policy.pt --strip strip.png

A policy plays with stochastic actions, as the scripts' evaluation does. A MuJoCo demo is drawn from its recorded
states (the file keeps qpos without x, qvel and x; Ant's y is not kept and is drawn at 0); an Atari demo is replayed from
its reset seed and actions (a frames-form file only has the 84x84 gray frames, drawn as they are). MuJoCo renders
headless with MUJOCO_GL=egl, the default here on Linux.
"""

import functools
import json
import os
import sys
from dataclasses import dataclass
from types import SimpleNamespace
from typing import Callable, NamedTuple, Optional

import gymnasium as gym
import mujoco
import numpy as np
import torch
import tyro
from PIL import Image, ImageDraw, ImageFont

import bco
import trex_atari as ta
import trex_mujoco as tm

# Atari steps per second of real time: 4 of the console's 60 frames/s a step (MaxAndSkip; ale-py's render_fps says 30).
# MuJoCo's render_fps is already 1 / (its step's dt).
ATARI_FPS = 60 / 4


@dataclass
class Args:
    policy: Optional[str] = None
    """a saved policy: runs/RUN/policy.pt of trex_mujoco.py, trex_atari.py, bco.py, gail.py, or a gen_demos_ppo.py
    checkpoint runs/RUN/checkpoints/update_XXXXX.pt"""
    demos: Optional[str] = None
    """a demo file of gen_demos_ppo.py"""
    trajectory: int = -1
    """which trajectory of --demos, by rank of true return: 0 the worst, -1 the best (MuJoCo: stage k's best demo is its
    size - 1; Atari: the demos first, then the extrapolation set, so the best demo is 11 of 12)"""
    seed: int = 1
    """env reset seed and action-sampling seed of the policy's episode"""
    max_steps: int = 1000
    """agent steps drawn at most"""
    every: int = 1
    """keep every k-th step in the animation (a smaller file)"""
    width: int = 320
    """MuJoCo frame width (Atari frames are the 160x210 screen)"""
    height: int = 240
    """MuJoCo frame height"""
    out: Optional[str] = None
    """the animated WebP (None: videos/<policy run or demo file name>.webp)"""
    video: bool = True
    """write the animated WebP (--no-video: the strip only, which draws just its frames)"""
    strip: Optional[str] = None
    """also a PNG strip of --strip-frames frames at fixed intervals (None: no strip)"""
    strip_frames: int = 6
    """frames in the strip"""


def make_render_env(env_id, args):
    if bco.is_atari(env_id):
        return ta.make_env(env_id, training=False, render_mode="rgb_array")()
    size = {"width": args.width, "height": args.height, "camera_name": "track"}  # the side camera that follows the body
    return gym.make(env_id, render_mode="rgb_array", **size, **tm.ENV_KWARGS.get(env_id, {}))


def policy_actor(state, env):
    """obs -> action of a saved policy, sampled as the scripts' evaluation samples it."""
    weights, generator = state["agent"], torch.Generator().manual_seed(0)
    bco_net = "net.0.weight" in weights  # BCO's nets; the other scripts save PPO's Agent
    if isinstance(env.action_space, gym.spaces.Discrete):  # Atari: categorical over the logits
        net = bco.DQNNet(4, env.action_space.n) if bco_net else ta.Agent(SimpleNamespace(single_action_space=env.action_space))
        net.load_state_dict(weights)
        logits = net if bco_net else lambda x: net.actor(net.network(x / 255.0))
        return lambda obs: int(torch.multinomial(logits(torch.as_tensor(obs[None])).softmax(-1), 1, generator=generator))
    obs_dim, act_dim, rms = env.observation_space.shape[0], env.action_space.shape[0], state["obs_rms"]
    net = bco.MLP(obs_dim, 2 * act_dim) if bco_net else tm.Agent(obs_dim, act_dim)
    net.load_state_dict(weights)

    def act(obs):
        if bco_net:  # mean and log-std from one MLP; inputs over the random data's mean and std
            mean, log_std = net(torch.as_tensor((obs[None] - rms["mean"]) / rms["std"], dtype=torch.float32)).chunk(2, -1)
            log_std = log_std.clamp(-5, 2)
        else:  # inputs normalised as VecNormalize does
            x = np.clip((obs[None] - rms["mean"]) / np.sqrt(rms["var"] + 1e-8), -10.0, 10.0)
            mean, log_std = net.actor_mean(torch.as_tensor(x, dtype=torch.float32)), net.actor_logstd
        action = (mean + log_std.exp() * torch.randn(mean.shape, generator=generator)).numpy()[0]
        return np.clip(action, env.action_space.low, env.action_space.high)

    return act


def load_policy(path):
    """A saved policy: its dict (env id, agent weights, observation statistics)."""
    try:
        state = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as e:
        raise tm.UserError(f"cannot read '{path}' as a saved policy ({type(e).__name__})") from None
    if not isinstance(state, dict) or "env" not in state or "agent" not in state:
        raise tm.UserError(f"cannot read '{path}' as a saved policy (no env and agent weights in it)")
    return state


def demo_env_id(path):
    """The env a demo file was made for."""
    try:
        with np.load(path, allow_pickle=False) as f:
            meta = json.loads(str(f["meta"])) if "meta" in f.files else None
    except Exception as e:
        raise tm.UserError(f"cannot read '{path}' as a demo file ({type(e).__name__})") from None
    if not isinstance(meta, dict) or "env_id" not in meta:
        raise tm.UserError(
            f"demo file '{path}' has no meta with an env_id (JSON, docs/demos.md); name the env it was made for"
        )
    return meta["env_id"]


class Clip(NamedTuple):
    """One episode to draw: frame(t) is the picture of its state t, for t in range(length) (the reset state, then one per
    step); MuJoCo draws a state only when it is asked for."""

    frame: Callable[[int], np.ndarray]
    length: int
    caption: str
    fps: float


def mujoco_clip(env, states, caption):
    """A Clip of MuJoCo states [(qpos, qvel), ...], each drawn by setting it in env."""
    model, data = env.unwrapped.model, env.unwrapped.data

    @functools.lru_cache(maxsize=4)
    def frame(t):
        data.qpos[:], data.qvel[:] = states[t]
        mujoco.mj_forward(model, data)
        return env.render()

    return Clip(frame, len(states), caption, env.metadata["render_fps"])


def play_policy(path, state, args):
    """A Clip of one episode of the saved policy state, read from path (at most --max-steps steps)."""
    env_id = state["env"]
    env, atari = make_render_env(env_id, args), bco.is_atari(env_id)
    act, score = policy_actor(state, env), 0.0
    record = env.render if atari else lambda: (env.unwrapped.data.qpos.copy(), env.unwrapped.data.qvel.copy())
    with torch.inference_mode():
        obs, _ = env.reset(seed=args.seed)
        steps, done = [record()], False
        while not done and len(steps) <= args.max_steps:
            obs, reward, terminated, truncated, info = env.step(act(obs))
            steps.append(record())
            score, done = score + reward, terminated or truncated
    run = os.path.basename(os.path.dirname(os.path.abspath(path)))
    caption = f"policy {run}, {len(steps) - 1} steps: " + (
        f"score {score:g}" if atari else f"distance {info['x_position']:.1f}"
    )
    return Clip(steps.__getitem__, len(steps), caption, ATARI_FPS) if atari else mujoco_clip(env, steps, caption)


def trajectory_index(n, trajectory):
    """--trajectory, checked against the file's n trajectories."""
    if not -n <= trajectory < n:
        raise tm.UserError(f"--trajectory {trajectory} is outside the file's {n} trajectories; pass 0..{n - 1}, or -{n}..-1")
    return trajectory


def play_demo(path, env_id, args):
    """A Clip of trajectory --trajectory of the demo file at path (at most --max-steps steps)."""
    if bco.is_atari(env_id):
        return play_atari_demo(path, env_id, args)
    demos = tm.load_demos(path, env_id)  # checked; worst -> best by true return, as argsort ranks them
    demo = demos[trajectory_index(len(demos), args.trajectory)]
    with np.load(path) as f:
        i = np.argsort(f["traj_return"], kind="stable")[args.trajectory]
        x_after = f["x_position"][f["traj_ptr"][i] : f["traj_ptr"][i + 1]]  # x after each row's step
    starts = np.zeros(len(demo.obs), bool)
    starts[np.cumsum(demo.episode_lengths)[:-1]] = starts[0] = True
    x = np.where(starts, 0.0, np.roll(x_after, 1))  # x of each row's own state: the previous step's x after
    env = make_render_env(env_id, args)
    env.reset(seed=0)
    nq = env.unwrapped.model.nq
    hidden = nq + env.unwrapped.model.nv - demo.obs.shape[1]  # positions the observation leaves out: x (and Ant's y)
    states = [
        (np.concatenate([[x[t]], np.zeros(hidden - 1), demo.obs[t, : nq - hidden]]), demo.obs[t, nq - hidden :])
        for t in range(min(len(demo.obs), args.max_steps + 1))
    ]
    whole = len(states) == len(demo.obs)  # all drawn: the file's distance, else the x of the last state drawn
    steps, distance = (len(demo.obs), demo.distance) if whole else (len(states) - 1, x[len(states) - 1])
    return mujoco_clip(env, states, f"demo of checkpoint {demo.checkpoint}, {steps} steps: distance {distance:.1f}")


def play_atari_demo(path, env_id, args):
    """A Clip of an Atari demo game replayed from its reset seed and actions; a frames-form file's gray frames, 2x."""
    data, _ = ta.read_demo_arrays(path, env_id)
    extrapolation = data.get("episode_extrapolation", np.zeros(len(data["episode_return"]), bool))
    order = np.lexsort((data["episode_return"], extrapolation))  # as trex_atari.load_demos: the demos, then the held out
    i, ptr = order[trajectory_index(len(order), args.trajectory)], data["episode_ptr"]
    caption = f"demo {data['episode_name'][i]}: score {data['episode_return'][i]:g}"
    if "frames" in data:
        gray = data["frames"][ptr[i] : ptr[i + 1]][: args.max_steps + 1]
        frames = [np.stack([g.repeat(2, 0).repeat(2, 1)] * 3, -1) for g in gray]
    else:
        env = make_render_env(env_id, args)
        env.reset(seed=int(data["episode_seed"][i]))
        frames = [env.render()]
        for action in data["actions"][ptr[i] : ptr[i + 1]][: args.max_steps]:
            env.step(int(action))
            frames.append(env.render())
    return Clip(frames.__getitem__, len(frames), caption, ATARI_FPS)


# ---- drawing ----
def captioned(frame, caption):
    """The frame under a white bar with the caption."""
    font = ImageFont.load_default(size=max(10, min(frame.shape[1], 480) // 30))
    bar = Image.new("RGB", (frame.shape[1], int(font.size) + 8), "white")
    ImageDraw.Draw(bar).text((4, 3), caption, fill="black", font=font)
    return np.concatenate([np.asarray(bar), frame], 0)


def pad_to(image, height, width):
    return np.pad(image, ((0, height - image.shape[0]), (0, width - image.shape[1]), (0, 0)), constant_values=255)


def side_by_side(clips, every):
    """Every every-th state of the clips, side by side, each captioned; a shorter clip holds its last frame."""
    pictures = []
    for t in range(0, max(clip.length for clip in clips), every):
        frames = [clip.frame(min(t, clip.length - 1)) for clip in clips]
        height = max(f.shape[0] for f in frames)
        pictures.append(
            np.concatenate([captioned(pad_to(f, height, f.shape[1]), c.caption) for f, c in zip(frames, clips)], 1)
        )
    return pictures


def frame_strip(clips, num_frames):
    """Each clip as a captioned row of num_frames frames at fixed intervals over its length; rows stacked."""
    rows = []
    for clip in clips:
        picks = np.linspace(0, clip.length - 1, num_frames).round().astype(int)
        rows.append(captioned(np.concatenate([clip.frame(k) for k in picks], 1), clip.caption))
    width = max(r.shape[1] for r in rows)
    return np.concatenate([pad_to(r, r.shape[0], width) for r in rows], 0)


def main():
    args = tyro.cli(Args)
    tm.silence_settotalmass_warning()
    try:
        if not (args.policy or args.demos):
            raise tm.UserError("nothing to draw: pass --policy runs/RUN/policy.pt and/or --demos demos/<env>.npz")
        if missing := [p for p in (args.policy, args.demos) if p and not os.path.exists(p)]:
            raise tm.UserError(f"'{missing[0]}' not found")
        if args.every < 1 or args.max_steps < 1 or args.strip_frames < 1:
            raise tm.UserError("--every, --max-steps and --strip-frames must be >= 1")
        policy = load_policy(args.policy) if args.policy else None
        env_ids = {policy["env"]} if policy else set()
        env_ids |= {demo_env_id(args.demos)} if args.demos else set()
        if len(env_ids) > 1:
            raise tm.UserError(f"the demo file and the policy are for different envs: {', '.join(sorted(env_ids))}")
        tm.check_renderer(lambda: make_render_env(next(iter(env_ids)), args))
        clips = [play_demo(args.demos, env_ids.pop(), args)] if args.demos else []
        clips += [play_policy(args.policy, policy, args)] if policy else []
    except (tm.UserError, ta.UserError) as e:
        sys.exit(f"error: {e}")
    if args.video:
        name = os.path.basename(os.path.dirname(os.path.abspath(args.policy))) if args.policy else None
        out = args.out or os.path.join("videos", f"{name or os.path.splitext(os.path.basename(args.demos))[0]}.webp")
        frames = side_by_side(clips, args.every)
        tm.save_video(out, frames, clips[0].fps / args.every)
        print(f"{out}: {len(frames)} frames, {frames[0].shape[1]}x{frames[0].shape[0]}")
    if args.strip:
        image = Image.fromarray(frame_strip(clips, args.strip_frames))
        os.makedirs(os.path.dirname(os.path.abspath(args.strip)), exist_ok=True)
        tm.save_atomic(args.strip, lambda p: image.save(p, "PNG"))
        print(f"{args.strip}: {image.width}x{image.height}")


if __name__ == "__main__":
    main()
