"""Keeping freed memory for the next render (glibc only).

A render allocates and frees some 100 MB of sample arrays per chunk (rays, hits, radiance, replay records). By
default glibc serves each block over 128 kB with a fresh mmap and unmaps it on free, so every render faults all
of its pages in again (about 10 % of a 256x256 forward pass on this project's 2-core machine). `keep_freed_memory`
raises the mmap threshold to its maximum (32 MB) and the trim threshold to TRIM_BYTES, so that freed blocks stay
in the heap and are reused: the resident size stays near its peak instead of falling back between renders. Called
on import; set INVRENDER_KEEP_FREED_MEMORY=0 to leave the allocator as it is.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os

M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3  # mallopt parameters, glibc's malloc.h
MMAP_BYTES = 32 << 20  # glibc's largest mmap threshold on 64-bit systems
TRIM_BYTES = 256 << 20


def keep_freed_memory() -> bool:
    """Ask glibc's malloc to reuse freed blocks instead of returning them to the system. -> whether it applied
    (False on other C libraries, or when INVRENDER_KEEP_FREED_MEMORY=0)."""
    if os.environ.get("INVRENDER_KEEP_FREED_MEMORY", "1") == "0":
        return False
    name = ctypes.util.find_library("c")
    if name is None:
        return False
    try:
        libc = ctypes.CDLL(name)
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    return bool(mallopt(M_MMAP_THRESHOLD, MMAP_BYTES)) and bool(mallopt(M_TRIM_THRESHOLD, TRIM_BYTES))
