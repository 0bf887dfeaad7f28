"""Freed memory kept for the next frame (pipeline.memory): glibc's thresholds set once, in a
fresh process each time, and an operator's own settings left alone."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's malloc only")

# How many bytes of an 8 MiB array glibc mapped on its own (mallinfo2's hblkhd grows by the
# block when the allocation is served by mmap, and not when it comes from the heap).
PROBE = """
import ctypes, sys
import numpy as np
from fzascan.pipeline import memory

class MallInfo2(ctypes.Structure):
    _fields_ = [(n, ctypes.c_size_t) for n in
                ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks", "uordblks", "fordblks", "keepcost")]

libc = ctypes.CDLL(None)
libc.mallinfo2.restype = MallInfo2
if sys.argv[1] == "retain":
    print("set", memory.retain_freed_memory(), memory.retain_freed_memory())
before = libc.mallinfo2().hblkhd
a = np.ones(1 << 20)  # 8 MiB
print("mapped", libc.mallinfo2().hblkhd - before)
"""


def _probe(mode: str, **env: str) -> dict[str, str]:
    clean = {k: v for k, v in os.environ.items() if not k.startswith("MALLOC_")}
    out = subprocess.run(
        [sys.executable, "-c", PROBE, mode], env={**clean, **env}, capture_output=True, text=True, check=True
    ).stdout
    return {line.split(" ", 1)[0]: line.split(" ", 1)[1] for line in out.splitlines()}


def test_without_the_thresholds_a_frame_sized_array_is_a_fresh_mapping():
    assert int(_probe("plain")["mapped"]) >= 8 << 20


def test_retained_a_frame_sized_array_comes_from_the_heap_and_the_call_is_made_once():
    probe = _probe("retain")
    assert probe["set"] == "True True"  # the second call is the first's cached answer
    assert int(probe["mapped"]) == 0


def test_an_operators_own_malloc_settings_are_left_alone():
    probe = _probe("retain", MALLOC_TRIM_THRESHOLD_="131072")
    assert probe["set"] == "False False"
    assert int(probe["mapped"]) >= 8 << 20  # glibc's own behaviour, untouched
