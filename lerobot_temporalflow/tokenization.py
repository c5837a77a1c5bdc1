"""Tokenizers for the temporalflow processor, and the prompt-budget guard.

The full-size model uses PaliGemma's tokenizer (gated on the hub, exactly as pi05). The small/tiny presets use a
character-level tokenizer built in code, so tests, CI and the quickstart need no download and the vocabulary fits
the tiny embedding table (1024 rows). Its vocabulary is fixed (printable ASCII + newline), so token ids are stable
across machines and versions: a checkpoint trained with it decodes the same prompts anywhere.

pi0.5 writes the discretised state into the prompt after the task (``Pi05PrepareStateTokenizerProcessorStep``:
``Task: <task>, State: <bins>;\nAction: ``), and LeRobot's ``TokenizerProcessorStep`` cuts the prompt at
``tokenizer_max_length`` without a word. A budget that holds the task but not the state trains a policy that never
sees its proprioception. Two checks keep that from happening silently:

- ``check_prompt_budget``: once, before training reads a batch, every task of the dataset with the longest state
  string pi0.5 can write (every dimension in a 3-digit bin) must fit;
- ``TemporalFlowTokenizerStep``: any prompt that the tokenizer actually cut is an error, in training and inference
  (an env's task is only known at its first step). A prompt that fits costs one sum over the attention mask.

A character the vocabulary lacks (the char tokenizer's is printable ASCII) becomes ``<unk>``: two Chinese task texts,
or an en dash and an em dash, give the same tokens. ``check_task_vocabulary`` runs at start-up over the dataset's
tasks: tasks that become identical are an error, other unknown characters one warning naming them.
"""

from __future__ import annotations

import functools
import logging
import math
import string
from dataclasses import dataclass
from typing import Any

import re

import torch
from lerobot.lerobot_types import TransitionKey
from lerobot.policies.pi05.processor_pi05 import Pi05PrepareStateTokenizerProcessorStep
from lerobot.processor import ProcessorStepRegistry, TokenizerProcessorStep
from lerobot.utils.constants import OBS_STATE

from .configuration_temporalflow import CHAR_TOKENIZER

_SPECIALS = ["<pad>", "<unk>", "<bos>", "<eos>"]
_CHARS = [c for c in string.printable if c not in "\t\r\x0b\x0c"]  # 96 chars incl. space and newline


@functools.cache
def build_char_tokenizer():
    from tokenizers import Regex, Tokenizer, models, pre_tokenizers
    from transformers import PreTrainedTokenizerFast

    vocab = {tok: i for i, tok in enumerate(_SPECIALS + _CHARS)}
    tok = Tokenizer(models.WordLevel(vocab=vocab, unk_token="<unk>"))
    tok.pre_tokenizer = pre_tokenizers.Split(Regex("."), behavior="isolated")  # one token per character
    return PreTrainedTokenizerFast(
        tokenizer_object=tok, pad_token="<pad>", unk_token="<unk>", bos_token="<bos>", eos_token="<eos>"
    )


@ProcessorStepRegistry.register(name="temporalflow_tokenizer_processor")
@dataclass
class TemporalFlowTokenizerStep(TokenizerProcessorStep):
    """LeRobot's TokenizerProcessorStep that also resolves the built-in char tokenizer by name (saved as a name, so
    the saved pipeline reloads on any machine)."""

    def __post_init__(self):
        if self.tokenizer is None and self.tokenizer_name == CHAR_TOKENIZER:
            self.input_tokenizer = build_char_tokenizer()
            return
        super().__post_init__()

    def _tokenize_text(self, text: str | list[str]) -> dict[str, torch.Tensor]:
        tokens = super()._tokenize_text(text)
        # Only a row whose every position is a real token can have been cut (the step pads to max_length).
        full = tokens["attention_mask"].sum(-1) >= self.max_length
        if self.truncation and bool(full.any()):
            texts = [text] if isinstance(text, str) else list(text)
            for i in full.nonzero().flatten().tolist():
                needed = prompt_length(self.input_tokenizer, texts[i])
                if needed > self.max_length:
                    raise PromptTooLongError(_too_long_message(texts[i], needed, self.max_length))
        return tokens

    def get_config(self) -> dict[str, Any]:
        config = super().get_config()
        if self.tokenizer is None and self.tokenizer_name is not None:
            config["tokenizer_name"] = self.tokenizer_name
        return config


class TaskVocabularyError(ValueError):
    """Distinct tasks that the tokenizer turns into the same tokens (their differing characters are all <unk>)."""


def unknown_characters(tokenizer, text: str) -> list[str]:
    """The characters of ``text`` that ``tokenizer`` maps to its unknown token (none for byte-fallback tokenizers)."""
    unk = tokenizer.unk_token_id
    if unk is None or unk not in tokenizer(text, add_special_tokens=False)["input_ids"]:
        return []
    return sorted(c for c in set(text) if unk in tokenizer(c, add_special_tokens=False)["input_ids"])


def _describe(chars) -> str:
    return ", ".join(f"{c!r} (U+{ord(c):04X})" for c in chars)


def check_task_vocabulary(config, tasks: list[str], source: str) -> None:
    """Every task's characters are in the tokenizer's vocabulary; otherwise they become <unk>. Distinct tasks that
    then tokenise the same are an error (the policy could not tell them apart), other unknown characters a warning."""
    tokenizer = tokenizer_for(config.tokenizer_name)
    unknown = {t: unknown_characters(tokenizer, t) for t in tasks}
    unknown = {t: chars for t, chars in unknown.items() if chars}
    if not unknown:
        return
    chars = sorted({c for cs in unknown.values() for c in cs})
    by_ids = {}
    for t in tasks:
        by_ids.setdefault(tuple(tokenizer(t, add_special_tokens=False)["input_ids"]), []).append(t)
    same = next((ts for ts in by_ids.values() if len(set(ts)) > 1), None)
    fix = (f"Write the tasks with the characters of tokenizer {config.tokenizer_name!r}"
           + (" (printable ASCII)" if config.tokenizer_name == CHAR_TOKENIZER else "")
           + (", or use --policy.model_size=full (PaliGemma's tokenizer)" if config.model_size != "full" else ""))
    if same is not None:
        raise TaskVocabularyError(
            f"{source}: tasks {sorted(set(same))!r} give the same tokens: their characters {_describe(chars)} are not "
            f"in the vocabulary of tokenizer {config.tokenizer_name!r} and all become <unk>, so the policy could not "
            f"tell these tasks apart. {fix}")
    logging.warning("temporalflow: %s: characters %s of %d task(s) (e.g. %r) are not in the vocabulary of tokenizer "
                    "%r and become <unk>. %s", source, _describe(chars), len(unknown), next(iter(unknown)),
                    config.tokenizer_name, fix)


class PromptTooLongError(ValueError):
    """A prompt (task + pi0.5's discretised state) longer than ``tokenizer_max_length``."""


def prompt_length(tokenizer, prompt: str) -> int:
    """Tokens of ``prompt`` untruncated, special tokens included, as TokenizerProcessorStep counts them."""
    return len(tokenizer(prompt, truncation=False)["input_ids"])


def _too_long_message(prompt: str, needed: int, max_length: int) -> str:
    task = re.match(r"Task: (.*?)(?:, State: |;\n)", prompt, re.S)
    return (
        f"prompt of task {task.group(1) if task else prompt!r} is {needed} tokens but tokenizer_max_length="
        f"{max_length}: LeRobot's tokenizer would cut its last {needed - max_length} tokens (pi0.5 writes the state "
        f"after the task), so the policy would not see them. Set --policy.tokenizer_max_length={needed} or more "
        f"(prompt: {prompt!r})"
    )


def worst_case_prompt(task: str, state_dim: int) -> str:
    """pi0.5's prompt for ``task`` with the longest state string it can write: every dimension in a 3-digit bin.

    Built by pi0.5's own step (Pi05PrepareStateTokenizerProcessorStep), so the format cannot drift from LeRobot's."""
    state = torch.full((1, state_dim), 0.999)  # normalized state in [-1, 1]: bin 255 of 256
    transition = {TransitionKey.OBSERVATION: {OBS_STATE: state}, TransitionKey.COMPLEMENTARY_DATA: {"task": [task]}}
    out = Pi05PrepareStateTokenizerProcessorStep()(transition)
    return out[TransitionKey.COMPLEMENTARY_DATA]["task"][0]


def tokenizer_for(tokenizer_name: str):
    """The tokenizer a TemporalFlowTokenizerStep with this name uses."""
    return TemporalFlowTokenizerStep(tokenizer_name=tokenizer_name).input_tokenizer


def required_prompt_length(tasks: list[str], state_dim: int, tokenizer_name: str = CHAR_TOKENIZER) -> int:
    """The smallest tokenizer_max_length that holds every task with any state (see worst_case_prompt)."""
    tokenizer = tokenizer_for(tokenizer_name)
    return max(prompt_length(tokenizer, worst_case_prompt(t, state_dim)) for t in tasks)


def prompt_budget(tasks: list[str], state_dim: int, tokenizer_name: str = CHAR_TOKENIZER, multiple: int = 8) -> int:
    """required_prompt_length rounded up to a multiple of ``multiple`` (the tiny presets' budget)."""
    return multiple * math.ceil(required_prompt_length(tasks, state_dim, tokenizer_name) / multiple)


def check_prompt_budget(config, tasks: list[str], state_dim: int, source: str) -> None:
    """Every task of ``source`` with its longest state fits ``config.tokenizer_max_length``, or one clear error."""
    tokenizer = tokenizer_for(config.tokenizer_name)
    lengths = {t: prompt_length(tokenizer, worst_case_prompt(t, state_dim)) for t in tasks}
    too_long = {t: n for t, n in lengths.items() if n > config.tokenizer_max_length}
    if too_long:
        task, needed = max(too_long.items(), key=lambda kv: kv[1])
        raise PromptTooLongError(
            f"{source}: task {task!r} with a {state_dim}-dim state needs up to {needed} prompt tokens but "
            f"tokenizer_max_length={config.tokenizer_max_length} ({len(too_long)} of {len(lengths)} tasks do not fit): "
            f"LeRobot's tokenizer would cut the state out of the prompt silently. Set "
            f"--policy.tokenizer_max_length={max(too_long.values())} or more"
        )
