"""``lerobot-temporalflow-serve``: LeRobot 0.7's ``lerobot-policy-server`` for temporalflow checkpoints.

The flags are LeRobot's ``ServerConfig`` (``--deployment``, ``--model.*``, ``--execution.*``, ``--zenoh.*``,
``--semantics``, ``--features``, ``--action_feature``, ...) and the serving path is LeRobot's own
(``lerobot.scripts.lerobot_policy_server.serve``: ``load_deployment`` -> ``PolicyRunner`` -> ``SessionWorker`` ->
``PolicyServer`` over Zenoh with the typed msgpack codec). Two things differ:

1. For a checkpoint whose config is temporalflow with history, the history features of the wire contract
   (inference/history_wire.py: ``<camera>.history.<rho>`` frames + ``<camera>.history_is_pad``) are appended to
   ``--features``, built from the served history-camera feature. A robot then has to send them: LeRobot's
   ``--inference.type=remote`` is refused at admission (feature names differ), ``--inference.type=temporalflow_remote``
   (inference/remote_client.py) sends them. Any other checkpoint is served exactly as ``lerobot-policy-server``
   would serve it.
2. With no ``--zenoh.*`` endpoint at all (LeRobot's server then refuses to start), the server listens on
   ``tcp/127.0.0.1:7447`` only: reachable from this machine, not from the network.
3. ``--tls.certificate/--tls.private_key/--tls.ca`` (inference/tls.py; ``lerobot-temporalflow-certs`` makes the
   files) serve on ``tls/`` endpoints with mutual TLS, merged into ``--zenoh.config_file`` when one is given. A
   non-loopback endpoint without mutual TLS is refused unless ``--insecure`` (tls.check_endpoints).

Nothing executable travels: the transport is LeRobot's (msgpack with size limits, no pickle).
"""

import logging
import sys
from collections.abc import Callable
from dataclasses import dataclass, field, fields, replace
from typing import cast

from lerobot.configs import parser
from lerobot.remote_inference import ServerConfig

from .history_wire import history_feature_specs
from .tls import TLSConfig, check_endpoints, file_tls, tls_setup_cause, write_zenoh_config

logger = logging.getLogger(__name__)

DEFAULT_LISTEN_ENDPOINT = "tcp/127.0.0.1:7447"
DEFAULT_TLS_LISTEN_ENDPOINT = "tls/127.0.0.1:7447"


@dataclass
class TemporalFlowServerConfig(ServerConfig):
    """LeRobot's ServerConfig with a localhost listen when no endpoint is given, plus TLS (``--tls.*``) and the
    explicit ``--insecure`` that a non-loopback endpoint without mutual TLS needs."""

    tls: TLSConfig = field(default_factory=TLSConfig)
    # nargs="?": a bare `--insecure` (as the messages and docs spell it) means true; `--insecure=false` still parses
    insecure: bool = field(default=False, metadata={"custom_args": {"nargs": "?", "const": "true"}})

    def __post_init__(self) -> None:
        if not self.zenoh.connect_endpoints and not self.zenoh.listen_endpoints:
            self.zenoh.listen_endpoints = [DEFAULT_TLS_LISTEN_ENDPOINT if self.tls.enabled else DEFAULT_LISTEN_ENDPOINT]
        super().__post_init__()
        self.tls.check("server", "--tls")


def secure_transport(cfg: TemporalFlowServerConfig) -> TemporalFlowServerConfig:
    """``cfg`` with the TLS flags written into the Zenoh config file LeRobot's transport loads, after the exposure
    rule (tls.check_endpoints) has passed on the merged settings (flags and ``--zenoh.config_file`` alike)."""
    config_file = cfg.zenoh.config_file
    if cfg.tls.enabled:
        config_file = write_zenoh_config(cfg.tls.zenoh_settings("server"), cfg.zenoh.config_file,
                                         "--zenoh.config_file")
    check_endpoints(cfg.zenoh.listen_endpoints, cfg.zenoh.connect_endpoints, file_tls(config_file), cfg.insecure)
    if cfg.insecure:
        logger.warning("lerobot-temporalflow-serve: --insecure: endpoints %s are served as given, without the "
                       "mutual-TLS requirement", cfg.zenoh.listen_endpoints + cfg.zenoh.connect_endpoints)
    return replace(cfg, zenoh=replace(cfg.zenoh, config_file=config_file))


def as_server_config(cfg: ServerConfig) -> ServerConfig:
    """The same settings as a plain ServerConfig (LeRobot's ``serve`` takes exactly that type)."""
    return ServerConfig(**{f.name: getattr(cfg, f.name) for f in fields(ServerConfig)})


def declare_history_features(cfg: ServerConfig) -> ServerConfig:
    """``cfg`` with the history features appended for a temporalflow checkpoint with history, else ``cfg``.

    Features already declared must equal the ones built from the camera (same shape/dtype/kind)."""
    from lerobot.configs import PreTrainedConfig

    from ..configuration_temporalflow import TemporalFlowConfig

    policy_cfg = PreTrainedConfig.from_pretrained(
        cfg.model.repo_or_path, revision=cfg.model.revision, trust_remote_code=cfg.model.trust_remote_code
    )
    if isinstance(policy_cfg, TemporalFlowConfig):
        # LeRobot's admission holds the robot's --fps to execution.action_fps, so this covers the robot too
        policy_cfg.check_control_rate(cfg.execution.action_fps, "the deployment (execution.action_fps)")
    if not isinstance(policy_cfg, TemporalFlowConfig) or not policy_cfg.uses_history:
        logger.info("Checkpoint type=%s history_mode=%s: serving the declared features unchanged",
                    policy_cfg.type, getattr(policy_cfg, "history_mode", None))
        return cfg
    camera = policy_cfg.history_camera
    served = {feature.name: feature for feature in cfg.features}
    if camera is None:  # not resolved in the saved config: the policy picks its first camera (validate_features)
        visual = [k for k, ft in policy_cfg.input_features.items() if ft.type.name == "VISUAL"]
        camera = policy_cfg.resolve_history_camera(visual, "the checkpoint's input_features")
    if camera not in served:
        raise ValueError(
            f"temporalflow checkpoint {cfg.model.repo_or_path}: its history camera {camera!r} is not among the "
            f"served --features {sorted(served)}. Declare it (an rgb HWC uint8 feature named as in the checkpoint): "
            "its history frames are built from that declaration."
        )
    specs = history_feature_specs(served[camera], policy_cfg.history_frame_offsets)
    added = []
    for spec in specs:
        declared = served.get(spec.name)
        if declared is None:
            added.append(spec)
        elif (declared.kind, declared.shape, declared.dtype) != (spec.kind, spec.shape, spec.dtype):
            raise ValueError(f"--features declares {declared}, but the history contract needs {spec}")
    if added:
        logger.info("temporalflow history_mode=%s: serving history features %s (camera %s at t-%s)",
                    policy_cfg.history_mode, [s.name for s in added], camera,
                    " and t-".join(map(str, policy_cfg.history_frame_offsets)))
    return replace(cfg, features=[*cfg.features, *added])


@parser.wrap()
def serve(cfg: TemporalFlowServerConfig) -> None:
    """Serve the deployment until terminated, through LeRobot's own serve path."""
    from lerobot.scripts import lerobot_policy_server
    from lerobot.utils.utils import init_logging

    init_logging(console_level=cfg.log_level)  # LeRobot's serve() re-initializes it the same way
    cfg = secure_transport(cfg)
    logger.info("lerobot-temporalflow-serve: zenoh mode=%s listen=%s connect=%s tls=%s", cfg.zenoh.mode,
                cfg.zenoh.listen_endpoints, cfg.zenoh.connect_endpoints,
                ("mutual" if cfg.tls.mutual else "server-only") if cfg.tls.enabled else "off")
    lerobot_policy_server.serve(declare_history_features(as_server_config(cfg)))


def main() -> None:
    """Register installed plugins (as lerobot-policy-server does) and parse the CLI."""
    from lerobot.utils.import_utils import register_third_party_plugins

    register_third_party_plugins()
    try:
        cast(Callable[[], None], serve)()
    except Exception as e:  # a TLS file or the exposure rule: one line, before any socket opens
        cause = tls_setup_cause(e)
        if cause is None:
            raise
        sys.exit(f"lerobot-temporalflow-serve: error: {cause}")


if __name__ == "__main__":
    main()
