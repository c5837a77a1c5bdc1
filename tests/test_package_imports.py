"""What importing the package does: the labelling tools do not load LeRobot's policies and datasets (~20 s of CPU
per CLI start); the top-level names register the plugin with LeRobot on first use."""

import subprocess
import sys


def _run(code: str) -> str:
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-3000:]
    return res.stdout.strip()


def test_labelling_and_check_clis_do_not_import_lerobot_policies_or_datasets():
    out = _run("import sys\n"
               "import lerobot_temporalflow.data.label_cli, lerobot_temporalflow.data.calibration_check\n"
               "import lerobot_temporalflow.data.labelling, lerobot_temporalflow.data.scenes\n"
               "print(sorted(m for m in sys.modules if m.startswith(('lerobot.policies', 'lerobot.datasets', "
               "'transformers'))))")
    assert out == "[]"


def test_top_level_names_register_the_plugin_on_first_use():
    out = _run("from lerobot.configs.policies import PreTrainedConfig\n"
               "import lerobot_temporalflow\n"
               "before = 'temporalflow' in PreTrainedConfig.get_known_choices()\n"
               "cfg = lerobot_temporalflow.TemporalFlowConfig\n"
               "from lerobot.envs.configs import EnvConfig\n"
               "print(before, 'temporalflow' in PreTrainedConfig.get_known_choices(), cfg.__name__,\n"
               "      'temporalflow_toy' in EnvConfig.get_known_choices())")
    assert out == "False True TemporalFlowConfig True"
