"""A scripted labeler for label_demos.py's page, a stand-in for the paper's noisy MTurk workers (§5.3, App. F): it
answers every pair through the page's own HTTP interface with the true order, flipped with probability --flip, and
Not sure where the true scores are equal. It tells the demos apart as a person does, by what the page shows: each
served clip is matched to the server's clip cache (the JPEG bytes), never by anything the page says.

    python label_demos.py --demos demos/HalfCheetah-v5.npz --stage 1 --labeler scripted --out runs/labels/raw.csv &
    python benchmarks/scripted_labeler.py --demos demos/HalfCheetah-v5.npz --stage 1 --clips runs/labels/raw.clips
"""

import hashlib
import json
import os
import sys
import urllib.request
from dataclasses import dataclass

import numpy as np
import tyro

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import label_demos as ld  # noqa: E402


@dataclass
class Args:
    demos: str = "demos/HalfCheetah-v5.npz"
    """the demo file the server shows"""
    stage: int = 1
    """the server's --stage"""
    clips: str = "labels_raw.clips"
    """the server's clip cache: the folder beside its --out"""
    url: str = "http://127.0.0.1:8000"
    """the page"""
    flip: float = 0.25
    """probability of answering against the true order"""
    seed: int = 1
    """seed of the flips"""


def fetch(url, body=None):
    data = None if body is None else json.dumps(body).encode()
    with urllib.request.urlopen(urllib.request.Request(url, data, method="GET" if body is None else "POST")) as r:
        return r.read()


def main():
    args = tyro.cli(Args)
    score = dict(ld.read_demos(ld.Args(demos=args.demos, stage=args.stage))[1])
    by_bytes = {}
    for name in score:
        with open(os.path.join(args.clips, f"{name}.jpg"), "rb") as f:
            by_bytes[hashlib.sha256(f.read()).hexdigest()] = name
    rng, right, asked = np.random.default_rng(args.seed), 0, 0
    state = json.loads(fetch(args.url + "/api/state"))
    while state["pair"] is not None:
        a, b = (by_bytes[hashlib.sha256(fetch(args.url + state[side]["url"])).hexdigest()] for side in ("a", "b"))
        if score[a] == score[b]:
            choice = "not_sure"
        else:
            truth = "B" if score[b] > score[a] else "A"
            flipped = rng.random() < args.flip
            choice = {"A": "B", "B": "A"}[truth] if flipped else truth
            right, asked = right + (not flipped), asked + 1
        state = json.loads(fetch(args.url + "/api/label", {"pair": state["pair"], "choice": choice}))
    print(f"labelled {state['total']} pairs: {asked} with a true order, {right} of them as it ({right / max(asked, 1):.3f})")


if __name__ == "__main__":
    main()
