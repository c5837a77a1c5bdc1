"""HistoryCache on its own, with an encoder whose output names the frame it encoded (no model needed)."""

from __future__ import annotations

import gc
import threading
import time

import pytest
import torch

from lerobot_temporalflow.inference.history_cache import THREAD_PREFIX, HistoryCache

OFFSETS = (15, 8)
B = 3


def frame_of(step: int, batch: int = B) -> torch.Tensor:
    """(B, C, H, W) frame whose pixels encode (step, row): row r of step s holds 1000 * s + r."""
    rows = torch.arange(batch, dtype=torch.float32)[:, None, None, None]
    return (1000.0 * step + rows).expand(batch, 3, 4, 4).clone()


def encode(frame: torch.Tensor) -> torch.Tensor:
    """(B, C, H, W) -> (B, N=2, D=3) features that carry the frame's id in every entry."""
    return frame[:, :1, :2, :3].reshape(frame.shape[0], 2, 3).clone()


def dataset_source(t: int, rho: int) -> tuple[int, bool]:
    """What LeRobotDataset yields for delta -rho at frame t of an episode starting at 0: clamp + is_pad."""
    return max(0, t - rho), t - rho < 0


def unpack(replan):
    """(features, is_pad, sources) of a replan that reads features (no ``prepare``)."""
    assert replan.prepared is None
    return replan.features, replan.is_pad, replan.sources


def live_workers() -> list[threading.Thread]:
    return [th for th in threading.enumerate() if th.name.startswith(THREAD_PREFIX) and th.is_alive()]


def run_episode(cache: HistoryCache, steps: int):
    """Drive the cache like select_action: observe every step, replan when the n-step queue is empty."""
    replans, queue = [], 0
    for s in range(steps):
        cache.observe(frame_of(s))
        if queue == 0:
            feats, is_pad, sources = unpack(cache.history_at_replan())
            replans.append((s, feats, is_pad, sources))
            queue = cache.n_action_steps
        queue -= 1
    return replans


@pytest.mark.parametrize("n_action_steps", [16, 1, 5, 7])
@pytest.mark.parametrize("mode", ["async", "naive"])
def test_history_at_every_replan_is_what_the_dataset_yields(mode, n_action_steps):
    cache = HistoryCache(encode, OFFSETS, n_action_steps, mode)
    replans = run_episode(cache, 100)
    assert [t for t, *_ in replans] == list(range(0, 100, n_action_steps))
    for t, feats, is_pad, sources in replans:
        expected = [dataset_source(t, rho) for rho in OFFSETS]
        assert sources == [s for s, _ in expected], t
        assert feats.shape == (B, 2, 2, 3)
        for h, (src, pad) in enumerate(expected):
            # features are exactly the encode of the source frame (all rows, row order kept)
            assert torch.equal(feats[:, h], encode(frame_of(src))), (t, h)
            assert is_pad[:, h].tolist() == [pad] * B, (t, h)
    cache.close()


@pytest.mark.parametrize("n_action_steps", [16, 1, 5])
def test_async_encodes_history_off_the_critical_path(n_action_steps):
    cache = HistoryCache(encode, OFFSETS, n_action_steps, "async")
    replans = run_episode(cache, 100)
    # Only the episode start may encode synchronously (frame 0 is read at the replan that observes it, n=16);
    # every other history frame was precomputed by the worker while the chunk executed.
    assert cache.encodes_on_critical_path <= 1
    distinct_sources = {s for *_, sources in replans for s in sources}
    # ... plus the frames already observed that the replans after the episode's end would read: each frame once
    after_end = range(replans[-1][0] + n_action_steps, 100 + max(OFFSETS), n_action_steps)
    distinct_sources |= {r - rho for r in after_end for rho in OFFSETS if 0 <= r - rho < 100}
    assert cache.encodes_in_worker + cache.encodes_on_critical_path == len(distinct_sources)
    naive = HistoryCache(encode, OFFSETS, n_action_steps, "naive")
    run_episode(naive, 100)
    assert naive.encodes_on_critical_path == 2 * len(replans)  # the paper's baseline: both history frames
    cache.close()


@pytest.mark.parametrize("n_action_steps", [16, 1, 5])
@pytest.mark.parametrize("mode", ["async", "naive"])
def test_memory_stays_bounded_over_a_long_episode(mode, n_action_steps):
    cache = HistoryCache(encode, OFFSETS, n_action_steps, mode)
    sizes = []
    queue = 0
    for s in range(200):
        cache.observe(frame_of(s))
        if queue == 0:
            cache.history_at_replan()
            queue = n_action_steps
        queue -= 1
        sizes.append(cache.num_entries)
        assert all(k >= s - max(OFFSETS) for k in cache.frames), (s, sorted(cache.frames))
    # Frames: the last max(OFFSETS) + 1 steps, so an off-schedule replan can re-encode what it reads. Features
    # (the expensive part) only where a scheduled replan reads them: n=16 reads 2 per replan, n=1 every frame once
    # within the last 15 steps.
    assert len(cache.frames) <= max(OFFSETS) + 1
    bound = max(OFFSETS) + 1 + (0 if mode == "naive" else {16: 2, 1: max(OFFSETS), 5: 5}[n_action_steps])
    assert max(sizes) <= bound, max(sizes)
    assert max(sizes[100:]) == max(sizes[50:100])  # steady state: no growth with episode length
    cache.close()


def test_reset_clears_the_episode():
    cache = HistoryCache(encode, OFFSETS, 16, "async")
    run_episode(cache, 40)
    assert cache.step == 40 and cache.num_entries > 0
    cache.reset()
    assert cache.step == 0 and cache.num_entries == 0 and cache.batch_size is None
    assert live_workers() == []
    # a new episode with another batch size starts from scratch: history is its own first frame, padded
    cache.observe(frame_of(7, batch=2))
    feats, is_pad, sources = unpack(cache.history_at_replan())
    assert sources == [0, 0] and is_pad.tolist() == [[True, True]] * 2
    assert torch.equal(feats[:, 0], encode(frame_of(7, batch=2)))
    cache.close()


def test_batch_size_change_without_reset_is_an_error():
    cache = HistoryCache(encode, OFFSETS, 16, "async")
    cache.observe(frame_of(0, batch=3))
    with pytest.raises(ValueError, match=r"batch size changed from 3 to 2 .*policy.reset\(\)"):
        cache.observe(frame_of(1, batch=2))
    cache.close()


def test_replan_before_any_observation_is_an_error():
    with pytest.raises(RuntimeError, match="before any observation"):
        HistoryCache(encode, OFFSETS, 16).history_at_replan()


@pytest.mark.parametrize("bad", [dict(mode="lazy"), dict(n_action_steps=0), dict(offsets=(15, 0))])
def test_invalid_settings_are_rejected(bad):
    kw = dict(encode=encode, offsets=OFFSETS, n_action_steps=16, mode="async") | bad
    with pytest.raises(ValueError):
        HistoryCache(**kw)


def test_worker_exception_reraises_in_the_caller():
    def failing(frame):
        if frame[0, 0, 0, 0] == 1000.0 * 8:  # step 8, which the replan at 16 reads as V8
            raise FloatingPointError("boom in the worker")
        return encode(frame)

    cache = HistoryCache(failing, OFFSETS, 16, "async")
    cache.observe(frame_of(0))
    cache.history_at_replan()
    with pytest.raises(RuntimeError, match="history-cache worker failed.*boom in the worker") as info:
        for s in range(1, 17):
            cache.observe(frame_of(s))
            time.sleep(0.001)
        cache.history_at_replan()
    assert isinstance(info.value.__cause__, FloatingPointError)
    # the cache stays failed (never silently drops the frame) until reset
    with pytest.raises(RuntimeError, match="boom"):
        cache.observe(frame_of(17))
    cache.reset()
    cache.observe(frame_of(0))
    cache.history_at_replan()
    cache.close()


def test_no_worker_thread_outlives_the_cache():
    def slow(frame):
        time.sleep(0.01)
        return encode(frame)

    for end in ("close", "reset", "gc"):
        cache = HistoryCache(slow, OFFSETS, 1, "async")
        for s in range(6):
            cache.observe(frame_of(s))  # queues encodes while the worker is busy
        assert len(live_workers()) == 1
        if end == "close":
            cache.close()
        elif end == "reset":
            cache.reset()
        else:
            del cache
            gc.collect()
        assert live_workers() == [], end


def test_replans_on_an_irregular_schedule_read_the_latest_step():
    """A caller with its own schedule (repeated predict_action_chunk calls) replans at the latest observation: each
    replan reads what the dataset yields at that step, the frames the worker did not precompute encoded on the spot."""
    cache = HistoryCache(encode, OFFSETS, 16, "async")
    for s in range(40):
        cache.observe(frame_of(s))
        if s in (0, 3, 21, 22, 39):  # an irregular schedule; the replan's step is the one just observed
            feats, is_pad, sources = unpack(cache.history_at_replan())
            expected = [dataset_source(s, rho) for rho in OFFSETS]
            assert sources == [src for src, _ in expected]
            assert all(torch.equal(feats[:, h], encode(frame_of(src))) for h, (src, _) in enumerate(expected))
            assert is_pad[0].tolist() == [pad for _, pad in expected]
    assert cache.num_entries <= 2 * (max(OFFSETS) + 1)
    cache.close()


def prepare(features: torch.Tensor, rho: int) -> tuple[torch.Tensor, int]:
    """A stand-in background pass that keeps what it was given: (features, offset rho of its role)."""
    return features.clone(), rho


@pytest.mark.parametrize("n_action_steps", [16, 1, 5, 7])
def test_prepared_history_is_the_frame_in_its_role_at_every_full_replan(n_action_steps):
    cache = HistoryCache(encode, OFFSETS, n_action_steps, "async", prepare=prepare)
    replans, queue, sizes = [], 0, []
    for s in range(120):
        cache.observe(frame_of(s))
        if queue == 0:
            replans.append((s, cache.history_at_replan()))
            queue = n_action_steps
        queue -= 1
        sizes.append(cache.num_entries)
    for t, replan in replans:
        expected = [dataset_source(t, rho) for rho in OFFSETS]
        assert replan.sources == [src for src, _ in expected]
        assert replan.is_pad[0].tolist() == [pad for _, pad in expected]
        if any(pad for _, pad in expected):  # the episode start: features and the full pass, as without prepare
            assert replan.prepared is None
            assert all(torch.equal(replan.features[:, h], encode(frame_of(src))) for h, (src, _) in enumerate(expected))
        else:
            assert replan.features is None
            for h, (src, _) in enumerate(expected):
                features, rho = replan.prepared[h]
                assert rho == OFFSETS[h] and torch.equal(features, encode(frame_of(src))), (t, h)
    full = [t for t, r in replans if r.prepared is not None]
    assert full and cache.prepares_in_worker >= 2 * len(full)
    assert cache.prepares_on_critical_path == 0 and cache.encodes_on_critical_path <= 1  # frame 0, at step 0
    assert max(sizes[60:]) == max(sizes[30:60])  # bounded: no growth with the episode
    assert "background VLM passes" in cache.summary()
    cache.close()


def test_off_schedule_replan_prepares_on_the_critical_path_and_is_never_wrong():
    cache = HistoryCache(encode, OFFSETS, 16, "async", prepare=prepare)
    for s in range(40):
        cache.observe(frame_of(s))
        if s % 16 == 0:
            cache.history_at_replan()
    replan = cache.history_at_replan()  # step 39: not on the schedule (next is 48)
    assert replan.sources == [24, 31]
    assert [(torch.equal(f, encode(frame_of(src))), rho) for (f, rho), src in zip(replan.prepared, [24, 31])] == [
        (True, OFFSETS[0]), (True, OFFSETS[1])
    ]
    assert cache.prepares_on_critical_path == 2
    cache.close()


def test_naive_mode_never_prepares():
    cache = HistoryCache(encode, OFFSETS, 16, "naive", prepare=prepare)
    run_episode(cache, 40)
    assert cache.prepares_in_worker == 0 and cache.encodes_in_worker == 0


def test_worker_exception_in_prepare_reraises_in_the_caller():
    def failing(features, rho):
        raise FloatingPointError("boom in the VLM pass")

    cache = HistoryCache(encode, OFFSETS, 16, "async", prepare=failing)
    with pytest.raises(RuntimeError, match="history-cache worker failed.*boom in the VLM pass"):
        for s in range(17):
            cache.observe(frame_of(s))
            if s % 16 == 0:
                cache.history_at_replan()
    cache.close()
