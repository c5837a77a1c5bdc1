"""TemporalFlowPolicy end to end on the tiny preset: losses, invariances, pi05 parity, checkpoints, hub."""

import json
import logging

import pytest
import torch

from lerobot_temporalflow import TemporalFlowPolicy
from lerobot_temporalflow.temporal import TokenGroup
from lerobot_temporalflow.temporal_model import ModelInputs
from tests.numerics import assert_equal_up_to_summation_order
from tests.policy.tiny import HEAD, make_dataset, make_policy_and_processors, make_tiny_pi05_policy, training_batch


@pytest.fixture(scope="module")
def policy_bundle(tiny_dataset):
    policy, pre, post = make_policy_and_processors(tiny_dataset.meta)
    batch = pre(training_batch(tiny_dataset, policy.config))
    return policy, pre, post, batch


@pytest.fixture(scope="module")
def raw_batch(tiny_dataset, policy_bundle):
    return training_batch(tiny_dataset, policy_bundle[0].config)


def test_labels_are_not_policy_inputs(policy_bundle):
    policy, pre, _, _ = policy_bundle
    assert not any("temporal_flow" in k for k in policy.config.input_features)
    norm = next(s for s in pre.steps if type(s).__name__ == "NormalizerProcessorStep")
    assert not any("temporal_flow" in k for k in norm.features)


def test_forward_reports_each_loss_and_valid_fraction(policy_bundle):
    policy, _, _, batch = policy_bundle
    torch.manual_seed(0)
    loss, info = policy.forward(batch)
    assert set(info) >= {"loss", "action_loss", "flow_loss_8", "flow_loss_15", "flow_loss", "flow_valid_fraction"}
    assert torch.isfinite(loss)
    assert info["flow_loss"] == pytest.approx((info["flow_loss_8"] + info["flow_loss_15"]) / 2, rel=1e-5)
    assert info["loss"] == pytest.approx(info["action_loss"] + policy.config.flow_loss_weight * info["flow_loss"], rel=1e-5)
    # valid fraction = label masks with padded source frames removed (frame 3: both padded; frame 12: t-15 padded)
    pad = batch[f"{HEAD}_is_pad"][:, :2]
    m15 = batch["observation.temporal_flow.15_mask"].flatten(1) * (~pad[:, 0])[:, None]
    m8 = batch["observation.temporal_flow.8_mask"].flatten(1) * (~pad[:, 1])[:, None]
    assert info["flow_valid_fraction"] == pytest.approx(((m15.sum() + m8.sum()) / (2 * m8.numel())).item())
    per_sample, _ = policy.forward(batch, reduction="none")
    assert per_sample.shape == (4,)


def test_flow_loss_weight_zero_trains_without_labels(tmp_path):
    ds = make_dataset(tmp_path / "nolabels", episodes=1, length=20, with_labels=False)
    policy, pre, _ = make_policy_and_processors(ds.meta, flow_loss_weight=0.0)
    loss, info = policy.forward(pre(training_batch(ds, policy.config, indices=(2, 18))))
    assert torch.isfinite(loss) and "flow_loss" not in info


def test_flow_loss_weight_zero_neither_runs_nor_trains_the_decoders(tiny_dataset):
    """lambda = 0: no loss reads D8/D15, so they do not run and hold no trainable parameter (under DDP they would sit
    unused); the diagnostic still decodes with them (decode_flow=True)."""
    from lerobot_temporalflow.diagnostics import evaluate_batch, matched_noise_time

    policy, pre, _ = make_policy_and_processors(tiny_dataset.meta, flow_loss_weight=0.0)
    decoders = list(policy.model.temporal.decoders.parameters())
    assert decoders and not any(p.requires_grad for p in decoders)
    assert all(p.requires_grad for p in policy.model.temporal.tokens.parameters())
    batch = pre(training_batch(tiny_dataset, policy.config))
    loss, info = policy.forward(batch)
    loss.backward()
    assert "flow_loss" not in info and all(p.grad is None for p in decoders)
    assert policy.model.temporal.tokens.queries.grad is not None
    noise, time = matched_noise_time(policy.model, [0, 1, 2, 3], 0, (16, policy.config.max_action_dim), "cpu")
    _, preds, _ = evaluate_batch(policy, batch, noise, time)
    assert sorted(preds) == [8, 15] and preds[8].shape == (4, 256, 2)
    trained, _, _ = make_policy_and_processors(tiny_dataset.meta, flow_loss_weight=1.0)
    assert all(p.requires_grad for p in trained.model.temporal.decoders.parameters())


def test_history_batch_without_is_pad_and_a_wrong_action_is_pad_are_errors(policy_bundle):
    policy, _, _, batch = policy_bundle
    without = {k: v for k, v in batch.items() if k != f"{HEAD}_is_pad"}
    with pytest.raises(KeyError, match=rf"needs {HEAD}_is_pad \(B, 3\) bool"):
        policy.forward(without)
    wrong = dict(batch, action_is_pad=batch["action_is_pad"][:, :8])
    with pytest.raises(ValueError, match=r"action_is_pad must have shape \(4, 16\), got \(4, 8\)"):
        policy.forward(wrong)


def test_a_training_batch_without_labels_is_refused_saying_where_they_come_from(tmp_path, monkeypatch):
    """lambda > 0: the labels join the batch on the dataset side (make_dataset's hook); a batch of a dataset made
    another way is refused before the model runs, in one error that says how to get them (the dataset itself is
    refused when it is made: tests/policy/test_sidecar_training.py)."""
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = make_dataset(tmp_path / "nolabels", episodes=1, length=20, with_labels=False)
    policy, pre, _ = make_policy_and_processors(ds.meta)  # the policy no longer looks for labels itself
    plain = LeRobotDataset(ds.repo_id, root=ds.root, delta_timestamps=resolve_delta_timestamps(policy.config, ds.meta))
    batch = pre(torch.utils.data.default_collate([plain[i] for i in (2, 18)]))
    monkeypatch.setattr(policy, "model_inputs", lambda batch: pytest.fail("the model ran"))
    with pytest.raises(ValueError, match=r"the flow term \(flow_loss_weight=1.0\) scores the queries \[8, 15\] "
                                         r"against flow labels, but the batch has no \['observation.temporal_flow.8', "
                                         r"'observation.temporal_flow.8_mask', .*this batch's dataset was not made "
                                         r"through the plugin's hook.*join_training_labels\(dataset, policy.config\)"
                                         r".*--policy.flow_loss_weight=0"):
        policy.forward(batch)


def test_attention_layout_is_the_one_forward_uses(policy_bundle):
    policy, _, _, batch = policy_bundle
    groups, allowed = policy.attention_layout(batch)
    n_lang = batch["observation.language.tokens"].shape[1]
    assert groups.count("V0") == 2 * 256 and groups.count("L") == n_lang
    assert groups.count("V15") == groups.count("V8") == 256 and groups.count("q8") == groups.count("q15") == 1
    assert groups.count("action") == policy.config.chunk_size and allowed.shape == (4, len(groups), len(groups))
    named = lambda *names: torch.tensor([x in names for x in groups])  # noqa: E731
    act, hist = named("action"), named("V8", "V15")
    assert not allowed[:, act][:, :, hist].any()
    assert allowed[:, act][:, :, named("q15")].all()
    lang_pad = ~batch["observation.language.attention_mask"].bool()  # padded language tokens are never read
    lang_cols = named("L").nonzero().squeeze(-1)
    assert not allowed[:, :, lang_cols][lang_pad[:, None, :].expand(-1, len(groups), -1)].any()


def test_attention_layout_of_an_inference_batch_leaves_the_history_cache_alone(policy_bundle):
    policy, _, _, batch = policy_bundle
    policy.reset()
    single = {**batch, HEAD: batch[HEAD][:, -1]}  # (B, C, H, W): what select_action receives
    for _ in range(3):
        policy.select_action(single)
    cache = policy.history_cache
    before = (cache.step, cache.next_replan, sorted(cache.frames))
    groups, allowed = policy.attention_layout(single)
    assert (cache.step, cache.next_replan, sorted(cache.frames)) == before
    training_groups, training_allowed = policy.attention_layout(batch)
    assert groups == training_groups and torch.equal(allowed, training_allowed)
    policy.reset()


def _perturb_history(batch):
    other = dict(batch)
    frames = batch[HEAD].clone()
    frames[:, :2] = torch.rand_like(frames[:, :2])
    other[HEAD] = frames
    return other


def test_p_std_hidden_states_are_bit_identical_whatever_the_history(policy_bundle):
    policy, _, _, batch = policy_bundle
    policy.eval()
    outs = []
    for b in (batch, _perturb_history(batch)):
        prefix_out, _, _, groups = policy.model.encode_prefix(policy.model_inputs(b))
        outs.append((prefix_out, groups.ids("cpu")))
    p_std = outs[0][1] <= TokenGroup.LANGUAGE
    n_img = int((outs[0][1] == TokenGroup.IMAGE).sum())
    real = torch.cat([torch.ones(4, n_img, dtype=torch.bool), batch["observation.language.attention_mask"].bool()], 1)
    # every real P_std token (padding rows read nothing and are never read, so their values are meaningless)
    assert torch.equal(outs[0][0][:, p_std][real], outs[1][0][:, p_std][real])
    q = outs[0][1] == TokenGroup.QUERY(0)  # q15: the query of slot 0 (t-15)
    assert not torch.equal(outs[0][0][:, q], outs[1][0][:, q])  # ...while the queries do see the history


def test_history_reaches_actions_only_in_history_modes(policy_bundle):
    policy, _, _, batch = policy_bundle
    noise = torch.randn(4, policy.config.chunk_size, policy.config.max_action_dim)
    a = policy.predict_action_chunk(batch, noise=noise)
    b = policy.predict_action_chunk(_perturb_history(batch), noise=noise)
    assert a.shape == (4, 16, 6) and not torch.equal(a, b)


def test_decoders_have_no_shared_parameters_and_do_not_run_at_inference(policy_bundle):
    policy, _, _, batch = policy_bundle
    d8, d15 = policy.model.temporal.decoders["flow_8"], policy.model.temporal.decoders["flow_15"]
    assert not {id(p) for p in d8.parameters()} & {id(p) for p in d15.parameters()}
    calls = []
    hook = d8.register_forward_hook(lambda *a: calls.append(1))
    policy.predict_action_chunk(batch)
    hook.remove()
    assert calls == []


def test_every_new_parameter_lives_in_self_model(policy_bundle):
    policy, _, _, _ = policy_bundle
    names = [n for n, _ in policy.named_parameters()]
    assert all(n.startswith("model.") for n in names)
    assert any(n.startswith("model.temporal.") for n in names)


def test_warm_start_from_pi05_checkpoint_matches_pi05_actions(tiny_dataset, tmp_path, caplog):
    source = make_tiny_pi05_policy(tiny_dataset.meta, seed=1)
    source.save_pretrained(tmp_path / "pi05")
    assert json.loads((tmp_path / "pi05" / "config.json").read_text())["type"] == "pi05"

    policy, pre, _ = make_policy_and_processors(tiny_dataset.meta, history_mode="none",
                                                init_from_pi05=str(tmp_path / "pi05"))
    batch = pre(training_batch(tiny_dataset, policy.config))
    for k, v in source.state_dict().items():
        assert torch.equal(policy.state_dict()[k], v), k
    noise = torch.randn(4, 16, 32)
    images, img_masks = source._preprocess_images(batch)
    tokens, masks = batch["observation.language.tokens"], batch["observation.language.attention_mask"]
    expected = source.model.sample_actions(images, img_masks, tokens, masks, noise=noise)  # pi05's own code
    # the same four tensors, as pi05 prepared them, in ModelInputs: no history (history_mode=none)
    ours = policy.model.sample_actions(ModelInputs(images, img_masks, tokens, masks), noise=noise)
    assert_equal_up_to_summation_order(ours, expected, what="actions vs pi05's sample_actions")

    with caplog.at_level(logging.INFO, logger="lerobot_temporalflow.modeling_temporalflow"):
        full, _, _ = make_policy_and_processors(tiny_dataset.meta, init_from_pi05=str(tmp_path / "pi05"))
    assert "new temporal parameters start fresh" in caplog.text and "model.temporal.tokens.queries" in caplog.text
    assert torch.equal(full.state_dict()["model.action_in_proj.weight"], source.state_dict()["model.action_in_proj.weight"])


def test_warm_start_mismatch_is_an_error(tiny_dataset, tmp_path):
    source = make_tiny_pi05_policy(tiny_dataset.meta)
    state = source.state_dict()
    state.pop("model.action_out_proj.bias")
    from safetensors.torch import save_file

    (tmp_path / "broken").mkdir()
    save_file({k: v.contiguous() for k, v in state.items()}, tmp_path / "broken" / "model.safetensors")
    with pytest.raises(ValueError, match=r"missing \(not in the checkpoint\).*action_out_proj.bias"):
        make_policy_and_processors(tiny_dataset.meta, init_from_pi05=str(tmp_path / "broken"))
    with pytest.raises(ValueError, match="shape mismatch"):
        make_policy_and_processors(tiny_dataset.meta, init_from_pi05=str(tmp_path / "broken"), max_action_dim=16)


def test_save_and_load_round_trip_is_exact(policy_bundle, raw_batch, tmp_path):
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors

    policy, pre, post, batch = policy_bundle
    policy.save_pretrained(tmp_path)
    pre.save_pretrained(tmp_path)
    post.save_pretrained(tmp_path)
    cfg = PreTrainedConfig.from_pretrained(tmp_path)
    assert cfg.type == "temporalflow" and cfg.history_offsets == (15, 8)
    loaded = get_policy_class(cfg.type).from_pretrained(tmp_path, config=cfg)
    assert isinstance(loaded, TemporalFlowPolicy)
    sd, lsd = policy.state_dict(), loaded.state_dict()
    assert sd.keys() == lsd.keys() and all(torch.equal(sd[k], lsd[k]) for k in sd)
    pre2, post2 = make_pre_post_processors(cfg, pretrained_path=str(tmp_path))
    b1, b2 = pre(raw_batch), pre2(raw_batch)
    assert torch.equal(b1["observation.language.tokens"], b2["observation.language.tokens"])
    noise = torch.randn(4, 16, 32)
    torch.testing.assert_close(post(loaded.predict_action_chunk(b2, noise=noise)),
                               post2(policy.predict_action_chunk(b1, noise=noise)), rtol=0, atol=0)


def test_loading_a_mismatched_checkpoint_is_an_error(policy_bundle, tmp_path):
    from lerobot.configs.policies import PreTrainedConfig

    policy, *_ = policy_bundle
    policy.save_pretrained(tmp_path)
    cfg = PreTrainedConfig.from_pretrained(tmp_path)
    cfg.history_mode = "q8_only"  # the checkpoint has q15's decoder and two queries
    with pytest.raises(RuntimeError):
        TemporalFlowPolicy.from_pretrained(tmp_path, config=cfg)


def test_push_to_hub_uploads_config_weights_and_processors_without_network(policy_bundle, monkeypatch, tmp_path):
    """LeRobot 0.7's publish_trained_model (what lerobot-train's --policy.push_to_hub calls): model, processors and
    the model card in separate commits, with the hub calls faked."""
    from huggingface_hub import HfApi, ModelCard
    from lerobot.common.train_utils import publish_trained_model
    from lerobot.configs.default import DatasetConfig
    from lerobot.configs.train import TrainPipelineConfig

    policy, pre, post, _ = policy_bundle
    uploads = []

    def fake_upload_folder(self, *, repo_id, folder_path, **kw):
        from pathlib import Path

        folder = Path(folder_path)
        files = {p.name: p.read_text() if p.suffix in (".json", ".md") else None for p in folder.iterdir()
                 if p.is_file()}
        uploads.append((repo_id, files))
        return type("Commit", (), {"repo_url": type("Url", (), {"url": f"https://hf.co/{repo_id}"})()})()

    monkeypatch.setattr(HfApi, "create_repo", lambda self, repo_id, **kw: type("R", (), {"repo_id": repo_id})())
    monkeypatch.setattr(HfApi, "create_branch", lambda self, *a, **kw: None, raising=False)
    monkeypatch.setattr(HfApi, "upload_folder", fake_upload_folder)
    monkeypatch.setattr(ModelCard, "validate", lambda self, *a, **k: None)  # card validation is a hub API call
    monkeypatch.setattr(policy.config, "repo_id", "me/temporalflow-tiny")
    cfg = TrainPipelineConfig(dataset=DatasetConfig(repo_id="local/tiny"), policy=policy.config)
    publish_trained_model(cfg, policy, pre, post, None)
    assert {repo for repo, _ in uploads} == {"me/temporalflow-tiny"}
    files = {name: text for _, f in uploads for name, text in f.items()}
    assert {"config.json", "model.safetensors", "train_config.json", "README.md",
            "policy_preprocessor.json", "policy_postprocessor.json"} <= set(files)
    assert json.loads(files["config.json"])["type"] == "temporalflow"
    # the card names the method, the plugin a loader needs, the history and whether flow supervised the queries
    card = files["README.md"]
    assert "## TemporalFlow-VLA" in card and "pip install lerobot_policy_temporalflow==" in card
    assert "history camera: `observation.images.head` at offsets t-15, t-8 (frames)" in card
    assert "the offsets count ticks at: 10.0 Hz" in card
    assert "queries trained with flow labels: yes: robot-surface flow labels for rho = 8, 15, lambda = 1" in card
    assert "# Model Card for temporalflow" in card  # LeRobot's own card follows
    # Our processor steps are saved by registry name, so loading them needs no trust_remote_code.
    steps = json.loads(files["policy_preprocessor.json"])["steps"]
    ours = [s for s in steps if "temporalflow" in json.dumps(s)]
    assert ours and all("registry_name" in s and "class" not in s for s in ours), ours


def test_full_size_parameter_count_is_pi05_plus_new_modules():
    from lerobot.policies.pi05.configuration_pi05 import PI05Config
    from lerobot.policies.pi05.modeling_pi05 import PI05Pytorch

    from lerobot_temporalflow import TemporalFlowConfig
    from lerobot_temporalflow.temporal_model import TemporalFlowPytorch

    with torch.device("meta"):
        pi05 = PI05Pytorch(PI05Config(device="cpu"))
        ours = TemporalFlowPytorch(TemporalFlowConfig(model_size="full", device="cpu"))
    n_pi05 = sum(p.numel() for p in pi05.parameters())
    n_new = sum(p.numel() for p in ours.temporal.parameters())
    width, hidden = 2048, 512
    decoder = 2 * width + 2 * (width * width + width) + (width * hidden + hidden) + (hidden * 2 + 2)
    assert n_new == 2 * width + 2 * width + 2 * width + 2 * decoder  # frame/invalid embeds, q8/q15, D8 + D15
    assert sum(p.numel() for p in ours.parameters()) == n_pi05 + n_new
    print(f"pi05 {n_pi05:,} + temporal {n_new:,} = {n_pi05 + n_new:,}")


def test_peft_keeps_temporal_modules_trainable_and_saved(policy_bundle):
    policy, *_ = policy_bundle
    targets = policy._get_default_peft_targets()
    assert targets["modules_to_save"] == ["temporal"]
    import re

    names = [n for n, _ in policy.named_modules()]
    assert any(re.fullmatch(targets["target_modules"], n) for n in names)
