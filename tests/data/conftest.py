import shutil

import pytest
from lerobot_temporalflow.data.synthetic import LIBERO_YAML, make_libero_like_dataset


@pytest.fixture(scope="session")
def _pristine_dataset(tmp_path_factory):
    return make_libero_like_dataset(tmp_path_factory.mktemp("pristine") / "libero_tiny")


@pytest.fixture(scope="session")
def labelled_reference(_pristine_dataset, tmp_path_factory):
    """One uninterrupted single-process labelling run, shared by the comparisons."""
    from lerobot_temporalflow.data.labelling import label_dataset

    root = tmp_path_factory.mktemp("ref") / "libero_tiny"
    shutil.copytree(_pristine_dataset, root)
    summary = label_dataset(root, LIBERO_YAML, num_workers=1, progress=False)
    return root, summary


@pytest.fixture
def dataset_copy(_pristine_dataset, tmp_path):
    root = tmp_path / "libero_tiny"
    shutil.copytree(_pristine_dataset, root)
    return root
