"""Tokenizers for the temporalflow processor.

The full-size model uses PaliGemma's tokenizer (gated on the hub, exactly as pi05). The small/tiny presets use a
character-level tokenizer built in code, so tests, CI and the quickstart need no download and the vocabulary fits
the tiny embedding table (1024 rows). Its vocabulary is fixed (printable ASCII + newline), so token ids are stable
across machines and versions: a checkpoint trained with it decodes the same prompts anywhere.
"""

from __future__ import annotations

import functools
import string
from dataclasses import dataclass
from typing import Any

from lerobot.processor import ProcessorStepRegistry, TokenizerProcessorStep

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

    def get_config(self) -> dict[str, Any]:
        config = super().get_config()
        if self.tokenizer is None and self.tokenizer_name is not None:
            config["tokenizer_name"] = self.tokenizer_name
        return config
