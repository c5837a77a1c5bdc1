"""Per-episode history of the history camera at inference, with the asynchronous feature cache of paper §III-D.

Every control step's frame enters a timestamped buffer (eq. cachewrite). Because the chunk length and the offsets
are fixed, the frames the *next* replan needs (t'-15 and t'-8, t' = t + n_action_steps) are known while the current
chunk executes; in ``async`` mode a single background worker (a thread; on CUDA with its own stream) encodes them as
they arrive, so at the replan only the current frame is encoded on the critical path (eq. cacheread, latency).
``naive`` encodes both history frames at every replan (the paper's baseline: three encodes per replan).

At an episode start the missing history is the earliest frame, marked invalid (``is_pad``) exactly as LeRobot's
dataset clamps indices and sets ``_is_pad``. Entries no future replan can read are evicted, so memory does not grow
with the episode. Both modes call the same ``encode`` on the same (B, C, H, W) frame, so their features, and hence
actions, are bitwise identical.
"""

from __future__ import annotations

import weakref
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor

import torch
from torch import Tensor


def _shutdown(executor: ThreadPoolExecutor) -> None:
    executor.shutdown(wait=True, cancel_futures=True)


class HistoryCache:
    def __init__(
        self,
        encode: Callable[[Tensor], Tensor],
        offsets: tuple[int, ...],
        n_action_steps: int,
        mode: str = "async",
    ):
        if mode not in ("async", "naive"):
            raise ValueError(f"history_cache={mode!r}: expected 'async' or 'naive'")
        self.encode = encode
        self.offsets = tuple(offsets)  # prefix order, e.g. (15, 8)
        self.n_action_steps = n_action_steps
        self.mode = mode
        self._executor: ThreadPoolExecutor | None = None
        self._finalizer = None
        self.reset()

    # State ---------------------------------------------------------------------------------------------------
    def reset(self) -> None:
        """Forget the episode (and stop the worker; a new one starts lazily)."""
        self.close()
        self.step = 0  # index of the next observation
        self.batch_size: int | None = None
        self.next_replan = 0
        self.frames: dict[int, Tensor] = {}
        self.features: dict[int, Future | Tensor] = {}
        self.encodes_on_critical_path = 0  # history encodes done synchronously at a replan (for tests/benchmarks)

    def close(self) -> None:
        if self._finalizer is not None:
            self._finalizer()  # shuts the executor down, waiting for a running encode
        self._executor, self._finalizer = None, None

    def _worker(self) -> ThreadPoolExecutor:
        if self._executor is None:
            self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="temporalflow-history")
            # No thread outlives the cache: garbage collection of the cache shuts the worker down too.
            self._finalizer = weakref.finalize(self, _shutdown, self._executor)
        return self._executor

    # Which steps are needed ----------------------------------------------------------------------------------
    def source_step(self, t: int, rho: int) -> tuple[int, bool]:
        """Frame step read for offset rho at replan t, and whether it is padding (before the episode start)."""
        return (t - rho, False) if t - rho >= 0 else (0, True)

    def _needed_by_future_replans(self, horizon: int) -> set[int]:
        """Steps read by replans next_replan, next_replan + n, ... up to `horizon` steps after the current one."""
        needed, r = set(), self.next_replan
        while r <= self.step + horizon:
            needed.update(self.source_step(r, rho)[0] for rho in self.offsets)
            r += self.n_action_steps
        return needed

    def _evict(self) -> None:
        keep = self._needed_by_future_replans(max(self.offsets) + self.n_action_steps)
        for store in (self.frames, self.features):
            for s in [s for s in store if s not in keep]:
                del store[s]

    # API -----------------------------------------------------------------------------------------------------
    def observe(self, frame: Tensor) -> int:
        """Record the history camera's preprocessed frame (B, C, H, W) of the current control step; returns its step."""
        if self.batch_size is None:
            self.batch_size = frame.shape[0]
        elif frame.shape[0] != self.batch_size:
            raise ValueError(
                f"batch size changed from {self.batch_size} to {frame.shape[0]} within an episode: call "
                "policy.reset() before starting episodes with a different number of environments"
            )
        s = self.step
        self.frames[s] = frame
        self.step += 1
        if self.mode == "async" and s in self._needed_by_future_replans(max(self.offsets) + self.n_action_steps):
            self.features[s] = self._submit(frame)
        self._evict()
        return s

    def _submit(self, frame: Tensor) -> Future:
        stream = torch.cuda.Stream(device=frame.device) if frame.is_cuda else None
        ready = torch.cuda.Event() if frame.is_cuda else None
        if frame.is_cuda:  # the worker's stream must see the frame the caller's stream produced
            stream.wait_stream(torch.cuda.current_stream(frame.device))

        def run() -> Tensor:
            with torch.no_grad():
                if stream is None:
                    return self.encode(frame)
                with torch.cuda.stream(stream):
                    out = self.encode(frame)
                    ready.record(stream)
                return out

        future = self._worker().submit(run)
        future.cuda_ready = ready  # type: ignore[attr-defined]
        return future

    def _feature(self, s: int) -> Tensor:
        entry = self.features.get(s)
        if isinstance(entry, Future):
            out = entry.result()  # re-raises a worker exception here, in the caller
            if entry.cuda_ready is not None:  # type: ignore[attr-defined]
                torch.cuda.current_stream(out.device).wait_event(entry.cuda_ready)  # type: ignore[attr-defined]
            self.features[s] = out
            return out
        if entry is not None:
            return entry
        if s not in self.frames:
            raise RuntimeError(f"history frame of step {s} was evicted or never observed (current step {self.step})")
        self.encodes_on_critical_path += 1
        with torch.no_grad():
            return self.encode(self.frames[s])

    def history_at_replan(self) -> tuple[Tensor, Tensor, list[int]]:
        """Features (B, H, N, D), is_pad (B, H) and source steps for a replan at the latest observed step."""
        if self.step == 0:
            raise RuntimeError("history_at_replan() before any observation")
        t = self.step - 1
        sources = [self.source_step(t, rho) for rho in self.offsets]
        if self.mode == "naive":
            feats = [self._encode_now(s) for s, _ in sources]
        else:
            feats = [self._feature(s) for s, _ in sources]
        self.next_replan = t + self.n_action_steps
        self._evict()
        is_pad = torch.tensor([[pad for _, pad in sources]], device=feats[0].device).expand(self.batch_size, -1)
        return torch.stack(feats, dim=1), is_pad, [s for s, _ in sources]  # (B, H, N, D)

    def _encode_now(self, s: int) -> Tensor:
        self.encodes_on_critical_path += 1
        with torch.no_grad():
            return self.encode(self.frames[s])
