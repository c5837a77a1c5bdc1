import pytest


@pytest.fixture(scope="session")
def tiny_policy_bundle(tiny_dataset):
    """(policy, preprocessor, postprocessor) of the tiny temporalflow model, built once per session; tests that
    change config fields restore them (see `configured`)."""
    from tests.policy.tiny import make_policy_and_processors

    return make_policy_and_processors(tiny_dataset.meta)


@pytest.fixture(scope="session")
def tiny_checkpoint(tiny_dataset, tmp_path_factory):
    """A tiny temporalflow checkpoint dir as lerobot-train writes it: config + weights + both processors."""
    from tests.policy.tiny import make_policy_and_processors

    policy, pre, post = make_policy_and_processors(tiny_dataset.meta)
    path = tmp_path_factory.mktemp("ckpt") / "pretrained_model"
    policy.save_pretrained(path)
    pre.save_pretrained(path)
    post.save_pretrained(path)
    policy.close()
    return path
