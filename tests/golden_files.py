"""Helpers of the golden-file tests (tests/test_unchanged_*.py): tiny fixed-seed runs of a script, reduced to numbers
and compared with the numbers recorded from the code before a refactor, in tests/golden/.

Recording: the tests of this commit, copied into a worktree of the code before the refactor, run with GOLDEN_RECORD=1
(tests/golden/<name>.json), or GOLDEN_RECORD=cpu for the kind of CPU they run on (tests/golden/<name>.<cpu>.json,
which that kind of CPU then compares with instead)."""

import glob
import json
import os

import numpy as np
import pytest

from conftest import run_script

SKIP_RESULTS = {"wall_time_s", "cpu_time_s", "phase_wall_time_s", "command", "args"}  # times and the command line


def stats(x):
    """Size, sum, absolute sum and position-weighted sum of an array: any changed value or order shows."""
    x = np.asarray(x, np.float64).ravel()
    return [float(len(x)), float(x.sum()), float(np.abs(x).sum()), float((x * np.arange(1, len(x) + 1)).sum())]


def flat_numbers(value, prefix, out):
    """Every number of a results.json value, keyed by its path, without SKIP_RESULTS."""
    if isinstance(value, dict):
        for k, v in value.items():
            if k not in SKIP_RESULTS:
                flat_numbers(v, f"{prefix}.{k}", out)
    elif isinstance(value, (list, tuple)):
        for i, v in enumerate(value):
            flat_numbers(v, f"{prefix}[{i}]", out)
    elif isinstance(value, bool) or value is None:
        out[prefix] = [float(bool(value)), float(value is None)]
    elif isinstance(value, (int, float)):
        out[prefix] = [float(value)]


def tb_scalars(run_dir, name, out, seen=None):
    """Every TensorBoard scalar of a run folder but SPS, values then steps; event files named in `seen` are skipped."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    for events in sorted(glob.glob(os.path.join(run_dir, "events.out.tfevents.*"))):
        if seen is not None and os.path.basename(events) in seen:
            continue
        if seen is not None:
            seen.add(os.path.basename(events))
        acc = EventAccumulator(events)
        acc.Reload()
        for tag in acc.Tags()["scalars"]:
            if tag != "charts/SPS":
                scalars = acc.Scalars(tag)
                out[f"{name}.tb.{tag}"] = [float(s.value) for s in scalars] + [float(s.step) for s in scalars]


def script_run(script, tmp_path, name, *args):
    """Run script as a user would into runs/<name> under tmp_path; returns the run folder."""
    result = run_script(script, *args, "--run-name", name, cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    return str(tmp_path / "runs" / name)


def cpu():
    """The CPU's vendor and the kernels torch picks for it: CPUs that differ here round conv and matmul differently."""
    import torch

    vendor = "unknown"
    if os.path.exists("/proc/cpuinfo"):
        with open("/proc/cpuinfo") as f:
            vendor = next((line.split(":")[1].strip() for line in f if line.startswith("vendor_id")), vendor)
    return f"{vendor}-{torch.backends.cpu.get_cpu_capability()}"


def golden_path(path):
    """tests/golden/<name>.<cpu>.json where the golden runs were also recorded on a CPU like this one, else path."""
    own = path.replace(".json", f".{cpu()}.json")
    return own if os.path.exists(own) else path


def load_golden(path):
    """The golden file of path (golden_path), and whether it was recorded on this kind of CPU."""
    own = golden_path(path)
    with open(own) as f:
        return json.load(f), own != path


def record_golden(data, path):
    """GOLDEN_RECORD=1 writes path, GOLDEN_RECORD=cpu the file of this CPU (golden_path); True if it wrote one."""
    mode = os.environ.get("GOLDEN_RECORD")
    if not mode:
        return False
    path = path.replace(".json", f".{cpu()}.json") if mode == "cpu" else path
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path + ".tmp", "w") as f:
        json.dump(data, f, indent=0, sort_keys=True)
    os.replace(path + ".tmp", path)
    return True


def differing(out, golden, rtol, atol):
    """The keys whose numbers differ beyond rtol and atol (exactly, with GOLDEN_EXACT=1 and rtol None)."""
    if rtol is None:
        return [k for k, v in golden.items() if not np.array_equal(out[k], v, equal_nan=True)]
    return [
        k for k, v in golden.items()
        if np.shape(out[k]) != np.shape(v) or not np.allclose(out[k], v, rtol=rtol, atol=atol, equal_nan=True)
    ]  # fmt: skip


def check_golden(out, golden, same_cpu):
    """out against golden (load_golden). Recorded on this kind of CPU (same_cpu): rtol 1e-5, atol 1e-6, or exact
    with GOLDEN_EXACT=1. Recorded on another kind: conv and matmul kernels round differently, and PPO and Adam amplify
    it to trained weights that differ by up to a few percent (measured on two kinds of AVX-512 CPU), so where the close
    comparison fails the numbers must still agree to rtol 5e-2, atol 5e-2; a changed algorithm moves them far more."""
    assert sorted(out) == sorted(golden), set(out) ^ set(golden)
    exact = os.environ.get("GOLDEN_EXACT")
    close = differing(out, golden, None, None) if exact else differing(out, golden, 1e-5, 1e-6)
    if exact or same_cpu:
        assert not close, close
    loose = differing(out, golden, 5e-2, 5e-2)
    assert not loose, f"{loose} differ beyond the tolerance between CPUs (this one: {cpu()}; GOLDEN_RECORD=cpu records it)"


def compare_golden(out, path):
    """out against the golden file of path (GOLDEN_RECORD writes it instead; see record_golden and check_golden)."""
    if record_golden(out, path):
        pytest.skip("recorded the golden runs of " + path)
    check_golden(out, *load_golden(path))
