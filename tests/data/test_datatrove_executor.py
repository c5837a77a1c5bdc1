"""Labelling on datatrove executors: the local executor with 1 and 3 tasks writes today's sidecar bit for bit, a killed
run resumes, and the Slurm executor's submissions are checked (and then executed) without a cluster."""

import json
import os
import re
import signal
import stat
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from lerobot_temporalflow.data.synthetic import LIBERO_YAML
from data_fixtures import kill_first_child, live_processes_named

from lerobot_temporalflow.data.datatrove_executor import TASK_COMM, label_with_datatrove
from lerobot_temporalflow.data.label_store import LabelStore

LABEL_CLI = Path(sys.executable).parent / "lerobot-temporalflow-label"
# differ between any two runs (wall clock, measured speed) or name the embodiment file's path
RUN_FIELDS = ("created_unix",)


def _same_sidecar(ref_root, root):
    ref, got = LabelStore.open(ref_root), LabelStore.open(root)
    a, b = ref.arrays(), got.arrays()
    assert sorted(a) == sorted(b) and all(np.array_equal(a[k], b[k]) for k in a)
    m1, m2 = dict(ref.manifest), dict(got.manifest)
    for m in (m1, m2):
        for k in RUN_FIELDS:
            m.pop(k)
        m["summary"] = {k: v for k, v in m["summary"].items() if k != "frames_per_s_last_run"}
    assert m1 == m2
    assert not (root / "temporal_flow" / "parts").exists()


def _cli(*args, **kw):
    return subprocess.run([str(LABEL_CLI), *map(str, args)], capture_output=True, text=True, timeout=600, **kw)


def test_local_executor_one_task_writes_todays_sidecar(labelled_reference, dataset_copy):
    s = label_with_datatrove(dataset_copy, LIBERO_YAML, tasks=1, num_workers=1)
    assert (s.frames, s.episodes, s.labelled_episodes) == (78, 3, 3) and s.frames_per_s > 0
    _same_sidecar(labelled_reference[0], dataset_copy)
    logs = next((dataset_copy / "temporal_flow" / "datatrove").glob("*-1tasks"))
    assert sorted(p.name for p in (logs / "label" / "completions").iterdir()) == ["00000"]
    assert (logs / "merge" / "completions" / "00000").is_file()
    again = label_with_datatrove(dataset_copy, LIBERO_YAML, tasks=1)  # today's no-op on a current sidecar
    assert again.labelled_episodes == 0


def test_cli_local_executor_three_tasks_writes_todays_sidecar(labelled_reference, dataset_copy):
    res = _cli(dataset_copy, LIBERO_YAML, "--tasks", "3", "--no-progress")
    assert res.returncode == 0, res.stderr[-3000:]
    assert "78 frames in 3 episodes (3 labelled now)" in res.stdout, res.stdout
    _same_sidecar(labelled_reference[0], dataset_copy)
    logs = next((dataset_copy / "temporal_flow" / "datatrove").glob("*-3tasks"))
    assert sorted(p.name for p in (logs / "label" / "completions").iterdir()) == ["00000", "00001", "00002"]


def test_cli_datatrove_flags_refuse_the_job_array_flags(dataset_copy, capsys):
    from lerobot_temporalflow.data.label_cli import main

    assert main([str(dataset_copy), str(LIBERO_YAML), "--tasks", "2", "--num-shards", "2", "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--num-shards/--shard-index/--merge-only are the job-array way without datatrove" in err[0]
    assert main([str(dataset_copy), str(LIBERO_YAML), "--executor", "slurm", "--no-progress"]) == 2
    assert capsys.readouterr().err.strip() == "lerobot-temporalflow-label: error: --executor slurm needs --partition"
    assert not (dataset_copy / "temporal_flow").exists()  # refused before anything was touched


def test_completion_markers_and_parts_agree(labelled_reference, dataset_copy):
    """Task 0 wrote its parts but died before datatrove marked it; task 1 is marked but its parts are gone (a copied
    dataset without parts/, a cleaned scratch disk). The rerun labels task 1's and task 2's episodes, not task 0's."""
    from lerobot_temporalflow.data.datatrove_executor import LabelEpisodeShard

    LabelEpisodeShard(dataset_copy, LIBERO_YAML, (8, 15), {}, 1, False, False).run(rank=0, world_size=3)
    assert [p.name for p in (dataset_copy / "temporal_flow" / "parts").iterdir()] == ["episode_000000.npz"]
    label_with_datatrove(dataset_copy, LIBERO_YAML, tasks=1, num_workers=1)  # only to learn the job's log folder
    job = next((dataset_copy / "temporal_flow" / "datatrove").glob("*-1tasks")).name.split("-")[0]
    (dataset_copy / "temporal_flow" / "manifest.json").unlink()  # back to: nothing merged, parts of episode 0
    LabelEpisodeShard(dataset_copy, LIBERO_YAML, (8, 15), {}, 1, False, False).run(rank=0, world_size=3)
    marker = dataset_copy / "temporal_flow" / "datatrove" / f"{job}-3tasks" / "label" / "completions" / "00001"
    marker.parent.mkdir(parents=True)
    marker.touch()
    s = label_with_datatrove(dataset_copy, LIBERO_YAML, tasks=3, workers=1, num_workers=1)
    assert s.labelled_episodes == 2  # episodes 1 and 2; episode 0's part was reused
    _same_sidecar(labelled_reference[0], dataset_copy)


@pytest.mark.slow
def test_cli_killed_local_run_resumes_bit_identical(labelled_reference, dataset_copy):
    args = [str(LABEL_CLI), str(dataset_copy), str(LIBERO_YAML), "--tasks", "3", "--workers", "1", "--no-progress"]
    proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    parts = dataset_copy / "temporal_flow" / "parts"
    deadline = time.time() + 300
    while time.time() < deadline and not (parts.exists() and any(parts.glob("episode_*.npz"))):
        time.sleep(0.01)
    os.killpg(proc.pid, signal.SIGKILL)  # the whole run: the CLI, datatrove's manager, any task
    proc.wait()
    done = sorted(p.name for p in parts.glob("episode_*.npz"))
    assert len(done) >= 1 and not (dataset_copy / "temporal_flow" / "manifest.json").exists(), done
    res = subprocess.run(args, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    assert f"78 frames in 3 episodes ({3 - len(done)} labelled now)" in res.stdout, (done, res.stdout)
    _same_sidecar(labelled_reference[0], dataset_copy)


@pytest.mark.slow
@pytest.mark.timeout(480)
def test_cli_one_killed_task_stops_the_run_then_resumes(labelled_reference, dataset_copy):
    """kill -9 one datatrove task, not the run: datatrove's own Pool would wait for it forever; ours says which task
    died, in one line, and the rerun finishes bit-identical."""
    args = [str(LABEL_CLI), str(dataset_copy), str(LIBERO_YAML), "--tasks", "3", "--workers", "2", "--no-progress"]
    proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    killed = kill_first_child(proc, comm_prefix=TASK_COMM)
    assert killed is not None, "no datatrove task process appeared"
    out, err = proc.communicate(timeout=300)
    assert proc.returncode == 2, (out, err[-3000:])
    line = [ln for ln in err.splitlines() if ln.startswith("lerobot-temporalflow-label: error: ")]
    assert len(line) == 1 and re.search(rf"datatrove task [0-2] \(pid {killed}\) was killed by SIGKILL .* run the same "
                                        rf"command again to resume", line[0]), err[-3000:]
    assert not (dataset_copy / "temporal_flow" / "manifest.json").exists()
    assert not live_processes_named(TASK_COMM)  # no task outlived the run (orphans go to init)
    res = subprocess.run(args, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    _same_sidecar(labelled_reference[0], dataset_copy)


@pytest.mark.slow
@pytest.mark.timeout(480)
def test_cli_task_killed_mid_run_with_one_worker_exits_2_naming_it(dataset_copy):
    """--workers 1, kill -9 the running task once datatrove's Manager is up: the Manager (forked from the task)
    keeps the task's sentinel pipe open, so waiting on the sentinel alone hung forever with the task a zombie."""
    args = [str(LABEL_CLI), str(dataset_copy), str(LIBERO_YAML), "--tasks", "3", "--workers", "1", "--no-progress"]
    proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    killed = kill_first_child(proc, comm_prefix=TASK_COMM, mid_run=True)
    assert killed is not None, "no datatrove task process with children appeared"
    try:
        out, err = proc.communicate(timeout=120)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.communicate()
        for c in Path("/proc").glob("[0-9]*/comm"):  # this test's orphans: the task's Manager
            if c.is_file() and c.read_text(errors="ignore").startswith(TASK_COMM):
                os.kill(int(c.parent.name), signal.SIGKILL)
        pytest.fail(f"the labeller hung after task pid {killed} was killed")
    assert proc.returncode == 2, (out, err[-3000:])
    line = [ln for ln in err.splitlines() if ln.startswith("lerobot-temporalflow-label: error: ")]
    assert len(line) == 1 and "Traceback" not in err, err[-3000:]  # the rest of stderr is datatrove's own log
    assert re.fullmatch(rf"lerobot-temporalflow-label: error: datatrove task ([0-2]) \(pid {killed}\) was killed by "
                        rf"SIGKILL .* run the same command again to resume\. The task's log: .*task_0000\1\.log",
                        line[0]), line[0]
    assert not live_processes_named(TASK_COMM)  # no task, nor its Manager, outlived the run


@pytest.mark.slow
def test_cli_ray_executor_writes_todays_sidecar(labelled_reference, dataset_copy):
    pytest.importorskip("ray")
    res = _cli(dataset_copy, LIBERO_YAML, "--executor", "ray", "--tasks", "2", "--cpus-per-task", "1", "--no-progress",
               env={**os.environ, "RAY_ADDRESS": ""})  # a local Ray instance for this run
    assert res.returncode == 0, res.stderr[-3000:]
    assert "78 frames in 3 episodes (3 labelled now)" in res.stdout, res.stdout
    _same_sidecar(labelled_reference[0], dataset_copy)
    logs = next((dataset_copy / "temporal_flow" / "datatrove").glob("*-2tasks"))
    assert sorted(p.name for p in (logs / "label" / "completions").iterdir()) == ["00000", "00001"]
    assert json.loads((logs / "label" / "stats.json").read_text())  # datatrove's merged stats of both Ray tasks


FAKE_SBATCH = """#!/bin/bash
# records what would be submitted: its arguments and the script, then answers like sbatch
n=$(( $(ls "$SBATCH_RECORD" | grep -c '\\.sh$') + 1 ))
printf '%s\\n' "$@" > "$SBATCH_RECORD/$n.args"
cp "${@: -1}" "$SBATCH_RECORD/$n.sh"
echo "Submitted batch job $((100 + n))"
"""
FAKE_SRUN = """#!/bin/bash
while [ $# -gt 0 ]; do case "$1" in -n|-N) shift 2;; -*) shift;; *) break;; esac; done
exec "$@"
"""
FAKE_SCONTROL = "#!/bin/bash\necho localhost\n"


@pytest.fixture
def fake_slurm(tmp_path):
    bin_dir, record = tmp_path / "bin", tmp_path / "sbatch"
    bin_dir.mkdir()
    record.mkdir()
    for name, text in (("sbatch", FAKE_SBATCH), ("srun", FAKE_SRUN), ("scontrol", FAKE_SCONTROL)):
        (bin_dir / name).write_text(text)
        (bin_dir / name).chmod(stat.S_IRWXU)
    env = {**os.environ, "PATH": f"{bin_dir}:{Path(sys.executable).parent}:{os.environ['PATH']}",
           "SBATCH_RECORD": str(record)}
    env.pop("SLURM_ARRAY_TASK_ID", None)
    return env, record


def _sbatch_lines(script: str) -> dict:
    return dict(re.findall(r"^#SBATCH --([\w-]+)=?(.*)$", script, re.M))


@pytest.mark.slow
def test_cli_slurm_submission_checked_without_a_cluster_then_run(labelled_reference, dataset_copy, fake_slurm):
    env, record = fake_slurm
    res = _cli(dataset_copy, LIBERO_YAML, "--executor", "slurm", "--tasks", "2", "--partition", "cpu", "--time",
               "01:30:00", "--cpus-per-task", "2", "--sbatch-arg", "account=robots", "--no-progress", env=env)
    assert res.returncode == 0, res.stderr[-3000:]
    assert "submitted 2 of 2 labelling tasks (job 101) and the merge (job 103" in res.stdout, res.stdout
    scripts = {int(p.stem): p.read_text() for p in record.glob("*.sh")}
    argv = {int(p.stem): p.read_text().split() for p in record.glob("*.args")}
    assert len(scripts) == 4  # labelling array, its stats merge, the sidecar merge, its stats merge
    label, merge = _sbatch_lines(scripts[1]), _sbatch_lines(scripts[3])
    assert {k: label[k] for k in ("partition", "time", "cpus-per-task", "array", "account", "job-name")} == {
        "partition": "cpu", "time": "01:30:00", "cpus-per-task": "2", "array": "0-1", "account": "robots",
        "job-name": "temporalflow-label"}
    assert merge["array"] == "0-0" and merge["cpus-per-task"] == "1" and merge["job-name"] == "temporalflow-label-merge"
    assert "--dependency=afterok:101" in argv[3]  # the merge starts only after every labelling task succeeded
    assert f"source {Path(sys.prefix) / 'bin' / 'activate'}" in scripts[1]
    logs = next((dataset_copy / "temporal_flow" / "datatrove").glob("*-2tasks"))
    assert f"launch_pickled_pipeline {logs / 'label' / 'executor.pik'}" in scripts[1]
    assert not (dataset_copy / "temporal_flow" / "manifest.json").exists()  # nothing ran yet
    # the cluster, played by bash: each array element, then the dependent merge
    for script, ranks in ((scripts[1], (0, 1)), (scripts[3], (0,))):
        for i in ranks:
            run = subprocess.run(["bash", "-c", script], env={**env, "SLURM_ARRAY_TASK_ID": str(i), "SLURM_JOB_ID": "1",
                                                              "SLURM_NODELIST": "localhost"},
                                 capture_output=True, text=True, timeout=600)
            assert run.returncode == 0, run.stderr[-3000:]
    _same_sidecar(labelled_reference[0], dataset_copy)
    assert json.loads((logs / "label" / "ranks_to_run.json").read_text()) == [0, 1]
