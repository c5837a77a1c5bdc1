"""lerobot-eval's policy construction checks the control rate against the rate the history was trained at.

LeRobot builds the policy for an env with ``make_policy(cfg, env_cfg=...)`` (lerobot_eval.eval_main) and never
tells the policy the env's rate. A temporalflow policy counts its history offsets in control ticks
(``TemporalFlowConfig.history_fps``), so an env stepping at another rate would read other past frames with no error.
The wrapper calls ``check_control_rate(env_cfg.fps)`` first; every other policy and call passes through untouched.
Installed once, when the plugin is imported (``plugin.register``), on ``lerobot.policies.factory``, the
``lerobot.policies`` re-export and an already imported ``lerobot.scripts.lerobot_eval`` (its ``from ... import``
bound the name before plugins load).
"""

from __future__ import annotations

import functools
import sys


def install() -> None:
    import lerobot.policies as lerobot_policies
    import lerobot.policies.factory as policy_factory

    if getattr(policy_factory, "_temporalflow_hooks", False):
        return
    original = policy_factory.make_policy

    @functools.wraps(original)
    def make_policy(cfg, *args, **kwargs):
        from .configuration_temporalflow import TemporalFlowConfig

        env_cfg = kwargs.get("env_cfg")
        if isinstance(cfg, TemporalFlowConfig) and env_cfg is not None and getattr(env_cfg, "fps", None):
            cfg.check_control_rate(env_cfg.fps, f"--env.type={env_cfg.type} (env fps)")
        return original(cfg, *args, **kwargs)

    policy_factory.make_policy = make_policy
    lerobot_policies.make_policy = make_policy
    eval_script = sys.modules.get("lerobot.scripts.lerobot_eval")
    if eval_script is not None and getattr(eval_script, "make_policy", None) is original:
        eval_script.make_policy = make_policy
    policy_factory._temporalflow_hooks = True
