"""Loopback: our policy server and a gRPC client (the RobotClient's calls) on localhost, in-process."""

from __future__ import annotations

import pickle
import socket

import numpy as np
import pytest

from tests.policy.tiny import STATE_DIM

pytest.importorskip("grpc")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_server_records_every_observation_and_replans_with_history(tiny_checkpoint):
    import grpc
    from lerobot.async_inference.configs import PolicyServerConfig
    from lerobot.async_inference.constants import SUPPORTED_POLICIES
    from lerobot.async_inference.helpers import RemotePolicyConfig, TimedObservation
    from lerobot.transport import services_pb2, services_pb2_grpc
    from lerobot.transport.utils import send_bytes_in_chunks

    from lerobot_temporalflow.inference.serve import start_server

    port = free_port()
    server, servicer = start_server(
        PolicyServerConfig(host="127.0.0.1", port=port, inference_latency=0.0, obs_queue_timeout=5)
    )
    assert "temporalflow" in SUPPORTED_POLICIES
    channel = grpc.insecure_channel(f"127.0.0.1:{port}")
    stub = services_pb2_grpc.AsyncInferenceStub(channel)
    try:
        names = [f"j{i}" for i in range(STATE_DIM)]
        features = {
            "observation.state": {"dtype": "float32", "shape": (STATE_DIM,), "names": names},
            "observation.images.head": {"dtype": "image", "shape": (60, 80, 3), "names": ["h", "w", "c"]},
            "observation.images.wrist": {"dtype": "image", "shape": (32, 32, 3), "names": ["h", "w", "c"]},
        }
        stub.Ready(services_pb2.Empty())
        spec = RemotePolicyConfig("temporalflow", str(tiny_checkpoint), features, actions_per_chunk=16, device="cpu")
        stub.SendPolicyInstructions(services_pb2.PolicySetup(data=pickle.dumps(spec)))
        cache = servicer.policy.history_cache
        assert cache is not None and cache.mode == "async" and cache.step == 0
        reads = []
        original = cache.history_at_replan
        cache.history_at_replan = lambda t=None: reads.append((t, original(t))) or reads[-1][1]

        rng = np.random.default_rng(0)
        for t in range(20):
            raw = {n: float(v) for n, v in zip(names, rng.random(STATE_DIM))}
            raw |= {"head": rng.integers(0, 255, (60, 80, 3), dtype=np.uint8),
                    "wrist": rng.integers(0, 255, (32, 32, 3), dtype=np.uint8), "task": "push the square"}
            obs = TimedObservation(timestamp=float(t), timestep=t, observation=raw, must_go=(t == 0))
            stub.SendObservations(send_bytes_in_chunks(pickle.dumps(obs), services_pb2.Observation, silent=True))
            assert cache.step == t + 1  # every observation reached the cache, not only the enqueued ones

        reply = stub.GetActions(services_pb2.Empty())
        actions = pickle.loads(reply.data)
        assert len(actions) == 16
        replanned = actions[0].get_timestep()
        assert replanned == 19 and [a.get_timestep() for a in actions] == list(range(replanned, replanned + 16))
        assert len(reads) == 1
        t_read, (feats, is_pad, sources) = reads[0]
        assert t_read == replanned  # history at the replanned observation's own step (cache step == timestep)
        assert sources == [4, 11] and not is_pad.any()  # >= 16 observations: real, unpadded history
        assert feats.shape[:2] == (1, 2)
        assert cache.step == 20  # predict did not record the observation a second time
    finally:
        channel.close()
        server.stop(grace=None)
        servicer.policy.close()
