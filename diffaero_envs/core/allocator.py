"""Memory of large batches: the check that ``num_envs`` fits, and a CPU allocator setting.

:func:`check_num_envs_fit` compares an estimate of a batch's memory with what the device has
free, before anything is allocated (:func:`available_bytes`: CUDA's free memory, or Linux's
``MemAvailable`` capped by the cgroup limit; unknown elsewhere, and then nothing is checked).

CPU allocator setting for large batches: keep freed memory in the process (glibc malloc).

A step at thousands of envs allocates and frees tensors of several MB (a multi-agent
observation at 4096 worlds of 8 agents is 12.7 MB). glibc's malloc serves such blocks with
``mmap`` and gives them back on free (``munmap``, or a trim of the heap top), so the next
step faults every page in again, a large share of an eager multi-agent step (figures in
docs/PERFORMANCE.md, ``benchmarks/results/fps_ma_cpu_tuned_malloc.json``). PyTorch's CPU
allocator has no cache of its own; its performance guide suggests jemalloc or tcmalloc
(``LD_PRELOAD``). :func:`keep_freed_memory` is the in-process glibc equivalent of
``MALLOC_MMAP_THRESHOLD_=268435456 MALLOC_TRIM_THRESHOLD_=1073741824``: it changes malloc for
the whole process (memory freed by tensors stays reserved by it, up to the trim threshold),
so it is opt-in and never called by the package itself.
"""

from __future__ import annotations

import ctypes
import os
import platform
from pathlib import Path

import torch

# mallopt parameters (glibc <malloc.h>)
M_TRIM_THRESHOLD = -1
M_MMAP_THRESHOLD = -3
MAX_INT = 2**31 - 1  # mallopt takes a C int


def keep_freed_memory(mmap_threshold: int = 256 * 2**20, trim_threshold: int = 2**30) -> bool:
    """Let glibc malloc keep freed large blocks for reuse instead of returning them to the OS.

    Call it once at the start of a CPU training or benchmark process, e.g.
    ``diffaero_envs.keep_freed_memory()``; it does not matter for CUDA tensors.

    Args:
        mmap_threshold: blocks of at least this many bytes are still served by ``mmap``
            (default 256 MiB); smaller ones come from the heap and are reused.
        trim_threshold: free memory at the top of the heap beyond this many bytes is
            returned to the OS (default 1 GiB).

    Returns:
        ``True`` if both settings were applied, ``False`` where the C library is not glibc
        (macOS, Windows, musl): nothing is changed there.

    Raises:
        ValueError: a threshold that is not a positive int below 2**31.

    """
    for name, value in (("mmap_threshold", mmap_threshold), ("trim_threshold", trim_threshold)):
        if isinstance(value, bool) or not isinstance(value, int) or not 0 < value <= MAX_INT:
            raise ValueError(f"{name} must be an int in (0, 2**31 - 1] bytes, got {value!r}")
    libc = _glibc()
    if libc is None:
        return False
    applied = libc.mallopt(M_MMAP_THRESHOLD, mmap_threshold) == 1
    return libc.mallopt(M_TRIM_THRESHOLD, trim_threshold) == 1 and applied


def _glibc() -> ctypes.CDLL | None:
    """The process's glibc, or ``None`` elsewhere."""
    if platform.system() != "Linux":
        return None
    try:
        libc = ctypes.CDLL("libc.so.6")
    except OSError:
        return None
    if not hasattr(libc, "gnu_get_libc_version") or not hasattr(libc, "mallopt"):
        return None  # e.g. musl
    libc.mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
    libc.mallopt.restype = ctypes.c_int
    return libc


def available_bytes(device: torch.device) -> int | None:
    """Bytes free for new tensors on ``device``, or ``None`` where that is unknown."""
    if device.type == "cuda":
        return int(torch.cuda.mem_get_info(device)[0])
    if device.type != "cpu":
        return None
    known = [b for b in (_meminfo_available(), _cgroup_free()) if b is not None]
    return min(known) if known else None


def check_num_envs_fit(num_envs: int, bytes_per_env: int, device: torch.device) -> None:
    """Raise ``ValueError`` (naming ``num_envs``) if the estimate exceeds the free memory.

    ``bytes_per_env`` is an estimate from below (a batch that fits is never rejected); nothing
    is checked where the free memory is unknown.
    """
    free = available_bytes(device)
    need = num_envs * bytes_per_env
    if free is None or need <= free:
        return
    raise ValueError(
        f"num_envs={num_envs} needs an estimated {need} bytes ({need / 2**30:.1f} GiB, "
        f"{bytes_per_env} bytes per env) on {device}, but only {free} bytes "
        f"({free / 2**30:.1f} GiB) are available; use num_envs <= {free // bytes_per_env}"
    )


def _meminfo_available() -> int | None:
    """Linux's estimate of memory available without swapping (``MemAvailable``)."""
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024  # kB
    except (OSError, ValueError, IndexError):
        pass
    try:  # other POSIX systems: free physical pages
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (AttributeError, OSError, ValueError):
        return None


def _cgroup_free() -> int | None:
    """What the process's cgroup (v2, else v1) still allows, or ``None`` without a limit."""
    for limit, usage in (
        ("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory.current"),
        (
            "/sys/fs/cgroup/memory/memory.limit_in_bytes",
            "/sys/fs/cgroup/memory/memory.usage_in_bytes",
        ),
    ):
        try:
            cap, used = Path(limit).read_text().strip(), Path(usage).read_text().strip()
        except OSError:
            continue
        if cap == "max" or not (cap.isdigit() and used.isdigit()):
            return None
        if int(cap) >= 2**62:  # v1 writes "no limit" as a huge number
            return None
        return max(int(cap) - int(used), 0)
    return None
