"""How far each script's PPO loop is from CleanRL's, and whether every changed line says why.

Takes the `for iteration in range(...)` block of each script and of the CleanRL file it follows
(ppo_continuous_action.py for MuJoCo, ppo_atari.py for Atari), compares them line by line (indentation removed), and
prints the lines each side has that the other has not. Every line a script adds should carry one of the markers
(`# T-REX:`, `# GAIL:`, `# BCO:`, `# demos:`, `# Baselines:`, `# resume:`, `# speed:`, `# log:`): on itself, on a
comment above it in the same paragraph, or on the added line that opens its block; the unmarked ones are listed.

    git clone https://github.com/vwxyzjn/cleanrl /tmp/cleanrl
    python benchmarks/cleanrl_diff.py --cleanrl /tmp/cleanrl
"""

import difflib
import json
import os
import re
import sys
from dataclasses import dataclass

import tyro

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
MARKER = re.compile(r"#\s*(T-REX|GAIL|BCO|demos|Baselines|resume|speed|log)\b")
# script, the CleanRL file its PPO loop follows (bco.py has none: it is behavioural cloning)
LOOPS = [
    ("trex_mujoco.py", "ppo_continuous_action.py"),
    ("trex_atari.py", "ppo_atari.py"),
    ("gen_demos_ppo.py", "ppo_continuous_action.py"),
    ("gail.py", "ppo_continuous_action.py"),
]


@dataclass
class Args:
    cleanrl: str = "/tmp/cleanrl"
    """a checkout of github.com/vwxyzjn/cleanrl"""


def loop_blocks(path):
    """Every `for iteration in range(` block of a file, as lists of (indent, text) with the indentation removed."""
    lines, blocks = open(path).read().splitlines(), []
    for i, line in enumerate(lines):
        if line.strip().startswith("for iteration in range("):
            indent = len(line) - len(line.lstrip())
            block = [line]
            for nxt in lines[i + 1 :]:
                if nxt.strip() and len(nxt) - len(nxt.lstrip()) <= indent:
                    break
                block.append(nxt)
            while block and not block[-1].strip():
                block.pop()
            blocks.append([(len(x) - len(x.lstrip()) - indent, x.strip()) for x in block])
    return blocks


def plain(text):
    """A line without its comment, and without what only names differently: CleanRL keeps the sizes it computes at
    run time on args (ours are local names), and moves tensors to a device (CPU-only scripts do not)."""
    text = re.sub(r"\s*#.*$", "", text)
    text = re.sub(r"args\.(batch_size|minibatch_size|num_iterations)\b", r"\1", text)
    return text.replace(".to(device)", "").replace(".cpu()", "")


def compare(ours, theirs):
    """(lines added, lines removed, added lines that no marker covers). A marker covers its own line; a comment line
    with a marker covers the lines below it up to the next blank line or dedent; a marked line that opens a block (a
    deeper-indented line follows) covers that block."""
    matcher = difflib.SequenceMatcher(None, [plain(t) for _, t in ours], [plain(t) for _, t in theirs], autojunk=False)
    added_at, removed = set(), 0
    for op, i1, i2, j1, j2 in matcher.get_opcodes():
        if op != "equal":
            added_at |= {i for i in range(i1, i2) if ours[i][1]}
            removed += j2 - j1
    covered, cover_indent, unmarked = {}, None, []
    for i, (indent, text) in enumerate(ours):
        if not text:
            cover_indent = None
            continue
        if text.startswith("#"):
            cover_indent = indent if MARKER.search(text) else cover_indent
            continue
        if cover_indent is not None and indent < cover_indent:
            cover_indent = None
        opener = next((j for j in sorted(covered, reverse=True) if ours[j][0] < indent), None)
        covered[i] = bool(MARKER.search(text)) or cover_indent is not None or (opener is not None and covered[opener])
        if i in added_at and not covered[i]:
            unmarked.append(text)
    return len(added_at), removed, unmarked


def main():
    args = tyro.cli(Args)
    rows = []
    for script, reference in LOOPS:
        theirs = loop_blocks(os.path.join(args.cleanrl, "cleanrl", reference))
        if not theirs:
            sys.exit(f"error: no PPO loop in {os.path.join(args.cleanrl, 'cleanrl', reference)}; pass --cleanrl CHECKOUT")
        for n, ours in enumerate(loop_blocks(os.path.join(REPO, script))):
            added, removed, unmarked = compare(ours, theirs[0])
            rows.append({"script": script, "loop": n, "versus": reference, "lines": len(ours), "added": added,
                         "removed": removed, "unmarked": unmarked})  # fmt: skip
            print(
                f"{script} loop {n} vs CleanRL {reference}: {len(ours)} lines, +{added} -{removed}, {len(unmarked)} unmarked"
            )
            for text in unmarked:
                print(f"    unmarked: {text}")
    print(json.dumps(rows))


if __name__ == "__main__":
    main()
