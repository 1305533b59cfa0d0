"""The golden-file comparison: close on the kind of CPU that recorded the runs, within the cross-CPU tolerance where
another kind did, and never past it."""

import os

import pytest

from golden_files import check_golden, cpu, golden_path


def test_a_small_change_fails_on_the_recording_cpu_and_a_large_one_everywhere(tmp_path, monkeypatch):
    monkeypatch.delenv("GOLDEN_EXACT", raising=False)
    path = str(tmp_path / "run.json")
    golden = {"weights": [16.0, -1.3158, 111.93], "loss": [0.25]}
    drifted = {"weights": [16.0, -1.3108, 111.93], "loss": [0.25]}  # 0.4 %, as trained weights drift between CPUs
    assert golden_path(path) == path
    check_golden(drifted, path, golden)  # recorded on another kind of CPU: within 5e-2
    with pytest.raises(AssertionError, match="loss"):
        check_golden({**drifted, "loss": [0.40]}, path, golden)
    own = str(tmp_path / f"run.{cpu()}.json")
    open(own, "w").close()
    assert golden_path(path) == own
    with pytest.raises(AssertionError, match="weights"):
        check_golden(drifted, path, golden)  # recorded on this kind of CPU: rtol 1e-5
    check_golden(dict(golden), path, golden)
    monkeypatch.setenv("GOLDEN_EXACT", "1")
    with pytest.raises(AssertionError, match="loss"):
        check_golden({**golden, "loss": [0.25 + 1e-12]}, path, golden)
    os.remove(own)
