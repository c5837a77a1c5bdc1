"""Inference-time history: the per-episode buffer + async feature cache, and the policy-server entry point."""

from .history_cache import HistoryCache

__all__ = ["HistoryCache"]
