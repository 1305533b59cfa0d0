"""The documentation cannot go stale: every `python <script> ...` command written in README.md, docs/**/*.md and
benchmarks/README.md, for the top-level scripts (enjoy.py too) and benchmarks/*.py, parses with the script's own tyro Args
(nothing runs); every `--flag` named in their prose belongs to one of the scripts; every relative link in those pages
points at a file (and a heading) that exists; and every function linked by name, [`name`](../script.py), is defined
in that script.

Commands are read from fenced code blocks and inline code spans. Shell pieces are handled as a reader would run
them: comments and line continuations, `VAR="..."` assignments and `for VAR in A B; do` loops of the same block
($VAR expands), pipes, redirections and `;`/`&&` end a command, `--help` is dropped (the rest still parses), and the
docs' placeholders (ENV, S, W, C, <...>) stand for an example value. A fenced block whose first line is a comment
naming a commit (`# ran at commit 2306ac2 ...`) records runs of an older version: its commands parse against the
scripts of that commit (`git show`), so that results keep the exact command that made them; a script missing at that
commit fails the test, since its command cannot be checked.
"""

import ast
import contextlib
import functools
import glob
import importlib.util
import io
import os
import re
import shlex
import subprocess
import sys
import tempfile
import types

import pytest

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCRIPTS = ["trex_mujoco.py", "trex_atari.py", "gen_demos_ppo.py", "gail.py", "bco.py", "enjoy.py", "label_demos.py"] + sorted(
    os.path.relpath(p, REPO) for p in glob.glob(os.path.join(REPO, "benchmarks", "*.py"))
)
PAGES = sorted(
    {os.path.join(REPO, "README.md"), os.path.join(REPO, "benchmarks", "README.md")}
    | set(glob.glob(os.path.join(REPO, "docs", "**", "*.md"), recursive=True))
)
PAGES = [p for p in PAGES if os.path.exists(p)]
OLD_SCRIPTS = tempfile.TemporaryDirectory()  # scripts of older commits, removed at exit
# the docs' placeholders, as whole words: an example value of the right type
PLACEHOLDERS = {"ENV": None, "S": "1", "W": "0.1", "C": "0.001", "K": "1", "N": "12", "SEED": "1", "SWAPS": "1"}
EXAMPLE_ENV = {"trex_atari.py": "BreakoutNoFrameskip-v4", "benchmarks/atari_ppo_sps.py": "BreakoutNoFrameskip-v4"}
SHELL_ENDS = {";", "&&", "||", "|", ">", ">>", "<", "2>", "&", "do", "done", "then", "fi", ")"}


def read(path):
    with open(path, encoding="utf-8") as f:
        return f.read()


def code_pieces(text):
    """(line number, code, commit) for each fenced block and each inline code span of a markdown page; commit: the one
    a fenced block's first-line comment names, else None."""
    pieces, prose, fence = [], [], None
    for i, line in enumerate(text.split("\n"), 1):
        if line.lstrip().startswith("```"):
            if fence is None:
                fence = (i + 1, [])
            else:
                m = re.match(r"\s*#.*\bcommit ([0-9a-f]{7,40})\b", fence[1][0] if fence[1] else "")
                pieces.append((fence[0], "\n".join(fence[1]), m.group(1) if m else None))
                fence = None
            prose.append("")
        elif fence is not None:
            fence[1].append(line)
            prose.append("")
        else:
            prose.append(line)
    body = "\n".join(prose)
    for m in re.finditer(r"(?<!`)`([^`]+?)`(?!`)", body):  # inline spans may wrap onto the next line
        pieces.append((body.count("\n", 0, m.start()) + 1, m.group(1).replace("\n", " "), None))
    return pieces


def shell_lines(code):
    """The block's logical lines: continuations joined, comments dropped."""
    joined = re.sub(r"\\\n\s*", " ", code)
    for line in joined.split("\n"):
        try:
            tokens = shlex.split(re.sub(r"<([^<>\s][^<>]*)>", placeholder, line), comments=True, posix=True)
        except ValueError:  # an unbalanced quote: not a shell line
            continue
        if tokens:
            yield line, tokens


def placeholder(m):
    return "Breakout" if m.group(1) == "Game" else "placeholder"


def expand(tokens, variables):
    out = []
    for tok in tokens:
        m = re.fullmatch(r"\$\{?(\w+)\}?", tok)
        if m and m.group(1) in variables:
            out.extend(variables[m.group(1)])
        else:
            out.append(re.sub(r"\$\{?(\w+)\}?", lambda v: " ".join(variables.get(v.group(1), ["1"])), tok))
    return out


def commands_in(code):
    """(script, argv, text) for each `python <script> ...` in a piece of code."""
    variables, found = {}, []
    for line, tokens in shell_lines(code):
        tokens = [t.rstrip(";") if t.endswith(";") and len(t) > 1 else t for t in tokens]
        if len(tokens) >= 1 and re.fullmatch(r"[A-Za-z_]\w*=.*", tokens[0]) and len(tokens) == 1:
            name, value = tokens[0].split("=", 1)
            variables[name] = shlex.split(value)
            continue
        if tokens[0] == "for" and len(tokens) > 3 and tokens[2] == "in":
            variables[tokens[1]] = [tokens[3]]
        tokens = expand(tokens, variables)
        for i, tok in enumerate(tokens[:-1]):
            if re.fullmatch(r"python3?", tok):
                script = os.path.normpath(tokens[i + 1]).replace(os.sep, "/")
                if script not in SCRIPTS:
                    continue
                argv = []
                for arg in tokens[i + 2 :]:
                    if arg in SHELL_ENDS or arg.startswith((">", "2>", "|")):
                        break
                    argv.append(arg)
                found.append((script, argv, line.strip()))
    return found


def documented_commands():
    out = []
    for page in PAGES:
        for lineno, code, commit in code_pieces(read(page)):
            for script, argv, text in commands_in(code):
                where = f"{os.path.relpath(page, REPO)}:{lineno}:{script}" + (f"@{commit}" if commit else "")
                out.append(pytest.param(script, argv, text, commit, id=where))
    return out


@functools.lru_cache(maxsize=None)
def load(script, commit=None):
    """Import a script by path; the top-level ones under their own names, so that benchmarks reuse them. With a commit,
    the script as it was there, under a name of its own."""
    name = os.path.splitext(script)[0].replace("/", "__")
    path = os.path.join(REPO, script)
    if commit:
        name = f"{name}__at_{commit}"
        try:
            source = subprocess.run(["git", "-C", REPO, "show", f"{commit}:{script}"], capture_output=True, check=True).stdout
        except (OSError, subprocess.CalledProcessError):  # a command that cannot be checked is a docs error
            pytest.fail(f"{script} does not exist at commit {commit}, which the docs say ran it; name the commit that has it")
        path = os.path.join(OLD_SCRIPTS.name, f"{commit}_{os.path.basename(script)}")
        with open(path, "wb") as f:
            f.write(source)
    if name in sys.modules:
        return sys.modules[name]
    if os.path.dirname(os.path.join(REPO, script)) not in sys.path:  # as `python script` puts its folder first
        sys.path.insert(0, os.path.dirname(os.path.join(REPO, script)))
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


def parse(script, argv, commit=None):
    """What the script's main() does with the command line, without running it."""
    import tyro

    module = load(script, commit)
    if not hasattr(module, "Args") and not hasattr(module, "parse_args"):  # a variant that runs a main script's main()
        module = next(v for v in vars(module).values() if isinstance(v, types.ModuleType) and hasattr(v, "Args"))
    if hasattr(module, "parse_args"):
        return module.parse_args(argv)
    if hasattr(module, "env_defaults") and hasattr(module, "env_from_argv"):
        env = module.env_from_argv(argv, module.Args.env)
        return tyro.cli(module.Args, args=argv, default=module.Args(env=env, **module.env_defaults(env)))
    return tyro.cli(module.Args, args=argv)


def substitute(script, argv):
    env = EXAMPLE_ENV.get(script, "HalfCheetah-v5")
    argv = [a for a in argv if a not in ("--help", "-h")]
    return [env if a == "ENV" else PLACEHOLDERS.get(a) or a for a in argv]


COMMANDS = documented_commands()


def test_the_docs_hold_commands():
    scripts = {p.values[0] for p in COMMANDS}
    assert len(COMMANDS) > 50 and {"trex_mujoco.py", "trex_atari.py", "gen_demos_ppo.py", "gail.py", "bco.py"} <= scripts


@pytest.mark.parametrize("script,argv,text,commit", COMMANDS)
def test_documented_command_parses(script, argv, text, commit):
    argv = substitute(script, argv)
    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            parse(script, argv, commit)
    except SystemExit as e:
        pytest.fail(f"`{text}` does not parse (exit {e.code}): {' '.join(err.getvalue().split())[:600]}")
    except Exception as e:  # e.g. the script's one-line UserError for a bad value
        pytest.fail(f"`{text}` does not parse: {type(e).__name__}: {e}")


def test_a_documented_flag_that_does_not_exist_fails():
    with pytest.raises(SystemExit), contextlib.redirect_stderr(io.StringIO()):
        parse("trex_mujoco.py", ["--env", "Hopper-v5", "--no-such-flag", "1"])
    found = commands_in('OLD="--seed 2"\npython trex_mujoco.py $OLD --stage S --help | tee log  # comment')
    assert found == [("trex_mujoco.py", ["--seed", "2", "--stage", "S", "--help"], found[0][2])]
    assert substitute("trex_mujoco.py", found[0][1]) == ["--seed", "2", "--stage", "1"]
    block = "```bash\n# ran at commit 2306ac2\npython trex_mujoco.py\n```\nthen `python bco.py --env Hopper-v5`"
    assert [(c[0], c[2]) for c in code_pieces(block)] == [(2, "2306ac2"), (5, None)]


def github_slug(heading):
    text = re.sub(r"\[([^\]]*)\]\([^)]*\)", r"\1", heading.strip().lower())  # GitHub's slug: link text kept
    return re.sub(r"[^\w\- ]", "", text).replace(" ", "-")


@functools.lru_cache(maxsize=None)
def anchors(path):
    slugs, seen = set(), {}
    for line in read(path).split("\n"):
        m = re.match(r"#{1,6}\s+(.*)", line)
        if m:
            slug = github_slug(m.group(1))
            n = seen.get(slug, 0)
            seen[slug] = n + 1
            slugs.add(slug if n == 0 else f"{slug}-{n}")
    return slugs


def links(page):
    text = re.sub(r"```.*?```", "", read(page), flags=re.S)
    for m in re.finditer(r"\[((?:[^\[\]]|\[[^\]]*\])*)\]\(([^)\s]+)\)", text):
        yield text.count("\n", 0, m.start()) + 1, m.group(1), m.group(2)


def test_relative_links_resolve():
    bad = []
    for page in PAGES:
        for lineno, _, target in links(page):
            if re.match(r"[a-z]+:", target):
                continue
            path, _, anchor = target.partition("#")
            full = os.path.normpath(os.path.join(os.path.dirname(page), path)) if path else page
            where = f"{os.path.relpath(page, REPO)}:{lineno}: {target}"
            if not os.path.exists(full):
                bad.append(where + " (no such file)")
            elif anchor and full.endswith(".md") and anchor not in anchors(full):
                bad.append(where + " (no such heading)")
    assert not bad, "\n".join(bad)


@functools.lru_cache(maxsize=None)
def top_level_names(path):
    tree = ast.parse(read(path))
    names = {n.name for n in tree.body if isinstance(n, (ast.FunctionDef, ast.ClassDef))}
    return names | {t.id for n in tree.body if isinstance(n, ast.Assign) for t in n.targets if isinstance(t, ast.Name)}


def test_linked_functions_exist():
    """[`name`](../script.py) names a top-level def, class or assignment of that script."""
    bad = []
    for page in PAGES:
        for lineno, label, target in links(page):
            m = re.fullmatch(r"`([A-Za-z_]\w*)(?:\(\))?`", label)
            path = target.partition("#")[0]
            if not m or not path.endswith(".py"):
                continue
            full = os.path.normpath(os.path.join(os.path.dirname(page), path))
            if not os.path.exists(full):
                continue  # test_relative_links_resolve reports it
            if m.group(1) not in top_level_names(full):
                bad.append(f"{os.path.relpath(page, REPO)}:{lineno}: `{m.group(1)}` not in {os.path.relpath(full, REPO)}")
    assert not bad, "\n".join(bad)


# flags of other tools that the docs mention in prose: tensorboard, Slurm, the authors' code, the syntax note, Chromium
OTHER_FLAGS = {"--logdir", "--partition", "--account", "--time", "--gres", "--flag", "--no-flag", "--max", "--noise"}
OTHER_FLAGS |= {"--headless", "--window-size", "--screenshot"}  # Chromium's, for the screenshot of docs/labelling.md


def script_flags(module):
    """The command-line flags of a script's tyro Args: --field-name, --no-field-name for booleans, aliases."""
    import dataclasses
    import typing

    hints = typing.get_type_hints(module.Args, include_extras=True)
    flags = set()
    for field in dataclasses.fields(module.Args):
        name = "--" + field.name.replace("_", "-")
        flags.add(name)
        if hints[field.name] is bool:
            flags.add("--no-" + name[2:])
        for meta in getattr(hints[field.name], "__metadata__", ()):
            flags.update(getattr(meta, "aliases", None) or ())
    return flags


def test_flags_named_in_prose_exist():
    """A `--flag` in an inline code span names a flag of one of the scripts (or of docs/collect_results.py), unless its
    paragraph gives the commit that had it."""
    known = set(OTHER_FLAGS) | set(
        re.findall(r'"(--[a-z][a-z0-9-]*)"', read(os.path.join(REPO, "docs", "collect_results.py")))
    )
    for script in SCRIPTS:
        module = load(script)
        module = (
            module
            if hasattr(module, "Args")
            else next(v for v in vars(module).values() if isinstance(v, types.ModuleType) and hasattr(v, "Args"))
        )
        known |= script_flags(module)
    bad = []
    for page in PAGES:
        text = re.sub(r"```.*?```", lambda m: "\n" * m.group(0).count("\n"), read(page), flags=re.S)
        lineno = 1
        for paragraph in re.split(r"(\n\s*\n)", text):
            if not re.search(r"\bcommit [0-9a-f]{7}", paragraph):  # a paragraph that gives the commit may name its flags
                for m in re.finditer(r"`([^`]*)`", paragraph):
                    for flag in re.findall(r"(?<![\w-])--[a-z][a-z0-9-]*", m.group(1)):
                        if flag not in known:
                            bad.append(
                                f"{os.path.relpath(page, REPO)}:{lineno + paragraph.count(chr(10), 0, m.start())}: {flag}"
                            )
            lineno += paragraph.count("\n")
    assert not bad, "\n".join(bad)
