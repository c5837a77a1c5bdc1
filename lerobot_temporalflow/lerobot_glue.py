"""Every LeRobot (and transformers) name the plugin replaces, in one table, and the one way it replaces them.

LeRobot 0.7 gives a plugin registries for its policy, env, processor and inference types, and nothing more: there is
no hook where a policy shapes the dataset ``lerobot-train`` builds, adds a check to ``lerobot-eval``, writes a section
of the hub card or brings its own rollout client. For those few jobs the plugin replaces a module-level name with a
wrapper that calls the upstream object and changes nothing for any other policy. Where a module has already bound the
same object under the same name (a package re-export, a script's ``from ... import``), the binding there is replaced
too, or a caller that imported the name first would bypass the hook.

The table (upstream symbol -> the plugin module that replaces it: why):

- ``draccus.parse`` -> cli_errors: draccus drops a config check's message; make it the last line the CLI prints
- ``lerobot.policies.factory.make_policy`` (+ ``lerobot.policies``, ``lerobot.scripts.lerobot_eval``) -> eval_hooks:
  lerobot-eval never tells the policy the env's rate; check it against ``history_fps``
- ``lerobot.datasets.factory.resolve_delta_timestamps`` (+ ``lerobot.datasets``) -> dataset_hooks: the history camera
  at t-15 / t-8, every other key as pi0.5 loads it
- ``lerobot.datasets.factory.make_dataset`` (+ ``lerobot.datasets``) -> dataset_hooks: image transforms and the
  prompt budget checked, the flow labels joined
- ``lerobot.datasets.factory.make_train_eval_datasets`` (+ ``lerobot.datasets``, ``lerobot.scripts.lerobot_train``)
  -> dataset_hooks: the same for a train / eval split
- ``lerobot.common.train_utils.generate_model_card`` -> model_card: the card names the paper, the plugin to install,
  the history and the flow supervision
- ``lerobot.rollout.context.RemoteClient`` and ``RemoteInferenceEngine`` -> inference.remote_client:
  ``--inference.type=temporalflow_remote`` gets the client and engine that send the history
- ``lerobot.policies.pi05.modeling_pi05.get_gemma_config``, ``PaliGemmaForConditionalGenerationWithPiGemma``,
  ``PiGemmaForCausalLM``, only while one model is built -> backbone.sized_pi05: PI05Pytorch always builds the 3B
  backbone; the tiny / small sizes for CPU
- ``config._attn_implementation`` of the VLM and of the expert, per pass -> temporal_model (``use_attention_kernel``):
  pi05 sets "eager" before each pass; ours is the plan-aware kernel (temporal/attention_kernels.py)

``SUBSTITUTIONS`` holds the table's rows with the upstream parameters each wrapper was written against, for the
LeRobot version in ``TESTED_LEROBOT``; tests/test_lerobot_glue.py checks that every upstream symbol still has them, so a
LeRobot upgrade that changes one fails there instead of deep inside a training run.
"""

from __future__ import annotations

import contextlib
import importlib
import inspect
import sys
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass

TESTED_LEROBOT = "0.7.1"


@dataclass(frozen=True)
class Substitution:
    module: str
    name: str
    parameters: str  # the upstream parameters (names and defaults) the wrapper was written against
    by: str  # the plugin module whose wrapper replaces it
    why: str
    reexported_by: tuple[str, ...] = ()  # packages that re-export the object under the same name (imported)
    bound_by_scripts: tuple[str, ...] = ()  # scripts that may have bound it already (only where already imported)
    temporary: bool = False  # replaced only inside a context manager (``substituted``)

    @property
    def key(self) -> str:
        return f"{self.module}.{self.name}"


SUBSTITUTIONS: tuple[Substitution, ...] = (
    Substitution("draccus", "parse",
                 "config_class, config_path=None, args=None, prog=None, exit_on_error=True, preferred_help='inline'",
                 "cli_errors", "a TemporalFlowConfig check is the last line lerobot-train / lerobot-eval print"),
    Substitution("lerobot.policies.factory", "make_policy",
                 "cfg, ds_meta=None, env_cfg=None, rename_map=None, defer_weight_load=False, pretrained_path=None",
                 "eval_hooks", "lerobot-eval: the env's rate must be the rate the history was trained at",
                 reexported_by=("lerobot.policies",), bound_by_scripts=("lerobot.scripts.lerobot_eval",)),
    Substitution("lerobot.datasets.factory", "resolve_delta_timestamps", "cfg, ds_meta, rename_map=None",
                 "dataset_hooks", "the history camera at its offsets", reexported_by=("lerobot.datasets",)),
    Substitution("lerobot.datasets.factory", "make_dataset", "cfg", "dataset_hooks",
                 "image transforms and prompt budget checked, flow labels joined", reexported_by=("lerobot.datasets",)),
    Substitution("lerobot.datasets.factory", "make_train_eval_datasets", "cfg", "dataset_hooks",
                 "the same for a train / eval split", reexported_by=("lerobot.datasets",),
                 bound_by_scripts=("lerobot.scripts.lerobot_train",)),
    Substitution("lerobot.common.train_utils", "generate_model_card", "model_cfg, cfg=None, dataset_meta=None",
                 "model_card", "the TemporalFlow-VLA section of the hub card"),
    Substitution("lerobot.rollout.context", "RemoteClient", "transport, config, descriptor", "inference.remote_client",
                 "lerobot-rollout connects our client for a TemporalFlowRemoteConfig (RemoteClient.connect)"),
    Substitution("lerobot.rollout.context", "RemoteInferenceEngine",
                 "client, config, dataset_features=None, rename_map=None, robot_wrapper=None, task='', "
                 "shutdown_event=None", "inference.remote_client",
                 "lerobot-rollout builds our engine for a TemporalFlowRemoteConfig"),
    Substitution("lerobot.policies.pi05.modeling_pi05", "get_gemma_config", "variant", "backbone",
                 "tiny / small text sizes by variant name", temporary=True),
    Substitution("lerobot.policies.pi05.modeling_pi05", "PaliGemmaForConditionalGenerationWithPiGemma", "config",
                 "backbone", "tiny / small vocabulary and SigLIP sizes", temporary=True),
    Substitution("lerobot.policies.pi05.modeling_pi05", "PiGemmaForCausalLM", "config, **kwargs", "backbone",
                 "the expert's vocabulary at tiny / small", temporary=True),
)
_BY_KEY = {s.key: s for s in SUBSTITUTIONS}
_ORIGINALS: dict[str, object] = {}  # upstream objects of the permanent substitutions made in this process
_TEMPORARY_LOCK = threading.Lock()  # a temporary substitution is module-global: one holder at a time


def _row(module: str, name: str) -> Substitution:
    try:
        return _BY_KEY[f"{module}.{name}"]
    except KeyError:
        raise KeyError(f"{module}.{name} is not in lerobot_glue.SUBSTITUTIONS: add its row (why, parameters) first")\
            from None


def upstream(module: str, name: str):
    """The upstream object behind a table row, whether or not it has been replaced in this process."""
    row = _row(module, name)
    return _ORIGINALS.get(row.key) or getattr(importlib.import_module(row.module), row.name)


def substitute(module: str, name: str, make_replacement: Callable[[object], object]) -> None:
    """Replace ``module.name`` by ``make_replacement(upstream)`` (idempotent), and rebind it where the same object is
    re-exported or already imported by a script."""
    row = _row(module, name)
    if row.temporary:
        raise ValueError(f"{row.key} is replaced only while a model is built: use lerobot_glue.substituted")
    if row.key in _ORIGINALS:
        return
    owner = importlib.import_module(row.module)
    original = getattr(owner, row.name)
    replacement = make_replacement(original)
    binders = [importlib.import_module(m) for m in row.reexported_by]
    binders += [sys.modules[m] for m in row.bound_by_scripts if m in sys.modules]
    for binder in [owner, *binders]:
        if binder is owner or getattr(binder, row.name, None) is original:
            setattr(binder, row.name, replacement)
    _ORIGINALS[row.key] = original


@contextlib.contextmanager
def substituted(module: str, replacements: dict[str, object]) -> Iterator[None]:
    """Within the block, ``module.<name>`` is ``replacements[name]`` for each (temporary) table row; restored after."""
    rows = [_row(module, name) for name in replacements]
    if not all(row.temporary for row in rows):
        raise ValueError(f"{[r.key for r in rows if not r.temporary]} are permanent substitutions: use substitute")
    owner = importlib.import_module(module)
    with _TEMPORARY_LOCK:
        saved = {name: getattr(owner, name) for name in replacements}
        for name, replacement in replacements.items():
            setattr(owner, name, replacement)
        try:
            yield
        finally:
            for name, original in saved.items():
                setattr(owner, name, original)


def use_attention_kernel(config, kernel_name: str) -> None:
    """Point a transformers module config at our registered attention kernel for the pass about to run.

    pi05 writes ``_attn_implementation = "eager"`` into the VLM's and the expert's configs before each pass
    (modeling_pi05 ``sample_actions`` / ``denoise_step``); the plan-aware kernel registered under ``kernel_name``
    (temporal/attention_kernels.install) computes eager attention when no plan is given, so pi05's passes are unchanged.
    """
    config._attn_implementation = kernel_name  # noqa: SLF001  transformers reads it per forward


def parameters_of(obj) -> str:
    """``obj``'s call parameters as the table writes them: names, ``**kwargs`` and defaults, no annotations (a class:
    its ``__init__`` without self)."""
    signature = inspect.signature(obj)
    parts = []
    for p in signature.parameters.values():
        if p.kind is p.VAR_POSITIONAL:
            parts.append(f"*{p.name}")
        elif p.kind is p.VAR_KEYWORD:
            parts.append(f"**{p.name}")
        elif p.default is p.empty:
            parts.append(p.name)
        else:
            parts.append(f"{p.name}={p.default!r}")
    return ", ".join(parts)
