"""Writes a tiny temporalflow checkpoint and what it computes, for tests/policy/test_reference_checkpoint.py.

    python tests/policy/make_reference_checkpoint.py tests/fixtures/reference_checkpoint

The kept copy under tests/fixtures/ was made by the code *before* the static sequence plan and the dataset-side label
join (commit 96548e4): a refactor that changes what a saved checkpoint computes fails that test. Rerunning this script
on later code makes a new reference, so only do that for a deliberate change of the numbers, and say so.
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
from pathlib import Path

import torch
from safetensors.torch import save_file

TASK_KEY = "task"


def fixed_draws(batch_size: int, chunk: int, action_dim: int):
    generator = torch.Generator().manual_seed(7)
    return (torch.randn(batch_size, chunk, action_dim, generator=generator),
            torch.rand(batch_size, generator=generator))


def main(out: Path) -> None:
    from tests.policy.tiny import make_dataset, make_policy_and_processors, training_batch

    with tempfile.TemporaryDirectory() as tmp:
        dataset = make_dataset(Path(tmp) / "tiny")
        policy, pre, post = make_policy_and_processors(dataset.meta, seed=3)
        raw = training_batch(dataset, policy.config, indices=(3, 20, 30))
    tensors = {k: v.contiguous() for k, v in raw.items() if isinstance(v, torch.Tensor)}
    strings = {k: list(v) for k, v in raw.items() if isinstance(v, list) and all(isinstance(x, str) for x in v)}
    batch = pre(dict(raw))
    noise, time = fixed_draws(len(strings[TASK_KEY]), policy.config.chunk_size, policy.config.max_action_dim)
    policy.train()
    losses = policy.losses(batch, noise=noise, time=time)
    policy.eval()
    with torch.no_grad():
        chunk = policy.predict_action_chunk(batch, noise=noise)
    out.mkdir(parents=True, exist_ok=True)
    policy.save_pretrained(out)
    pre.save_pretrained(out)
    post.save_pretrained(out)
    save_file(tensors, str(out / "batch.safetensors"))
    reference = {"action_per_sample": losses.action_per_sample.detach(), "chunk": chunk.contiguous()}
    reference.update({f"flow_{rho}": term.loss.detach() for rho, term in losses.flow.items()})
    reference.update({f"predicted_flow_{rho}": flow.detach() for rho, flow in losses.predicted_flow.items()})
    save_file(reference, str(out / "reference.safetensors"))
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                            cwd=Path(__import__("lerobot_temporalflow").__file__).parent).stdout.strip()
    (out / "reference.json").write_text(json.dumps(
        {"strings": strings, "made_by_commit": commit, "cpu": machine()}, indent=1))


def machine() -> dict:
    """What decides the float summation order on a CPU: the vector width torch dispatches to and the thread count."""
    return {"capability": torch.backends.cpu.get_cpu_capability(), "threads": torch.get_num_threads()}


if __name__ == "__main__":
    main(Path(sys.argv[1]))
