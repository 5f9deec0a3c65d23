"""The heap policy of `frontend/memory.py`: freed memory kept by the raised thresholds stays mapped
and goes back to the kernel at a trim (RSS falls by what was freed). Ground truth: the process's
own RSS from /proc (Linux) before and after."""
import numpy as np
import pytest

from momentba_plugin.frontend import memory


def _rss_mib() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    pytest.skip("no VmRSS in /proc/self/status")


def test_a_trim_hands_back_freed_heap_that_the_thresholds_keep():
    if not memory.keep_freed_memory():
        pytest.skip("no glibc mallopt here, or MOMENTBA_KEEP_HEAP=0")
    blocks = [np.ones(1 << 17) for _ in range(200)]  # 200 x 1 MiB from the heap (below the mmap threshold)
    pin = np.ones(1 << 17)  # allocated last: the freed blocks lie below it, so the heap top cannot shrink
    held = _rss_mib()
    del blocks
    kept = _rss_mib()
    assert memory.release_freed_memory()
    trimmed = _rss_mib()
    print(f"RSS MiB: 200 MiB held {held:.0f}, freed {kept:.0f}, after the trim {trimmed:.0f}")
    assert kept > held - 50  # freed but kept mapped (the raised thresholds)
    assert trimmed < kept - 150  # the trim gave most of the 200 MiB back
    del pin
