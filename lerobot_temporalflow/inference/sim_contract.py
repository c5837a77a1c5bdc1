"""The serving contract of a LeRobot simulator robot (``lerobot-rollout --robot.type=sim --robot.env.type=<env>``).

``lerobot-temporalflow-serve`` (as ``lerobot-policy-server``) needs ``--semantics``, ``--features``,
``--action_feature`` and ``--execution.action_fps`` equal, field for field, to what the robot declares; the rollout
refuses any difference before motion. For a simulator that declaration is ``SimRobot.descriptor``, so the flags are
read from it rather than written by hand:

    lerobot-temporalflow-serve --deployment=tf --model.repo_or_path=<checkpoint> --model.device=cpu \\
      $(python -m lerobot_temporalflow.inference.sim_contract so101_pickplace)

prints one flag per line (compact JSON, no spaces: safe to splice unquoted).
"""

from __future__ import annotations

import argparse
import json
from dataclasses import asdict


def _spec_json(spec) -> str:
    return json.dumps({k: list(v) if isinstance(v, tuple) else v for k, v in asdict(spec).items()},
                      separators=(",", ":"))


def serve_flags(env_type: str) -> list[str]:
    """The server flags that match ``--robot.type=sim --robot.env.type=env_type`` (the env's defaults)."""
    import lerobot_policy_temporalflow  # noqa: F401  registers this plugin's env types
    from lerobot.envs.configs import EnvConfig
    from lerobot.robots.sim_robot import SimRobot
    from lerobot.robots.sim_robot.config_sim_robot import SimRobotConfig

    robot = SimRobot(SimRobotConfig(env=EnvConfig.get_choice_class(env_type)()))
    try:
        d = robot.descriptor
        return [f"--semantics={d.semantics}", "--features=[" + ",".join(map(_spec_json, d.features)) + "]",
                f"--action_feature={_spec_json(d.action_feature)}", f"--execution.action_fps={d.fps:g}"]
    finally:
        robot._env.close()  # built in SimRobot.__init__; disconnect() needs a connect() first


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="python -m lerobot_temporalflow.inference.sim_contract",
                                description=__doc__.split("\n\n")[0])
    p.add_argument("env_type", help="the --robot.env.type of the rollout, e.g. so101_pickplace")
    print("\n".join(serve_flags(p.parse_args(argv).env_type)))


if __name__ == "__main__":
    main()
