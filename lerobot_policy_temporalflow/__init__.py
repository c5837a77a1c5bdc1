"""Discovery shim: LeRobot auto-imports installed distributions named ``lerobot_policy_*``
(lerobot/utils/import_utils.py, ``register_third_party_plugins``); importing this registers ``temporalflow``."""

from lerobot_temporalflow import register

register()
