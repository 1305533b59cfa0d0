"""label_demos.py: the page in a real browser (Debian's headless Chromium through chromedriver), the server's answers to
bad requests, a kill -9 in the middle of labelling, the resolved CSV (paper App. F) and --preferences reading it."""

import csv
import dataclasses
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request

import numpy as np
import pytest

import label_demos as ld
import trex_atari as ta
import trex_mujoco as tm
from conftest import REPO, run_main

HOPPER = os.path.join(REPO, "demos", "Hopper-v5.npz")
BREAKOUT = os.path.join(REPO, "demos", "BreakoutNoFrameskip-v4.npz")
QUICK = ["--max-steps", "20", "--every", "5"]  # small clips: the tests need the page, not the pictures


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Server:
    """label_demos.py serving in a subprocess, as a user starts it; .url, .out (the raw CSV), .kill()."""

    def __init__(self, cwd, demos=HOPPER, out="raw.csv", *extra):
        self.port, self.out = free_port(), os.path.join(cwd, out)
        command = [sys.executable, os.path.join(REPO, "label_demos.py"), "--demos", demos, "--out", out, *QUICK]
        command += ["--port", str(self.port), *extra]
        self.process = subprocess.Popen(command, cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        self.url, lines = f"http://127.0.0.1:{self.port}", []
        for line in self.process.stdout:
            lines.append(line)
            if line.startswith("open http://127.0.0.1"):
                return
        raise AssertionError("the server did not start:\n" + "".join(lines))

    def kill(self, sig=signal.SIGKILL):
        self.process.send_signal(sig)
        self.process.wait(30)


@pytest.fixture
def server(tmp_path):
    s = Server(tmp_path)
    yield s
    s.kill()


def call(server, path, body=None, raw=None):
    """(status, JSON answer) of a GET (body None) or a POST of body as JSON (or raw bytes)."""
    data = raw if raw is not None else None if body is None else json.dumps(body).encode()
    request = urllib.request.Request(server.url + path, data=data, method="GET" if data is None else "POST")
    try:
        with urllib.request.urlopen(request, timeout=30) as r:
            return r.status, json.loads(r.read())
    except urllib.error.HTTPError as e:
        return e.code, json.loads(e.read())


def raw_rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def listens_on_loopback_only(port):
    """Every listening socket of this port (/proc/net/tcp and tcp6) is bound to 127.0.0.1."""
    found = []
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        with open(table) as f:
            for line in f.readlines()[1:]:
                local, state = line.split()[1], line.split()[3]
                if state == "0A" and int(local.split(":")[1], 16) == port:
                    found.append(local.split(":")[0])
    return found == ["0100007F"]


def test_the_server_binds_loopback_only_and_shows_no_name_score_or_checkpoint(server):
    assert listens_on_loopback_only(server.port)
    status, state = call(server, "/api/state")
    assert status == 200 and state["done"] == 0 and state["total"] == 36 and state["pair"] == 0  # Hopper stage 1: 9 demos
    names = [name for name, _ in ld.read_demos(ld.Args(demos=HOPPER))[1]]
    with urllib.request.urlopen(server.url + "/") as r:
        page = r.read().decode()
    shown = page + json.dumps(state)
    assert not [n for n in names if n in shown] and "score" not in shown and "checkpoint" not in shown
    assert set(state["a"]) == {"url", "frames", "columns", "width", "height", "fps"} and state["a"]["frames"] == 5
    with urllib.request.urlopen(server.url + state["a"]["url"]) as r:
        assert r.headers["Content-Type"] == "image/jpeg" and r.read()[:2] == b"\xff\xd8"


def test_bad_requests_get_a_4xx_answer_and_change_nothing(server):
    assert call(server, "/api/label", {"pair": 0, "choice": "A"})[0] == 200
    before = open(server.out).read()
    bad = {
        "unknown pair": ({"pair": 999, "choice": "A"}, None, 404),
        "negative pair": ({"pair": -1, "choice": "B"}, None, 404),
        "pair not a number": ({"pair": "0", "choice": "B"}, None, 404),
        "label outside the three": ({"pair": 1, "choice": "C"}, None, 400),
        "stale tab: a labelled pair again": ({"pair": 0, "choice": "B"}, None, 409),
        "malformed body": (None, b"{not json", 400),
        "a list, not an object": (None, b"[1, 2]", 400),
    }
    for case, (body, raw, code) in bad.items():
        status, answer = call(server, "/api/label", body, raw)
        assert status == code and "error" in answer, case
    assert call(server, "/api/nothing", {})[0] == 404 and call(server, "/clip/0123.jpg")[0] == 404
    assert open(server.out).read() == before and call(server, "/api/state")[1]["done"] == 1


def test_undo_takes_back_the_last_label_and_the_pair_is_asked_again(server):
    call(server, "/api/label", {"pair": 0, "choice": "A"})
    status, state = call(server, "/api/label", {"pair": 1, "choice": "not_sure"})
    assert state["done"] == 2 and state["pair"] == 2 and state["can_undo"]
    status, state = call(server, "/api/undo", {})
    assert status == 200 and state["done"] == 1 and state["pair"] == 1
    assert [r["choice"] for r in raw_rows(server.out)] == ["left", "not_sure", "undo"]
    call(server, "/api/undo", {})
    assert call(server, "/api/undo", {})[0] == 409  # nothing left to undo


def test_a_kill_9_loses_no_label_and_a_restart_never_asks_a_labelled_pair_again(tmp_path):
    """Atari this time: Breakout's 12 demos, 66 pairs; killed after 5 labels, restarted, labelled to the end."""
    server = Server(tmp_path, BREAKOUT)
    asked = []
    for choice in ["A", "B", "not_sure", "A", "B"]:
        pair = call(server, "/api/state")[1]["pair"]
        asked.append(pair)
        assert call(server, "/api/label", {"pair": pair, "choice": choice})[0] == 200
    server.kill()
    assert len(raw_rows(server.out)) == 5
    with open(server.out, "a") as f:
        f.write("1766.5,labeler,0a1b")  # what a kill in the middle of a write would leave: a torn line
    server = Server(tmp_path, BREAKOUT)  # the same command again
    state = call(server, "/api/state")[1]
    assert state["done"] == 5 and state["total"] == 66 and state["pair"] not in asked
    while state["pair"] is not None:
        asked.append(state["pair"])
        state = call(server, "/api/label", {"pair": state["pair"], "choice": "A"})[1]
    server.kill(signal.SIGTERM)
    rows = raw_rows(server.out)  # the torn line is gone, every row whole
    assert sorted(asked) == list(range(66)) and len({r["pair"] for r in rows}) == len(rows) == 66
    names = {n for n, _ in ld.read_demos(ld.Args(demos=BREAKOUT))[1]}
    assert {r["left"] for r in rows} | {r["right"] for r in rows} == names


def webdriver(port, method, path, body=None):
    request = urllib.request.Request(
        f"http://127.0.0.1:{port}{path}", json.dumps(body or {}).encode() if method == "POST" else None, method=method
    )
    request.add_header("Content-Type", "application/json")
    with urllib.request.urlopen(request, timeout=60) as r:
        return json.loads(r.read())["value"]


@pytest.fixture
def browser():
    """A headless Chromium session through chromedriver (W3C WebDriver over HTTP): (port, session path)."""
    chromium, driver = shutil.which("chromium"), shutil.which("chromedriver")
    if not (chromium and driver):
        assert not os.environ.get("CI"), ".ci/run installs Debian's chromium and chromium-driver"
        pytest.skip("needs Debian's chromium and chromium-driver (apt-get install chromium chromium-driver)")
    port = free_port()
    process = subprocess.Popen([driver, f"--port={port}"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    for _ in range(100):
        try:
            webdriver(port, "GET", "/status")
            break
        except OSError:
            time.sleep(0.1)
    options = {"binary": chromium, "args": ["--headless=new", "--no-sandbox", "--disable-gpu", "--window-size=800,600"]}
    session = webdriver(port, "POST", "/session", {"capabilities": {"alwaysMatch": {"goog:chromeOptions": options}}})
    yield port, f"/session/{session['sessionId']}"
    webdriver(port, "DELETE", f"/session/{session['sessionId']}")
    process.terminate()
    process.wait(30)


def page_says(browser, script):
    port, session = browser
    return webdriver(port, "POST", f"{session}/execute/sync", {"script": script, "args": []})


def wait_until(browser, script, what):
    """Poll the page for up to 20 s until the script returns something true (the page redraws and loads clips async)."""
    for _ in range(200):
        if page_says(browser, script):
            return
        time.sleep(0.1)
    raise AssertionError(f"the page never {what}")


def wait_for(browser, text):
    wait_until(browser, f"return document.getElementById('progress-text').textContent.includes({text!r})", f"said {text!r}")


def test_the_page_in_chromium_labels_by_click_and_by_key_and_undoes(server, browser):
    port, session = browser
    webdriver(port, "POST", f"{session}/url", {"url": server.url + "/"})
    wait_for(browser, "Pair 1 of 36")
    button = webdriver(port, "POST", f"{session}/element", {"using": "css selector", "value": "#btn-A"})
    webdriver(port, "POST", f"{session}/element/{next(iter(button.values()))}/click")
    wait_for(browser, "Pair 2 of 36")
    for key, then in [("b", "Pair 3 of 36"), ("\ue015", "Pair 4 of 36"), ("u", "Pair 3 of 36")]:  # \ue015: Down
        actions = [{"type": "keyDown", "value": key}, {"type": "keyUp", "value": key}]
        webdriver(port, "POST", f"{session}/actions", {"actions": [{"type": "key", "id": "keyboard", "actions": actions}]})
        wait_for(browser, then)
    rows = raw_rows(server.out)
    pairs = ld.Labels(ld.Args(demos=HOPPER, out=str(server.out) + ".none"), ld.read_demos(ld.Args(demos=HOPPER))[1]).pairs
    assert [r["choice"] for r in rows] == ["left", "right", "not_sure", "undo"]
    assert [(r["left"], r["right"]) for r in rows] == [pairs[0], pairs[1], pairs[2], pairs[2]]
    drawn = "const c = document.getElementById('A'), d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;"
    drawn += " return d.some(v => v > 0)"
    wait_until(browser, drawn, "drew the clip on the canvas")
    assert page_says(browser, "return document.getElementById('progress').value") == 2


def write_raw(path, labeler, answers, demo_file):
    """A raw file of label_demos.py: answers = [(left, right, choice)]."""
    new = not os.path.exists(path)
    with open(path, "a", newline="") as f:
        writer = csv.DictWriter(f, ld.RAW_COLUMNS)
        if new:
            writer.writeheader()
        for left, right, choice in answers:
            row = {"time": "0", "labeler": labeler, "demo_file": demo_file, "left": left, "right": right, "choice": choice}
            writer.writerow(row | {"pair": f"{left}|{right}"})


def test_resolve_takes_the_majority_and_drops_ties_and_not_sure_and_trex_mujoco_reads_it(tmp_path):
    demos = ld.read_demos(ld.Args(demos=HOPPER))[1]
    (n0, s0), (n1, s1), (n2, s2), (n3, _) = demos[:4]  # the worst first
    sha = ld.file_sha256(HOPPER)
    write_raw(tmp_path / "alice.csv", "alice", [(n1, n0, "left"), (n0, n2, "left"), (n0, n3, "not_sure")], sha)
    write_raw(tmp_path / "alice.csv", "bob", [(n0, n1, "right"), (n2, n0, "left"), (n0, n3, "not_sure")], sha)
    write_raw(tmp_path / "carol.csv", "carol", [(n0, n1, "left"), (n0, n2, "right"), (n1, n2, "left"), (n1, n2, "undo")], sha)
    args = ["--demos", HOPPER, "--resolve", "alice.csv", "carol.csv", "--out", "labels.csv"]
    result = run_main("label_demos.py", *args, cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    # n0-n1: n1 by alice and bob, n0 by carol: n1; n0-n2: n0 by alice, n2 by bob and carol: n2;
    # n0-n3: Not sure wins, dropped; n1-n2: carol's label undone. A, B: the pair's names in sorted order
    score = {n0: s0, n1: s1, n2: s2}
    expected = [[*sorted((n0, w)), str(int(w == max(n0, w))), *(repr(score[n]) for n in sorted((n0, w)))] for w in (n1, n2)]
    assert list(csv.reader(open(tmp_path / "labels.csv"))) == [["A", "B", "label", "scoreA", "scoreB"], *sorted(expected)]
    assert "2 labelled pairs (1 dropped" in result.stdout and "agreement with the true ranking 1.000" in result.stdout
    train = tm.load_demos(HOPPER, "Hopper-v5")[:9]
    assert sorted(tm.read_preferences(str(tmp_path / "labels.csv"), train).tolist()) == [[0, 1], [0, 2]]


def test_the_resolved_atari_labels_are_what_trex_atari_reads(tmp_path):
    demos = ld.read_demos(ld.Args(demos=BREAKOUT))[1]
    (worst, _), (best, _) = demos[0], demos[-1]
    write_raw(tmp_path / "raw.csv", "alice", [(best, worst, "right")], ld.file_sha256(BREAKOUT))  # a wrong label
    result = run_main("label_demos.py", "--demos", BREAKOUT, "--resolve", "raw.csv", "--out", "labels.csv", cwd=tmp_path)
    assert result.returncode == 0 and "agreement with the true ranking 0.000 over the 1 pairs" in result.stdout
    data, _ = ta.read_demo_arrays(BREAKOUT, "BreakoutNoFrameskip-v4")
    train = [
        ta.Demo(str(n), float(r), None, False)
        for n, r, x in zip(data["episode_name"], data["episode_return"], data["episode_extrapolation"])
        if not x
    ]
    index = {d.name: i for i, d in enumerate(train)}
    assert ta.read_preferences(str(tmp_path / "labels.csv"), train) == [(index[best], index[worst])]


def test_snippet_pairs_come_from_the_labelled_pairs_with_their_labels():
    demos = tm.load_demos(HOPPER, "Hopper-v5")[:9]
    obs, lengths, offsets, episodes = tm.flatten_demos(demos)
    labelled = np.array([[4, 1], [2, 7]])  # (worse, better): demo 4 labelled worse than 1, 2 worse than 7
    sa, la, sb, lb, label = tm.sample_pairs(
        lengths, offsets, episodes, None, 4000, 40, "episode", np.random.default_rng(0), labelled
    )
    demo_of = np.searchsorted(offsets, np.stack([sa, sb]), side="right") - 1
    better = np.where(label == 1, demo_of[1], demo_of[0])
    worse = np.where(label == 1, demo_of[0], demo_of[1])
    assert sorted(set(zip(worse.tolist(), better.tolist()))) == [(2, 7), (4, 1)] and 0.45 < label.mean() < 0.55


@pytest.mark.parametrize(
    "case, expected",
    [
        ("unknown_demo", "demo '99999' is not a training demo"),
        ("other_scores", "line 2: its scores are not the demo file's"),
        ("bad_label", "line 2: expected A,B,label,scoreA,scoreB with label 0 or 1"),
        ("no_header", "line 1: expected a header starting A,B,label"),
    ],
)
def test_trex_mujoco_refuses_labels_of_other_demos_in_one_line(case, expected, tmp_path):
    demos = ld.read_demos(ld.Args(demos=HOPPER))[1]
    (n0, s0), (n1, s1) = demos[:2]
    row = {
        "unknown_demo": ["99999", n1, "1", repr(s0), repr(s1)],
        "other_scores": [n0, n1, "1", repr(s0 + 1.0), repr(s1)],
        "bad_label": [n0, n1, "2", repr(s0), repr(s1)],
    }.get(case)
    with open(tmp_path / "labels.csv", "w", newline="") as f:
        csv.writer(f).writerows([["A", "B", "label", "scoreA", "scoreB"], row] if row else [[n0, n1, "1"]])
    args = ["--env", "Hopper-v5", "--preferences", "labels.csv", "--reward-only", "--run-name", "bad"]
    result = run_main("trex_mujoco.py", *args, cwd=tmp_path)
    assert result.returncode == 1 and result.stderr.count("\n") == 1 and expected in result.stderr, result.stderr
    assert not (tmp_path / "runs").exists()


def test_trex_mujoco_learns_from_labels_and_records_their_agreement(tmp_path):
    demos = ld.read_demos(ld.Args(demos=HOPPER))[1]
    rows = [[a, b, "1", repr(sa), repr(sb)] for (a, sa), (b, sb) in zip(demos[:8], demos[1:9])]  # each above the last
    rows[0][2] = "0"  # one of the 8 labels wrong
    with open(tmp_path / "labels.csv", "w", newline="") as f:
        csv.writer(f).writerows([["A", "B", "label", "scoreA", "scoreB"], *rows])
    tiny = ["--reward-steps", "50", "--num-pairs", "200", "--num-val-pairs", "100", "--ensemble-size", "1"]
    args = ["--env", "Hopper-v5", "--preferences", "labels.csv", "--reward-only", *tiny, "--run-name", "labels"]
    result = run_main("trex_mujoco.py", *args, cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    assert "labels.csv: 8 labelled pairs, agreement with the true ranking 0.875" in result.stdout
    results = json.load(open(tmp_path / "runs" / "labels" / "results.json"))
    assert results["label_agreement"] == 0.875 and results["args"]["preferences"] == "labels.csv"


def test_bad_input_to_label_demos_is_one_line(tmp_path):
    busy = socket.socket()
    busy.bind(("127.0.0.1", 0))
    busy.listen()
    with_other_file = tmp_path / "other.csv"
    write_raw(with_other_file, "alice", [("00001", "00005", "left")], "0" * 64)
    corrupt = tmp_path / "corrupt.npz"
    corrupt.write_bytes(b"PK\x03\x04 not really")
    cases = {
        "port in use": (["--demos", HOPPER, "--port", str(busy.getsockname()[1])], "pass another --port"),
        "missing demo file": (["--demos", "nope.npz"], "demo file 'nope.npz' not found"),
        "corrupt demo file": (["--demos", str(corrupt)], "cannot read"),
        "--out with labels of another demo file": (["--demos", HOPPER, "--out", str(with_other_file)], "another demo file"),
        "resolve labels of another file": (["--demos", HOPPER, "--resolve", str(with_other_file)], "another demo file"),
        "no pairs": (["--demos", HOPPER, "--pairs", "0"], "--pairs, --every and --max-steps must be >= 1"),
    }
    for case, (args, expected) in cases.items():
        before = open(with_other_file).read()
        result = run_main("label_demos.py", *args, cwd=tmp_path)
        lines = result.stderr.strip().splitlines()
        assert result.returncode == 1 and len(lines) == 1 and expected in lines[0], (case, result.stderr)
        assert open(with_other_file).read() == before and not list(tmp_path.glob("*.clips")), case
    busy.close()


@pytest.mark.parametrize("game", ["BeamRider", "Breakout", "Enduro", "Hero", "Pong", "Qbert", "Seaquest", "SpaceInvaders"])
def test_the_twelve_demos_of_each_of_the_papers_atari_games_are_labelled_by_their_names(game):
    path = os.path.join(REPO, "demos", f"{game}NoFrameskip-v4.npz")
    env_id, demos = ld.read_demos(ld.Args(demos=path))
    data, _ = ta.read_demo_arrays(path, env_id)
    names = [str(n) for n, x in zip(data["episode_name"], data["episode_extrapolation"]) if not x]
    assert env_id == f"{game}NoFrameskip-v4" and len(demos) == 12 and sorted(n for n, _ in demos) == sorted(names)
    assert [s for _, s in demos] == sorted(s for _, s in demos)  # worst first, as trex_atari.py ranks them


def test_trex_mujoco_refuses_labels_when_two_demos_share_a_checkpoint_name():
    demos = tm.load_demos(HOPPER, "Hopper-v5")[:3]
    demos[1] = dataclasses.replace(demos[1], checkpoint=demos[0].checkpoint)
    with pytest.raises(tm.UserError, match="two training demos share a checkpoint"):
        tm.read_preferences("unused.csv", demos)
