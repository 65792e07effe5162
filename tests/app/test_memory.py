"""Resident memory ahead of the request path (app.memory): glibc keeps what was touched and freed."""

import sys

import numpy as np
import pytest

from app.memory import CHUNK, keep_freed_memory, pretouch


def _resident_bytes() -> int:
    with open("/proc/self/statm") as handle:
        return int(handle.read().split()[1]) * 4096


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt and /proc are Linux's")
def test_touched_memory_stays_resident_after_it_is_freed_and_serves_later_arrays():
    assert keep_freed_memory()  # glibc accepted every setting
    pretouch(1)  # the compiled loop loaded (its own memory is not the point); one chunk kept
    before = _resident_bytes()
    touched = pretouch(5 * CHUNK - 1)
    assert touched == 5 * CHUNK  # whole chunks
    after = _resident_bytes()
    assert after - before >= 4 * CHUNK  # resident although freed (without the settings: ~0, glibc unmaps them)
    # Arrays allocated now come from those pages: resident memory hardly grows while they are filled.
    arrays = [np.ones(CHUNK // 8) for _ in range(3)]
    assert _resident_bytes() - after < CHUNK
    assert all(a.sum() == CHUNK // 8 for a in arrays)
    assert pretouch(0) == 0
