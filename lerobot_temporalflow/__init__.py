"""lerobot-temporalflow: TemporalFlow-VLA as a LeRobot plugin.

The top-level names (``TemporalFlowConfig``, ``TemporalFlowPolicy``, ``make_temporalflow_pre_post_processors``)
load on first use and register the plugin with LeRobot (``plugin.register``: policy, env and inference types,
dataset hooks). Importing a submodule alone (``lerobot_temporalflow.data.label_cli``) does not import LeRobot's
policies: the labelling tools start in a few seconds.

Where each concept of the paper lives (one module each):

    temporal flow labels (§III-B)        flow/labels.py (eqs. projection, normalizedflow, patchflow), drawn by
                                         flow/render.py from flow/robot.py (FK + meshes) and flow/camera.py;
                                         labelling a dataset: data/labelling.py, its files: data/label_store.py
    history frames V15, V8 by rho        temporal/history_frames.py
    frame-identity, invalid, q8/q15      temporal/temporal_tokens.py (eq. prefix)
    the directed attention mask          temporal/attention_layout.py (eq. querymask, jointattn); evaluated
                                         by the kernels of temporal/attention_kernels.py (block by block in
                                         temporal/block_attention.py, the default)
    FiLM flow decoders, masked Huber     temporal/flow_decoder.py (eqs. filmdecoder, flowloss)
    pi0.5 with the temporal pathway      temporal_model.py (prefix, positions, training pass, inference passes)
    L = L_action + lambda L_temp         modeling_temporalflow.py (TemporalFlowPolicy.forward, eq. objective)
    the async history cache (§III-D)     inference/history_cache.py; across processes: inference/history_wire.py
    history ablations (Table III)        configuration_temporalflow.py (history_mode)
    does the history matter (§IV)        diagnostics.py
"""

from .plugin import register

__version__ = "0.1.0"
__all__ = ["TemporalFlowConfig", "TemporalFlowPolicy", "make_temporalflow_pre_post_processors", "register",
           "__version__"]

_LAZY = {
    "TemporalFlowConfig": "configuration_temporalflow",
    "TemporalFlowPolicy": "modeling_temporalflow",
    "make_temporalflow_pre_post_processors": "processor_temporalflow",
}


def __getattr__(name):  # PEP 562: the heavy names on first use, registered with LeRobot
    if name in _LAZY:
        import importlib

        register()
        value = getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
