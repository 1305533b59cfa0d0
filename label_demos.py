"""Rank demos yourself (paper §5.3, App. F): a local page shows two demos of a demo file side by side, named only A and
B, and you say which is better, or Not sure. Every judgement is appended to a raw CSV at once (flushed and fsynced), and
a restart resumes where it stopped. --resolve then turns one or more labelers' raw files into the labels that
trex_mujoco.py and trex_atari.py read with --preferences: the majority per pair, ties and "Not sure" majorities dropped.

    python label_demos.py --demos demos/HalfCheetah-v5.npz --stage 1 --out labels_raw.csv   # open the printed URL
    python label_demos.py --demos demos/HalfCheetah-v5.npz --stage 1 --resolve labels_raw.csv --out labels.csv
    python trex_mujoco.py --env HalfCheetah-v5 --stage 1 --preferences labels.csv

Keys: a or Left (A better), b or Right (B better), n or Down (Not sure), u or Backspace (undo the last label).
"""

import csv
import hashlib
import http.server
import io
import itertools
import json
import os
import secrets
import sys
import threading
import time
from dataclasses import dataclass, field
from types import SimpleNamespace
from typing import Optional

import numpy as np
import tyro
from PIL import Image

import bco
import enjoy
import trex_atari as ta
import trex_mujoco as tm

RAW_COLUMNS = ["time", "labeler", "demo_file", "pair", "left", "right", "choice"]
CHOICES = {"A": "left", "B": "right", "not_sure": "not_sure"}  # the page's three answers -> the raw file's
COLUMNS = 10  # frames per row of a clip's sprite sheet


@dataclass
class Args:
    demos: str = os.path.join(tm.REPO_DIR, "demos", "HalfCheetah-v5.npz")
    """demo file of gen_demos_ppo.py (MuJoCo or Atari)"""
    stage: int = 1
    """MuJoCo: label the paper stage's worst N demos (HalfCheetah 9/12/24, Hopper 9/12/18, Ant 12/40); Atari: all demos"""
    out: str = "labels_raw.csv"
    """labelling: the raw CSV that every judgement is appended to; --resolve: the resolved labels CSV"""
    labeler: str = "labeler"
    """your name in the raw CSV (one raw file may hold several labelers)"""
    pairs: Optional[int] = None
    """ask at most N pairs (None: every pair of demos)"""
    seed: int = 1
    """seed of the pairs' order and of their sides"""
    port: int = 8000
    """port of the page on 127.0.0.1"""
    max_steps: int = 1000
    """agent steps shown of each demo, at most"""
    every: int = 2
    """show every k-th step (smaller clips; the page plays them at the env's speed)"""
    width: int = 240
    """MuJoCo frame width (Atari frames are the 160x210 screen)"""
    height: int = 180
    """MuJoCo frame height"""
    resolve: list[str] = field(default_factory=list)
    """raw CSVs to resolve into --out (the majority per pair, paper App. F), instead of labelling"""


# ---- the demos and their clips ----
def read_demos(args):
    """(env id, [(name, true score)], worst first) of the demos to label: MuJoCo the stage's worst N, named by checkpoint
    as trex_mujoco.py --preferences names them; Atari the demos (not the extrapolation set) by their episode names."""
    if not os.path.exists(args.demos):
        raise tm.UserError(f"demo file '{args.demos}' not found; make one with: python gen_demos_ppo.py --env ENV")
    env_id = enjoy.demo_env_id(args.demos)
    if bco.is_atari(env_id):
        data, _ = ta.read_demo_arrays(args.demos, env_id)
        extrapolation = data.get("episode_extrapolation", np.zeros(len(data["episode_return"]), bool))
        order = np.lexsort((data["episode_return"], extrapolation))  # as trex_atari.load_demos
        demos = [(str(data["episode_name"][i]), float(data["episode_return"][i])) for i in order if not extrapolation[i]]
    else:
        if env_id not in tm.STAGES or not 1 <= args.stage <= len(tm.STAGES[env_id]):
            raise tm.UserError(f"{env_id} has no stage {args.stage} (stages: {tm.STAGES.get(env_id, 'none')})")
        ranked = tm.load_demos(args.demos, env_id)[: tm.STAGES[env_id][args.stage - 1]]
        demos = [(tm.demo_name(d), d.true_return) for d in ranked]
    if len(demos) < 2:
        raise tm.UserError(f"'{args.demos}' holds {len(demos)} demos to label; a pair needs 2")
    return env_id, demos


def render_clips(args, env_id, demos, folder):
    """Each demo's frames as one JPEG sprite sheet in folder (rendered once by enjoy.py, then reused): name -> layout."""
    os.makedirs(folder, exist_ok=True)
    settings = f"{file_sha256(args.demos)}-{args.max_steps}-{args.every}-{args.width}x{args.height}"
    layouts = {}
    for rank, (name, _) in enumerate(demos):
        path = os.path.join(folder, f"{name}.jpg")
        manifest = path + ".json"
        if os.path.exists(manifest) and (layout := json.load(open(manifest))).get("settings") == settings:
            layouts[name] = layout
            continue
        print(f"rendering demo {rank + 1} of {len(demos)} ...", flush=True)
        clip = enjoy.play_demo(args.demos, env_id, SimpleNamespace(**vars(args), trajectory=rank))
        frames = [clip.frame(t) for t in range(0, clip.length, args.every)]
        h, w = frames[0].shape[:2]
        rows = -(-len(frames) // COLUMNS)
        sheet = np.zeros((rows * h, COLUMNS * w, 3), np.uint8)
        for k, frame in enumerate(frames):
            sheet[k // COLUMNS * h : (k // COLUMNS + 1) * h, k % COLUMNS * w : (k % COLUMNS + 1) * w] = frame
        tm.save_atomic(path, lambda p: Image.fromarray(sheet).save(p, "JPEG", quality=85))
        layout = {"frames": len(frames), "columns": COLUMNS, "width": w, "height": h, "fps": clip.fps / args.every}
        tm.save_atomic(manifest, lambda p: json.dump({**layout, "settings": settings}, open(p, "w")))
        layouts[name] = {**layout, "settings": settings}
    return layouts


# ---- the labels: an append-only raw file, replayed on start ----
class Labels:
    """The pairs to ask, in a seeded order with seeded sides, and this labeler's answers so far, replayed from the raw CSV
    (a label row sets a pair's answer, an undo row takes it back). Each new row is flushed and fsynced as it is given."""

    def __init__(self, args, demos):
        rng = np.random.default_rng(args.seed)
        names = [name for name, _ in demos]
        pairs = list(itertools.combinations(names, 2))
        pairs = [pairs[i] for i in rng.permutation(len(pairs))][: args.pairs]
        self.pairs = [(a, b) if rng.random() < 0.5 else (b, a) for a, b in pairs]  # (left: A, right: B)
        self.path, self.labeler, self.demo_file = args.out, args.labeler, file_sha256(args.demos)
        self.answers, self.history, self.lock = {}, [], threading.Lock()
        rows = read_raw(self.path, self.demo_file, args.demos)
        if os.path.exists(self.path):  # a kill in mid-write leaves a torn last line: the label in flight, cut off
            with open(self.path, "rb+") as f:
                f.truncate(f.read().rfind(b"\n") + 1)
        for row in rows:
            if row["labeler"] == self.labeler:
                self.apply(row)

    def apply(self, row):
        key = frozenset((row["left"], row["right"]))
        if row["choice"] == "undo":
            self.answers.pop(key, None)
            self.history = [k for k in self.history if k != key]
        else:
            self.answers[key] = row
            self.history.append(key)

    def state(self):
        """The next pair to ask (its index in self.pairs) and the progress."""
        todo = [i for i, pair in enumerate(self.pairs) if frozenset(pair) not in self.answers]
        done = len(self.pairs) - len(todo)
        return {"done": done, "total": len(self.pairs), "pair": todo[0] if todo else None, "can_undo": bool(self.history)}

    def append(self, pair, choice):
        """Record an answer to self.pairs[pair], or (choice "undo", pair a key of self.answers) take one back."""
        left, right = self.pairs[pair] if choice != "undo" else (self.answers[pair]["left"], self.answers[pair]["right"])
        row = {"time": f"{time.time():.3f}", "labeler": self.labeler, "demo_file": self.demo_file}
        row |= {"pair": f"{left}|{right}", "left": left, "right": right, "choice": choice}
        new = not os.path.exists(self.path) or os.path.getsize(self.path) == 0
        with open(self.path, "a", newline="") as f:
            writer = csv.DictWriter(f, RAW_COLUMNS)
            if new:
                writer.writeheader()
            writer.writerow(row)
            f.flush()
            os.fsync(f.fileno())
        self.apply(row)


def read_raw(path, demo_file, demos_path):
    """The rows of a raw CSV, refused if they label another demo file."""
    if not os.path.exists(path):
        return []
    with open(path, newline="") as f:
        text = f.read()
    rows = list(csv.DictReader(io.StringIO(text[: text.rfind("\n") + 1])))  # without a torn last line
    if rows and list(rows[0]) != RAW_COLUMNS:
        raise tm.UserError(f"'{path}' is not a raw labels file of label_demos.py (columns {', '.join(RAW_COLUMNS)})")
    if other := {r["demo_file"] for r in rows} - {demo_file}:
        raise tm.UserError(
            f"'{path}' holds labels of another demo file (SHA-256 {sorted(other)[0][:12]}…, not {demos_path}'s "
            f"{demo_file[:12]}…); pass another --out"
        )
    return rows


def file_sha256(path):
    with open(path, "rb") as f:
        return hashlib.sha256(f.read()).hexdigest()


# ---- the server: the page, the clips, and three JSON calls ----
def make_handler(labels, clips, folder):
    """GET / (the page), GET /clip/<token>.jpg, GET /api/state, POST /api/label {pair, choice}, POST /api/undo {}.
    A bad request gets a 4xx answer and changes nothing; the page never sees a demo's name, score or checkpoint."""
    tokens = {name: secrets.token_hex(8) for name in clips}  # opaque clip names, new at each start
    files = {token: os.path.join(folder, f"{name}.jpg") for name, token in tokens.items()}

    def view(state):
        if state["pair"] is not None:
            left, right = labels.pairs[state["pair"]]
            show = {"settings"}
            state["a"] = {"url": f"/clip/{tokens[left]}.jpg", **{k: v for k, v in clips[left].items() if k not in show}}
            state["b"] = {"url": f"/clip/{tokens[right]}.jpg", **{k: v for k, v in clips[right].items() if k not in show}}
        return state

    class Handler(http.server.BaseHTTPRequestHandler):
        def log_message(self, *args):  # quiet: the terminal shows the progress line instead
            pass

        def reply(self, code, body, kind="application/json"):
            data = body if isinstance(body, bytes) else json.dumps(body).encode()
            self.send_response(code)
            self.send_header("Content-Type", kind)
            self.send_header("Content-Length", str(len(data)))
            self.send_header("Cache-Control", "no-store")
            self.end_headers()
            self.wfile.write(data)

        def do_GET(self):
            if self.path == "/":
                return self.reply(200, PAGE.encode(), "text/html; charset=utf-8")
            if self.path == "/api/state":
                with labels.lock:
                    return self.reply(200, view(labels.state()))
            token = self.path.removeprefix("/clip/").removesuffix(".jpg")
            if self.path.startswith("/clip/") and token in files:
                return self.reply(200, open(files[token], "rb").read(), "image/jpeg")
            self.reply(404, {"error": "not found"})

        def do_POST(self):
            try:
                length = int(self.headers.get("Content-Length", 0))
                body = json.loads(self.rfile.read(length) or b"null") if 0 <= length <= 10_000 else None
            except (ValueError, UnicodeDecodeError):
                body = None
            if not isinstance(body, dict):
                return self.reply(400, {"error": "the body must be a JSON object"})
            with labels.lock:
                if self.path == "/api/undo":
                    if not labels.history:
                        return self.reply(409, {"error": "nothing to undo"})
                    labels.append(labels.history[-1], "undo")
                elif self.path == "/api/label":
                    pair, choice = body.get("pair"), body.get("choice")
                    if not isinstance(pair, int) or isinstance(pair, bool) or not 0 <= pair < len(labels.pairs):
                        return self.reply(404, {"error": f"unknown pair {pair!r}"})
                    if choice not in CHOICES:
                        return self.reply(400, {"error": f"choice must be one of {', '.join(CHOICES)}, got {choice!r}"})
                    if frozenset(labels.pairs[pair]) in labels.answers:
                        return self.reply(409, {"error": f"pair {pair} is already labelled (a stale tab?); reload"})
                    labels.append(pair, CHOICES[choice])
                else:
                    return self.reply(404, {"error": "not found"})
                state = labels.state()
                print(f"pair {state['done']} of {state['total']} labelled", flush=True)
                self.reply(200, view(state))

    return Handler


# ---- resolving: the majority per pair over labelers (paper App. F) ----
def resolve(args, demos):
    """The resolved labels CSV (A,B,label,scoreA,scoreB; label 1: B preferred), the form trex_*.py --preferences reads."""
    score = dict(demos)
    demo_file, answers = file_sha256(args.demos), {}
    for path in args.resolve:
        if not os.path.exists(path):
            raise tm.UserError(f"raw labels file '{path}' not found")
        rows = read_raw(path, demo_file, args.demos)
        if unknown := {n for r in rows for n in (r["left"], r["right"]) if n not in score}:
            raise tm.UserError(
                f"'{path}' labels demos {', '.join(sorted(unknown))} that --stage {args.stage} of the file lacks"
            )
        for labeler in {r["labeler"] for r in rows}:  # each labeler's last word on each pair
            labels = SimpleNamespace(answers={}, history=[])
            for row in rows:
                if row["labeler"] == labeler:
                    Labels.apply(labels, row)
            for key, row in labels.answers.items():
                winner = {"left": row["left"], "right": row["right"]}.get(row["choice"], "not_sure")
                answers.setdefault(tuple(sorted(key)), []).append(winner)
    out, dropped = [], 0
    for (a, b), votes in sorted(answers.items()):
        counts = sorted(((votes.count(v), v) for v in set(votes)), reverse=True)
        if counts[0][1] == "not_sure" or (len(counts) > 1 and counts[0][0] == counts[1][0]):
            dropped += 1
            continue
        out.append([a, b, int(counts[0][1] == b), repr(score[a]), repr(score[b])])
    if not out:
        raise tm.UserError(f"no pair has a majority label in {', '.join(args.resolve)}")
    agree = [(row[2] == 1) == (score[row[1]] > score[row[0]]) for row in out if score[row[0]] != score[row[1]]]

    def write(p):
        with open(p, "w", newline="") as f:
            csv.writer(f).writerows([["A", "B", "label", "scoreA", "scoreB"], *out])

    tm.save_atomic(args.out, write)
    print(f"{args.out}: {len(out)} labelled pairs ({dropped} dropped: a tie or Not sure); agreement with the true "
          f"ranking {np.mean(agree):.3f} over the {len(agree)} pairs whose true scores differ")  # fmt: skip


def main():
    args = tyro.cli(Args)
    tm.silence_settotalmass_warning()
    try:
        if (args.pairs is not None and args.pairs < 1) or args.every < 1 or args.max_steps < 1:
            raise tm.UserError("--pairs, --every and --max-steps must be >= 1")
        env_id, demos = read_demos(args)
        if args.resolve:
            return resolve(args, demos)
        labels = Labels(args, demos)
        try:
            server = http.server.ThreadingHTTPServer(("127.0.0.1", args.port), http.server.BaseHTTPRequestHandler)
        except OSError as e:
            raise tm.UserError(f"cannot serve on 127.0.0.1:{args.port} ({e.strerror}); pass another --port") from None
        folder = os.path.splitext(args.out)[0] + ".clips"
        server.RequestHandlerClass = make_handler(labels, render_clips(args, env_id, demos, folder), folder)
    except (tm.UserError, ta.UserError) as e:
        sys.exit(f"error: {e}")
    state = labels.state()
    print(f"{env_id}: {len(demos)} demos, {state['total']} pairs, {state['done']} labelled in {args.out}", flush=True)
    print(f"open http://127.0.0.1:{args.port}/ (Ctrl-C stops; a restart resumes)", flush=True)
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        server.server_close()


PAGE = """<!doctype html>
<html><head><meta charset="utf-8"><title>Which demo is better?</title>
<style>
body { font-family: sans-serif; margin: 2em; background: #fafafa; }
.clips { display: flex; gap: 2em; } figure { margin: 0; text-align: center; }
figcaption { font-size: 2em; font-weight: bold; } canvas { border: 1px solid #888; background: #000; }
button { font-size: 1.1em; margin: 0.8em 0.5em 0 0; padding: 0.4em 1em; } progress { width: 30em; }
</style></head><body>
<h1>Which demo is better?</h1>
<p>Each clip shows an agent; say which one does the task better. <span id="progress-text"></span></p>
<progress id="progress" value="0" max="1"></progress>
<div class="clips">
<figure><figcaption>A</figcaption><canvas id="A" width="240" height="180"></canvas></figure>
<figure><figcaption>B</figcaption><canvas id="B" width="240" height="180"></canvas></figure>
</div>
<div id="buttons">
<button id="btn-A" onclick="answer('A')">A better (a, &larr;)</button>
<button id="btn-B" onclick="answer('B')">B better (b, &rarr;)</button>
<button id="btn-not_sure" onclick="answer('not_sure')">Not sure (n, &darr;)</button>
<button id="btn-undo" onclick="undo()">Undo last label (u, Backspace)</button>
</div>
<p id="message"></p>
<script>
let state = null, sheets = {}, frame = 0, busy = false;
function show(s) {
  state = s;
  document.getElementById("progress").max = s.total;
  document.getElementById("progress").value = s.done;
  document.getElementById("btn-undo").disabled = !s.can_undo;
  const todo = s.pair !== null;
  document.getElementById("progress-text").textContent = todo ? `Pair ${s.done + 1} of ${s.total}.`
    : `All ${s.total} pairs labelled; you can close this page.`;
  for (const c of ["A", "B", "not_sure"]) document.getElementById("btn-" + c).disabled = !todo;
  frame = 0; sheets = {};
  if (!todo) return;
  for (const side of ["a", "b"]) {
    const img = new Image(); img.src = s[side].url; sheets[side] = img;
    const canvas = document.getElementById(side.toUpperCase());
    canvas.width = s[side].width; canvas.height = s[side].height;
  }
}
function draw() {  // both clips step together; the shorter holds its last frame until the longer ends, then both loop
  if (state && state.pair !== null) {
    const length = Math.max(state.a.frames, state.b.frames);
    for (const side of ["a", "b"]) {
      const c = state[side], img = sheets[side], k = Math.min(frame, c.frames - 1);
      if (!img || !img.complete) continue;
      const ctx = document.getElementById(side.toUpperCase()).getContext("2d");
      ctx.drawImage(img, (k % c.columns) * c.width, Math.floor(k / c.columns) * c.height, c.width, c.height,
                    0, 0, c.width, c.height);
    }
    frame = (frame + 1) % length;
  }
  setTimeout(draw, 1000 / (state && state.a ? state.a.fps : 10));
}
async function call(path, body) {
  if (busy) return;
  busy = true;
  try {
    const r = await fetch(path, {method: body ? "POST" : "GET", body: body ? JSON.stringify(body) : undefined});
    const s = await r.json();
    document.getElementById("message").textContent = r.ok ? "" : s.error;
    if (r.ok) show(s); else if (r.status === 409) { busy = false; return call("/api/state"); }
  } finally { busy = false; }
}
function answer(choice) { if (state && state.pair !== null) call("/api/label", {pair: state.pair, choice: choice}); }
function undo() { call("/api/undo", {}); }
document.addEventListener("keydown", e => {
  const key = {a: "A", ArrowLeft: "A", b: "B", ArrowRight: "B", n: "not_sure", ArrowDown: "not_sure"}[e.key];
  if (key) { e.preventDefault(); answer(key); }
  else if (e.key === "u" || e.key === "Backspace") { e.preventDefault(); undo(); }
});
call("/api/state"); draw();
</script></body></html>
"""

if __name__ == "__main__":
    main()
