"""The allocator setting made on import (memory.py): applied on glibc, left alone when the user opts out."""

from __future__ import annotations

import ctypes.util

import pytest

from invrender.memory import keep_freed_memory


def test_opt_out_leaves_the_allocator_alone(monkeypatch):
    monkeypatch.setenv("INVRENDER_KEEP_FREED_MEMORY", "0")
    assert keep_freed_memory() is False


@pytest.mark.skipif(ctypes.util.find_library("c") is None, reason="no C library found by ctypes")
def test_applies_on_glibc(monkeypatch):
    monkeypatch.delenv("INVRENDER_KEEP_FREED_MEMORY", raising=False)
    if not hasattr(ctypes.CDLL(ctypes.util.find_library("c")), "mallopt"):
        pytest.skip("the C library has no mallopt (not glibc)")
    assert keep_freed_memory() is True
