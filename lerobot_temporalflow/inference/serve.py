"""LeRobot's async policy server for temporalflow: ``python -m lerobot_temporalflow.inference.serve --port=8080``
(console script ``lerobot-temporalflow-serve``); same flags as ``python -m lerobot.async_inference.policy_server``.

LeRobot's server rejects policy types outside ``SUPPORTED_POLICIES``, never imports plugins, and runs the policy
only on the observations it picks (``_enqueue_observation`` drops near-duplicates; ``GetActions`` takes the latest)
through ``predict_action_chunk`` — so the history cache would see a few frames per chunk instead of every step.
This entry point registers the plugin, allows ``temporalflow``, and records **every** observation the client sends
into the history cache (keyed by the client's timestep); a replan reads the history at the replanned observation's
own timestep (``history_at_replan(t)``), so a chunk sees V15/V8 exactly as training did. Run the client with
``--chunk_size_threshold=1.0`` so it sends every frame (robot_client.py only sends when its queue is low otherwise;
missing timesteps are filled by holding the last frame, with a warning).
"""

from __future__ import annotations

import logging
import threading
from concurrent import futures
from dataclasses import asdict
from pprint import pformat

import draccus
import grpc
import torch
from lerobot.async_inference.configs import PolicyServerConfig
from lerobot.async_inference.constants import SUPPORTED_POLICIES
from lerobot.async_inference.helpers import TimedObservation, raw_observation_to_observation
from lerobot.async_inference.policy_server import PolicyServer
from lerobot.transport import services_pb2_grpc  # type: ignore

POLICY_TYPE = "temporalflow"
logger = logging.getLogger(__name__)


def register() -> None:
    """Import the plugin (registers the policy type) and allow it in LeRobot's server (the module-level list that
    policy_server.py imported by name is the same object, so appending is enough)."""
    import lerobot_temporalflow  # noqa: F401

    if POLICY_TYPE not in SUPPORTED_POLICIES:
        SUPPORTED_POLICIES.append(POLICY_TYPE)


class TemporalFlowPolicyServer(PolicyServer):
    def __init__(self, config: PolicyServerConfig):
        super().__init__(config)
        self._history_lock = threading.Lock()
        self._cache_step: dict[int, int] = {}  # client timestep -> history-cache step
        self._last_timestep: int | None = None
        self._last_frame: dict | None = None
        self._replan_timestep = threading.local()

    # Episode state -------------------------------------------------------------------------------------------
    def _history_max_lag(self) -> int:
        # GetActions replans on an observation that may be a few steps older than the newest one recorded while
        # the previous chunk was being computed: keep two chunks of slack.
        return 2 * self.policy.config.n_action_steps

    def _reset_history(self) -> None:
        with self._history_lock:
            self._cache_step, self._last_timestep, self._last_frame = {}, None, None
            if self.policy is not None:
                self.policy.reset()
                if self.policy.history_cache is not None:
                    self.policy.history_cache.max_lag = self._history_max_lag()

    def Ready(self, request, context):  # noqa: N802
        out = super().Ready(request, context)
        self._reset_history()  # a (re)connecting client starts a new episode
        return out

    def SendPolicyInstructions(self, request, context):  # noqa: N802
        out = super().SendPolicyInstructions(request, context)
        if self.policy is not None:
            self.policy.eval()
            self._reset_history()
        return out

    # Every observation enters the history -------------------------------------------------------------------
    def _enqueue_observation(self, obs: TimedObservation) -> bool:
        if self.policy is not None and getattr(self.policy, "history_cache", None) is not None:
            self.record_history(obs)
        return super()._enqueue_observation(obs)

    @torch.no_grad()
    def record_history(self, obs: TimedObservation) -> int:
        """Push this observation's history-camera frame into the cache; returns its cache step."""
        # The exact tensor predict would see: the same raw->observation conversion and preprocessor.
        batch = self.preprocessor(
            raw_observation_to_observation(obs.get_observation(), self.lerobot_features, self.policy_image_features)
        )
        timestep = obs.get_timestep()
        with self._history_lock:
            if self._last_timestep is not None and timestep <= self._last_timestep:
                logger.info("timestep %d after %d: a new episode, history reset", timestep, self._last_timestep)
                self._cache_step, self._last_timestep, self._last_frame = {}, None, None
                self.policy.reset()
                self.policy.history_cache.max_lag = self._history_max_lag()
            if self._last_timestep is not None and timestep > self._last_timestep + 1:
                logger.warning(
                    "timesteps %d..%d never reached the server: holding the last frame for them (run the client "
                    "with --chunk_size_threshold=1.0 so it sends every frame)", self._last_timestep + 1, timestep - 1
                )
                for missing in range(self._last_timestep + 1, timestep):
                    self.policy._observe(self._last_frame)
                    self._cache_step[missing] = self.policy.history_cache.step - 1
            self.policy._observe(batch)
            step = self.policy.history_cache.step - 1
            self._cache_step[timestep] = step
            self._last_timestep, self._last_frame = timestep, {self.policy.config.history_camera: batch[
                self.policy.config.history_camera]}
            oldest = timestep - self._history_max_lag() - 1  # older ones can no longer be replanned on
            for old in [k for k in self._cache_step if k < oldest]:
                del self._cache_step[old]
        return step

    # A replan reads history at its own observation's timestep -----------------------------------------------
    def _predict_action_chunk(self, observation_t: TimedObservation):
        self._replan_timestep.value = observation_t.get_timestep()
        return super()._predict_action_chunk(observation_t)

    @torch.no_grad()
    def _get_action_chunk(self, observation: dict[str, torch.Tensor]) -> torch.Tensor:
        if getattr(self.policy, "history_cache", None) is None:
            return super()._get_action_chunk(observation)
        timestep = self._replan_timestep.value
        with self._history_lock:
            step = self._cache_step.get(timestep)
        if step is None:
            raise RuntimeError(f"observation #{timestep} was never recorded in the history cache")
        chunk = self.policy._predict_chunk(observation, history_step=step)  # (B, chunk, A); never re-observes
        return chunk[:, : self.actions_per_chunk, :]


def start_server(cfg: PolicyServerConfig, max_workers: int = 4) -> tuple[grpc.Server, TemporalFlowPolicyServer]:
    """Build and start the gRPC server (as lerobot's ``serve``, with our servicer); returns (server, servicer)."""
    register()
    servicer = TemporalFlowPolicyServer(cfg)
    server = grpc.server(futures.ThreadPoolExecutor(max_workers=max_workers))
    services_pb2_grpc.add_AsyncInferenceServicer_to_server(servicer, server)
    server.add_insecure_port(f"{cfg.host}:{cfg.port}")
    server.start()
    servicer.logger.info(f"TemporalFlow PolicyServer started on {cfg.host}:{cfg.port}")
    return server, servicer


@draccus.wrap()
def serve(cfg: PolicyServerConfig) -> None:
    logging.info(pformat(asdict(cfg)))
    server, servicer = start_server(cfg)
    try:
        server.wait_for_termination()
    finally:
        if servicer.policy is not None:
            servicer.policy.close()


def main() -> None:
    from lerobot.utils.utils import init_logging

    init_logging()
    register()
    serve()


if __name__ == "__main__":
    main()
