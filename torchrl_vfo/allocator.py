"""Keeping freed memory in the process: no page faults on every update's large tensors.

PyTorch's CPU allocator takes its memory from the C library's ``malloc``. glibc serves a block
above its *mmap threshold* (128 KiB at start, raised dynamically up to 32 MiB) with a fresh
``mmap`` and gives it back to the kernel when it is freed, and it trims the heap's free top
back to the kernel above its *trim threshold*. A training update allocates and frees the same
few-MiB tensors every step (autocast's bf16 weight copies, gradients under
``zero_grad(set_to_none=True)``, activations of ``[K, B, 512]`` stacked layers), so every step
page-faults them back in, and the kernel zeroes each page first: memory traffic on top of the
update's own, on a CPU whose updates are already memory-bound.

:func:`keep_freed_memory` sets both thresholds once (``mallopt``), so that freed blocks stay in
the heap and are reused. The process keeps its peak memory instead of returning it, which is
what a training process wants. Measured with ``benchmarks/update_speed.py`` (numbers in
``docs/speed.md``); the recipes call it through ``recipes/utils.set_runtime``
(``keep_freed_memory: true``).

This is a property of glibc, not of PyTorch or TorchRL; on other C libraries (musl, macOS) the
function does nothing and says so.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import platform

from torchrl._utils import logger as torchrl_logger

# mallopt parameters (glibc's malloc.h)
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
# glibc refuses an mmap threshold above HEAP_MAX_SIZE / 2: 32 MiB on 64-bit systems
MAX_MMAP_THRESHOLD = 32 * 1024 * 1024

_SETTINGS: tuple[int, int] | None = None


def keep_freed_memory(mmap_threshold: int = MAX_MMAP_THRESHOLD, trim_threshold: int = 1 << 30) -> bool:
    """Makes glibc's ``malloc`` keep freed blocks for reuse; returns whether it took effect.

    Args:
        mmap_threshold (int): blocks up to this size (bytes) come from the heap rather than a
            fresh ``mmap`` each time. At most :data:`MAX_MMAP_THRESHOLD` (glibc's limit).
        trim_threshold (int): free memory at the heap's top is kept up to this size (bytes)
            instead of being returned to the kernel.

    Calling it again with the same values does nothing; other values set them again.

    Examples:
        >>> from torchrl_vfo.allocator import keep_freed_memory
        >>> keep_freed_memory()  # on Linux with glibc; False elsewhere
        True
    """
    global _SETTINGS
    for name, value in (("mmap_threshold", mmap_threshold), ("trim_threshold", trim_threshold)):
        if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
            raise ValueError(f"{name} must be a positive number of bytes, got {value!r}.")
    if mmap_threshold > MAX_MMAP_THRESHOLD:
        raise ValueError(f"mmap_threshold={mmap_threshold} is above glibc's limit of "
                         f"{MAX_MMAP_THRESHOLD} bytes (32 MiB).")
    if _SETTINGS == (mmap_threshold, trim_threshold):
        return True
    libc = _glibc()
    if libc is None:
        torchrl_logger.info("keep_freed_memory: the C library is not glibc; malloc is left as it is.")
        return False
    ok = libc.mallopt(_M_MMAP_THRESHOLD, mmap_threshold) == 1
    ok = libc.mallopt(_M_TRIM_THRESHOLD, trim_threshold) == 1 and ok
    if not ok:
        torchrl_logger.warning("keep_freed_memory: glibc's mallopt refused the thresholds.")
        return False
    _SETTINGS = (mmap_threshold, trim_threshold)
    return True


def _glibc():
    if platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
        return None
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
    except OSError:
        return None
    if not hasattr(libc, "mallopt"):
        return None
    libc.mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
    libc.mallopt.restype = ctypes.c_int
    return libc
