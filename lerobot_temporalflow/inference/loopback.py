"""The toy robot served on loopback: a tiny checkpoint, ``lerobot-temporalflow-serve`` on 127.0.0.1 (plain TCP or
mutual TLS) and the robot side's engine (``--inference.type=temporalflow_remote``) streaming the toy scene. What
tests/inference/test_remote.py, test_remote_tls.py and benchmarks/remote_latency.py run; CPU, offline, no robot.

The contract is ``--robot.type=sim --robot.env.type=temporalflow_toy``'s (sim/fake_env.py): SimRobot's semantics
and state / command names, the head (60x80) and wrist (32x32) cameras and a 6-D state, served at FPS (5 Hz, so the
16-action horizon lasts 3.2 s, inside LeRobot's RTC delay check). The checkpoint is a tiny temporalflow policy
(``tiny_config``) on the toy dataset (data/synthetic.make_toy_dataset) with deterministic chunks
(``inference_noise_seed``), so a local ``PolicyRunner`` (``local_runner``) gives bitwise the server's chunk for the
same observation and history (``history_of``: LeRobotDataset's clamped history of a frame sequence).

    ds = make_toy_dataset(tmp / "ds"); ckpt = save_checkpoint(ds.meta, tmp / "ckpt")
    srv = ServerProcess.console_script("lerobot-temporalflow-serve", server_args(ckpt, port), tmp / "log", port)
    engine = engine_for(srv.wait_ready().endpoint)
    records, dispatched = run_episode(engine, [scene_frame(s) for s in scene_steps(40)])
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

from lerobot_temporalflow.data.synthetic import HEAD, WRIST

BIN = Path(sys.executable).parent  # the console scripts of this environment
SEMANTICS = "temporalflow_toy-delta-v1"  # the toy env's SimRobot semantics (lerobot/envs/configs.py _gym_settings)
STATE = "observation.state"
STATE_NAMES = tuple(f"state_{i}" for i in range(6))  # SimRobot's names for the toy env
ACTION_NAMES = tuple(f"command_{i}" for i in range(6))
DEPLOYMENT = "tf_test"
FPS = 5  # horizon 16 x 0.2 s: LeRobot refuses a request whose turnaround exceeds it ("Invalid RTC delay")
TASK = "push the square"
# one thread per process (servers and robots share the cores), never a hub
ENV = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
       "HF_HUB_OFFLINE": "1"}


# The tiny policy --------------------------------------------------------------------------------------------------
def tiny_config(**overrides):
    """The tiny temporalflow config on the toy robot (history camera HEAD, 16-action chunks, 3 denoising steps)."""
    from lerobot_temporalflow import TemporalFlowConfig

    kw = dict(model_size="tiny", device="cpu", push_to_hub=False, chunk_size=16, n_action_steps=16,
              history_camera=HEAD, num_inference_steps=3, tokenizer_max_length=64)
    kw.update(overrides)
    return TemporalFlowConfig(**kw)


def make_policy_and_processors(ds_meta, seed=0, **overrides):
    """(policy, preprocessor, postprocessor) of ``tiny_config(**overrides)`` for `ds_meta`, through LeRobot's
    make_policy / make_pre_post_processors, weights drawn after ``torch.manual_seed(seed)``."""
    import torch
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    cfg = tiny_config(**overrides)
    torch.manual_seed(seed)
    policy = make_policy(cfg, ds_meta=ds_meta)
    pre, post = make_pre_post_processors(cfg, dataset_stats=ds_meta.stats)
    return policy, pre, post


def save_checkpoint(ds_meta, path: Path, **overrides) -> Path:
    """A tiny checkpoint trained on the toy robot's joint names (SimRobot's), with deterministic chunks; its history
    counts ticks of the served rate (the tiny dataset's frames taken as FPS ticks, --policy.history_fps)."""
    overrides = {"history_fps": FPS, **overrides}
    policy, pre, post = make_policy_and_processors(ds_meta, inference_noise_seed=1234, **overrides)
    policy.config.action_feature_names = list(ACTION_NAMES)
    policy.save_pretrained(path)
    pre.save_pretrained(path)
    post.save_pretrained(path)
    policy.close()
    return path


# The contract and the server's flags --------------------------------------------------------------------------------
def robot_features():
    from lerobot.utils.feature_spec import FeatureSpec

    return (FeatureSpec(HEAD, (60, 80, 3), "uint8", "rgb", (), SEMANTICS),
            FeatureSpec(WRIST, (32, 32, 3), "uint8", "rgb", (), SEMANTICS),
            FeatureSpec(STATE, (6,), "float32", "tensor", STATE_NAMES, SEMANTICS))


def action_feature():
    from lerobot.utils.feature_spec import FeatureSpec

    return FeatureSpec("action", (6,), "float32", "tensor", ACTION_NAMES, SEMANTICS)


def _spec_json(spec) -> str:
    return json.dumps({k: list(v) if isinstance(v, tuple) else v for k, v in asdict(spec).items()})


def server_args(checkpoint, port, *extra) -> list[str]:
    """lerobot-temporalflow-serve's flags for `checkpoint` on tcp/127.0.0.1:`port`."""
    return [f"--deployment={DEPLOYMENT}", f"--model.repo_or_path={checkpoint}", "--model.device=cpu",
            f"--semantics={SEMANTICS}", "--features=[" + ",".join(map(_spec_json, robot_features())) + "]",
            f"--action_feature={_spec_json(action_feature())}", f"--execution.action_fps={FPS}",
            "--execution.action_deadline_s=60", f"--zenoh.listen_endpoints=[tcp/127.0.0.1:{port}]", *extra]


def tls_server_args(checkpoint, lab: Path, port: int, *extra) -> list[str]:
    """The same on tls/127.0.0.1:`port` with mutual TLS, the server's files from the lab `lab` (inference/certs)."""
    args = [a for a in server_args(checkpoint, port) if not a.startswith("--zenoh")]
    return [*args, f"--zenoh.listen_endpoints=[tls/127.0.0.1:{port}]", f"--tls.ca={lab / 'ca.pem'}",
            f"--tls.certificate={lab / 'server.pem'}", f"--tls.private_key={lab / 'server.key'}", *extra]


def robot_tls(lab: Path, name: str = "robot", ca: str = "ca.pem"):
    """The robot side's --inference.tls.* from the lab `lab`: certificate `name`, CA `ca`."""
    from lerobot_temporalflow.inference.tls import TLSConfig

    return TLSConfig(ca=str(lab / ca), certificate=str(lab / f"{name}.pem"), private_key=str(lab / f"{name}.key"))


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class ServerProcess:
    """A server subprocess (a console script, or ``python -c``), its log in a file, reached at `endpoint`."""

    def __init__(self, argv: list[str], log: Path, endpoint: str):
        self.log, self.endpoint = log, endpoint
        self._file = open(log, "w")
        self.proc = subprocess.Popen(argv, stdout=self._file, stderr=subprocess.STDOUT, env=ENV, cwd=log.parent)

    @classmethod
    def console_script(cls, exe: str, args: list[str], log: Path, port: int) -> ServerProcess:
        """This environment's console script `exe` listening on tcp/127.0.0.1:`port`."""
        return cls([str(BIN / exe), *args], log, f"tcp/127.0.0.1:{port}")

    def text(self) -> str:
        return self.log.read_text(errors="replace")

    def wait_ready(self, timeout=240) -> ServerProcess:
        deadline = time.monotonic() + timeout
        while "Policy server ready" not in self.text():
            if self.proc.poll() is not None or time.monotonic() > deadline:
                raise AssertionError(f"server not ready (rc={self.proc.poll()}):\n{self.text()[-4000:]}")
            time.sleep(0.25)
        return self

    def alive(self) -> bool:
        return self.proc.poll() is None

    def stop(self):
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGCONT)
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
        self._file.close()


def local_runner(checkpoint):
    """LeRobot's PolicyRunner on `checkpoint` in this process, loaded exactly as the server loads it."""
    import draccus
    from lerobot.remote_inference import load_deployment

    from lerobot_temporalflow.inference.remote_server import TemporalFlowServerConfig, as_server_config, \
        declare_history_features

    cfg = draccus.parse(TemporalFlowServerConfig, args=server_args(checkpoint, free_port()))
    runner, _ = load_deployment(declare_history_features(as_server_config(cfg)))
    return runner


# The robot side -----------------------------------------------------------------------------------------------------
def remote_config(endpoint: str, tls=None, **overrides):
    """--inference.type=temporalflow_remote for this deployment, with slack for a loaded machine (the timeouts)."""
    from lerobot_temporalflow.inference.remote_client import TemporalFlowRemoteConfig
    from lerobot_temporalflow.inference.tls import TLSConfig

    kw = dict(deployment=DEPLOYMENT, semantics=SEMANTICS, endpoint=endpoint, action_timeout_s=60.0,
              startup_timeout_s=120.0, max_observation_age_s=60.0, handshake_timeout_s=20.0, tls=tls or TLSConfig())
    kw.update(overrides)
    return TemporalFlowRemoteConfig(**kw)


def engine_for(endpoint: str, tls=None, **overrides):
    """The robot side's engine, connected and admitted (``remote_config``'s fields, `overrides` on top)."""
    from lerobot_temporalflow.inference.remote_client import connect_engine

    return connect_engine(remote_config(endpoint, tls, **overrides), features=robot_features(),
                          action_feature=action_feature(), action_interval=1 / FPS, task=TASK)


def scene_frame(step: int) -> dict[str, np.ndarray]:
    """The observation at scene step `step` (a square moving right; wrist and state follow the step)."""
    head = np.zeros((60, 80, 3), np.uint8)
    x = (step * 3) % 70
    head[20:30, x:x + 10] = 255
    head[..., 2] = (step * 7) % 256
    wrist = np.full((32, 32, 3), (step * 11) % 256, np.uint8)
    state = np.full(6, step / 40, np.float32)
    return {HEAD: head, WRIST: wrist, STATE: state}


def scene_steps(n_ticks: int) -> list[int]:
    """Scene step per control tick, with repeated identical ticks (the robot idles: same frame, same state)."""
    steps, s = [], 0
    for t in range(n_ticks):
        steps.append(s)
        if not (4 <= t < 9 or 30 <= t < 34):  # ticks 5-9 and 31-34 repeat the previous observation exactly
            s += 1
    return steps


def history_of(frames: list[dict], tick: int, offsets, camera=HEAD) -> dict[str, np.ndarray]:
    """Ground truth: LeRobotDataset's clamped history of the frame sequence `frames` at index `tick`."""
    from lerobot_temporalflow.inference.history_wire import history_frame_key, history_pad_key

    out = {history_frame_key(camera, rho): frames[max(tick - rho, 0)][camera] for rho in offsets}
    out[history_pad_key(camera)] = np.array([tick - rho < 0 for rho in offsets], dtype=bool)
    return out


def record_requests(engine) -> list[tuple[int, dict, object]]:
    """(tick, features sent, canonical chunk returned) of every exchange, captured at the client."""
    records = []
    infer = engine.client.infer

    def recording_infer(request, **kwargs):
        chunk = infer(request, **kwargs)
        records.append((engine.tick_of(request.observation.observation_id), dict(request.observation.features),
                        chunk.canonical_actions.clone()))
        return chunk

    engine.client.infer = recording_infer
    return records


def run_episode(engine, frames, *, on_tick=None, until_failed=False, max_s=None):
    """The control loop at FPS; returns (tick, features sent, chunk) per exchange and the ticks at which an action
    was dispatched. until_failed: keep ticking (the last frame repeated) until the engine latches a fault, popping
    an action at every allowed tick as lerobot-rollout does (so the buffer can run dry); otherwise only while more
    than one is buffered (the robot never starves on a loaded machine)."""
    records, dispatched = record_requests(engine), []
    engine.start()
    engine.resume()
    t, started = 0, time.monotonic()
    while True:
        if t >= len(frames) and not until_failed:
            break
        if until_failed and (engine.failed or (max_s and time.monotonic() - started > max_s)):
            break
        tick_start = time.monotonic()
        engine.submit_observation({k: v.copy() for k, v in frames[min(t, len(frames) - 1)].items()})
        if engine.dispatch_allowed() and (until_failed or engine.runtime.queue.qsize() > 1) and \
                engine.get_action(None) is not None:
            dispatched.append(t)
        if on_tick is not None:
            on_tick(t)
        t += 1
        time.sleep(max(0.0, 1 / FPS - (time.monotonic() - tick_start)))
    return records, dispatched
