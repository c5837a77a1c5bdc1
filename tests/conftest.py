import os
import sys

# one BLAS/OpenMP thread: the 2-core CI box is shared, and threaded BLAS on small matmuls only contends for its cores
for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_v, "1")
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])
# LIBERO writes ~/.libero/config.yaml on first import unless this is set: keep it in the venv (sim/libero.py's default).
os.environ.setdefault("LIBERO_CONFIG_PATH", os.path.join(sys.prefix, "etc", "libero"))
# Offline by construction: nothing here may reach a model/dataset hub.
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")
os.environ.setdefault("WANDB_MODE", "disabled")

import pytest  # noqa: E402


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory):
    """2 episodes x 24 frames, a non-square head camera, a wrist camera, synthetic flow labels as features
    (tests/policy/tiny.py); shared by the policy and inference tests."""
    from tests.policy.tiny import make_dataset

    return make_dataset(tmp_path_factory.mktemp("ds") / "tiny")
