"""Static size of the five top-level scripts: lines, top-level defs and classes, the longest function, lines over 100
columns, and the lines of each `# ---- section ----` (the part before the first banner is "header and Args").

    python benchmarks/line_counts.py            # every script, one table
    python benchmarks/line_counts.py --sections # and each script's sections
"""

import ast
import os
import re
from dataclasses import dataclass

import tyro

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCRIPTS = ["trex_mujoco.py", "trex_atari.py", "gen_demos_ppo.py", "gail.py", "bco.py"]


@dataclass
class Args:
    sections: bool = False
    """also print the lines of each script's sections"""


def measure(path):
    src = open(path).read()
    lines, tree = src.splitlines(), ast.parse(src)
    defs = [n for n in tree.body if isinstance(n, (ast.FunctionDef, ast.ClassDef))]
    longest = max((n for n in ast.walk(tree) if isinstance(n, ast.FunctionDef)), key=lambda n: n.end_lineno - n.lineno)
    banners = [(i, line) for i, line in enumerate(lines) if re.match(r"# ---- .* ----", line)]
    bounds = [(0, "header and Args")] + [(i, re.sub(r"^# ---- | ----$", "", line)) for i, line in banners]
    sections = [(name, end - start) for (start, name), (end, _) in zip(bounds, bounds[1:] + [(len(lines), "")])]
    return {
        "lines": len(lines),
        "defs": len(defs),
        "longest": (longest.end_lineno - longest.lineno + 1, longest.name),
        "over_100": sum(len(line) > 100 for line in lines),
        "sections": sections,
    }


if __name__ == "__main__":
    args = tyro.cli(Args)
    print(f"{'script':18s} {'lines':>6s} {'defs':>5s} {'longest function':>24s} {'> 100 cols':>10s}")
    results = {name: measure(os.path.join(REPO, name)) for name in SCRIPTS}
    for name, m in results.items():
        longest = f"{m['longest'][0]} ({m['longest'][1]})"
        print(f"{name:18s} {m['lines']:6d} {m['defs']:5d} {longest:>24s} {m['over_100']:10d}")
    if args.sections:
        for name, m in results.items():
            print(f"\n{name}")
            for section, count in m["sections"]:
                print(f"  {count:5d}  {section[:110]}")
