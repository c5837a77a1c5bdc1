"""Registration with LeRobot: the ``temporalflow`` policy type (``--policy.type=temporalflow``), the env types
``temporalflow_toy``, ``so101_pickplace`` and ``so101_sweep``, the rollout inference type ``temporalflow_remote``, the dataset hooks
that load the history camera at its offsets (``dataset_hooks``), config errors as one CLI line (``cli_errors``) and
the one-line torchcodec warning (``video_backend``).

LeRobot's CLIs run it through the ``lerobot_policy_temporalflow`` distribution they discover; Python code gets it
from ``import lerobot_policy_temporalflow``, ``lerobot_temporalflow.register()`` or any of the package's top-level
names (``from lerobot_temporalflow import TemporalFlowConfig``). It is not run by importing the package itself:
importing LeRobot's policies and datasets takes ~20 s of CPU, which the labelling and check CLIs (pure NumPy,
numba and pytorch-kinematics) do not need.
"""

from __future__ import annotations

_registered = False


def register() -> None:
    """Idempotent: import the modules whose decorators register with LeRobot, then install the hooks."""
    global _registered
    if _registered:
        return
    from . import configuration_temporalflow, dataset_hooks, modeling_temporalflow, processor_temporalflow  # noqa: F401
    from . import video_backend
    # --inference.type=temporalflow_remote for lerobot-rollout (robot side of remote serving with history).
    from .inference import remote_client  # noqa: F401
    # Env types for lerobot-eval: temporalflow_toy (CI's fast env) and so101_pickplace (SO-101 with a visible goal;
    # its simulator package is imported only when the env is built).
    from .sim import fake_env, so101_env, so101_sweep  # noqa: F401

    dataset_hooks.install()
    from . import cli_errors, eval_hooks

    cli_errors.install()  # lerobot-train / lerobot-eval: a config check is the last line the user sees

    eval_hooks.install()  # lerobot-eval: the env's rate must be the rate the history was trained at
    from . import model_card

    model_card.install()  # the hub card names the paper, the plugin to install, the history and flow supervision
    video_backend.install_log_filter()  # LeRobot's torchcodec fallback warning: one line
    _registered = True
