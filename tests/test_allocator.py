"""keep_freed_memory: glibc reuses freed blocks instead of page-faulting them back each time."""
import platform
import subprocess
import sys
import textwrap

import pytest

from torchrl_vfo.allocator import MAX_MMAP_THRESHOLD, keep_freed_memory

glibc = pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="mallopt thresholds are glibc's")

# Two allocation patterns taking turns (a training loop and an evaluation, or the benchmark's
# two loops): four 8 MiB tensors alive at once, then twenty 1.2 MiB ones. Prints the minor page
# faults of 20 rounds after 10 of warm-up.
_FAULTS = textwrap.dedent("""
    import resource, sys, torch
    from torchrl_vfo.allocator import keep_freed_memory
    if sys.argv[1] == "keep":
        assert keep_freed_memory()
    def rounds(n):
        for i in range(n):
            xs = [torch.empty(size).fill_(1.0) for size in ([2 * 1024 * 1024] * 4 if i % 2 else [300_000] * 20)]
            del xs
    rounds(10)
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    rounds(20)
    print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
""")



def _faults(mode: str) -> int:
    out = subprocess.run([sys.executable, "-c", _FAULTS, mode], capture_output=True, text=True, check=True)
    return int(out.stdout.strip().splitlines()[-1])


@glibc
def test_freed_blocks_are_reused():
    # what keep_freed_memory prevents: glibc trims the heap's freed top (above 2x its dynamic
    # mmap threshold) and the next round page-faults it in again. Whether it does depends on
    # the process's history of allocations (a suite run once measured none), so the comparison
    # is made only where the defaults do fault
    default = _faults("default")
    if default < 10 * 4 * 2048:
        pytest.skip(f"glibc's defaults did not page-fault this pattern here ({default} faults in 20 rounds)")
    # a round holds 8192 pages of 4 KiB (32 MiB, or 24 MiB): reused, none faults in again
    kept = _faults("keep")
    assert kept < 2048, f"{kept} page faults in 20 rounds of reused blocks (defaults: {default})"


@glibc
def test_same_settings_twice_is_a_no_op():
    assert keep_freed_memory()
    assert keep_freed_memory()


@pytest.mark.parametrize("kwargs, match", [
    ({"mmap_threshold": 0}, "mmap_threshold must be a positive"),
    ({"trim_threshold": -1}, "trim_threshold must be a positive"),
    ({"mmap_threshold": 1.5}, "mmap_threshold must be a positive"),
    ({"mmap_threshold": True}, "mmap_threshold must be a positive"),
    ({"mmap_threshold": MAX_MMAP_THRESHOLD + 1}, "above glibc's limit"),
])
def test_bad_thresholds_are_refused(kwargs, match):
    with pytest.raises(ValueError, match=match):
        keep_freed_memory(**kwargs)
