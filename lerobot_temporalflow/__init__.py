"""lerobot-temporalflow: TemporalFlow-VLA as a LeRobot plugin.

The top-level names (``TemporalFlowConfig``, ``TemporalFlowPolicy``, ``make_temporalflow_pre_post_processors``)
load on first use and register the plugin with LeRobot (``plugin.register``: policy, env and inference types,
dataset hooks). Importing a submodule alone (``lerobot_temporalflow.data.label_cli``) does not import LeRobot's
policies: the labelling tools start in a few seconds.
"""

from .plugin import register

__version__ = "0.1.0"
__all__ = ["TemporalFlowConfig", "TemporalFlowPolicy", "make_temporalflow_pre_post_processors", "register",
           "__version__"]

_LAZY = {
    "TemporalFlowConfig": "configuration_temporalflow",
    "TemporalFlowPolicy": "modeling_temporalflow",
    "make_temporalflow_pre_post_processors": "processor_temporalflow",
}


def __getattr__(name):  # PEP 562: the heavy names on first use, registered with LeRobot
    if name in _LAZY:
        import importlib

        register()
        value = getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
