"""No value is read back from the device in a training pass or a denoising step (the layout is planned on the host,
attention_layout.TokenLayout): on a GPU each read-back is a synchronisation per step."""

import pytest
import torch

from tests.policy.readback import no_read_back
from tests.policy.tiny import make_policy_and_processors, training_batch


@pytest.mark.parametrize("mode", ["queries", "multi_frame"])
def test_training_pass_and_denoising_step_read_nothing_back(tiny_dataset, mode):
    policy, pre, _ = make_policy_and_processors(tiny_dataset.meta, history_mode=mode)
    model = policy.model
    batch = pre(training_batch(tiny_dataset, policy.config))
    inputs = policy.model_inputs(batch)
    actions = policy.prepare_action(batch)
    noise, time = torch.randn_like(actions), torch.full((actions.shape[0],), 0.5)

    def training_pass():
        losses, flow = model.forward(inputs, actions, noise, time)
        (losses.mean() + sum(f.mean() for f in flow.values())).backward()
        return losses

    with torch.no_grad():
        _, kv, pads, groups = model.encode_prefix(inputs)
        kv, pads, groups = model.action_readable_cache(kv, pads, groups)
    first = training_pass(), model.denoise_step(pads, kv, noise, time, prefix_groups=groups)  # layouts made once
    with no_read_back():
        again = training_pass(), model.denoise_step(pads, kv, noise, time, prefix_groups=groups)
    assert torch.equal(first[0], again[0]) and torch.equal(first[1], again[1])
    with pytest.raises(AssertionError, match="read a value back"), no_read_back():
        bool(noise.sum() > 0)  # the probe itself catches a read-back
    policy.close()
