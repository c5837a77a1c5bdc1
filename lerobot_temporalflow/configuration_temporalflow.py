"""TemporalFlowConfig: pi05's config plus the temporal pathway (paper §III-C) and a backbone-size preset."""

import logging
import math
import numbers
from dataclasses import dataclass

from lerobot.configs.policies import PreTrainedConfig
from lerobot.configs.types import FeatureType
from lerobot.policies.pi05.configuration_pi05 import PI05Config

from .constants import FLOW_INTERVALS, is_flow_label_key
from .temporal.history_modes import HISTORY_MODES, HistoryMode, history_mode as _history_mode

MODEL_SIZES = ("full", "small", "tiny")
HISTORY_CACHES = ("async", "naive")
ATTENTION_KERNELS = ("block_sparse", "dense", "flex")  # temporal/attention_kernels.py KERNELS
PALIGEMMA_TOKENIZER = "google/paligemma-3b-pt-224"  # pi05's (gated) tokenizer, PI05Config.text_tokenizer_name
CHAR_TOKENIZER = "lerobot_temporalflow/char-tokenizer"  # built in code, needs no download (tokenization.py)


class TemporalFlowConfigError(ValueError):
    """A TemporalFlowConfig field that cannot work; the message (one line) names the field and what it expects.

    Its own type so that LeRobot's CLIs can show it as one line: draccus replaces any ValueError of a config's
    __post_init__ with "Couldn't instantiate class ..." (cli_errors.py finds this one under it)."""


@PreTrainedConfig.register_subclass("temporalflow")
@dataclass
class TemporalFlowConfig(PI05Config):
    # Temporal pathway ------------------------------------------------------------------------------------------
    # History offsets in frames, longest first: V15 = frame t-15, V8 = frame t-8 (paper §III-A, 16-step chunks). Any
    # number >= 1 of distinct positive offsets, e.g. (12, 6, 3): frame V_rho and query q_rho per offset rho.
    history_offsets: tuple[int, ...] = FLOW_INTERVALS
    # Camera key giving history frames and flow labels (the head camera). None: the first camera of the dataset.
    history_camera: str | None = None
    # Table III rows (temporal/history_modes.py): queries (a query per offset: Q8+Q15, ours) | q8_only (the shortest
    # offset's query) | q15_only (the longest's) | multi_frame (raw history, no queries) | none (pi05)
    # | mem: pi05 with LeRobot's MEM visual memory (arXiv:2603.03596, lerobot/policies/pi05/memory.py) at our size
    # presets, no temporal pathway. mem is set together with pi05's own fields: use_visual_memory=true,
    # memory_frames, memory_stride (in dataset frames: 3 x 8 reads t-16, t-8, t, the window of our t-15/t-8) and
    # memory_temporal_attention_every (<= the preset's SigLIP depth: 1 at tiny, 4 at small and full).
    history_mode: str = "queries"
    # lambda_temp of eq. (objective). "2Q w/o flow" is history_mode=queries with flow_loss_weight=0.
    flow_loss_weight: float = 1.0
    # Huber delta of eq. (temploss), in the 224-normalized flow unit (0.02 ~ 4.5 px on the policy plane).
    flow_huber_delta: float = 0.02
    # Hidden width of the pointwise MLP in each flow decoder D_rho (eq. filmdecoder).
    flow_decoder_hidden: int = 512
    # Every N-th training forward, also log how much gradient lambda*L_temp and L_action each send into the queries
    # and the VLM's last layer (grad_share_temp_*, two extra autograd.grad passes on that step only). Set it to
    # lerobot-train's --log_freq (or a divisor) so every logged window averages real measurements; 0: off.
    grad_share_freq: int = 0

    # Backbone --------------------------------------------------------------------------------------------------
    # full: pi05 (PaliGemma gemma_2b + SigLIP So400m/14 + gemma_300m expert); small/tiny: same architecture, CPU sizes.
    model_size: str = "full"
    # Warm start: a pi05 checkpoint (hub id or local dir, e.g. lerobot/pi05_base) whose backbone weights load at
    # construction; the new temporal modules start fresh. Keep pretrained_path unset for this (it would also load
    # pi05's processors instead of ours, see lerobot_train.py make_pre_post_processors).
    init_from_pi05: str | None = None
    # Tokenizer name or local path. None: PaliGemma's for full size, the built-in char tokenizer otherwise.
    tokenizer_name: str | None = None

    # Joint attention: block_sparse evaluates only the (row group, column group) blocks the layout allows
    # (temporal/block_attention.py; the same values as dense up to float summation order); dense is pi05's eager
    # kernel over the full masked matrix; flex is torch's FlexAttention with the layout as a BlockMask
    # (temporal/flex_kernel.py: compiled on CUDA; on CPU its eager operator, which materialises the full matrix).
    attention_kernel: str = "block_sparse"

    # Inference -------------------------------------------------------------------------------------------------
    # async: while the chunk executes, a background worker encodes each history frame a coming replan reads and runs
    # its VLM pass in its role (V15/V8), keeping the per-layer K/V; the replan runs the VLM over P_std + queries only.
    # naive: every replan encodes both history frames and runs the full prefix (the paper's baseline).
    history_cache: str = "async"

    # Reproducible chunks: when set, a chunk's initial noise is a function of this seed and the observation's first
    # camera image (as the model sees it), so the same observation gives the same actions in every process (a
    # local rollout, a policy server, a replay). None: fresh noise per chunk, as pi05.
    inference_noise_seed: int | None = None

    # The control rate (Hz) the history offsets count ticks at: training's dataset frames are taken as control
    # ticks, so this is the dataset's fps unless set. Set it when the dataset's fps metadata is not the rate its
    # frames were recorded at (e.g. frames recorded every env step at 20 Hz under a card that declares 10 fps).
    # Saved with the checkpoint; lerobot-eval (--env.fps) and the policy server (execution.action_fps) refuse
    # another rate (check_control_rate).
    history_fps: float | None = None

    # pi05 overrides: the paper executes 16-step chunks, which the (15, 8) offsets are aligned to.
    n_action_steps: int = 16

    def __post_init__(self):
        try:
            super().__post_init__()
        except TemporalFlowConfigError:
            raise
        except ValueError as e:  # pi05's own checks (dtype, variants, memory fields): one line as ours
            raise TemporalFlowConfigError(" ".join(str(e).split())) from e
        if self.history_mode not in HISTORY_MODES:
            raise TemporalFlowConfigError(f"history_mode={self.history_mode!r}: expected one of {HISTORY_MODES}")
        if self.attention_kernel not in ATTENTION_KERNELS:
            raise TemporalFlowConfigError(
                f"attention_kernel={self.attention_kernel!r}: expected one of {ATTENTION_KERNELS}")
        if self.model_size not in MODEL_SIZES:
            raise TemporalFlowConfigError(f"model_size={self.model_size!r}: expected one of {MODEL_SIZES}")
        self._check_memory_fields()
        if self.history_cache not in HISTORY_CACHES:
            raise TemporalFlowConfigError(f"history_cache={self.history_cache!r}: expected one of {HISTORY_CACHES}")
        offsets, problem = _whole_offsets(self.history_offsets)
        if problem:
            raise TemporalFlowConfigError(
                f"history_offsets={self.history_offsets!r}: {problem}; expected one or more distinct positive whole "
                "frame offsets, strictly decreasing (longest first), e.g. (15, 8) or (12, 6, 3)"
            )
        self.history_offsets = offsets
        if self.flow_loss_weight < 0:
            raise TemporalFlowConfigError(f"flow_loss_weight={self.flow_loss_weight}: must be >= 0")
        if self.flow_huber_delta <= 0:
            raise TemporalFlowConfigError(f"flow_huber_delta={self.flow_huber_delta}: must be > 0")
        if self.grad_share_freq < 0:
            raise TemporalFlowConfigError(
                f"grad_share_freq={self.grad_share_freq}: must be >= 0 (0 turns the measurement off)")
        if self.uses_history and self.n_action_steps != self.history_offsets[0] + 1:
            logging.warning(
                "n_action_steps=%d but history_offsets=%s assume %d-step chunks (the longest offset, t-%d, is the "
                "first step of the previous chunk, as t-15 of a 16-step chunk in the paper); history still works, "
                "the offsets just lose that meaning",
                self.n_action_steps,
                list(self.history_offsets),
                self.history_offsets[0] + 1,
                self.history_offsets[0],
            )
        if self.tokenizer_name is None:
            self.tokenizer_name = PALIGEMMA_TOKENIZER if self.model_size == "full" else CHAR_TOKENIZER
        if self.history_fps is not None and not self.history_fps > 0:
            raise TemporalFlowConfigError(f"history_fps={self.history_fps}: must be a positive control rate in Hz")

    @property
    def counts_frames(self) -> bool:
        """History offsets (ours or MEM's memory_stride) are counted in frames, so they depend on the rate."""
        return self.uses_history or self.uses_memory

    def record_dataset_fps(self, dataset_fps: float, source: str) -> None:
        """Training: the rate the history is learned at is the dataset's fps, unless history_fps overrides it."""
        if not self.counts_frames:
            return
        if self.history_fps is None:
            self.history_fps = float(dataset_fps)
        elif not math.isclose(self.history_fps, float(dataset_fps)):
            logging.warning(
                "temporalflow: history_fps=%g overrides %s's fps metadata (%g): its frames are taken as control ticks "
                "at %g Hz", self.history_fps, source, dataset_fps, self.history_fps)

    def check_control_rate(self, control_fps: float, where: str) -> None:
        """The history offsets count control ticks at history_fps: another control rate reads other past frames."""
        if not self.counts_frames:
            return
        if self.history_fps is None:
            logging.warning("temporalflow: this checkpoint records no history_fps (trained before it was saved); "
                            "%s runs at %g Hz unchecked", where, control_fps)
            return
        if not math.isclose(self.history_fps, float(control_fps)):
            raise ValueError(
                f"{where} runs at {control_fps:g} Hz but this policy's history was trained at {self.history_fps:g} Hz "
                f"(history_fps, saved in the checkpoint): t-{self.history_offsets[0]} would read "
                f"{self.history_offsets[0] / float(control_fps):g} s back instead of "
                f"{self.history_offsets[0] / self.history_fps:g} s. Run at {self.history_fps:g} Hz, or, if the "
                f"training dataset's fps metadata was wrong, retrain with --policy.history_fps=<its real rate>"
            )

    def check_history_fps_is_the_checkpoints(self, saved_history_fps: float | None, source: str) -> None:
        """Evaluation: history_fps is what the checkpoint's history was trained at, not a setting. An override
        (--policy.history_fps at lerobot-eval) would only make check_control_rate pass at another rate; the offsets
        would still have been learned at the saved rate."""
        if not self.counts_frames or saved_history_fps is None or self.history_fps is None:
            return
        if not math.isclose(self.history_fps, float(saved_history_fps)):
            raise TemporalFlowConfigError(
                f"history_fps={self.history_fps:g} overrides the rate this checkpoint's history was trained at "
                f"({float(saved_history_fps):g} Hz, {source}): at evaluation that only switches the control-rate "
                f"check off, t-{self.history_offsets[0]} still means {self.history_offsets[0]} ticks of "
                f"{float(saved_history_fps):g} Hz. Drop --policy.history_fps and run the env at "
                f"{float(saved_history_fps):g} Hz; --policy.history_fps is a training flag (the dataset's real rate)"
            )

    def _check_memory_fields(self) -> None:
        """history_mode=mem and pi05's MEM fields go together; nothing combines MEM with our history silently."""
        if self.uses_memory and not self.use_visual_memory:
            raise TemporalFlowConfigError(
                "history_mode='mem' is pi05 with LeRobot's MEM visual memory: set use_visual_memory=true "
                "(--policy.use_visual_memory=true) with memory_frames / memory_stride, e.g. 3 and 8 for t-16, t-8, t"
            )
        if self.use_visual_memory and not self.uses_memory:
            raise TemporalFlowConfigError(
                f"use_visual_memory=true with history_mode={self.history_mode!r}: MEM's visual memory is its own "
                "baseline row, history_mode='mem'; combining it with the temporal pathway is not supported"
            )
        if self.use_proprioceptive_memory:
            raise TemporalFlowConfigError(
                "use_proprioceptive_memory=true is not supported by temporalflow (state enters as pi05's discretized "
                "language tokens); history_mode='mem' uses MEM's visual memory only"
            )

    # Which pieces of the temporal pathway this mode has (its record: temporal/history_modes.py) -----------------
    @property
    def mode_spec(self) -> HistoryMode:
        return _history_mode(self.history_mode)

    @property
    def uses_history(self) -> bool:
        """The temporal pathway (history frames of the history camera, queries, history cache)."""
        return self.mode_spec.history_frames

    @property
    def uses_memory(self) -> bool:
        """LeRobot's MEM visual memory (pi05's code path): every camera at memory_frames x memory_stride."""
        return self.mode_spec.memory

    @property
    def history_frame_offsets(self) -> tuple[int, ...]:
        """Offsets of the history frames in prefix order (long first, eq. prefix); q8_only: t-8 alone (q8 reads
        {L, V8, V0, q8}, V15 is never read)."""
        return self.mode_spec.frame_offsets(tuple(self.history_offsets))

    @property
    def query_offsets(self) -> tuple[int, ...]:
        """Offsets rho of the supervised queries in prefix order (q8 before q15, eq. prefix)."""
        return self.mode_spec.query_offsets(tuple(self.history_offsets))

    @property
    def trains_flow(self) -> bool:
        return bool(self.query_offsets) and self.flow_loss_weight > 0

    # Dataset ---------------------------------------------------------------------------------------------------
    @property
    def observation_delta_indices(self) -> None:
        # State and every other observation stay single-frame (as pi05 without MEM).
        return None

    @property
    def image_observation_delta_indices(self) -> list[int] | None:
        """History-camera frames [-15, -8, 0]. LeRobot 0.7 would apply them to every camera; the plugin's dataset
        hook (dataset_hooks.py) gives them to the history camera only. mem: pi05's MEM indices, on every camera
        (LeRobot's own resolve_delta_timestamps)."""
        if self.uses_memory:
            return super().image_observation_delta_indices
        if not self.uses_history:
            return None
        return [-o for o in self.history_frame_offsets] + [0]

    def resolve_history_camera(self, camera_keys: list[str], source: str) -> str:
        """Pick/validate the history camera against the cameras of `source` (a dataset or the policy features)."""
        if self.history_camera is None:
            if not camera_keys:
                raise ValueError(f"history_mode={self.history_mode!r} needs a camera, but {source} has none")
            self.history_camera = camera_keys[0]
            logging.info("temporalflow: history_camera not set, using %s (first camera of %s)", camera_keys[0], source)
        elif self.history_camera not in camera_keys:
            raise ValueError(
                f"history_camera={self.history_camera!r} is not a camera of {source}; available: {camera_keys}"
            )
        return self.history_camera

    def validate_features(self) -> None:
        # Flow labels are supervision, not inputs: keep them out of input_features, normalization and the state
        # tokenizer (make_policy classifies every non-image observation.* key as STATE, feature_utils.py).
        for key in [k for k in self.input_features if is_flow_label_key(k)]:
            self.input_features.pop(key)
        super().validate_features()
        if self.uses_history:
            cams = [k for k, ft in self.input_features.items() if ft.type is FeatureType.VISUAL]
            cams = [k for k in cams if ".empty_camera_" not in k]
            self.resolve_history_camera(cams, "the policy's input_features")


def _whole_offsets(raw) -> tuple[tuple[int, ...], str | None]:
    """history_offsets as whole frame counts, and what is wrong with them (None: nothing).

    int() would truncate (15.7, 8.2) to (15, 8) silently: frames are counted in whole ticks, so only whole numbers are
    offsets (15.0 from a YAML/JSON float is 15). Longest first is the prefix order (eq. prefix) and the frames' slots."""
    raw = tuple(raw) if isinstance(raw, (tuple, list)) else (raw,)
    whole = all(isinstance(o, numbers.Integral) and not isinstance(o, bool)
                or isinstance(o, float) and o.is_integer() for o in raw)
    offsets = tuple(int(o) for o in raw) if whole else ()
    problem = ("no offset" if not raw else "not whole frame counts" if not whole
               else "not positive" if min(offsets) <= 0 else "repeated" if len(set(offsets)) < len(offsets)
               else "not longest first" if list(offsets) != sorted(offsets, reverse=True) else None)
    return offsets, problem
