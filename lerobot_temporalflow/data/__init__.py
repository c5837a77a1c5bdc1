"""Label store sidecar, attach transform, the training label join and labelling entry points for LeRobotDatasets."""

from lerobot_temporalflow.data.attach import (
    FlowLabelDataset,
    FlowLabelIterableDataset,
    attach_flow_labels,
    find_label_store,
    materialize_flow_labels,
)
from lerobot_temporalflow.data.label_store import LabelStore, StaleLabelsError
from lerobot_temporalflow.data.training_labels import join_training_labels

__all__ = [
    "FlowLabelDataset",
    "FlowLabelIterableDataset",
    "LabelStore",
    "StaleLabelsError",
    "attach_flow_labels",
    "find_label_store",
    "join_training_labels",
    "label_dataset",
    "materialize_flow_labels",
]


def __getattr__(name):  # label_dataset pulls in the renderer; import it only when asked for
    if name == "label_dataset":
        from lerobot_temporalflow.data.labelling import label_dataset

        return label_dataset
    raise AttributeError(name)
