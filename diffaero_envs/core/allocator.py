"""CPU allocator setting for large batches: keep freed memory in the process (glibc malloc).

A step at thousands of envs allocates and frees tensors of several MB (a multi-agent
observation at 4096 worlds of 8 agents is 12.7 MB). glibc's malloc serves such blocks with
``mmap`` and gives them back on free (``munmap``, or a trim of the heap top), so the next
step faults every page in again: on the 2-core benchmark CPU that was 10–30 % of an eager
multi-agent step (``benchmarks/results/fps_ma_cpu_tuned_malloc.json``). PyTorch's CPU
allocator has no cache of its own; its performance guide suggests jemalloc or tcmalloc
(``LD_PRELOAD``). :func:`keep_freed_memory` is the in-process glibc equivalent of
``MALLOC_MMAP_THRESHOLD_=268435456 MALLOC_TRIM_THRESHOLD_=1073741824``: it changes malloc for
the whole process (memory freed by tensors stays reserved by it, up to the trim threshold),
so it is opt-in and never called by the package itself.
"""

from __future__ import annotations

import ctypes
import platform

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
