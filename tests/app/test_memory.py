"""Resident memory ahead of the request path (app.memory): glibc keeps what was touched and freed."""

import json
import subprocess
import sys

import pytest

from tests.conftest import REPO

#: run in a fresh interpreter: how much of a process's heap is already resident depends on its past
PROBE = """
import json, sys
import numpy as np
from app.memory import CHUNK, keep_freed_memory, pretouch

def resident():
    with open("/proc/self/statm") as handle:
        return int(handle.read().split()[1]) * 4096

kept = keep_freed_memory() if sys.argv[1] == "keep" else False
pretouch(1)  # the compiled loop loaded (its own memory is not the point); one chunk
before = resident()
touched = pretouch(5 * CHUNK - 1)
after = resident()
arrays = [np.ones(CHUNK // 8) for _ in range(3)]
filled = resident()
print(json.dumps({"kept": kept, "touched": touched, "chunk": CHUNK, "grew": after - before,
                  "grew_filling": filled - after, "sums": [float(a.sum()) for a in arrays]}))
"""


def _probe(mode: str) -> dict:
    done = subprocess.run([sys.executable, "-c", PROBE, mode], cwd=REPO, capture_output=True, text=True, check=True)
    return json.loads(done.stdout)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt and /proc are Linux's")
def test_touched_memory_stays_resident_after_it_is_freed_and_serves_later_arrays():
    kept = _probe("keep")
    chunk = kept["chunk"]
    assert kept["kept"]  # glibc accepted every setting
    assert kept["touched"] == 5 * chunk  # whole chunks
    # Resident although every chunk was freed again (a few pages elsewhere may be reclaimed meanwhile).
    assert kept["grew"] >= 3.5 * chunk
    # Arrays allocated now come from those pages: resident memory hardly grows while they are filled.
    assert kept["grew_filling"] < chunk
    assert kept["sums"] == [chunk // 8] * 3
    # Without the settings glibc unmaps the freed chunks: nothing stays.
    plain = _probe("plain")
    assert plain["grew"] < chunk
