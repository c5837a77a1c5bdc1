import errno
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import yaml
from lerobot_temporalflow.data.synthetic import EPISODE_LENGTHS, LIBERO_YAML
from data_fixtures import REPO, kill_first_child, rewrite_column

from lerobot_temporalflow.data.embodiment import Embodiment, EmbodimentError
from lerobot_temporalflow.data.label_store import LabelStore, read_columns
from lerobot_temporalflow.data.labelling import WORKER_COMM, label_dataset, merge_parts
from lerobot_temporalflow.flow import label_sequence


def _arrays(root):
    return {k: np.array(v) for k, v in LabelStore.open(root).arrays().items()}


def test_labels_every_frame_as_the_library_does_per_episode(labelled_reference):
    root, summary = labelled_reference
    store = LabelStore.open(root)
    arr = store.arrays()
    n = sum(EPISODE_LENGTHS)
    assert store.num_frames == n and store.intervals == (8, 15)
    assert arr["flow_8"].shape == (n, 16, 16, 2) and arr["flow_8"].dtype == np.float32
    assert arr["mask_15"].shape == (n, 16, 16) and arr["mask_15"].dtype == np.bool_
    emb = Embodiment.load(LIBERO_YAML)
    cols = read_columns(root, emb.source_keys())
    start = 0
    for length in EPISODE_LENGTHS:
        sl = slice(start, start + length)
        q = emb.joint_positions({k: cols[k][sl] for k in emb.source_keys()}, {})
        ref = label_sequence(emb.robot, emb.camera(), q, (8, 15))
        for r in (8, 15):
            assert np.array_equal(arr[f"flow_{r}"][sl], ref[r].flow)  # the sidecar is the library's output, bitwise
            assert np.array_equal(arr[f"mask_{r}"][sl], ref[r].mask)
            assert np.array_equal(arr[f"count_{r}"][sl], ref[r].count)
            assert not arr[f"mask_{r}"][sl][:r].any()  # t - rho before the episode start
            assert arr[f"mask_{r}"][sl][r:].any()  # the arm is in view of agentview
        start += length
    m = store.manifest
    assert m["embodiment"]["name"] == "libero_panda_agentview" and len(m["dataset_fingerprint"]) == 64
    assert m["params"] == {"max_residual_m": 0.005, "min_coverage": 0.1, "patch": 14, "cull": True}
    assert summary.frames == n and summary.labelled_episodes == 3 and summary.nonfinite_frames == 0
    assert not (root / "temporal_flow" / "parts").exists()


def test_rerun_is_a_noop_and_overwrite_relabels(labelled_reference, dataset_copy):
    label_dataset(dataset_copy, LIBERO_YAML, num_workers=1, progress=False)
    mf = dataset_copy / "temporal_flow" / "manifest.json"
    before = mf.stat().st_mtime_ns
    s = label_dataset(dataset_copy, LIBERO_YAML, num_workers=1, progress=False)
    assert s.labelled_episodes == 0 and mf.stat().st_mtime_ns == before
    s = label_dataset(dataset_copy, LIBERO_YAML, num_workers=2, overwrite=True, progress=False)
    assert s.labelled_episodes == 3
    ref = _arrays(labelled_reference[0])
    got = _arrays(dataset_copy)
    assert all(np.array_equal(ref[k], got[k]) for k in ref)  # 2 processes == 1 process, bitwise


def test_shards_then_merge_equal_a_single_run(labelled_reference, dataset_copy):
    for i in range(2):
        s = label_dataset(dataset_copy, LIBERO_YAML, num_workers=1, num_shards=2, shard_index=i, progress=False)
        assert s.store is None
    assert not (dataset_copy / "temporal_flow" / "manifest.json").exists()
    merge_parts(dataset_copy, embodiment_yaml=LIBERO_YAML)
    ref, got = _arrays(labelled_reference[0]), _arrays(dataset_copy)
    assert all(np.array_equal(ref[k], got[k]) for k in ref)


def test_merge_refuses_missing_shards(dataset_copy):
    label_dataset(dataset_copy, LIBERO_YAML, num_workers=1, num_shards=2, shard_index=0, progress=False)
    with pytest.raises(FileNotFoundError, match=r"1 episode parts missing .* \(first: episode 1\)"):
        merge_parts(dataset_copy, embodiment_yaml=LIBERO_YAML)


@pytest.mark.slow
def test_sigkill_then_rerun_resumes_bit_identical(labelled_reference, dataset_copy):
    cmd = [sys.executable, "-m", "lerobot_temporalflow.data.label_cli", str(dataset_copy), str(LIBERO_YAML),
           "--num-workers", "1", "--no-progress"]
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    parts = dataset_copy / "temporal_flow" / "parts"
    deadline = time.time() + 120
    while time.time() < deadline and not (parts.exists() and any(parts.glob("episode_*.npz"))):
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    done = sorted(p.name for p in parts.glob("episode_*.npz"))
    assert len(done) >= 1, done  # killed after at least one episode (usually mid-run)
    assert not (dataset_copy / "temporal_flow" / "manifest.json").exists()
    s = label_dataset(dataset_copy, LIBERO_YAML, num_workers=1, progress=False)
    assert s.labelled_episodes == 3 - len(done)
    ref, got = _arrays(labelled_reference[0]), _arrays(dataset_copy)
    assert all(np.array_equal(ref[k], got[k]) for k in ref)


def test_nonfinite_joint_state_invalidates_its_frames_and_is_counted(dataset_copy):
    def poison(c):
        c[40, 2] = np.nan  # episode 1 (frames 30..51), local frame 10
        return c

    rewrite_column(dataset_copy, "observation.joint_pos", poison)
    s = label_dataset(dataset_copy, LIBERO_YAML, num_workers=1, progress=False)
    assert s.nonfinite_frames == 1
    a = _arrays(dataset_copy)
    assert not a["mask_8"][40].any() and not a["mask_8"][48].any()  # target 40, and source 40 of t = 48
    assert a["mask_8"][47].any() and a["mask_8"][49].any()


def _yaml_with(tmp_path, edit):
    raw = yaml.safe_load(LIBERO_YAML.read_text())
    edit(raw)
    p = tmp_path / "emb.yaml"
    p.write_text(yaml.safe_dump(raw))
    return p


def test_camera_key_absent_from_dataset(dataset_copy, tmp_path):
    p = _yaml_with(tmp_path, lambda r: r["camera"].update(key="observation.images.wrist"))
    with pytest.raises(EmbodimentError, match=r"emb.yaml: field `camera.key`: 'observation.images.wrist' is not a "
                                              r"feature of .*; cameras there: \['observation.images.image'\]"):
        label_dataset(dataset_copy, p, num_workers=1, progress=False)
    assert not (dataset_copy / "temporal_flow").exists()  # nothing half-written


def test_mapping_names_a_joint_the_robot_lacks(dataset_copy, tmp_path):
    p = _yaml_with(tmp_path, lambda r: r["joints"].update(robot0_joint8={"key": "observation.joint_pos", "index": 6}))
    with pytest.raises(EmbodimentError, match=r"field `joints.robot0_joint8`: the robot .* has no joint 'robot0_joint8'"):
        label_dataset(dataset_copy, p, num_workers=1, progress=False)


def test_unmapped_robot_joint_is_a_dof_mismatch(dataset_copy, tmp_path):
    p = _yaml_with(tmp_path, lambda r: r["joints"].pop("gripper0_finger_joint2"))
    with pytest.raises(EmbodimentError, match=r"robot joints \['gripper0_finger_joint2'\] are not mapped"):
        label_dataset(dataset_copy, p, num_workers=1, progress=False)


def test_column_index_out_of_range(dataset_copy, tmp_path):
    p = _yaml_with(tmp_path, lambda r: r["joints"]["robot0_joint7"].update(index=7))
    with pytest.raises(EmbodimentError, match=r"`joints.robot0_joint7.index`: 7 is out of range for "
                                              r"observation.joint_pos of size 7"):
        label_dataset(dataset_copy, p, num_workers=1, progress=False)


@pytest.mark.parametrize(
    "edit,match",
    [
        (lambda r: r["camera"].update(fovy_deg=-3), r"field `camera.fovy_deg`: must be in \(0, 180\)"),
        (lambda r: (r["camera"].pop("fovy_deg"), r["camera"].update(K=[[-1, 0, 1], [0, 1, 1], [0, 0, 1]])),
         r"field `camera.K`: focal lengths must be positive"),
        (lambda r: r["camera"]["T_cam_from_base"][0].__setitem__(0, 2.0),
         r"field `camera.T_cam_from_base`: rotation at frame 0 is not a proper rotation"),
        (lambda r: r["camera"].update(image_ops=["spin"]), r"field `camera.image_ops`: unknown op 'spin'"),
        (lambda r: r.update(robot={"urdf": "nope.urdf"}), r"URDF .*nope.urdf does not exist"),
    ],
)
def test_bad_embodiment_fields_are_named(tmp_path, edit, match):
    p = _yaml_with(tmp_path, edit)
    with pytest.raises((EmbodimentError, FileNotFoundError), match=match):
        Embodiment.load(p).robot


def test_episode_shorter_than_rho_is_refused_unless_allowed(tmp_path):
    from lerobot_temporalflow.data.synthetic import make_libero_like_dataset

    root = make_libero_like_dataset(tmp_path / "short", lengths=(20, 12))
    with pytest.raises(ValueError, match=r"episode 1 has 12 frames, not more than rho=15"):
        label_dataset(root, LIBERO_YAML, num_workers=1, progress=False)
    assert not (root / "temporal_flow").exists()
    label_dataset(root, LIBERO_YAML, num_workers=1, progress=False, allow_short_episodes=True)
    a = _arrays(root)
    assert not a["mask_15"][20:].any() and a["mask_8"][28:].any()


def test_cli_reports_errors_in_one_line(dataset_copy, tmp_path, capsys):
    from lerobot_temporalflow.data.label_cli import main

    p = _yaml_with(tmp_path, lambda r: r["camera"].update(key="observation.images.wrist"))
    assert main([str(dataset_copy), str(p), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "field `camera.key`" in err[0]
    assert main([str(dataset_copy), str(LIBERO_YAML), "--no-progress", "--num-workers", "1"]) == 0
    out = capsys.readouterr().out
    assert "78 frames in 3 episodes" in out and "frames/s" in out
    assert json.loads((dataset_copy / "temporal_flow" / "manifest.json").read_text())["total_frames"] == 78


# ------------------------------------------------------------------------------------------------- hardening (issue 11)
LABEL_CLI = REPO / ".venv" / "bin" / "lerobot-temporalflow-label"


def _cli(*args, **kw):
    exe = [str(LABEL_CLI)] if LABEL_CLI.exists() else [sys.executable, "-m", "lerobot_temporalflow.data.label_cli"]
    return subprocess.run([*exe, *map(str, args)], capture_output=True, text=True, timeout=300, **kw)


def _error_line(res):
    """The CLI's one error line (stderr also carries LeRobot's import-time warnings, if any)."""
    lines = [ln for ln in res.stderr.splitlines() if ln.startswith("lerobot-temporalflow-label: error: ")]
    assert len(lines) == 1 and "Traceback" not in res.stderr, res.stderr
    return lines[0]


def _temp_files(root):
    return sorted(str(p) for p in (root / "temporal_flow").rglob("*") if ".tmp" in p.name)


@pytest.mark.timeout(180)
def test_a_worker_that_dies_stops_the_run_naming_its_episode_and_keeps_the_rest(
        labelled_reference, dataset_copy, monkeypatch):
    """Item 4: multiprocessing.Pool waited forever for a worker killed mid-episode (OOM killer, kill -9)."""
    from lerobot_temporalflow.data import labelling

    real = labelling._label_episode

    def dies_on_episode_1(task):
        if task[0] == 1:
            os._exit(3)
        return real(task)

    monkeypatch.setattr(labelling, "_label_episode", dies_on_episode_1)  # inherited by the forked workers
    with pytest.raises(labelling.WorkerLostError,
                       match=r"labelling worker pid \d+ exited with status 3 while labelling episode 1; the episodes "
                             r"finished so far are kept in .*parts: rerun the same command to resume"):
        label_dataset(dataset_copy, LIBERO_YAML, num_workers=2, progress=False)
    parts = dataset_copy / "temporal_flow" / "parts"
    assert (parts / "episode_000000.npz").is_file() and not (parts / "episode_000001.npz").exists()
    assert _temp_files(dataset_copy) == []
    # the other worker may or may not have finished episode 2 before the death was seen (a loaded machine)
    kept = len(list(parts.glob("episode_*.npz")))
    assert kept in (1, 2)
    monkeypatch.undo()
    s = label_dataset(dataset_copy, LIBERO_YAML, num_workers=2, progress=False)  # the resume
    assert s.labelled_episodes == 3 - kept  # exactly the episodes that were missing
    ref, got = _arrays(labelled_reference[0]), _arrays(dataset_copy)
    assert all(np.array_equal(ref[k], got[k]) for k in ref)


@pytest.mark.slow
@pytest.mark.timeout(480)
def test_cli_worker_sigkilled_mid_episode_exits_2_with_one_line(dataset_copy):
    """Item 4 through the real console script: kill -9 one worker while it labels; the CLI must not hang."""
    exe = [str(LABEL_CLI)] if LABEL_CLI.exists() else [sys.executable, "-m", "lerobot_temporalflow.data.label_cli"]
    proc = subprocess.Popen([*exe, str(dataset_copy), str(LIBERO_YAML), "--num-workers", "2", "--no-progress"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    killed = kill_first_child(proc, comm_prefix=WORKER_COMM)  # a worker, not a helper program forked at start-up
    assert killed is not None, "no worker process appeared"
    kids = [killed]
    out, err = proc.communicate(timeout=120)  # the old Pool hung here forever
    res = subprocess.CompletedProcess(proc.args, proc.returncode, out, err)
    assert proc.returncode == 2, (out, err)
    line = _error_line(res)
    assert re.search(rf"labelling worker pid {kids[0]} was killed by SIGKILL \(what the OOM killer sends.*\) while "
                     rf"labelling episode \d", line), line
    assert not (dataset_copy / "temporal_flow" / "manifest.json").exists()
    assert _temp_files(dataset_copy) == []
    assert _cli(dataset_copy, LIBERO_YAML, "--num-workers", "2", "--no-progress").returncode == 0  # resumes


def test_shards_share_the_lock_a_whole_run_does_not(dataset_copy):
    from lerobot_temporalflow.data.label_store import LabellerBusyError, labeller_lock

    store = dataset_copy / "temporal_flow"
    with labeller_lock(store, shard=(2, 0)), labeller_lock(store, shard=(2, 1)):  # a job array: side by side
        with pytest.raises(LabellerBusyError, match=rf"another labeller holds the lock on {store} \(pid {os.getpid()} "
                                                    rf"on host .*, shard 0 of 2, since .*; pid {os.getpid()} .*shard "
                                                    rf"1 of 2.*\); wait for it to finish, or pass --wait"):
            with labeller_lock(store):
                pass
        with pytest.raises(LabellerBusyError, match=r"shard 0 of 2"):
            with labeller_lock(store, shard=(2, 0)):
                pass
    with labeller_lock(store):  # released
        pass


@pytest.mark.timeout(300)
def test_cli_second_labeller_refuses_naming_the_holder_or_waits(labelled_reference, dataset_copy):
    """Item 5: two labellers on one dataset collided (a vanished .tmp file); now the second one refuses or waits."""
    import socket

    holder = subprocess.Popen(
        [sys.executable, "-c", "import sys; from pathlib import Path; "
         "from lerobot_temporalflow.data.label_store import labeller_lock\n"
         f"with labeller_lock(Path({str(dataset_copy / 'temporal_flow')!r})):\n"
         "    print('held', flush=True); sys.stdin.read()"],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        res = _cli(dataset_copy, LIBERO_YAML, "--num-workers", "1", "--no-progress")
        assert res.returncode == 2
        assert re.fullmatch(rf"lerobot-temporalflow-label: error: another labeller holds the lock on "
                            rf"{dataset_copy / 'temporal_flow'} \(pid {holder.pid} on host "
                            rf"{re.escape(socket.gethostname())}, since [-0-9: ]+\); wait for it to finish, or pass "
                            rf"--wait to start when it does", _error_line(res)), res.stderr
        assert not (dataset_copy / "temporal_flow" / "parts").exists()  # touched nothing
        exe = [str(LABEL_CLI)] if LABEL_CLI.exists() else [sys.executable, "-m", "lerobot_temporalflow.data.label_cli"]
        waiter = subprocess.Popen([*exe, str(dataset_copy), str(LIBERO_YAML), "--num-workers", "1", "--no-progress",
                                   "--wait"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        for line in waiter.stderr:
            if "waiting for the labeller holding" in line:
                assert f"pid {holder.pid} on host" in line
                break
        else:
            pytest.fail("the --wait run never said it waits")
        assert waiter.poll() is None
        holder.kill()  # kill -9: the lock dies with its holder
        out, _ = waiter.communicate(timeout=240)
        assert waiter.returncode == 0 and "78 frames in 3 episodes" in out
    finally:
        holder.kill()
        holder.wait()
    ref, got = _arrays(labelled_reference[0]), _arrays(dataset_copy)
    assert all(np.array_equal(ref[k], got[k]) for k in ref)


def _enospc():
    return OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))


def test_disk_full_is_one_message_with_path_and_free_space_and_no_temp_files(
        labelled_reference, dataset_copy, monkeypatch, capsys):
    """Item 6: ENOSPC was a raw traceback with a .tmp left behind, and the merge wrote through a memory map (SIGBUS
    on a full disk). Simulated here at the writers; the merge must not memory-map a file it writes."""
    from lerobot_temporalflow.data import label_store
    from lerobot_temporalflow.data.label_cli import main

    def savez_half_then_full(path, **arrays):  # a part write that runs out of space half-way
        with open(path, "wb") as f:
            f.write(b"PK\x03\x04" + b"\0" * 1000)
        raise _enospc()

    monkeypatch.setattr(label_store.np, "savez", savez_half_then_full)
    assert main([str(dataset_copy), str(LIBERO_YAML), "--no-progress", "--num-workers", "2"]) == 2  # in a worker
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert re.fullmatch(r"lerobot-temporalflow-label: error: cannot write \S+/temporal_flow/parts/episode_00000\d\.npz: "
                        r"No space left on device \([0-9.]+ [KMGT]?i?B free there\); free some space \(or label onto "
                        r"a bigger disk\) and rerun the same command: finished episodes are kept", err[0]), err[0]
    assert _temp_files(dataset_copy) == [] and not list((dataset_copy / "temporal_flow" / "parts").iterdir())
    monkeypatch.undo()

    real_write, calls = label_store._write, []

    def write_then_full(f, data):  # the merge streams the .npy files: the 4th chunk finds the disk full
        if ".npy.tmp" in str(getattr(f, "name", "")):
            calls.append(1)
            if len(calls) == 4:
                f.write(data[: len(data) // 2])
                raise _enospc()
        return real_write(f, data)

    monkeypatch.setattr(label_store, "_write", write_then_full)
    monkeypatch.setattr(np.lib.format, "open_memmap", lambda *a, **k: pytest.fail("writable memory map"))
    assert main([str(dataset_copy), str(LIBERO_YAML), "--no-progress", "--num-workers", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and re.match(r"lerobot-temporalflow-label: error: cannot write \S+/temporal_flow/\w+_(8|15)"
                                      r"\.npy: No space left on device \(.* free there\)", err[0]), err
    assert _temp_files(dataset_copy) == []
    assert len(list((dataset_copy / "temporal_flow" / "parts").glob("episode_*.npz"))) == 3  # kept for the retry
    assert not (dataset_copy / "temporal_flow" / "manifest.json").exists()
    monkeypatch.undo()
    assert main([str(dataset_copy), str(LIBERO_YAML), "--no-progress", "--num-workers", "1"]) == 0
    assert "(0 labelled now)" in capsys.readouterr().out  # the retry only merged
    ref, got = _arrays(labelled_reference[0]), _arrays(dataset_copy)
    assert all(np.array_equal(ref[k], got[k]) for k in ref)


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_cli_real_full_tmpfs_never_sigbus(dataset_copy, tmp_path):
    """Item 6 on a real full file system (a small tmpfs, where a write through a memory map is SIGBUS): needs root."""
    mnt = tmp_path / "small"
    mnt.mkdir()
    if os.geteuid() != 0 or subprocess.run(["mount", "-t", "tmpfs", "-o", "size=3m", "tmpfs", str(mnt)],
                                           capture_output=True).returncode != 0:
        pytest.skip("mounting a tmpfs needs root")
    try:
        root = mnt / "libero_tiny"
        shutil.copytree(dataset_copy, root, ignore=shutil.ignore_patterns("images"))
        free = shutil.disk_usage(mnt).free
        (mnt / "filler").write_bytes(b"\0" * (free - 700_000))  # room for the parts (~470 kB), not the store too
        for _ in range(2):  # the retry on the still-full disk: SIGBUS (-7) before
            res = _cli(root, LIBERO_YAML, "--num-workers", "1", "--no-progress")
            assert res.returncode == 2, (res.returncode, res.stderr[-2000:])
            assert re.match(r"lerobot-temporalflow-label: error: cannot write \S+: No space left on device \(.* free "
                            r"there\)", _error_line(res))
            assert _temp_files(root) == []
        (mnt / "filler").unlink()
        assert _cli(root, LIBERO_YAML, "--num-workers", "1", "--no-progress").returncode == 0
    finally:
        subprocess.run(["umount", "-l", str(mnt)], check=False)


@pytest.mark.slow
@pytest.mark.timeout(400)
def test_cli_merge_only_takes_the_parts_parameters(dataset_copy):
    """Item 7: shards labelled with --max-residual-m could never be merged (--merge-only recomputed the job from the
    embodiment's defaults); now the merge reads the parameters from the parts and checks any flag against them."""
    for i in range(2):
        res = _cli(dataset_copy, LIBERO_YAML, "--num-workers", "1", "--no-progress", "--num-shards", 2,
                   "--shard-index", i, "--max-residual-m", 0.01, "--min-coverage", 0.2)
        assert res.returncode == 0, res.stderr
    res = _cli(dataset_copy, LIBERO_YAML, "--merge-only", "--max-residual-m", 0.02)
    assert res.returncode == 2
    assert re.fullmatch(r"lerobot-temporalflow-label: error: the parts in \S+/temporal_flow/parts were labelled with "
                        r"max_residual_m=0.01, min_coverage=0.2, intervals=\[8, 15\], but --max-residual-m 0.02 was "
                        r"given; drop the flag \(the merge takes the parts' parameters\) or pass the values the "
                        r"shards used", _error_line(res)), res.stderr
    res = _cli(dataset_copy, LIBERO_YAML, "--merge-only")
    assert res.returncode == 0, res.stderr
    m = LabelStore.open(dataset_copy).manifest
    assert m["params"]["max_residual_m"] == 0.01 and m["params"]["min_coverage"] == 0.2
    # the same flags as the shards are accepted too, and the merged store is what one run with them gives
    ref = _arrays(dataset_copy)
    s = label_dataset(dataset_copy, LIBERO_YAML, num_workers=1, progress=False, overwrite=True, params=__import__(
        "dataclasses").replace(Embodiment.load(LIBERO_YAML).params, max_residual_m=0.01, min_coverage=0.2))
    assert s.labelled_episodes == 3
    got = _arrays(dataset_copy)
    assert all(np.array_equal(ref[k], got[k]) for k in ref)


def test_merge_only_flags_matching_the_parts_are_accepted(dataset_copy):
    from dataclasses import replace

    params = replace(Embodiment.load(LIBERO_YAML).params, min_coverage=0.2)
    for i in range(2):
        label_dataset(dataset_copy, LIBERO_YAML, num_workers=1, num_shards=2, shard_index=i, params=params,
                      progress=False)
    merge_parts(dataset_copy, embodiment_yaml=LIBERO_YAML, params_overrides={"min_coverage": 0.2},
                intervals=[15, 8])
    assert LabelStore.open(dataset_copy).manifest["params"]["min_coverage"] == 0.2


def test_cli_short_episode_rho_below_its_length_is_labelled_as_documented(tmp_path):
    """Item 13: docs/labelling.md and --help said --allow-short-episodes labels short episodes "all-masked", yet a
    10-frame episode gets rho=8 labels (frames 8, 9): the right behaviour. Docs, help and error now say so."""
    from lerobot_temporalflow.data.synthetic import make_libero_like_dataset

    root = make_libero_like_dataset(tmp_path / "short", lengths=(30, 10))
    res = _cli(root, LIBERO_YAML, "--num-workers", "1", "--no-progress")
    assert res.returncode == 2
    assert _error_line(res).endswith(
        "episode 1 has 10 frames, not more than rho=15: none of its frames could get a 15-step label (1 such "
        "episodes). Pass --allow-short-episodes to label them anyway: each rho < the episode's length labels its "
        "frames t >= rho, a rho >= the length is all-masked there; rho=[8] still label its frames t >= rho")
    res = _cli(root, LIBERO_YAML, "--num-workers", "1", "--no-progress", "--allow-short-episodes")
    assert res.returncode == 0, res.stderr
    a = _arrays(root)
    assert not a["mask_15"][30:].any() and not a["mask_8"][30:38].any()
    assert a["mask_8"][38:40].any()  # rho=8 < 10 frames: frames 8 and 9 are labelled
    helptext = " ".join(_cli("--help").stdout.split())
    assert "a rho shorter than the episode labels its frames t >= rho; a rho >= its length is all-masked" in helptext
    doc = " ".join((REPO / "docs" / "labelling.md").read_text().split())
    assert "labels them all-masked" not in doc
    assert "a ρ shorter than the episode still labels its frames t ≥ ρ" in doc
