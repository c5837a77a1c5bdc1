"""Build hook (the rest is pyproject.toml): the top-level configs/ ships inside the wheel as lerobot_temporalflow/configs.

Copied by build_py, not mapped with [tool.setuptools.package-dir]: a mapping makes setuptools serve an editable install
through a meta-path finder, which prints "Please be careful with folders in your working directory ..." on every
`make venv`; without one the editable install is a plain .pth to this checkout, whose shipped_configs.py reads the
top-level configs/ (lerobot_temporalflow/shipped_configs.py). tests/data/test_shipped_configs.py builds and installs
both and checks where every config resolves.
"""

from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py

CONFIGS = Path(__file__).resolve().parent / "configs"
CONFIG_GLOBS = ("embodiments/*.yaml", "train/*.yaml", "train/*.md")  # every file under configs/ (the test checks)


class BuildPyWithConfigs(build_py):
    def run(self):
        super().run()
        dest = Path(self.build_lib) / "lerobot_temporalflow" / "configs"
        for f in sorted(p for g in CONFIG_GLOBS for p in CONFIGS.glob(g)):
            self.mkpath(str(dest / f.parent.relative_to(CONFIGS)))
            self.copy_file(str(f), str(dest / f.relative_to(CONFIGS)))


setup(cmdclass={"build_py": BuildPyWithConfigs})
