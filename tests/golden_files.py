"""Helpers of the golden-file tests (tests/test_unchanged_*.py): tiny fixed-seed runs of a script, reduced to numbers
and compared with the numbers recorded from the code before a refactor, in tests/golden/."""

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


def compare_golden(out, path):
    """out against the golden file at path (GOLDEN_RECORD=1 writes it instead; GOLDEN_EXACT=1 asks for exact equality,
    otherwise rtol 1e-5, atol 1e-6 allow another CPU's rounding)."""
    if os.environ.get("GOLDEN_RECORD"):
        os.makedirs(os.path.dirname(path), exist_ok=True)
        with open(path + ".tmp", "w") as f:
            json.dump(out, f, indent=0, sort_keys=True)
        os.replace(path + ".tmp", path)
        pytest.skip("recorded " + path)
    golden = json.load(open(path))
    assert sorted(out) == sorted(golden), set(out) ^ set(golden)
    for key, value in golden.items():
        if os.environ.get("GOLDEN_EXACT"):
            assert out[key] == value, key
        else:
            np.testing.assert_allclose(out[key], value, rtol=1e-5, atol=1e-6, err_msg=key)
