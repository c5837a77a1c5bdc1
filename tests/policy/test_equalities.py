"""Equalities the review checked by hand (issue 22 §5), pinned.

- The training forward's velocity is the denoising step's velocity at the same x_t and t (full prefix pass,
  history_cache=naive) in every history mode, with every attention kernel, over a batch that mixes prompt lengths,
  an absent camera and episode-start history.
- The flex kernel equals block_sparse to summation order (training forward and backward, the background history
  pass, the cached replan), and a deliberately wrong flex mask is caught.
- Knowledge insulation changes gradients, never values.
- q8_only / q15_only train on their own interval and read only their own frames.
- history_mode=mem is LeRobot's own pi0.5 ``use_visual_memory`` path, bit for bit.
- docs/method_choices.md: the queries read the discretised state; L_temp's batch mean counts unsupervised rows as 0.
"""

from __future__ import annotations

import contextlib

import pytest
import torch
from lerobot.policies.common.flow_matching import FlowConvention, make_flow_matching_inputs

from lerobot_temporalflow.constants import flow_key, flow_mask_key
from lerobot_temporalflow.temporal import masked_flow_loss
from tests.inference.test_policy_history import configured, raw_obs
from tests.numerics import assert_equal_up_to_summation_order, magnitude
from tests.policy.tiny import HEAD, WRIST, drawn, make_policy_and_processors, make_tiny_pi05_policy, training_batch

MODES = ("queries", "q8_only", "q15_only", "multi_frame", "none")  # HISTORY_MODES but mem (its own test below)
KERNELS = ("block_sparse", "dense", "flex")  # configuration_temporalflow.ATTENTION_KERNELS
# Three prompt lengths in one batch. The longest, "Task: push the red square to the left corner, State: <6 bins>;
# \nAction: ", is at most 53 + 24 + 10 = 87 char tokens: a 96-token budget never cuts it (PromptTooLongError).
TASKS = ("go", "push the square", "push the red square to the left corner")
PROMPT_BUDGET = 96
# dataset rows: ep 0 at t=3 (t-15, t-8 padded), t=12 (t-15 padded), t=20 (valid); ep 1 at t=6 (both padded)
ROWS = (3, 12, 20, 30)
MEM = dict(history_mode="mem", use_visual_memory=True, memory_frames=3, memory_stride=8,
           memory_temporal_attention_every=1)  # the tiny preset's SigLIP has one layer


@contextlib.contextmanager
def velocities(model):
    """Collects every velocity the action expert emits: action_out_proj runs once per training forward and once
    per Euler step (TemporalFlowPytorch.forward / denoise_step)."""
    seen = []
    handle = model.action_out_proj.register_forward_hook(lambda _m, _i, v: seen.append(v.detach().clone()))
    try:
        yield seen
    finally:
        handle.remove()


def training_velocity(policy, batch, noise, time):
    """v_t of lerobot-train's path: TemporalFlowPolicy.forward in train mode."""
    policy.train()
    with drawn(policy.model, noise, time), velocities(policy.model) as seen:
        policy.forward(batch)
    assert len(seen) == 1
    return seen[0]


@torch.no_grad()
def denoising_velocity(policy, batch, x_t, time):
    """The velocity one Euler step of sample_actions computes at (x_t, time), composed as sample_actions composes it:
    the full prefix/KV pass, the action-readable columns, denoise_step."""
    policy.eval()
    model = policy.model
    _, kv, pads, groups = model.encode_prefix(policy.model_inputs(batch))
    kv, pads, groups = model.action_readable_cache(kv, pads, groups)
    return model.denoise_step(pads, kv, x_t, time, prefix_groups=groups)


@pytest.fixture(scope="module")
def built(tiny_dataset):
    """(policy, batch) per (mode, kernel, camera), each policy built once; batch as lerobot-train collates it, with
    three tasks and, for camera="wrist_missing", no wrist image (pi05 then feeds an empty, masked camera)."""
    policies = {}

    def build(mode, kernel, camera):
        if (mode, kernel) not in policies:
            policies[mode, kernel] = make_policy_and_processors(
                tiny_dataset.meta, history_mode=mode, attention_kernel=kernel, tokenizer_max_length=PROMPT_BUDGET
            )
        policy, pre, _ = policies[mode, kernel]
        raw = training_batch(tiny_dataset, policy.config, indices=ROWS)
        raw["task"] = [TASKS[i % len(TASKS)] for i in range(len(ROWS))]
        batch = pre(raw)
        if camera == "wrist_missing":
            batch = {k: v for k, v in batch.items() if not k.startswith(WRIST)}
        return policy, batch

    yield build
    for policy, _, _ in policies.values():
        policy.close()


def exact_in(mode: str, kernel: str) -> bool:
    """Where the two passes sum the same terms in the same order.

    block_sparse: each action block reads the same columns in the same order in both passes (P_std, queries, actions),
    so the products and sums are the same: bitwise. dense with queries: the training pass's action rows run eager
    softmax and weights @ V over every column, V8/V15 included (masked: exact zeros); the denoising step has dropped
    those columns first (action_readable_cache). Same non-zero terms over a longer reduction, so the sums block
    differently: 2.4e-7 at most measured on |v| ~ 1.8 (a few fp32 ulps), bitwise once the step keeps every column.
    flex on CPU is torch's eager flex operator: dense's products over the full score matrix (a masked score is -inf
    where eager adds -2.4e38, both exp to exactly 0), so it behaves as dense here.
    multi_frame / none: actions read every column, nothing is dropped: bitwise."""
    return kernel == "block_sparse" or mode in ("multi_frame", "none")


def assert_same_velocity(got, want, exact):
    if exact:
        assert torch.equal(got, want), (got - want).abs().max().item()
    else:
        assert_equal_up_to_summation_order(got, want, what="velocity")  # fp32 summation order only, see exact_in


# 1. Training forward == inference step -----------------------------------------------------------------------------
# flex on CPU is the slowest kernel by far (torch's eager flex operator over the full score matrix): it is checked
# here on one mode and both camera sets; section 5 pins it to block_sparse in every mode.
KERNEL_MODES = [(m, k) for m in MODES for k in KERNELS if k != "flex" or m == "queries"]


@pytest.mark.parametrize("camera", ["all", "wrist_missing"])
@pytest.mark.parametrize(("mode", "kernel"), KERNEL_MODES)
def test_training_velocity_is_the_denoising_step_velocity(built, mode, kernel, camera, monkeypatch):
    policy, batch = built(mode, kernel, camera)
    # the batch really mixes what it claims to: three prompt lengths, a masked camera, padded and valid history
    inputs = policy.model_inputs(batch)
    masks, image_masks, history = inputs.token_masks, inputs.image_masks, inputs.history
    assert len(set(masks.sum(-1).tolist())) == len(TASKS) and int(masks.sum(-1).max()) < PROMPT_BUDGET
    assert len(image_masks) == 2 and bool(image_masks[0].all())
    assert bool(image_masks[1].all()) if camera == "all" else not bool(image_masks[1].any())
    if policy.config.uses_history:
        assert bool(history.is_pad.all(-1).any()) and bool((~history.is_pad).all(-1).any())
    actions = policy.prepare_action(batch)
    generator = torch.Generator().manual_seed(0)
    noise = torch.randn(actions.shape, generator=generator)
    exact = exact_in(mode, kernel)

    # at any t, one per row
    time = torch.rand(actions.shape[0], generator=generator)
    v_train = training_velocity(policy, batch, noise, time)
    x_t, _, _ = make_flow_matching_inputs(actions, noise, time, convention=FlowConvention.NOISE_AT_ONE)
    assert_same_velocity(denoising_velocity(policy, batch, x_t, time), v_train, exact)

    # sample_actions itself (predict_action_chunk, the batch bringing its history: the full pass): its one Euler step
    # is at t = 1, x_1 = noise, and its actions are noise - v
    ones = torch.ones(actions.shape[0])
    v_train = training_velocity(policy, batch, noise, ones)
    with velocities(policy.model) as seen:
        chunk = policy.predict_action_chunk(batch, noise=noise, num_steps=1)
    assert len(seen) == 1
    assert_same_velocity(seen[0], v_train, exact)
    dim = chunk.shape[-1]
    assert_same_velocity(chunk, (noise - v_train)[..., :dim], exact)

    if not exact:  # the only difference is the dropped columns: keep them and the two passes agree bit for bit
        keep_all = lambda self, kv, pads, groups: (kv, pads, groups)  # noqa: E731
        monkeypatch.setattr(type(policy.model), "action_readable_cache", keep_all)
        assert torch.equal(denoising_velocity(policy, batch, noise, ones), v_train)


def test_the_summation_order_comparison_catches_a_real_difference(built):
    """The tolerance of the non-exact pair above (dense kernel with queries) is tight enough to see a real change: the
    denoising step with one output bias moved by 2e-5 of the velocity's magnitude is refused, the unchanged one passes."""
    policy, batch = built("queries", "dense", "all")
    actions = policy.prepare_action(batch)
    generator = torch.Generator().manual_seed(0)
    noise, time = torch.randn(actions.shape, generator=generator), torch.rand(actions.shape[0], generator=generator)
    v_train = training_velocity(policy, batch, noise, time)
    x_t, _, _ = make_flow_matching_inputs(actions, noise, time, convention=FlowConvention.NOISE_AT_ONE)
    assert_equal_up_to_summation_order(denoising_velocity(policy, batch, x_t, time), v_train)
    bias = policy.model.action_out_proj.bias
    original = bias.detach().clone()
    with torch.no_grad():
        bias[0] += 2e-5 * magnitude(v_train)
    try:
        moved = denoising_velocity(policy, batch, x_t, time)
    finally:
        with torch.no_grad():
            bias.copy_(original)
    with pytest.raises(AssertionError, match="more than summation order explains"):
        assert_equal_up_to_summation_order(moved, v_train, what="velocity with a moved bias")


# 2. Knowledge insulation --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("kernel", KERNELS)
def test_knowledge_insulation_changes_gradients_not_values(tiny_dataset, kernel):
    """KI is PaliGemmaWithExpertModel.knowledge_insulation (a switch, off in pi05; no PI05Config field): the action
    rows read detached VLM keys/values. Values: unchanged. Gradients: L_action no longer reaches the VLM, nor the
    temporal tokens (the queries are then trained by L_temp alone); the expert's gradient is unchanged."""
    policy, pre, _ = make_policy_and_processors(tiny_dataset.meta, seed=1, attention_kernel=kernel)
    batch = pre(training_batch(tiny_dataset, policy.config, indices=ROWS))
    model = policy.model
    switch = model.paligemma_with_expert
    assert type(switch).knowledge_insulation is False
    vlm_prefixes = ("paligemma_with_expert.paligemma.", "temporal.tokens.")  # the VLM and the tokens it reads
    vlm = [p for n, p in model.named_parameters() if n.startswith(vlm_prefixes) and p.requires_grad]
    expert = [p for n, p in model.named_parameters() if n.startswith("paligemma_with_expert.gemma_expert.")]
    assert vlm and expert
    actions = policy.prepare_action(batch)
    generator = torch.Generator().manual_seed(5)
    noise, time = torch.randn(actions.shape, generator=generator), torch.rand(actions.shape[0], generator=generator)
    runs = {}
    for ki in (False, True):
        switch.knowledge_insulation = ki
        try:
            policy.train()
            with drawn(model, noise, time):
                loss, info = policy.forward(batch)
            action_losses, flow = model.forward(policy.model_inputs(batch), actions, noise, time)
            grads = torch.autograd.grad(action_losses.mean(), vlm + expert, allow_unused=True)
            grads = [torch.zeros_like(p) if g is None else g for p, g in zip(vlm + expert, grads, strict=True)]
            chunk = policy.predict_action_chunk(batch, noise=noise)
        finally:
            del switch.knowledge_insulation  # back to the class default
        runs[ki] = (loss.detach(), action_losses.detach(), {rho: f.detach() for rho, f in flow.items()},
                    grads[: len(vlm)], grads[len(vlm):], chunk)
    (l0, a0, f0, gv0, ge0, c0), (l1, a1, f1, gv1, ge1, c1) = runs[False], runs[True]
    assert f0.keys() == f1.keys() == {8, 15}
    if kernel == "dense":
        # KI evaluates the VLM rows and the action rows as two eager calls over the same columns: each row's sums are
        # the unsplit call's, bit for bit
        assert torch.equal(l0, l1) and torch.equal(a0, a1)
        assert all(torch.equal(f0[rho], f1[rho]) for rho in f0)
    else:
        # KI's split rows are evaluated by pi05's eager kernel over the full layout mask (the block plan describes
        # unsplit rows only, attention_kernels.joint_attention): the same values in another fp32 summation order
        # (a few ulps of the largest per-element loss, ~8; tests/numerics.py)
        assert_equal_up_to_summation_order(l1, l0, what="loss")
        assert_equal_up_to_summation_order(a1, a0, what="per-element action loss")
        for rho in f0:
            assert_equal_up_to_summation_order(f1[rho], f0[rho], what=f"flow {rho}")
    # the prefix pass and the denoising steps never split rows: inference is untouched
    assert torch.equal(c0, c1)
    assert sum(g.abs().sum().item() for g in gv0) > 0  # without KI, L_action trains the VLM and the queries
    assert all(not g.any() for g in gv1)
    scale = magnitude(*ge0)
    for g0, g1 in zip(ge0, ge1, strict=True):  # fp32 summation order (block_sparse vs eager)
        assert_equal_up_to_summation_order(g1, g0, scale=scale, what="expert gradient")
    assert sum(g.abs().sum().item() for g in ge1) > 0


# 3. Single-query ablations --------------------------------------------------------------------------------------------
@pytest.mark.parametrize(("mode", "rho", "frames"), [("q8_only", 8, (8,)), ("q15_only", 15, (15, 8))])
def test_single_query_mode_trains_on_its_interval_only(tiny_dataset, mode, rho, frames):
    """q8 reads {L, V8, V0, q8}: q8_only loads t-8 alone; q15 reads {L, V15, V8, V0, q15}: q15_only loads both. Each
    has one decoder and one flow target: the batch without the other interval's labels trains."""
    policy, pre, _ = make_policy_and_processors(tiny_dataset.meta, seed=2, history_mode=mode)
    cfg = policy.config
    assert cfg.query_offsets == (rho,) and cfg.history_frame_offsets == frames
    assert cfg.image_observation_delta_indices == [-f for f in frames] + [0]
    assert set(policy.model.temporal.decoders) == {f"flow_{rho}"}
    assert policy.model.temporal.tokens.queries.shape[0] == 1
    raw = training_batch(tiny_dataset, cfg, indices=ROWS)
    assert raw[HEAD].shape[1] == len(frames) + 1
    other = 8 if rho == 15 else 15
    batch = {k: v for k, v in pre(raw).items() if k not in (flow_key(other), flow_mask_key(other))}
    policy.train()
    torch.manual_seed(0)
    loss, info = policy.forward(batch)
    assert torch.isfinite(loss)
    assert f"flow_loss_{rho}" in info and f"flow_loss_{other}" not in info
    assert info["flow_loss"] == info[f"flow_loss_{rho}"] > 0  # L_temp is the one query's loss
    loss.backward()
    assert policy.model.temporal.tokens.queries.grad.abs().sum() > 0
    assert all(p.grad is not None and p.grad.abs().sum() > 0
               for p in policy.model.temporal.decoders[f"flow_{rho}"].out.parameters())
    policy.zero_grad()


@pytest.mark.parametrize("history_cache", ["async", "naive"])
def test_single_query_modes_read_only_their_frames_at_inference(tiny_dataset, history_cache):
    """select_action with 16-step chunks replans at steps 0 and 16; the second replan reads step 1 (t-15) and step 8
    (t-8). A different head frame at step 1 leaves q8_only's chunk bit for bit and changes q15_only's; one at step 8
    changes both. Steps 1-15 serve the first chunk, which neither frame can reach."""
    results = {}
    for mode in ("q8_only", "q15_only"):
        policy, pre, _ = make_policy_and_processors(tiny_dataset.meta, seed=3, history_mode=mode)
        noise = torch.randn(2, policy.config.chunk_size, policy.config.max_action_dim,
                            generator=torch.Generator().manual_seed(4))
        runs = {}
        for changed in (None, 1, 8):
            steps = []
            for s in range(17):
                obs = raw_obs(s, batch=2)
                if s == changed:
                    obs[HEAD] = torch.rand(obs[HEAD].shape, generator=torch.Generator().manual_seed(99))
                steps.append(pre(obs))
            with configured(policy, history_cache=history_cache), torch.inference_mode():
                runs[changed] = torch.stack([policy.select_action(b, noise=noise) for b in steps])  # (17, B, A)
        policy.close()
        for changed in (1, 8):
            assert torch.equal(runs[changed][:16], runs[None][:16]), (mode, changed)
        results[mode] = {changed: (runs[changed][16] - runs[None][16]).abs().max().item() for changed in (1, 8)}
    assert results["q8_only"][1] == 0.0, results  # t-15 is never read
    assert results["q8_only"][8] > 1e-6 and results["q15_only"][1] > 1e-6 and results["q15_only"][8] > 1e-6, results


# 4. MEM is pi05's own path ------------------------------------------------------------------------------------------
@pytest.mark.parametrize("kernel", KERNELS)
def test_mem_is_lerobots_pi05_visual_memory_bit_for_bit(tiny_dataset, kernel):
    """history_mode=mem with the weights of a genuine PI05Policy (use_visual_memory=True, same memory fields): the
    same losses, gradients and chunks, and the same actions step by step through pi05's MEM queue."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.pi05.modeling_pi05 import PI05Policy, PI05Pytorch

    ours, pre, _ = make_policy_and_processors(tiny_dataset.meta, seed=2, attention_kernel=kernel, **MEM)
    pi05 = make_tiny_pi05_policy(tiny_dataset.meta, seed=7)  # other initial weights: the load below must matter
    for field, value in MEM.items():  # MEM adds no parameter (memory.py reuses SigLIP's), so only the config changes
        if field != "history_mode":
            setattr(pi05.config, field, value)
    pi05.reset()  # builds pi05's MEM queues from the config
    assert type(pi05) is PI05Policy and type(pi05.model) is PI05Pytorch and pi05.model.config is pi05.config
    pi05.load_state_dict(ours.state_dict(), strict=True)

    batch = pre(training_batch(tiny_dataset, ours.config, indices=(3, 12, 20, 41)))
    assert batch[HEAD].shape[1] == batch[WRIST].shape[1] == 3
    pad = batch[f"{HEAD}_is_pad"][:, :-1]
    assert bool(pad.all(-1).any()) and bool((~pad).all(-1).any())  # an episode start and full memory
    runs = []
    for policy in (ours, pi05):
        policy.train()
        torch.manual_seed(0)  # the same noise and time draws, in the same order
        loss, _ = policy.forward(batch)
        loss.backward()
        grads = {n: p.grad.clone() for n, p in policy.named_parameters() if p.grad is not None}
        policy.zero_grad()
        torch.manual_seed(0)
        per_sample, _ = policy.forward(batch, reduction="none")
        noise = torch.randn(4, 16, 32, generator=torch.Generator().manual_seed(1))
        runs.append((loss.detach(), per_sample.detach(), grads, policy.predict_action_chunk(batch, noise=noise)))
    (l0, s0, g0, c0), (l1, s1, g1, c1) = runs
    assert torch.equal(l0, l1) and torch.equal(s0, s1)
    assert g0.keys() == g1.keys() and len(g0) > 0
    if kernel == "flex":
        # flex's forward is eager's products and softmax (bitwise above); its backward is torch's
        # sdpa_dense_backward (softmax's gradient written out), not autograd through eager's softmax: the same
        # gradients in another fp32 summation order
        scale = magnitude(*g1.values())
        for n in g0:
            assert_equal_up_to_summation_order(g0[n], g1[n], scale=scale, what=f"gradient {n}")
    else:
        assert all(torch.equal(g0[n], g1[n]) for n in g0), [n for n in g0 if not torch.equal(g0[n], g1[n])][:5]
    assert torch.equal(c0, c1)
    # pi05's memory is live here: other past frames, other actions for the rows that have them
    past = {**batch, HEAD: batch[HEAD].clone()}
    past[HEAD][:, :-1] = torch.rand_like(past[HEAD][:, :-1])
    moved = (pi05.predict_action_chunk(past, noise=noise) - c1).abs().amax(dim=(1, 2))
    assert bool((moved > 1e-6)[~pad.all(-1)].all())

    single = LeRobotDataset(tiny_dataset.repo_id, root=tiny_dataset.root)
    noise = torch.randn(1, 16, 32, generator=torch.Generator().manual_seed(2))
    rollouts = []
    for policy in (ours, pi05):
        policy.reset()
        with torch.inference_mode():
            rollouts.append(torch.stack([
                policy.select_action(pre(torch.utils.data.default_collate([single[t]])), noise=noise)
                for t in range(24)  # episode 0: replans at 0 and 16, the second with a full memory
            ]))
    assert torch.equal(rollouts[0], rollouts[1])
    assert not torch.equal(rollouts[1][16], rollouts[1][0])


# 5. The flex kernel is block_sparse's attention ----------------------------------------------------------------------
def same_weights(a, b) -> None:
    """Two policies built from one seed (make_policy_and_processors): the comparisons below compare kernels only."""
    sa, sb = a.state_dict(), b.state_dict()
    assert sa.keys() == sb.keys() and all(torch.equal(sa[n], sb[n]) for n in sa)


def training_run(policy, batch, noise, time):
    """lerobot-train's forward and backward at a fixed draw: (loss, log dict, velocity, decoded flow, gradients)."""
    policy.train()
    seen_flow = {}
    real = policy.model.decode_flow

    def decode(*args):
        seen_flow.update(real(*args))
        return seen_flow

    policy.model.decode_flow = decode
    try:
        with drawn(policy.model, noise, time), velocities(policy.model) as seen:
            loss, info = policy.forward(batch)
            loss.backward()
    finally:
        del policy.model.decode_flow
    grads = {n: p.grad.clone() for n, p in policy.named_parameters() if p.grad is not None}
    policy.zero_grad(set_to_none=True)
    assert len(seen) == 1
    return loss.detach(), info, seen[0], {rho: f.detach() for rho, f in seen_flow.items()}, grads


def assert_same_training(got, want, what=""):
    (l1, i1, v1, f1, g1), (l0, i0, v0, f0, g0) = got, want
    ulps = [assert_equal_up_to_summation_order(l1, l0, what=f"{what} loss"),
            assert_equal_up_to_summation_order(v1, v0, what=f"{what} velocity")]
    for key in ("action_loss", "flow_loss"):
        if key in i0:
            ulps.append(assert_equal_up_to_summation_order(i1[key], i0[key], what=f"{what} {key}"))
    assert f1.keys() == f0.keys()
    ulps += [assert_equal_up_to_summation_order(f1[rho], f0[rho], what=f"{what} flow {rho}") for rho in f0]
    assert g1.keys() == g0.keys() and len(g0) > 0
    scale = magnitude(*g0.values())  # a model's gradients at the scale of all of them (tests/numerics.py)
    ulps += [assert_equal_up_to_summation_order(g1[n], g0[n], scale=scale, what=f"{what} gradient {n}") for n in g0]
    return max(ulps)


@pytest.mark.parametrize("camera", ["all", "wrist_missing"])
@pytest.mark.parametrize("mode", MODES)
def test_flex_training_forward_and_backward_equal_block_sparse(built, mode, camera):
    """The training pass (every row over every column: P_std, history, queries, actions) and its gradients."""
    flex, batch = built(mode, "flex", camera)
    block, batch_b = built(mode, "block_sparse", camera)
    same_weights(flex, block)
    actions = flex.prepare_action(batch)
    generator = torch.Generator().manual_seed(3)
    noise, time = torch.randn(actions.shape, generator=generator), torch.rand(actions.shape[0], generator=generator)
    ulps = assert_same_training(training_run(flex, batch, noise, time), training_run(block, batch_b, noise, time))
    print(f"{mode} {camera}: flex vs block_sparse training, max {ulps:.1f} ulps")


def cached_replan(policy, batch, x_t, time):
    """The async path's pieces as the policy composes them: each history frame's background pass in its role
    (prepare_history_frame), the replan's prefix pass over P_std + queries on their K/V (encode_prefix_cached), and
    one denoising step on that cached prefix."""
    policy.eval()
    model = policy.model
    with torch.no_grad():
        inputs = policy.model_inputs(batch)
        frames = [model.prepare_history_frame(inputs.history.features[:, slot], rho)
                  for slot, rho in enumerate(policy.config.history_frame_offsets)]
        prefix_out, kv, pads, groups = model.encode_prefix_cached(inputs, frames)
        kv, pads, groups = model.action_readable_cache(kv, pads, groups)
        velocity = model.denoise_step(pads, kv, x_t, time, prefix_groups=groups)
    return frames, prefix_out, kv, velocity


@pytest.mark.parametrize("mode", ["queries", "q8_only", "q15_only", "multi_frame"])  # the modes with history
def test_flex_background_pass_and_cached_replan_equal_block_sparse(built, mode):
    flex, batch = built(mode, "flex", "all")
    block, batch_b = built(mode, "block_sparse", "all")
    same_weights(flex, block)
    actions = flex.prepare_action(batch)
    generator = torch.Generator().manual_seed(4)
    x_t, time = torch.randn(actions.shape, generator=generator), torch.rand(actions.shape[0], generator=generator)
    (f_frames, f_out, f_kv, f_v), (b_frames, b_out, b_kv, b_v) = (cached_replan(flex, batch, x_t, time),
                                                                  cached_replan(block, batch_b, x_t, time))
    ulps = []
    for f_frame, b_frame in zip(f_frames, b_frames, strict=True):  # the background pass, layer by layer
        assert f_frame.rho == b_frame.rho
        for (fk, fv, _), (bk, bv, _) in zip(f_frame.layers, b_frame.layers, strict=True):
            ulps += [assert_equal_up_to_summation_order(fk, bk, what=f"V{f_frame.rho} keys"),
                     assert_equal_up_to_summation_order(fv, bv, what=f"V{f_frame.rho} values")]
    # the replan's rows (P_std, queries) and its action-readable cache, layer by layer
    ulps.append(assert_equal_up_to_summation_order(f_out, b_out, what="cached prefix states"))
    for (fk, fv, _), (bk, bv, _) in zip(f_kv, b_kv, strict=True):
        ulps += [assert_equal_up_to_summation_order(fk, bk, what="cached keys"),
                 assert_equal_up_to_summation_order(fv, bv, what="cached values")]
    ulps.append(assert_equal_up_to_summation_order(f_v, b_v, what="velocity on the cached prefix"))
    print(f"{mode}: flex vs block_sparse background pass + cached replan, max {max(ulps):.1f} ulps")


def test_a_wrong_flex_mask_is_caught(built, monkeypatch):
    """The comparison above can fail: flex with a rule that lets the action rows read V8 (eq. jointattn forbids it)
    moves the training velocity by more than summation order explains; the right rule passes in the same run."""
    from lerobot_temporalflow.temporal import TokenGroup, flex_kernel
    from lerobot_temporalflow.temporal.attention_layout import rule_matrix

    flex, batch = built("queries", "flex", "all")
    block, batch_b = built("queries", "block_sparse", "all")
    actions = flex.prepare_action(batch)
    generator = torch.Generator().manual_seed(5)
    noise, time = torch.randn(actions.shape, generator=generator), torch.rand(actions.shape[0], generator=generator)
    want = training_velocity(block, batch_b, noise, time)

    def wrong_rule(mode):
        rule = rule_matrix(mode).clone()
        rule[TokenGroup.ACTION, TokenGroup.PATCH(1)] = True  # V8: slot 1 of (15, 8)
        return rule

    flex.model.sequence._kernel_plans.clear()  # the kept BlockMasks were made with the right rule
    monkeypatch.setattr(flex_kernel, "rule_matrix", wrong_rule)
    try:
        wrong = training_velocity(flex, batch, noise, time)
    finally:
        monkeypatch.undo()
        flex.model.sequence._kernel_plans.clear()
    with pytest.raises(AssertionError, match="more than summation order explains") as refused:
        assert_equal_up_to_summation_order(wrong, want, what="velocity, actions reading V8")
    print(refused.value)
    assert_equal_up_to_summation_order(training_velocity(flex, batch, noise, time), want, what="velocity")


# docs/method_choices.md ---------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def queries_bundle(tiny_dataset):
    policy, pre, post = make_policy_and_processors(tiny_dataset.meta, seed=5)
    yield policy, pre
    policy.close()


def test_queries_read_the_discretised_state(tiny_dataset, queries_bundle):
    """pi0.5 writes the state into the prompt (group L) and q8/q15 read L: another state moves z_8 and z_15, while
    V8/V15, which read only their own frame, keep their final states bit for bit."""
    from lerobot_temporalflow.temporal import TokenGroup

    policy, pre = queries_bundle
    raw = training_batch(tiny_dataset, policy.config, indices=ROWS)
    other = {**raw, "observation.state": raw["observation.state"].flip(0)}  # another row's state, same images
    states = []
    with torch.no_grad():
        for batch in (pre(raw), pre(other)):
            inputs = policy.model_inputs(batch)
            prefix_out, _, _, groups = policy.model.encode_prefix(inputs)
            states.append((inputs.tokens, prefix_out, groups))
    (tokens0, out0, groups), (tokens1, out1, _) = states
    assert not torch.equal(tokens0, tokens1)  # the state is in the prompt
    for group in (TokenGroup.QUERY(1), TokenGroup.QUERY(0)):  # q8, q15
        z = groups.ids("cpu") == int(group)
        assert (out0[:, z] - out1[:, z]).abs().amax(dim=(1, 2)).min() > 1e-6, group  # every row's query moved
    for group in (TokenGroup.PATCH(0), TokenGroup.PATCH(1)):  # V15, V8
        patches = groups.ids("cpu") == int(group)
        assert torch.equal(out0[:, patches], out1[:, patches]), group


def test_temp_loss_is_the_batch_mean_with_unsupervised_rows_as_zero(tiny_dataset, queries_bundle, monkeypatch):
    """L_temp = (1/B) sum_b (L8_b + L15_b) / 2 over every row: a row (or interval) with no valid patch adds exactly 0
    and still counts in 1/B and in the 1/2 (eq. temploss per sample; the batch reduction is ours)."""
    policy, pre = queries_bundle
    batch = pre(training_batch(tiny_dataset, policy.config, indices=ROWS))
    model = policy.model
    seen = {}
    real_forward = model.forward

    def capture(*args, **kwargs):
        seen["out"] = real_forward(*args, **kwargs)
        return seen["out"]

    monkeypatch.setattr(model, "forward", capture)
    policy.train()
    torch.manual_seed(0)
    loss, info = policy.forward(batch)
    _, flow = seen["out"]
    is_pad = batch[f"{HEAD}_is_pad"][:, :-1].bool()  # (B, 2): t-15, t-8
    per_rho = {}
    for rho, frame in ((15, 0), (8, 1)):
        target = batch[flow_key(rho)].reshape(len(ROWS), -1, 2)
        mask = batch[flow_mask_key(rho)].reshape(len(ROWS), -1) * (~is_pad[:, frame])[:, None].float()
        per_rho[rho], _ = masked_flow_loss(flow[rho], target, mask, policy.config.flow_huber_delta)
    temp = torch.stack([per_rho[8], per_rho[15]]).mean(0)  # (2, B) -> (B,): (L8 + L15) / 2 per row
    supervised = ~is_pad.all(-1)
    assert bool(supervised.any()) and not bool(supervised.all())
    assert torch.equal(per_rho[8][is_pad[:, 1]], torch.zeros(int(is_pad[:, 1].sum())))
    assert info["flow_loss"] == temp.mean().item()  # the same fp32 ops as forward: exact
    assert abs(info["flow_loss"] - temp[supervised].mean().item()) > 1e-6  # not renormalised to supervised rows
    assert_equal_up_to_summation_order(loss.detach(), info["action_loss"] + policy.config.flow_loss_weight * temp.mean(),
                                       what="L_action + lambda L_temp")
