"""examples/so101_diagnostics.py through its real entry point at the smallest size: lerobot-train with
--policy.grad_share_freq, then lerobot-temporalflow-diagnose's function, the report table."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


@pytest.mark.slow
def test_so101_diagnostics_trains_diagnoses_and_reports_grad_share(tiny_dataset, tmp_path):
    out = tmp_path / "diag"
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1")
    env.pop("PYTHONPATH", None)
    cmd = [sys.executable, str(REPO / "examples" / "so101_diagnostics.py"), f"--train-root={tiny_dataset.root}",
           f"--heldout-root={tiny_dataset.root}", f"--out={out}", "--steps=4", "--batch-size=2", "--max-frames=3",
           "--rows", "queries:1"]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=900, env=env, cwd=tmp_path)
    assert res.returncode == 0, (res.stdout + res.stderr)[-4000:]
    log = (out / "runs" / "queries_l1.train.log").read_text()
    assert "grad_share_temp_queries:" in log and "grad_share_temp_vlm:" in log  # lerobot-train logged it
    rep = json.loads((out / "diag" / "queries_l1" / "diagnostics.json").read_text())
    assert set(rep["loss"]) == {"correct", "removed", "swapped", "other_episode"} and rep["steps"] == 4
    assert set(rep["grad_share"]) == {"grad_share_temp_queries", "grad_share_temp_vlm"}
    report = (out / "report.md").read_text()
    assert "| queries_l1 |" in report and (out / "diag" / "queries_l1" / "flow_fields.png").is_file()
    # run again: the finished row is read back, not trained (a stopped table goes on where it was)
    trained = (out / "runs" / "queries_l1.train.log").stat().st_mtime_ns
    again = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=env, cwd=tmp_path)
    assert again.returncode == 0, (again.stdout + again.stderr)[-4000:]
    assert "queries_l1: finished with these settings, kept" in again.stdout
    assert (out / "runs" / "queries_l1.train.log").stat().st_mtime_ns == trained
    assert (out / "report.md").read_text() == report
