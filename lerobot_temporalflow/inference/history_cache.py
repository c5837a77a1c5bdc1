"""Per-episode history of the history camera at inference, with the asynchronous feature cache of paper §III-D.

Every control step's frame enters a timestamped buffer (eq. cachewrite). Because the chunk length and the offsets
are fixed, the frames the *next* replan needs (t'-15 and t'-8, t' = t + n_action_steps) are known while the current
chunk executes; in ``async`` mode a single background worker (a thread; on CUDA with its own stream) encodes them as
they arrive, so at the replan only the current frame is encoded on the critical path (eq. cacheread, latency).
``naive`` encodes both history frames at every replan (the paper's baseline: three encodes per replan).

Beyond the paper: given ``prepare`` (the policy's background pass, ``TemporalFlowPytorch.prepare_history_frame``),
the ``async`` worker also runs each needed frame through every VLM layer in the role the coming replan reads it in
(V15 or V8) and keeps its per-layer K/V. A history frame's tokens read only that frame and sit at fixed positions,
so those K/V do not depend on the replan's observation; the replan then runs the VLM over P_std and the queries
only (``encode_prefix_cached``), and its cost approaches pi0.5's. A replan whose history is padded (the episode
start) takes features and the full prefix pass, exactly as without ``prepare``.

At an episode start the missing history is the earliest frame, marked invalid (``is_pad``) exactly as LeRobot's
dataset clamps indices and sets ``_is_pad`` (``LeRobotDataset._get_query_indices``). Frames older than the longest
offset are evicted, and features (and prepared K/V) are kept only where some scheduled replan reads them, so
memory does not grow with the episode. Both modes call the same ``encode`` on the same (B, C, H, W)
frame, so their features are bitwise identical; with ``prepare`` the actions agree with naive's to float summation
order (max |delta| <= 1e-5 in fp32, tests/inference/test_background_pass.py).

A replan reads the history of the latest observed step. Replans normally follow the chunk schedule
(``select_action``: every ``n_action_steps`` steps from step 0); at a replan off it (a repeated
``predict_action_chunk``) a history feature the worker did not precompute is encoded on the critical path (counted
in ``encodes_on_critical_path``), never read wrong.
"""

from __future__ import annotations

import logging
import threading
import weakref
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, fields, is_dataclass
from typing import Any

import torch
from torch import Tensor

from .history_wire import source_step

logger = logging.getLogger(__name__)

THREAD_PREFIX = "temporalflow-history"  # tests look threads up by this name


def _shutdown(executor: ThreadPoolExecutor) -> None:
    executor.shutdown(wait=True, cancel_futures=True)


def _tensors(obj: Any) -> Iterator[torch.Tensor]:
    """Every tensor inside a worker result (a feature tensor, or a prepared HistoryKV's nested layers)."""
    if isinstance(obj, torch.Tensor):
        yield obj
    elif isinstance(obj, (tuple, list)):
        for item in obj:
            yield from _tensors(item)
    elif is_dataclass(obj):
        for field in fields(obj):
            yield from _tensors(getattr(obj, field.name))


@dataclass
class ReplanHistory:
    """What one replan reads. Either ``prepared`` (one background-pass result per history frame, prefix order:
    every source valid and ``prepare`` given) or ``features`` (B, H, N, D) for the full prefix pass."""

    features: torch.Tensor | None
    is_pad: torch.Tensor  # (B, H) bool
    sources: list[int]
    prepared: list[Any] | None = None


class HistoryCache:
    def __init__(
        self,
        encode: Callable[[Tensor], Tensor],
        offsets: tuple[int, ...],
        n_action_steps: int,
        mode: str = "async",
        prepare: Callable[[Tensor, int], Any] | None = None,
    ):
        if mode not in ("async", "naive"):
            raise ValueError(f"history_cache={mode!r}: expected 'async' or 'naive'")
        if n_action_steps < 1:
            raise ValueError(f"n_action_steps={n_action_steps}: must be >= 1")
        if not offsets or min(offsets) <= 0:
            raise ValueError(f"history offsets {offsets!r}: expected positive frame offsets")
        self.encode = encode
        # (features (B, N, D), rho) -> the frame's background-pass result in the role of offset rho; async only.
        self.prepare = prepare if mode == "async" else None
        self.offsets = tuple(int(o) for o in offsets)  # prefix order, e.g. (15, 8)
        self.n_action_steps = int(n_action_steps)
        self.mode = mode
        self._executor: ThreadPoolExecutor | None = None
        self._finalizer = None
        self._stream = None  # the worker's CUDA stream, created with the first CUDA frame
        # observe / history_at_replan may come from different threads (a caller's control loop and its inference
        # thread): one lock keeps the episode's state consistent. Worker jobs never touch it (see _submit).
        self._lock = threading.RLock()
        self.reset()

    # State ---------------------------------------------------------------------------------------------------
    def reset(self) -> None:
        """Forget the episode (and stop the worker; a new one starts lazily)."""
        with self._lock:
            self._reset()

    def _reset(self) -> None:
        if getattr(self, "step", 0) > 0:
            logger.info("%s", self.summary())
        self.close()
        self.step = 0  # index of the next observation
        self.batch_size: int | None = None
        self._device = torch.device("cpu")  # of the episode's frames
        self.next_replan = 0  # the schedule's next replan step (select_action replans at 0, n, 2n, ...)
        self.frames: dict[int, Tensor] = {}
        self.features: dict[int, Future | Tensor] = {}
        self.prepared: dict[tuple[int, int], Future | Any] = {}  # (step, rho) -> background-pass result
        # Worker exceptions, shared with the done-callbacks (which must not reference self: see _submit).
        self._errors: list[BaseException] = []
        self.encodes_on_critical_path = 0  # history encodes done synchronously at a replan (for tests/benchmarks)
        self.encodes_in_worker = 0  # encodes submitted to the worker
        self.prepares_in_worker = 0  # background VLM passes submitted to the worker
        self.prepares_on_critical_path = 0  # background passes a replan had to run itself (off-schedule replans)
        self.replans = 0
        self._first_full_replan: int | None = None

    def close(self) -> None:
        if self._finalizer is not None:
            self._finalizer()  # shuts the executor down, waiting for a running encode
        self._executor, self._finalizer = None, None

    def _worker(self) -> ThreadPoolExecutor:
        if self._executor is None:
            self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix=THREAD_PREFIX)
            # No thread outlives the cache: garbage collection of the cache shuts the worker down too.
            self._finalizer = weakref.finalize(self, _shutdown, self._executor)
        return self._executor

    def summary(self) -> str:
        """One line per episode (logged at reset): shows the cache ran, and where its encodes happened."""
        return (
            f"temporalflow history cache ({self.mode}): {self.step} steps, {self.replans} replans, "
            f"{self.encodes_in_worker} history encodes in the worker, {self.encodes_on_critical_path} on the "
            f"critical path"
            + (
                f"; {self.prepares_in_worker} background VLM passes in the worker, "
                f"{self.prepares_on_critical_path} on the critical path"
                if self.prepare is not None
                else ""
            )
        )

    @property
    def num_entries(self) -> int:
        """Frames + features + prepared K/V held (bounded independently of the episode length)."""
        return len(self.frames) + len(self.features) + len(self.prepared)

    # Which steps are needed ----------------------------------------------------------------------------------
    def source_step(self, t: int, rho: int) -> tuple[int, bool]:
        """Frame step read for offset rho at replan t, and whether it is padding (history_wire.source_step)."""
        return source_step(t, rho)

    def _replan_needs(self, r: int) -> tuple[set[int], set[tuple[int, int]]]:
        """What replan r reads: feature steps (padded history: the full pass) or (step, rho) background passes."""
        sources = [self.source_step(r, rho) for rho in self.offsets]
        if self.prepare is not None and not any(pad for _, pad in sources):
            return set(), {(s, rho) for rho, (s, _) in zip(self.offsets, sources, strict=True)}
        return {s for s, _ in sources}, set()

    def _scheduled_needs(self) -> tuple[set[int], set[tuple[int, int]]]:
        """What the scheduled replans next_replan, next_replan + n, ... read, up to the last replan that can read a
        frame already observed (replan r reads frames >= r - max(offsets))."""
        steps, prepared, r = set(), set(), self.next_replan
        while r - max(self.offsets) <= self.step - 1:
            more_steps, more_prepared = self._replan_needs(r)
            steps |= more_steps
            prepared |= more_prepared
            r += self.n_action_steps
        return steps, prepared

    def _oldest_readable(self) -> int:
        """No replan, on schedule or not, reads a frame older than this (a replan reads the latest step's history)."""
        return self.step - 1 - max(self.offsets)

    def _evict(self) -> None:
        oldest = self._oldest_readable()
        needed_steps, needed_prepared = self._scheduled_needs()
        # Frames of the last max(offsets) steps stay, so a replan off the schedule (a repeated
        # predict_action_chunk) re-encodes what it reads; features and prepared K/V only where a scheduled replan
        # reads them. (a padded source reads frame 0 only while oldest <= 0, so s >= oldest covers it)
        for s in [s for s in self.frames if s < oldest]:
            del self.frames[s]
        for s in list(self.features):
            if s < oldest or s not in needed_steps:
                del self.features[s]
        for key in list(self.prepared):
            if key[0] < oldest or key not in needed_prepared:
                del self.prepared[key]

    def _raise_worker_error(self) -> None:
        if self._errors:
            err = self._errors[0]
            raise RuntimeError(f"the history-cache worker failed while encoding a history frame: {err!r}") from err

    # API -----------------------------------------------------------------------------------------------------
    def observe(self, frame: Tensor) -> int:
        """Record the history camera's preprocessed frame (B, C, H, W) of the current control step; returns its step."""
        with self._lock:
            return self._observe(frame)

    def _observe(self, frame: Tensor) -> int:
        self._raise_worker_error()
        if frame.dim() != 4:
            raise ValueError(f"history cache: expected one (B, C, H, W) frame per step, got {tuple(frame.shape)}")
        if self.batch_size is None:
            self.batch_size = frame.shape[0]
        elif frame.shape[0] != self.batch_size:
            raise ValueError(
                f"batch size changed from {self.batch_size} to {frame.shape[0]} within an episode: call "
                "policy.reset() before starting episodes with a different number of environments"
            )
        s = self.step
        self._device = frame.device
        self.frames[s] = frame
        self.step += 1
        # Precompute only for a replan after this step (eq. cachewrite); a frame a replan reads at its own step
        # (the episode start: every source is frame 0) is encoded there, as the paper's cache is bypassed until
        # both history entries exist.
        if self.mode == "async":
            steps, prepared = set(), set()
            for r in self._scheduled_replans_after(s):
                more_steps, more_prepared = self._replan_needs(r)
                steps |= more_steps
                prepared |= more_prepared
            roles = sorted(rho for step, rho in prepared if step == s)
            if s in steps or roles:
                features = self._submit(lambda frame=frame, encode=self.encode: encode(frame), inputs=(frame,))
                self.encodes_in_worker += 1
                if s in steps:
                    self.features[s] = features
                for rho in roles:
                    # FIFO on one worker: the encode above has finished when this runs
                    self.prepared[(s, rho)] = self._submit(
                        lambda rho=rho, features=features, prepare=self.prepare: prepare(features.result(), rho)
                    )
                    self.prepares_in_worker += 1
        self._evict()
        return s

    def _scheduled_replans_after(self, s: int) -> range:
        """Scheduled replans r > s that may read frame s (r <= s + max offset, or any early replan for frame 0)."""
        first = self.next_replan
        if first <= s:
            first += ((s - first) // self.n_action_steps + 1) * self.n_action_steps
        return range(first, s + max(self.offsets) + 1, self.n_action_steps)

    def _submit(self, job: Callable[[], Any], inputs: tuple[Tensor, ...] = ()) -> Future:
        """Run ``job`` on the worker (on CUDA, on the worker's stream); ``inputs``: caller tensors it reads."""
        # The job closes over encode/prepare and its inputs, never self: a running job must not keep the cache alive
        # (the cache's finalizer would then run on the worker thread and try to join it).
        errors = self._errors
        stream = ready = None
        if self._device.type == "cuda":
            if self._stream is None:
                self._stream = torch.cuda.Stream(device=self._device)
            stream, ready = self._stream, torch.cuda.Event()
            stream.wait_stream(torch.cuda.current_stream(self._device))  # the frame is produced on the caller's
            for tensor in inputs:
                tensor.record_stream(stream)  # the allocator must not reuse the frame while the worker reads it

        def run() -> Any:
            with torch.no_grad():
                if stream is None:
                    return job()
                with torch.cuda.stream(stream):
                    out = job()
                    ready.record(stream)
                return out

        def on_done(f: Future) -> None:
            if not f.cancelled() and f.exception() is not None:
                errors.append(f.exception())

        future = self._worker().submit(run)
        future.cuda_ready = ready  # type: ignore[attr-defined]
        future.add_done_callback(on_done)
        return future

    def _result(self, future: Future, what: str) -> Any:
        try:
            out = future.result()  # re-raises a worker exception here, in the caller
        except Exception as err:
            raise RuntimeError(f"the history-cache worker failed while {what}: {err!r}") from err
        if future.cuda_ready is not None:  # type: ignore[attr-defined]
            current = torch.cuda.current_stream(self._device)
            current.wait_event(future.cuda_ready)  # type: ignore[attr-defined]
            for tensor in _tensors(out):
                tensor.record_stream(current)
        return out

    def _feature(self, s: int) -> Tensor:
        entry = self.features.get(s)
        if isinstance(entry, Future):
            out = self._result(entry, f"encoding step {s}")
            self.features[s] = out
            return out
        if entry is not None:
            return entry
        out = self._encode_now(s)
        self.features[s] = out  # a later replan may read it too (frame 0 at the episode start)
        return out

    def _prepared(self, s: int, rho: int) -> Any:
        entry = self.prepared.get((s, rho))
        if isinstance(entry, Future):
            out = self._result(entry, f"preparing step {s} as the history frame at t-{rho}")
            self.prepared[(s, rho)] = out
            return out
        if entry is not None:
            return entry
        # off the schedule (a repeated predict_action_chunk): computed here, never read wrong
        self.prepares_on_critical_path += 1
        with torch.no_grad():
            out = self.prepare(self._feature(s), rho)
        self.prepared[(s, rho)] = out
        return out

    def _encode_now(self, s: int) -> Tensor:
        if s not in self.frames:
            raise RuntimeError(
                f"history frame of step {s} was evicted or never observed (latest step {self.step - 1}): a replan "
                f"reads the history of the latest step"
            )
        self.encodes_on_critical_path += 1
        with torch.no_grad():
            return self.encode(self.frames[s])

    def history_at_replan(self) -> ReplanHistory:
        """What a replan at the latest observed step reads: prepared K/V or features, is_pad, source steps."""
        with self._lock:
            return self._history_at_replan()

    def _history_at_replan(self) -> ReplanHistory:
        self._raise_worker_error()
        if self.step == 0:
            raise RuntimeError("history_at_replan() before any observation")
        t = self.step - 1
        sources = [self.source_step(t, rho) for rho in self.offsets]
        steps = [s for s, _ in sources]
        padded = any(pad for _, pad in sources)
        use_prepared = self.prepare is not None and not padded
        if self._first_full_replan is None and not padded:
            self._first_full_replan = t
            store = self.prepared if use_prepared else self.features
            keys = list(zip(steps, self.offsets, strict=True)) if use_prepared else steps
            ready = sum(key in store for key in keys)
            logger.info(
                "temporalflow history cache (%s): first replan with full history at step %d reads steps %s "
                "(%d/%d %s by the worker)", self.mode, t, steps, ready, len(steps),
                "prepared (VLM K/V)" if use_prepared else "precomputed",
            )
        feats = prepared = None
        if use_prepared:
            prepared = [self._prepared(s, rho) for s, rho in zip(steps, self.offsets, strict=True)]
        elif self.mode == "naive":
            feats = torch.stack([self._encode_now(s) for s in steps], dim=1)  # H x (B, N, D) -> (B, H, N, D)
        else:
            feats = torch.stack([self._feature(s) for s in steps], dim=1)  # H x (B, N, D) -> (B, H, N, D)
        self.next_replan = max(self.next_replan, t + self.n_action_steps)
        self.replans += 1
        self._evict()
        is_pad = torch.tensor([[pad for _, pad in sources]], device=self._device).expand(self.batch_size, -1)
        return ReplanHistory(feats, is_pad, steps, prepared)
