"""idf.alloc.tune_allocator: megabyte buffers are reused from the heap instead of being mapped
fresh (and page-faulted) every time — counted in minor page faults, in fresh subprocesses."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

CHURN = """
import resource, sys
sys.path.insert(0, {root!r})
from idf.alloc import tune_allocator
tuned = tune_allocator() if {tune} else False
def message():  # what building and serializing a 1 MB reply does: two halves, then their join
    a, b = bytearray(540_000), bytearray(540_000)  # zero-filled: every page touched
    return len(bytes(a) + bytes(b))
for _ in range(5):
    message()
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(100):
    message()
print(tuned, resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""


def _faults(tune: bool, env: dict | None = None) -> tuple[str, int]:
    out = subprocess.run([sys.executable, "-c", CHURN.format(root=str(ROOT), tune=tune)], capture_output=True,
                         text=True, check=True, env=env).stdout.split()  # fmt: skip
    return out[0], int(out[1])


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc mallopt")
def test_tuned_allocator_reuses_megabyte_buffers():
    plain_tuned, plain = _faults(False)
    tuned_ok, tuned = _faults(True)
    assert plain_tuned == "False" and tuned_ok == "True"
    assert plain >= 100 * 128, plain  # untuned: hundreds of freshly mapped pages per message
    assert tuned < plain / 10, (tuned, plain)
    off, _ = _faults(True, dict(os.environ, IDF_MALLOC_TUNE="0"))
    assert off == "False"
