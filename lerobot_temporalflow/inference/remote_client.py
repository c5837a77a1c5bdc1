"""Robot side of remote serving with history: ``lerobot-rollout --inference.type=temporalflow_remote``.

LeRobot 0.7's remote engine keeps only the latest observation and sends it when a chunk is due, so the server
sees one observation per chunk. Here the robot keeps the history instead: every control tick
(``submit_observation``, on the control thread, also while a chunk is in flight) appends the history camera's
frame to a ring buffer indexed by tick, and the snapshot of that tick carries the frames at t-15 and t-8 plus their
is_pad flags (inference/history_wire.py). At episode start the missing frames are the episode's first frame with
is_pad True, as LeRobotDataset clamps. ``reset()`` (LeRobot's new-episode signal) clears the buffer; repeated,
identical or idle ticks are ticks like any other.

    TemporalFlowRemoteConfig   --inference.type=temporalflow_remote: LeRobot's RemoteInferenceConfig, same flags
    TemporalFlowRemoteClient   RemoteClient that hides the history features from the rollout's robot checks
                               (capabilities) and declares them at admission (built from the robot's own camera)
    TemporalFlowRemoteEngine   RemoteInferenceEngine whose submit_observation adds the history features
    RobotSideHistory           the ring buffer (usable on its own)

A control loop outside lerobot-rollout uses it as LeRobot's remote engine (see ``connect_engine``):
``engine.start(); engine.resume()``, then per tick ``engine.submit_observation(features)``,
``engine.dispatch_allowed()`` and ``engine.get_action(None)``; ``engine.reset()`` between episodes.
"""

from __future__ import annotations

import logging
from collections import OrderedDict, deque
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from threading import Lock

import numpy as np
from lerobot.inference import FeatureSpec, InferenceEngineConfig, RemoteInferenceConfig
from lerobot.remote_inference import RemoteClient, RemoteInferenceEngine
from lerobot.remote_inference.codec import RGBImage
from lerobot.remote_inference.protocol import ErrorCode, ProtocolError

from .history_wire import (
    HISTORY_SEMANTICS,
    PAD_SEMANTICS,
    history_feature_specs,
    history_frame_key,
    history_pad_key,
    source_step,
)
from .tls import TLSConfig, TLSSetupError, endpoint_host, file_tls, is_loopback, write_zenoh_config

logger = logging.getLogger(__name__)


@InferenceEngineConfig.register_subclass("temporalflow_remote")
@dataclass
class TemporalFlowRemoteConfig(RemoteInferenceConfig):
    """``--inference.type=remote`` (same flags) whose requests carry the history camera's past frames, plus
    ``--inference.tls.*`` (inference/tls.py): the robot's certificate and key and the lab CA, for a ``tls/``
    endpoint."""

    tls: TLSConfig = field(default_factory=TLSConfig)

    def __post_init__(self) -> None:
        super().__post_init__()
        self.tls.check("robot", "--inference.tls")
        proto, host = endpoint_host(self.endpoint)
        file_has_tls = bool(file_tls(self.zenoh_config_path).get("root_ca_certificate"))
        if proto == "tls" and not (self.tls.enabled or file_has_tls):
            raise TLSSetupError(f"--inference.endpoint={self.endpoint} is TLS: pass --inference.tls.ca (the lab's "
                                "ca.pem) and, for mutual TLS, --inference.tls.certificate/--inference.tls.private_key")
        if proto != "tls" and self.tls.enabled:
            raise TLSSetupError(f"--inference.tls.* is set but --inference.endpoint={self.endpoint} is plain {proto}: "
                                f"use tls/{host}:<port>")
        if proto != "tls" and not is_loopback(host):
            logger.warning("--inference.endpoint=%s is plain %s off this machine: camera frames and actions cross "
                           "the network unencrypted (see the README's Deploy section for TLS)", self.endpoint, proto)
        install_rollout_hook()  # selecting this type is what makes lerobot-rollout build our client/engine

    def for_transport(self) -> TemporalFlowRemoteConfig:
        """This config with the TLS flags written into the Zenoh config file LeRobot's client loads."""
        if not self.tls.enabled:
            return self
        path = write_zenoh_config(self.tls.zenoh_settings("robot"), self.zenoh_config_path,
                                  "--inference.zenoh_config_path")
        return replace(self, zenoh_config_path=path, tls=TLSConfig())


def history_layout(features) -> tuple[str, tuple[int, ...]] | None:
    """(camera, offsets in prefix order) from a served feature list, or None when it declares no history."""
    pads = [f for f in features if f.semantics == PAD_SEMANTICS]
    if not pads:
        return None
    if len(pads) != 1 or not pads[0].name.endswith(".history_is_pad"):
        raise ProtocolError(ErrorCode.INCOMPATIBLE, f"Expected one history pad feature, got {pads}")
    camera = pads[0].name.removesuffix(".history_is_pad")
    prefix = f"{camera}.history."
    offsets = []
    for feature in features:
        if feature.semantics != HISTORY_SEMANTICS:
            continue
        rho = feature.name.removeprefix(prefix)
        if not feature.name.startswith(prefix) or not rho.isdigit() or int(rho) <= 0:
            raise ProtocolError(ErrorCode.INCOMPATIBLE, f"Unexpected history feature {feature.name!r}")
        offsets.append(int(rho))
    if not offsets or pads[0].shape != (len(offsets),):
        raise ProtocolError(ErrorCode.INCOMPATIBLE, f"History frames {offsets} do not match {pads[0]}")
    return camera, tuple(offsets)


class RobotSideHistory:
    """The history camera's frames of the current episode, indexed by control tick (0 = first tick after reset).

    Keeps ``max(offsets) + 1`` frames plus the episode's first one; thread-safe."""

    def __init__(self, camera: str, offsets: tuple[int, ...]):
        self.camera, self.offsets = camera, tuple(offsets)
        self._frames: deque[np.ndarray] = deque(maxlen=max(self.offsets) + 1)
        self._first: np.ndarray | None = None
        self._lock = Lock()
        self.tick = -1

    def clear(self) -> None:
        with self._lock:
            self._frames.clear()
            self._first, self.tick = None, -1

    def observe(self, frame: np.ndarray) -> tuple[dict[str, np.ndarray], int]:
        """Record this tick's frame; return the history features for this tick and the tick index."""
        if not isinstance(frame, np.ndarray) or frame.dtype != np.uint8 or frame.ndim != 3 or frame.shape[-1] != 3:
            got = f"{frame.dtype} {frame.shape}" if isinstance(frame, np.ndarray) else type(frame).__name__
            raise ValueError(f"history camera {self.camera!r}: expected an HWC uint8 RGB frame, got {got}")
        frame = frame.copy()  # the robot may reuse its buffer; the snapshots keep referring to this copy
        with self._lock:
            if self._frames and self._frames[-1].shape != frame.shape:
                raise ValueError(f"history camera {self.camera!r}: frame shape changed within an episode "
                                 f"({self._frames[-1].shape} -> {frame.shape})")
            self.tick += 1
            if self._first is None:
                self._first = frame
            self._frames.append(frame)
            features: dict[str, np.ndarray] = {}
            pads = []
            for rho in self.offsets:
                step, before_start = source_step(self.tick, rho)
                pads.append(before_start)
                # self._frames[-1] is this tick's frame, so step s is self._frames[s - self.tick - 1]
                features[history_frame_key(self.camera, rho)] = (
                    self._first if before_start else self._frames[step - self.tick - 1])
            features[history_pad_key(self.camera)] = np.asarray(pads, dtype=bool)
            return features, self.tick


class TemporalFlowRemoteClient(RemoteClient):
    """A RemoteClient whose ``capabilities`` are the robot-facing contract (without the history features) and
    whose admission and requests carry the full one (``wire_capabilities``)."""

    @classmethod
    def connect(cls, config: RemoteInferenceConfig) -> TemporalFlowRemoteClient:
        """LeRobot's connect, with ``--inference.tls.*`` in the Zenoh config it loads. Over TLS a refused handshake
        (no, another CA's or an expired certificate; a host name not in the server's certificate) reaches LeRobot
        as a connection timeout: the error then says what to check."""
        transport_config = config.for_transport() if isinstance(config, TemporalFlowRemoteConfig) else config
        try:
            return super().connect(transport_config)
        except ConnectionError as e:
            if isinstance(config, TemporalFlowRemoteConfig) and config.tls.enabled:
                mine = config.tls.certificate or "a robot certificate (none given)"
                raise ConnectionError(
                    f"{e} Over TLS, a refused handshake looks the same: the host in {config.endpoint} must be one "
                    f"of the server certificate's names (--server-host), and {mine} must be signed by the CA the "
                    "server trusts and in date (the server requires one unless --tls.mutual=false).") from e
            raise

    def __init__(self, transport, config, descriptor: dict) -> None:
        super().__init__(transport, config, descriptor)
        self.wire_capabilities = self.capabilities
        layout = history_layout(self.wire_capabilities.features)
        self.history_camera, self.history_offsets = layout if layout else (None, ())
        self._history_frames = {history_frame_key(self.history_camera, r) for r in self.history_offsets}
        hidden = self._history_frames | ({history_pad_key(self.history_camera)} if layout else set())
        self.capabilities = replace(
            self.wire_capabilities, features=tuple(f for f in self.wire_capabilities.features if f.name not in hidden)
        )
        self._full_history_answered = False
        if layout is None:
            logger.info("Deployment %r declares no history features: temporalflow_remote sends plain observations "
                        "(as --inference.type=remote)", config.deployment)

    def admit(self, *, features: tuple[FeatureSpec, ...], action_feature: FeatureSpec, semantics: str,
              action_interval: float, mode: str) -> None:
        """Admit with the robot's features plus the history features built from the robot's own camera spec,
        in the server's order; LeRobot's admission then compares every field with the server's contract."""
        if self.history_camera is None:
            return super().admit(features=features, action_feature=action_feature, semantics=semantics,
                                 action_interval=action_interval, mode=mode)
        supplied = {feature.name: feature for feature in features}
        camera = supplied.get(self.history_camera)
        if camera is None:
            raise ProtocolError(
                ErrorCode.INCOMPATIBLE,
                f"The deployment reads history from {self.history_camera!r}, which is not among the robot's "
                f"features {sorted(supplied)}. Check the robot cameras and --rename_map.",
            )
        own = {spec.name: spec for spec in history_feature_specs(camera, self.history_offsets)}
        robot = iter(features)
        full = [own[f.name] if f.name in own else next(robot, f) for f in self.wire_capabilities.features]
        full.extend(robot)  # extra robot features: LeRobot's admission reports the difference
        hidden, self.capabilities = self.capabilities, self.wire_capabilities
        try:
            super().admit(features=tuple(full), action_feature=action_feature, semantics=semantics,
                          action_interval=action_interval, mode=mode)
        finally:
            self.capabilities = hidden

    def infer(self, request, **kwargs):
        chunk = super().infer(request, **kwargs)
        if self.history_camera is not None and not self._full_history_answered:
            pad = request.observation.features.get(history_pad_key(self.history_camera))
            if pad is not None and not pad.any():
                self._full_history_answered = True
                logger.info("temporalflow remote: the server answered the first request with full history "
                            "(is_pad=%s)", pad.tolist())
        return chunk

    def _observation_body(self, observation) -> dict:
        body = super()._observation_body(observation)
        features = body["features"]
        for name in self._history_frames:  # rgb features of the wire contract: the configured image encoding
            if name in features and not isinstance(features[name], RGBImage):
                features[name] = RGBImage(features[name], self.config.encoding, self.config.jpeg_quality)
        return body


class TemporalFlowRemoteEngine(RemoteInferenceEngine):
    """LeRobot's remote engine; every submitted observation also enters the robot-side history."""

    def __init__(self, client: RemoteClient, config: RemoteInferenceConfig, **kwargs) -> None:
        super().__init__(client, config, **kwargs)
        camera = getattr(client, "history_camera", None)
        self.history = RobotSideHistory(camera, client.history_offsets) if camera else None
        self._ticks: OrderedDict[str, int] = OrderedDict()  # observation_id -> tick, for diagnostics
        self._full_history_logged = False

    def submit_observation(self, features: Mapping[str, np.ndarray], capture_time: float | None = None) -> None:
        """LeRobot's submit_observation (control thread, every tick) with this tick's history features added."""
        if self.history is None:
            return super().submit_observation(features, capture_time)
        if self.history.camera not in features:
            raise KeyError(f"history camera {self.history.camera!r} missing from the observation "
                           f"(keys: {sorted(features)})")
        wire, tick = self.history.observe(features[self.history.camera])
        super().submit_observation({**features, **wire}, capture_time)
        with self._lock:
            snapshot = self._observation
        if snapshot is not None:
            self._ticks[snapshot.observation_id] = tick
            while len(self._ticks) > 512:
                self._ticks.popitem(last=False)
        if not self._full_history_logged and tick >= max(self.history.offsets):
            self._full_history_logged = True
            self._event("temporalflow_history", tick=tick)
            logger.info("temporalflow remote history: tick %d is the first with full history (reads ticks %s)",
                        tick, [tick - rho for rho in self.history.offsets])

    def tick_of(self, observation_id: str) -> int | None:
        """The episode tick of a submitted observation (ActionChunk.provenance.observation_id), if recent."""
        return self._ticks.get(observation_id)

    def reset(self) -> None:
        """New episode: forget the history, then LeRobot's reset (invalidate motion, reset the server policy)."""
        if self.history is not None:
            self.history.clear()
        self._full_history_logged = False
        super().reset()


def connect_engine(config: TemporalFlowRemoteConfig, *, features: tuple[FeatureSpec, ...],
                   action_feature: FeatureSpec, action_interval: float, task: str = "") -> TemporalFlowRemoteEngine:
    """For control loops outside lerobot-rollout: connect, admit the robot's own contract (``features`` without
    the history ones; the history features are built from the history camera's spec) and build the engine.
    Then ``start()``, ``resume()`` and per tick ``submit_observation`` / ``dispatch_allowed`` / ``get_action``."""
    client = TemporalFlowRemoteClient.connect(config)
    try:
        client.admit(features=tuple(features), action_feature=action_feature, semantics=config.semantics,
                     action_interval=action_interval, mode=config.mode)
        return TemporalFlowRemoteEngine(client, config, task=task)
    except BaseException:
        client.close()
        raise


# The one hook into lerobot-rollout -----------------------------------------------------------------------------
# build_remote_rollout_context (lerobot/rollout/context.py) calls its module-level names `RemoteClient.connect(config)`
# and `RemoteInferenceEngine(client=..., config=..., ...)`. They are replaced by dispatchers that pick our classes
# for a TemporalFlowRemoteConfig only, so --inference.type=remote keeps LeRobot's classes unchanged.
class _RolloutRemoteClient:
    @staticmethod
    def connect(config: RemoteInferenceConfig) -> RemoteClient:
        cls = TemporalFlowRemoteClient if isinstance(config, TemporalFlowRemoteConfig) else RemoteClient
        return cls.connect(config)


def _rollout_remote_engine(*args, **kwargs) -> RemoteInferenceEngine:
    config = kwargs.get("config", args[1] if len(args) > 1 else None)
    cls = TemporalFlowRemoteEngine if isinstance(config, TemporalFlowRemoteConfig) else RemoteInferenceEngine
    return cls(*args, **kwargs)


def install_rollout_hook() -> None:
    """Idempotent; done when a TemporalFlowRemoteConfig is built (lerobot.rollout is not imported before)."""
    from .. import lerobot_glue

    lerobot_glue.substitute("lerobot.rollout.context", "RemoteClient", lambda upstream: _RolloutRemoteClient)
    lerobot_glue.substitute("lerobot.rollout.context", "RemoteInferenceEngine",
                            lambda upstream: _rollout_remote_engine)
