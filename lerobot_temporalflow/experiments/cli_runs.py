"""Running LeRobot's CLIs (`lerobot-train`, `lerobot-eval`) from the simulator experiments: the tiny preset's
`lerobot-train` argv, the subprocess environment, a logged run, lerobot-train's loss lines, and the success interval
the reports print."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

VENV_BIN = Path(sys.executable).parent


def dataset_prompt_budget(dataset_root: Path) -> int:
    """The tiny preset's tokenizer_max_length for a local dataset: its longest task with pi0.5's longest state
    string, in the char tokenizer, rounded up to a multiple of 8 (tokenization.prompt_budget)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    from lerobot_temporalflow.tokenization import prompt_budget

    dataset_root = Path(dataset_root).resolve()
    meta = LeRobotDatasetMetadata(f"local/{dataset_root.name}", root=dataset_root)
    return prompt_budget(list(meta.tasks.index), int(meta.features["observation.state"]["shape"][0]))


def tiny_train_argv(dataset_root: Path, out_dir: Path, *, steps: int, batch_size: int = 8, seed: int = 0,
                    extra: list[str] = ()) -> list[str]:
    """`lerobot-train` of the tiny temporalflow preset on a local dataset, CPU, 16-step chunks, one checkpoint at the
    end. The prompt budget holds the dataset's every task and state (dataset_prompt_budget): the state is part of
    pi0.5's prompt, and a shorter budget would cut it silently. ``extra`` flags come last and win."""
    from lerobot_temporalflow.video_backend import choose_video_backend

    dataset_root, out_dir = Path(dataset_root).resolve(), Path(out_dir).resolve()
    return [
        str(VENV_BIN / "lerobot-train"), "--policy.type=temporalflow", "--policy.model_size=tiny",
        f"--dataset.repo_id=local/{dataset_root.name}", f"--dataset.root={dataset_root}", "--policy.device=cpu",
        "--policy.push_to_hub=false", "--policy.chunk_size=16", "--policy.n_action_steps=16",
        f"--policy.tokenizer_max_length={dataset_prompt_budget(dataset_root)}", f"--steps={steps}",
        f"--batch_size={batch_size}", "--num_workers=0", f"--save_freq={steps}",
        f"--log_freq={max(1, min(25, steps // 4))}", "--env_eval_freq=0", "--trackio.enable=false", f"--seed={seed}",
        f"--output_dir={out_dir}", f"--job_name={out_dir.name}", f"--dataset.video_backend={choose_video_backend()}",
        *extra,
    ]


def subprocess_env() -> dict:
    env = dict(os.environ, HF_HUB_OFFLINE="1", HF_DATASETS_OFFLINE="1", WANDB_MODE="disabled",
               MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"), PYOPENGL_PLATFORM=os.environ.get("MUJOCO_GL", "egl"))
    for v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        env.setdefault(v, "1")  # shared 2-core box: threaded BLAS on tiny matmuls is slower under contention
    return env


def run_logged(cmd: list[str], log: Path, timeout: float | None = None, env: dict | None = None) -> float:
    """Run `cmd` with stdout+stderr to `log` (env: default subprocess_env()); wall seconds, or an error quoting the
    log's tail."""
    log.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    with open(log, "w") as f:
        res = subprocess.run(cmd, env=env if env is not None else subprocess_env(), stdout=f,
                             stderr=subprocess.STDOUT, timeout=timeout)
    if res.returncode != 0:
        tail = log.read_text()[-3000:]
        raise RuntimeError(f"{cmd[0]} failed (rc={res.returncode}); log {log}:\n{tail}")
    return time.perf_counter() - t0


def parse_train_losses(log: Path) -> list[dict]:
    """lerobot-train's periodic log lines `step:… loss:… action_loss:…` as dicts (first and last matter)."""
    rows = []
    for line in Path(log).read_text().splitlines():
        if "loss:" not in line or "step:" not in line:
            continue
        row = {}
        for k, v in re.findall(r"(\w+):([-+0-9.eE]+[KMB]?)", line[line.index("step:"):]):
            mult = {"K": 1e3, "M": 1e6, "B": 1e9}.get(v[-1], 1)
            try:
                row[k] = float(v.rstrip("KMB")) * mult
            except ValueError:
                pass
        rows.append(row)
    return rows


def finished_result(path: Path, settings: dict, name: str) -> dict | None:
    """A stopped runner going on: the record at ``path`` when it was measured with exactly ``settings`` (its
    ``"settings"`` entry), else None, so the caller measures again. Says which, under ``name``."""
    if not path.is_file():
        return None
    kept = json.loads(path.read_text())
    if kept.get("settings") == settings:
        print(f"{name}: finished with these settings, kept ({path})", flush=True)
        return kept
    print(f"{name}: {path} was measured with {kept.get('settings')}, not {settings}: measuring again", flush=True)
    return None
