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


def test_report_table_shows_the_flow_gradient_share_only_for_rows_with_queries():
    """multi_frame logs grad_share_temp_vlm (0: it has no flow term) but no query share: its cell stays empty
    instead of printing 'nan / 0.000'."""
    sys.path.insert(0, str(REPO / "examples"))
    try:
        import so101_diagnostics
    finally:
        sys.path.remove(str(REPO / "examples"))
    loss = {"correct": {"mean": 0.4, "ci95": 0.06}, "removed": {"relative_change": {"rel": 1.08, "ci95": 0.28}}}
    rows = [{"name": "multi_frame", "loss": loss, "flow": {}, "grad_share": {"grad_share_temp_vlm": 0.0}},
            {"name": "queries_l1", "loss": loss, "flow": {},
             "grad_share": {"grad_share_temp_queries": 0.016, "grad_share_temp_vlm": 0.010}}]
    lines = so101_diagnostics.table(rows).splitlines()
    assert lines[2] == "| multi_frame | 0.4000 ± 0.0600 | +108.000 % ± 28.000 | n/a | n/a |  |  |  |"
    assert lines[3].endswith("| 0.016 / 0.010 |")
