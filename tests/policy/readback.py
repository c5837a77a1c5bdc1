"""The device read-back probe shared by the policy tests: every torch.Tensor method that hands a value to the host
(on a GPU each one waits for the device's queue to drain), refused or counted inside a context."""

from __future__ import annotations

import collections
import contextlib

import torch

READ_BACKS = ("tolist", "item", "__bool__", "__int__", "__float__", "__index__", "nonzero", "numpy", "cpu")


@contextlib.contextmanager
def _patched(wrap):
    """torch.Tensor's READ_BACKS replaced by wrap(name, original) for the context, restored after."""
    saved = {name: getattr(torch.Tensor, name) for name in READ_BACKS}
    try:
        for name, method in saved.items():
            setattr(torch.Tensor, name, wrap(name, method))
        yield
    finally:
        for name, method in saved.items():
            setattr(torch.Tensor, name, method)


@contextlib.contextmanager
def no_read_back():
    """Every Tensor method that hands a value to the host raises inside this context."""

    def refuse(name, _original):
        def method(self, *args, **kwargs):
            raise AssertionError(f"Tensor.{name} read a value back from the device")
        return method

    with _patched(refuse):
        yield


@contextlib.contextmanager
def counted_read_backs():
    """Yields a Counter {method name: calls} of the read-backs made inside the context; the calls go through."""
    calls = collections.Counter()

    def count(name, original):
        def method(self, *args, **kwargs):
            calls[name] += 1
            return original(self, *args, **kwargs)
        return method

    with _patched(count):
        yield calls
