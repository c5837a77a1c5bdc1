"""The quickstart's checkpoint on LeRobot's SO-101 sim robot through lerobot-rollout, locally and remotely (the
README's Deploy commands with `--robot.type=sim --robot.env.type=so101_pickplace`).

The checkpoint is made as the quickstart's lerobot-train makes it (record -> label -> make_policy(ds_meta) with the
tiny preset's flags, experiments/cli_runs.tiny_train_argv), untrained: the rollout checks names, shapes and rates,
not skill. Its action_feature_names are the recording's (dx, dy, dz, grasp); the sim robot has to declare those.
"""

from __future__ import annotations

import shutil

import pytest

from lerobot_temporalflow.inference.loopback import BIN, ENV, ServerProcess, free_port

ENV_TYPE = "so101_pickplace"
TASK = "pick up the purple cube and place it on the green disc"
DEPLOYMENT = "sim"  # the README's


@pytest.fixture(scope="module")
def quickstart_checkpoint(so101_recording, tmp_path_factory):
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    from lerobot_temporalflow.experiments.cli_runs import dataset_prompt_budget
    from lerobot_temporalflow.sim.so101 import label_so101_dataset
    from tests.policy.tiny import make_policy_and_processors

    root = tmp_path_factory.mktemp("so101_rollout") / "dataset"
    shutil.copytree(so101_recording[0], root)  # labelled here: the shared recording stays as other tests expect
    label_so101_dataset(root, num_workers=1)
    meta = LeRobotDatasetMetadata(f"local/{root.name}", root=root)
    # tiny_train_argv's policy flags: tiny, chunk 16 / 16 steps, the dataset's prompt budget, first camera
    policy, pre, post = make_policy_and_processors(meta, history_camera=None,
                                                   tokenizer_max_length=dataset_prompt_budget(root))
    assert policy.config.action_feature_names == ["dx", "dy", "dz", "grasp"]
    path = root.parent / "pretrained_model"
    for part in (policy, pre, post):
        part.save_pretrained(path)
    policy.close()
    return path


def rollout(args: list[str], cwd, timeout=300) -> tuple[int, str]:
    import subprocess

    cmd = [str(BIN / "lerobot-rollout"), "--strategy.type=base", "--robot.type=sim", f"--robot.env.type={ENV_TYPE}",
           f"--task={TASK}", "--fps=10", *args]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=ENV, cwd=cwd)
    return proc.returncode, proc.stdout + proc.stderr


def test_sim_contract_is_the_recordings_names():
    from lerobot_temporalflow.inference.sim_contract import serve_flags
    from lerobot_temporalflow.sim.so101 import ACTION_NAMES, STATE_NAMES

    flags = serve_flags(ENV_TYPE)
    assert flags[0] == "--semantics=so101_pickplace-delta-v1" and flags[-1] == "--execution.action_fps=10", flags
    assert '"names":' + str(ACTION_NAMES).replace("'", '"').replace(" ", "") in flags[2], flags[2]
    assert ",".join(f'"{n}"' for n in STATE_NAMES) in flags[1], flags[1]
    assert not any(" " in f for f in flags)  # spliced unquoted by the README's $(...)


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_quickstart_checkpoint_rolls_out_on_the_so101_sim_locally_and_remotely(quickstart_checkpoint, tmp_path):
    rc, log = rollout([f"--policy.path={quickstart_checkpoint}", "--inference.type=sync", "--device=cpu",
                       "--duration=3"], tmp_path)
    assert rc == 0, log[-5000:]
    assert "history cache (async): first replan with full history at step 16" in log, log[-5000:]

    import subprocess
    import sys

    flags = subprocess.run([sys.executable, "-m", "lerobot_temporalflow.inference.sim_contract", ENV_TYPE],
                           capture_output=True, text=True, env=ENV, timeout=120, check=True).stdout.split()
    port = free_port()
    srv = ServerProcess.console_script("lerobot-temporalflow-serve",
                                       [f"--deployment={DEPLOYMENT}", f"--model.repo_or_path={quickstart_checkpoint}",
                                        "--model.device=cpu", *flags, f"--zenoh.listen_endpoints=[tcp/127.0.0.1:{port}]"],
                                       tmp_path / "server.log", port)
    try:
        srv.wait_ready()
        # the README's command: LeRobot's defaults (16 actions at 10 Hz, 1.6 s: a turnaround under ~0.8 s keeps going)
        rc, log = rollout(["--inference.type=temporalflow_remote", f"--inference.endpoint={srv.endpoint}",
                           f"--inference.deployment={DEPLOYMENT}", "--inference.semantics=so101_pickplace-delta-v1",
                           "--duration=5"], tmp_path)
        assert rc == 0, log[-5000:]
        assert "Remote rollout admitted" in log and "tick 15 is the first with full history" in log, log[-5000:]
        assert srv.alive()
    finally:
        srv.stop()
