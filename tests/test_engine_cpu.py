"""Engine CPU per frame: what the workers do to keep it low, tested on behaviour.

A worker tunes glibc's allocator (unit_runner.tune_malloc) so that the
full-size arrays each frame allocates and frees are reused from the heap
instead of being mapped and unmapped each time; the page faults that cost
~12-16 ms of system CPU per 540x960 frame are what is measured here."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import numpy as np
import pytest

from stereo_data_engine.writer import encode_png

_FAULTS = textwrap.dedent("""
    import resource, sys
    import numpy as np
    from stereo_data_engine.unit_runner import tune_malloc
    if sys.argv[1] == "tuned":
        assert tune_malloc()
    def frame():  # a frame's worth of float32 temporaries at 540x960
        a = np.ones((540, 960), np.float32)
        b = a * 2.0
        c = np.where(b > 1, a, b)
        return float(c[0, 0])
    frame()
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(30):
        frame()
    print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
""")


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_a_tuned_worker_reuses_frame_sized_arrays_without_page_faults():
    faults = {}
    for mode in ("default", "tuned"):
        out = subprocess.run([sys.executable, "-c", _FAULTS, mode], capture_output=True, text=True, check=True)
        faults[mode] = int(out.stdout.strip())
    # Default: each 2 MB temporary is mmapped afresh (about 500 faults each).
    assert faults["default"] > 30 * 500, faults
    assert faults["tuned"] < faults["default"] / 20, faults


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
def test_png_members_round_trip_exactly(dtype):
    import cv2

    rng = np.random.default_rng(0)
    a = rng.integers(0, np.iinfo(dtype).max, size=(54, 96), dtype=dtype)
    a[10:30] = 7  # runs, as in flags and disparities
    back = cv2.imdecode(np.frombuffer(encode_png(a), np.uint8), cv2.IMREAD_UNCHANGED)
    assert back.dtype == dtype and np.array_equal(back, a)
