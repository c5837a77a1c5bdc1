"""Remote serving with history (LeRobot 0.7): lerobot-temporalflow-serve + --inference.type=temporalflow_remote.

The server runs through its real console script on a free localhost port; the robot side is our engine (and, at the
end, lerobot-rollout with LeRobot's SimRobot on the toy env). Chunks are compared bitwise with a local PolicyRunner
(LeRobot's own chunk runner, the one the server uses) fed the history of the ground-truth frame sequence, which the
checkpoint's ``inference_noise_seed`` makes deterministic across processes.
"""

from __future__ import annotations

import os
import pickle
import re
import signal
import subprocess
import threading
import time
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import pytest
import torch

from lerobot_temporalflow.data.synthetic import HEAD, WRIST
from lerobot_temporalflow.inference.loopback import (
    BIN,
    DEPLOYMENT,
    ENV,
    FPS,
    SEMANTICS,
    STATE,
    ServerProcess,
    action_feature,
    engine_for,
    free_port,
    history_of,
    local_runner,
    record_requests,
    save_checkpoint,
    scene_frame,
    scene_steps,
    server_args,
)

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def seeded_checkpoint(tiny_dataset, tmp_path_factory):
    return save_checkpoint(tiny_dataset.meta, tmp_path_factory.mktemp("remote") / "pretrained_model")


@pytest.fixture(scope="module")
def server(seeded_checkpoint, tmp_path_factory):
    """lerobot-temporalflow-serve on a free localhost port; presence grace 3 s (the hostile-session test)."""
    port = free_port()
    srv = ServerProcess.console_script("lerobot-temporalflow-serve",
                                       server_args(seeded_checkpoint, port, "--execution.idle_timeout_s=3"),
                                       tmp_path_factory.mktemp("server") / "server.log", port)
    try:
        yield srv.wait_ready()
    finally:
        srv.stop()


@pytest.fixture(scope="module")
def reference_runner(seeded_checkpoint):
    return local_runner(seeded_checkpoint)


def connect_with_retry(endpoint: str, timeout=60.0):
    """Our engine, admitted; retries while an earlier (stalled or closing) session still owns the deployment."""
    from lerobot.remote_inference import AdmissionDeniedError

    deadline = time.monotonic() + timeout
    while True:
        try:
            return engine_for(endpoint)
        except AdmissionDeniedError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.5)


def reference_chunk(runner, frames, tick, offsets, history_frames=None, history_tick=None) -> torch.Tensor:
    """The chunk LeRobot's runner computes locally for `frames[tick]` with the history of `history_frames`."""
    from lerobot.inference import ObservationSnapshot

    hist = history_of(history_frames or frames, tick if history_tick is None else history_tick, offsets)
    snapshot = ObservationSnapshot({**frames[tick], **hist}, 0.0, "push the square", observation_id=f"ref{tick}")
    return runner.predict(snapshot).canonical_actions


def stream(engine, observations, *, tick_s=1 / FPS, on_tick=None):
    """The control loop: one submit_observation per tick, never blocked by the network; actions are popped
    while more than one is buffered (the robot never starves, so an in-flight chunk just lets ticks pass)."""
    for t, obs in enumerate(observations):
        started = time.monotonic()
        engine.submit_observation({k: v.copy() for k, v in obs.items()})
        if engine.dispatch_allowed() and engine.runtime.queue.qsize() > 1:
            engine.get_action(None)
        if on_tick is not None:
            on_tick(t)
        assert not engine.failed, engine.failure_traceback
        time.sleep(max(0.0, tick_s - (time.monotonic() - started)))


def serve_a_well_behaved_run(engine, frames) -> list[tuple[int, dict, torch.Tensor]]:
    """Start the engine, stream `frames` at the control rate, stop; the run must get chunks and not fail."""
    records = record_requests(engine)
    engine.start()
    engine.resume()
    try:
        stream(engine, frames)
    finally:
        engine.stop()
    assert records and not engine.failed, engine.failure_traceback
    return records


# Unit tests: the ring buffer, the config, the hook --------------------------------------------------------------
def test_robot_side_history_matches_dataset_clamping():
    from lerobot_temporalflow.inference.remote_client import RobotSideHistory

    frames = [scene_frame(s) for s in scene_steps(40)]
    history = RobotSideHistory(HEAD, (15, 8))
    for t, obs in enumerate(frames):
        wire, tick = history.observe(obs[HEAD])
        assert tick == t
        expected = history_of(frames, t, (15, 8))
        assert wire.keys() == expected.keys()
        for key in wire:
            np.testing.assert_array_equal(wire[key], expected[key], err_msg=f"tick {t} {key}")
    assert len(history._frames) == 16  # bounded: t-15 .. t
    history.clear()
    wire, tick = history.observe(frames[20][HEAD])  # new episode: its first frame, padded
    assert tick == 0 and wire[f"{HEAD}.history_is_pad"].tolist() == [True, True]
    np.testing.assert_array_equal(wire[f"{HEAD}.history.15"], frames[20][HEAD])
    with pytest.raises(ValueError, match="HWC uint8"):
        history.observe(frames[0][HEAD].astype(np.float32))


def test_server_config_defaults_to_localhost_and_declares_history(seeded_checkpoint, tiny_dataset, tmp_path):
    import draccus

    from lerobot_temporalflow.inference.history_wire import history_feature_names
    from lerobot_temporalflow.inference.remote_server import DEFAULT_LISTEN_ENDPOINT, TemporalFlowServerConfig, \
        as_server_config, declare_history_features

    args = [a for a in server_args(seeded_checkpoint, 1) if not a.startswith("--zenoh")]
    cfg = draccus.parse(TemporalFlowServerConfig, args=args)
    assert DEFAULT_LISTEN_ENDPOINT == "tcp/127.0.0.1:7447" and cfg.zenoh.listen_endpoints == [DEFAULT_LISTEN_ENDPOINT]
    routed = draccus.parse(TemporalFlowServerConfig, args=[*args, "--zenoh.mode=client",
                                                          "--zenoh.connect_endpoints=[tls/router:7447]"])
    assert routed.zenoh.listen_endpoints == []  # a router client cannot listen: no default is added

    served = declare_history_features(as_server_config(cfg))
    names = [f.name for f in served.features]
    assert names == [HEAD, WRIST, STATE, *history_feature_names(HEAD, (15, 8))]
    assert declare_history_features(served).features == served.features  # idempotent

    no_head = replace(as_server_config(cfg), features=[f for f in cfg.features if f.name != HEAD])
    with pytest.raises(ValueError, match=r"history camera 'observation.images.head' is not among the served"):
        declare_history_features(no_head)

    none_ckpt = save_checkpoint(tiny_dataset.meta, tmp_path / "none", history_mode="none")
    plain = replace(as_server_config(cfg), model=replace(cfg.model, repo_or_path=str(none_ckpt)))
    assert declare_history_features(plain).features == plain.features  # history_mode=none: unchanged

    # the checkpoint's history was trained at the dataset's 10 fps: a deployment at another rate is refused
    other_rate = replace(as_server_config(cfg), execution=replace(cfg.execution, action_fps=2 * FPS))
    with pytest.raises(ValueError, match=rf"execution.action_fps\) runs at {2 * FPS} Hz but this policy's history "
                                         rf"was trained at {FPS} Hz"):
        declare_history_features(other_rate)


def test_inference_type_is_registered_and_the_rollout_hook_dispatches_on_it(monkeypatch):
    from lerobot.inference import InferenceEngineConfig, RemoteInferenceConfig
    from lerobot.remote_inference import RemoteClient, RemoteInferenceEngine

    from lerobot_temporalflow.inference import remote_client as rc

    assert InferenceEngineConfig.get_choice_class("temporalflow_remote") is rc.TemporalFlowRemoteConfig
    rc.TemporalFlowRemoteConfig(deployment="d", semantics="s")  # building one installs the hook
    from lerobot.rollout import context

    assert context.RemoteClient is rc._RolloutRemoteClient
    calls = []
    monkeypatch.setattr(RemoteClient, "connect", classmethod(lambda cls, cfg: calls.append(cls) or cls))
    context.RemoteClient.connect(RemoteInferenceConfig(deployment="d", semantics="s"))
    context.RemoteClient.connect(rc.TemporalFlowRemoteConfig(deployment="d", semantics="s"))
    assert calls == [RemoteClient, rc.TemporalFlowRemoteClient]  # --inference.type=remote keeps LeRobot's class
    built = []
    monkeypatch.setattr(RemoteInferenceEngine, "__init__", lambda self, client, config, **kw: built.append(type(self)))
    context.RemoteInferenceEngine(client=None, config=RemoteInferenceConfig(deployment="d", semantics="s"))
    context.RemoteInferenceEngine(client=None, config=rc.TemporalFlowRemoteConfig(deployment="d", semantics="s"))
    assert built[0] is RemoteInferenceEngine and built[1] is rc.TemporalFlowRemoteEngine


def test_nothing_in_the_package_unpickles():
    """No pickle / marshal / shelve / dill anywhere, and every torch.load passes weights_only=True."""
    offenders = []
    for path in (REPO / "lerobot_temporalflow").rglob("*.py"):
        for n, line in enumerate(path.read_text().splitlines(), 1):
            code = line.split("#", 1)[0]
            if re.search(r"\b(import|from)\s+(pickle|cPickle|dill|shelve|marshal|cloudpickle)\b", code) or \
                    re.search(r"\b(pickle|dill|cloudpickle)\.loads?\(", code):
                offenders.append(f"{path.relative_to(REPO)}:{n}: {line.strip()}")
            if "torch.load(" in code and "weights_only=True" not in code:
                offenders.append(f"{path.relative_to(REPO)}:{n}: {line.strip()}")
    assert not offenders, offenders


# Through the real console scripts -------------------------------------------------------------------------------
@pytest.mark.slow
def test_plain_lerobot_policy_server_refuses_a_history_checkpoint(seeded_checkpoint, tmp_path):
    port = free_port()
    proc = subprocess.run([str(BIN / "lerobot-policy-server"), *server_args(seeded_checkpoint, port)],
                          capture_output=True, text=True, timeout=300, env=ENV, cwd=tmp_path)
    log = proc.stdout + proc.stderr
    assert proc.returncode != 0, log[-3000:]
    assert "served features lack ['observation.images.head.history.15'" in log, log[-3000:]
    assert "lerobot-temporalflow-serve" in log and "--inference.type=temporalflow_remote" in log


@pytest.mark.slow
def test_loopback_every_chunk_equals_the_local_chunk_for_its_tick(server, reference_runner):
    """Repeated identical ticks, and a server stalled (SIGSTOP) while a chunk is in flight and the robot keeps
    ticking: every request carries the ground-truth history of its tick, and every chunk the server returns is
    bitwise the chunk a local runner computes for that tick with that history."""
    offsets = (15, 8)
    frames = [scene_frame(s) for s in scene_steps(75)]
    engine = connect_with_retry(server.endpoint)
    records = record_requests(engine)
    stall, current = {}, {"tick": -1}

    def stall_server():  # once a chunk is in flight after tick 36, stop the server; the robot keeps ticking
        while current["tick"] < 36 or engine.runtime.pending is None:
            if current["tick"] >= len(frames) - 20:
                return
            time.sleep(0.002)
        os.kill(server.proc.pid, signal.SIGSTOP)
        stall["start"] = current["tick"]
        # Stopped for 1 s and at least 9 ticks (a loaded machine ticks slower): with more than min(offsets) ticks in
        # the stall, the next request (within max(offsets) ticks of its end) reads a frame ticked during it. Not much
        # longer: the next request's RTC delay, estimated from this latency, must stay within the chunk.
        stopped = time.monotonic()

        def stalled_enough() -> bool:
            return time.monotonic() - stopped >= 1.0 and current["tick"] >= stall["start"] + min(offsets) + 1

        while not stalled_enough() and time.monotonic() - stopped < 20 and current["tick"] < len(frames) - 1:
            time.sleep(0.01)
        os.kill(server.proc.pid, signal.SIGCONT)
        stall["end"] = current["tick"]

    staller = threading.Thread(target=stall_server, daemon=True)
    engine.start()
    engine.resume()
    staller.start()
    try:
        stream(engine, frames, on_tick=lambda t: current.update(tick=t))
        deadline = time.monotonic() + 30
        while engine.runtime.pending is not None and time.monotonic() < deadline:
            time.sleep(0.05)
    finally:
        staller.join(5)
        os.kill(server.proc.pid, signal.SIGCONT)
        engine.stop()
    assert not engine.failed, engine.failure_traceback
    assert "start" in stall and "end" in stall, stall
    ticks = [tick for tick, _, _ in records]
    assert len(records) >= 4 and None not in ticks, ticks

    for tick, sent, chunk in records:
        expected = history_of(frames, tick, offsets)
        for key, value in expected.items():  # what the robot sent: the ground truth of its tick
            np.testing.assert_array_equal(sent[key], value, err_msg=f"tick {tick} {key}")
        ref = reference_chunk(reference_runner, frames, tick, offsets)
        assert torch.equal(chunk, ref), f"tick {tick}: server chunk differs from the local one"

    full = [t for t in ticks if t >= 15]
    assert full, ticks  # full, unpadded history reached the server
    # A request after the stall reads frames ticked while the server was stopped (ticks start+1 .. end were
    # submitted during it, with a chunk in flight): no tick was lost.
    assert any(t > stall["end"] and any(stall["start"] < t - rho <= stall["end"] for rho in offsets) for t in ticks), \
        (ticks, stall)
    # The test tells the 0.6 behaviours apart: a history built from the requested observations only, or reset at
    # a repeated observation, gives other chunks for the same ticks (so the equality above would fail).
    steps = scene_steps(len(frames))
    k = next(k for k, t in enumerate(ticks) if t >= 15)
    requested_only = reference_chunk(reference_runner, frames, ticks[k], offsets,
                                     history_frames=[frames[t] for t in ticks], history_tick=k)
    assert not torch.equal(records[k][2], requested_only)
    last_repeat = {t: max(r for r in range(1, t + 1) if steps[r] == steps[r - 1]) for t in ticks if t >= 15}
    k, tick = next((k, t) for k, t in enumerate(ticks) if t in last_repeat and t - last_repeat[t] < max(offsets))
    reset_on_repeat = reference_chunk(reference_runner, frames, tick, offsets,
                                      history_frames=frames[last_repeat[tick]:], history_tick=tick - last_repeat[tick])
    assert not torch.equal(records[k][2], reset_on_repeat)


@pytest.mark.slow
def test_hostile_input_is_refused_and_the_server_keeps_serving(server, tmp_path, reference_runner):
    from lerobot.remote_inference.protocol import deployment_prefix, instance_prefix, session_prefix
    from lerobot.transport import Envelope, MessageType, ZenohConfig, ZenohTransport, decode_message, \
        encode_message

    marker = tmp_path / "pwned"

    class Exploit:
        def __reduce__(self):
            return (open, (str(marker), "w"))

    evil = pickle.dumps(Exploit())
    probe = tmp_path / "probe"
    pickle.loads(pickle.dumps(type("P", (), {"__reduce__": lambda s: (open, (str(probe), "w"))})()))
    assert probe.exists()  # the payload really is executable when unpickled
    malformed = [b"\xc1\xc1\xc1", b"\x92\xa1x" + b"\xff" * 64, b"\xdd\xff\xff\xff\xff",  # bad / lying msgpack
                 b"\x91" * 10000 + b"\xc0"]  # nesting bomb
    oversized = b"\x00" * (33 * 1024 * 1024)  # over the 32 MiB transport/codec limit

    attacker = ZenohTransport(ZenohConfig(connect_endpoints=[server.endpoint], max_payload_bytes=64 * 1024 * 1024))
    attacker.open()
    try:
        describe = deployment_prefix(DEPLOYMENT) + "/describe"
        replies = attacker.query(describe, encode_message(Envelope(MessageType.DESCRIBE, request_id="x")), 10.0)
        instance = decode_message(replies[0]).instance_id
        for payload in [evil, *malformed]:
            for key in (describe, instance_prefix(DEPLOYMENT, instance) + "/open"):
                try:
                    attacker.query(key, payload, 2.0)
                except (TimeoutError, Exception):
                    pass  # dropped: no reply is the refusal
        # A legitimate session; the attacker sprays its data and control keys while it runs.
        engine = connect_with_retry(server.endpoint)
        key = session_prefix(DEPLOYMENT, instance, engine.client.session_id)
        for payload in [evil, *malformed, oversized]:
            attacker.publish(key + "/obs", payload)
            attacker.publish(key + "/language/request", payload)
            if len(payload) < 1024 * 1024:
                try:
                    attacker.query(key + "/control", payload, 2.0)
                except Exception:
                    pass
        serve_a_well_behaved_run(engine, [scene_frame(s) for s in range(24)])

        # Stalled sessions: OPENs that never send anything nor show presence, one client that vanishes after
        # admission; the deployment is exclusive, so each holds it until the server's presence grace (3 s) expires.
        open_body = {"expected_artifact": engine.client.artifact_identity,
                     "features": [asdict(f) for f in engine.client.wire_capabilities.features],
                     "action_feature": asdict(action_feature()),
                     "semantics": SEMANTICS, "action_interval": 1 / FPS, "mode": "chunk", "encoding": "raw"}
        outcomes = []
        for i in range(4):
            request = Envelope(MessageType.OPEN, instance, request_id=f"stall{i}", body=open_body)
            try:
                reply = decode_message(attacker.query(instance_prefix(DEPLOYMENT, instance) + "/open",
                                                      encode_message(request), 5.0)[0])
                outcomes.append(reply.message_type.value if reply.message_type is not MessageType.ERROR
                                else reply.body.get("code"))
            except Exception as exc:  # noqa: BLE001
                outcomes.append(type(exc).__name__)
        assert outcomes[0] == "accepted" and all(o != "accepted" for o in outcomes[1:]), outcomes
        vanishing = connect_with_retry(server.endpoint)  # admitted once the stalled OPEN expired
        vanishing.client.transport.close()  # gone without closing its session
    finally:
        attacker.close()

    engine = connect_with_retry(server.endpoint)  # a well-behaved client is served afterwards
    frames = [scene_frame(s) for s in range(20)]
    records = serve_a_well_behaved_run(engine, frames)
    tick, _, chunk = records[0]
    assert torch.equal(chunk, reference_chunk(reference_runner, frames, tick, (15, 8)))
    assert not marker.exists(), "the server unpickled a payload"
    assert server.alive(), server.text()[-3000:]
    log = server.text()
    assert "Rejected malformed" in log, log[-3000:]
    assert "initial_presence_timeout" in log or "awaiting initial presence" in log.lower(), log[-3000:]


# lerobot-rollout with LeRobot's SimRobot on the toy env -------------------------------------------------------------
def rollout(args: list[str], cwd: Path, timeout=300) -> tuple[int, str]:
    cmd = [str(BIN / "lerobot-rollout"), "--strategy.type=base", "--robot.type=sim",
           "--robot.env.type=temporalflow_toy", f"--robot.env.fps={FPS}", "--task=push the square", f"--fps={FPS}",
           *args]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=ENV, cwd=cwd)
    return proc.returncode, proc.stdout + proc.stderr


def remote_rollout_args(endpoint: str, inference_type: str) -> list[str]:
    return [f"--inference.type={inference_type}", f"--inference.endpoint={endpoint}",
            f"--inference.deployment={DEPLOYMENT}", f"--inference.semantics={SEMANTICS}",
            "--inference.startup_timeout_s=120", "--inference.action_timeout_s=60",
            "--inference.max_observation_age_s=60", "--inference.handshake_timeout_s=20",
            # Slack for a loaded CI box (the tests check the protocol and the history, not latency): the first
            # full-history replan on the server starved LeRobot's 0.5 s refill / 1 s grace with 3 jobs on 2 cores.
            "--inference.refill_seconds=2.0", "--inference.action_starvation_grace_s=10"]


@pytest.mark.slow
def test_lerobot_rollout_temporalflow_remote_on_the_sim_robot(server, tmp_path):
    """The documented robot command against the documented server command: full history after tick 15."""
    rc, log = rollout([*remote_rollout_args(server.endpoint, "temporalflow_remote"), "--duration=7"], tmp_path)
    assert rc == 0, log[-5000:]
    assert "Remote rollout admitted" in log, log[-5000:]
    assert "tick 15 is the first with full history (reads ticks [0, 7])" in log, log[-5000:]
    assert "the server answered the first request with full history (is_pad=[False, False])" in log, log[-5000:]
    assert server.alive()


@pytest.mark.slow
def test_lerobot_rollout_plain_remote_is_refused_by_a_history_deployment(server, tmp_path):
    """LeRobot's --inference.type=remote would send no history: the rollout stops at its feature check, before
    any motion (a simulator: 'declaration missing from simulator'; a real robot: 'Remote observation features
    differ: expected {... history ...}')."""
    rc, log = rollout([*remote_rollout_args(server.endpoint, "remote"), "--duration=3"], tmp_path)
    assert rc != 0, log[-3000:]
    assert "Remote observation declaration missing from simulator" in log, log[-3000:]
    assert "Remote rollout admitted" not in log


@pytest.mark.slow
def test_lerobot_rollout_sync_on_the_sim_robot(seeded_checkpoint, tmp_path):
    """Local deployment keeps working: the policy's async history cache, fed every tick."""
    rc, log = rollout([f"--policy.path={seeded_checkpoint}", "--inference.type=sync", "--device=cpu",
                       "--duration=4"], tmp_path)
    assert rc == 0, log[-5000:]
    assert "history cache (async): first replan with full history at step 16" in log, log[-5000:]


@pytest.mark.slow
def test_history_none_checkpoint_on_plain_lerobot_policy_server(tiny_dataset, tmp_path):
    """history_mode=none is pi05's contract: LeRobot's own server and --inference.type=remote, unchanged."""
    ckpt = save_checkpoint(tiny_dataset.meta, tmp_path / "none", history_mode="none")
    port = free_port()
    srv = ServerProcess.console_script("lerobot-policy-server", server_args(ckpt, port), tmp_path / "plain.log", port)
    try:
        srv.wait_ready()
        rc, log = rollout([*remote_rollout_args(srv.endpoint, "remote"), "--duration=4"], tmp_path)
        assert rc == 0, log[-5000:]
        assert "Remote rollout admitted" in log and "Remote session closed" in log, log[-5000:]
    finally:
        srv.stop()
