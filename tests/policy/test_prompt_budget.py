"""The prompt-budget guard: pi0.5 writes the state after the task, and LeRobot's tokenizer cuts at
tokenizer_max_length silently, so a short budget would train a state-blind policy."""

import subprocess

import pytest
import torch

from lerobot_temporalflow.configuration_temporalflow import CHAR_TOKENIZER, TemporalFlowConfig
from lerobot_temporalflow.tokenization import (
    PromptTooLongError,
    TemporalFlowTokenizerStep,
    check_prompt_budget,
    prompt_budget,
    required_prompt_length,
    worst_case_prompt,
)
from tests.policy.test_training import VENV_BIN, _env, _train_cmd

TASK = "push the square"


def _step(max_length):
    return TemporalFlowTokenizerStep(tokenizer_name=CHAR_TOKENIZER, max_length=max_length, padding="max_length",
                                     padding_side="right")


def test_worst_case_prompt_is_pi05s_prompt_with_every_state_bin_at_three_digits():
    prompt = worst_case_prompt(TASK, 5)
    assert prompt == "Task: push the square, State: 255 255 255 255 255;\nAction: "
    # the char tokenizer: one token per character, no special tokens
    assert required_prompt_length([TASK], 5) == len(prompt) == 59
    assert required_prompt_length([TASK, TASK + " twice"], 5) == 65
    assert prompt_budget([TASK], 5) == 64 and prompt_budget([TASK], 5, multiple=1) == 59


def test_tokenizer_step_refuses_a_cut_prompt_and_passes_one_that_fits_exactly():
    prompt = worst_case_prompt(TASK, 5)  # 59 tokens
    ids = _step(59)._tokenize_text([prompt, "Task: x;\nAction: "])
    assert ids["attention_mask"].sum(-1).tolist() == [59, 17]  # an exact fit is no cut
    with pytest.raises(PromptTooLongError) as err:
        _step(58)._tokenize_text(["Task: x;\nAction: ", prompt])
    msg = str(err.value)
    assert "'push the square'" in msg and "is 59 tokens" in msg and "tokenizer_max_length=58" in msg
    assert "--policy.tokenizer_max_length=59" in msg and "\n" not in msg.replace("\\n", "")


def test_check_prompt_budget_names_the_longest_task_that_does_not_fit():
    cfg = TemporalFlowConfig(model_size="tiny", tokenizer_max_length=62)
    check_prompt_budget(cfg, [TASK], 5, "dataset d")  # 59 tokens fit
    with pytest.raises(PromptTooLongError, match=r"dataset d: task 'push the square twice' with a 5-dim state needs "
                                                 r"up to 65 prompt tokens but tokenizer_max_length=62 \(1 of 2"):
        check_prompt_budget(cfg, [TASK, TASK + " twice"], 5, "dataset d")


def test_processor_pipeline_refuses_at_the_first_batch_of_inference(tiny_dataset):
    from lerobot_temporalflow.processor_temporalflow import make_temporalflow_pre_post_processors
    from tests.policy.tiny import STATE_DIM

    cfg = TemporalFlowConfig(model_size="tiny", tokenizer_max_length=40, device="cpu")
    pre, _ = make_temporalflow_pre_post_processors(cfg, dataset_stats=None)
    obs = {"observation.state": torch.zeros(STATE_DIM), "task": TASK}
    with pytest.raises(PromptTooLongError, match="tokenizer_max_length=40"):
        pre(obs)


@pytest.mark.slow
def test_lerobot_train_refuses_a_budget_that_cuts_the_state_before_the_first_step(tiny_dataset, tmp_path):
    out_dir = tmp_path / "cut"
    cmd = [a for a in _train_cmd(tiny_dataset, out_dir) if not a.startswith("--policy.tokenizer_max_length")]
    res = subprocess.run(cmd + ["--policy.tokenizer_max_length=40"], env=_env(), capture_output=True, text=True,
                         cwd="/", timeout=600)
    out = res.stdout + res.stderr
    assert res.returncode != 0, out[-3000:]
    assert "PromptTooLongError" in out and "task 'push the square'" in out, out[-3000:]
    assert "tokenizer_max_length=40" in out and "step:" not in out, out[-3000:]
    assert not (out_dir / "checkpoints").exists()
    assert VENV_BIN.is_dir()


def _meta(tasks):
    """What check_dataset_prompts reads of a LeRobotDatasetMetadata."""
    import pandas as pd
    from types import SimpleNamespace

    return SimpleNamespace(tasks=pd.DataFrame({"task_index": range(len(tasks))}, index=tasks), repo_id="local/d",
                           root="/data/d", features={"observation.state": {"shape": (5,)}})


def test_tasks_the_char_tokenizer_cannot_tell_apart_are_refused_at_start_up():
    """An en dash and an em dash are both <unk>: the two tasks would train as one."""
    from lerobot_temporalflow.dataset_hooks import check_dataset_prompts
    from lerobot_temporalflow.tokenization import TaskVocabularyError

    cfg = TemporalFlowConfig(model_size="tiny", tokenizer_max_length=96)
    with pytest.raises(TaskVocabularyError) as err:
        check_dataset_prompts(cfg, _meta(["pick \u2013 place", "pick \u2014 place", TASK]))
    msg = str(err.value)
    assert msg.startswith("dataset local/d (/data/d): tasks ['pick \u2013 place', 'pick \u2014 place'] give the same "
                          "tokens: their characters '\u2013' (U+2013), '\u2014' (U+2014) are not in the vocabulary")
    assert "printable ASCII" in msg and "--policy.model_size=full" in msg and "\n" not in msg


def test_a_task_with_unknown_characters_is_one_warning_naming_them(caplog):
    from lerobot_temporalflow.dataset_hooks import check_dataset_prompts

    cfg = TemporalFlowConfig(model_size="tiny", tokenizer_max_length=96, device="cpu")
    with caplog.at_level("WARNING"):
        check_dataset_prompts(cfg, _meta([TASK]))
        assert not caplog.records  # printable ASCII: nothing to say
        check_dataset_prompts(cfg, _meta(["\u628a\u65b9\u5757\u63a8\u5230\u5de6\u8fb9", TASK]))
    warned = [r.getMessage() for r in caplog.records if "become <unk>" in r.getMessage()]
    assert len(warned) == 1, warned
    assert "'\u5757' (U+5757)" in warned[0] and "1 task(s)" in warned[0]
