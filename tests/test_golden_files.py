"""The golden-file comparison: close on the kind of CPU that recorded the runs, within the cross-CPU tolerance where
another kind did, and never past it."""

import json

import pytest

from golden_files import check_golden, cpu, load_golden


def test_a_small_change_fails_on_the_recording_cpu_and_a_large_one_everywhere(tmp_path, monkeypatch):
    monkeypatch.delenv("GOLDEN_EXACT", raising=False)
    path = str(tmp_path / "run.json")
    golden = {"weights": [16.0, -1.3158, 111.93], "loss": [0.25]}
    drifted = {"weights": [16.0, -1.3108, 111.93], "loss": [0.25]}  # 0.4 %, as trained weights drift between CPUs
    with open(path, "w") as f:
        json.dump(golden, f)
    assert load_golden(path) == (golden, False)
    check_golden(drifted, golden, False)  # recorded on another kind of CPU: within 5e-2
    with pytest.raises(AssertionError, match="loss"):
        check_golden({**drifted, "loss": [0.40]}, golden, False)
    with open(str(tmp_path / f"run.{cpu()}.json"), "w") as f:
        json.dump(golden, f)
    assert load_golden(path) == (golden, True)
    with pytest.raises(AssertionError, match="weights"):
        check_golden(drifted, golden, True)  # recorded on this kind of CPU: rtol 1e-5
    check_golden(dict(golden), golden, True)
    monkeypatch.setenv("GOLDEN_EXACT", "1")
    with pytest.raises(AssertionError, match="loss"):
        check_golden({**golden, "loss": [0.25 + 1e-12]}, golden, False)
