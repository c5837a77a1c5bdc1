import os

# one BLAS/OpenMP thread: the 2-core CI box is shared, and threaded BLAS on small matmuls is 10-25x slower under
# contention (notes/flow-label-rendering §6)
for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_v, "1")
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])
