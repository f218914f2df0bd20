"""keep_freed_memory: glibc keeps freed large blocks, so re-allocating them faults no pages."""

from __future__ import annotations

import platform
import subprocess
import sys

import pytest

from diffaero_envs import keep_freed_memory
from diffaero_envs.core.allocator import _glibc

# In a child process (the setting is process-wide): page faults of five 40 MB tensors, each
# allocated, filled and freed, before and after the call. 40 MB is above glibc's largest
# dynamic mmap threshold (32 MB), so by default every one is a fresh mapping.
CHILD = """
import resource, torch
import diffaero_envs

def faults():
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(5):
        torch.ones(10 * 2**20).sum()
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before

torch.ones(10).sum()
default = faults()
applied = diffaero_envs.keep_freed_memory()
faults()  # the first block after the call grows the heap once
print(applied, default, faults())
"""


@pytest.mark.skipif(_glibc() is None, reason="glibc malloc only")
def test_freed_large_blocks_are_reused_without_page_faults():
    out = subprocess.run([sys.executable, "-c", CHILD], capture_output=True, text=True, check=True)
    applied, default, kept = out.stdout.split()
    pages = 5 * 40 * 2**20 // 4096
    assert applied == "True"
    assert int(default) > 0.8 * pages  # every tensor faulted its pages in
    assert int(kept) < 0.05 * pages


@pytest.mark.parametrize("bad", [0, -5, 2**31, 1.5, True, "1"])
def test_bad_thresholds_raise(bad):
    with pytest.raises(ValueError, match="threshold"):
        keep_freed_memory(mmap_threshold=bad)
    with pytest.raises(ValueError, match="threshold"):
        keep_freed_memory(trim_threshold=bad)


@pytest.mark.skipif(platform.system() == "Linux", reason="non-glibc platforms")
def test_other_platforms_change_nothing():
    assert keep_freed_memory() is False
