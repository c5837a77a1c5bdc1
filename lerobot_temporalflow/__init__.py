"""lerobot-temporalflow: TemporalFlow-VLA as a LeRobot plugin.

Importing this package registers the ``temporalflow`` policy type (``--policy.type=temporalflow``) and installs the
dataset hooks that load the history camera at its offsets (see ``dataset_hooks``).
"""

from . import dataset_hooks
from .configuration_temporalflow import TemporalFlowConfig
from .modeling_temporalflow import TemporalFlowPolicy
from .processor_temporalflow import make_temporalflow_pre_post_processors
from .sim import fake_env  # noqa: F401  registers --env.type=temporalflow_toy (CI's fast env for lerobot-eval)

dataset_hooks.install()

__version__ = "0.1.0"
__all__ = ["TemporalFlowConfig", "TemporalFlowPolicy", "make_temporalflow_pre_post_processors", "__version__"]
