"""The memory guard and the measured peak that OUT.json reports."""
import os

import numpy as np
import pytest

from hifi3d.core import InputError
from hifi3d.core.memory import PeakMemory, available_bytes, check_memory


def test_an_estimate_beyond_the_available_memory_is_refused_with_how_to_reduce_it():
    with pytest.raises(InputError, match="needs about .* MiB .* lower the resolution"):
        check_memory(4 * available_bytes(), "a test job", "lower the resolution")
    check_memory(1 << 20, "a test job", "lower the resolution")


@pytest.mark.skipif(not os.path.exists("/proc/self/clear_refs"), reason="resets the peak on Linux only")
def test_the_peak_is_the_blocks_own_even_after_a_larger_earlier_one():
    big = np.ones(400 << 17)             # 400 MiB, freed before the block
    del big
    with PeakMemory() as outer:
        before = outer.mb
    with PeakMemory() as peak:
        block = np.ones(100 << 17)       # 100 MiB, touched
        block += 1
        del block
    assert peak.mb - before > 90
    assert peak.mb - before < 300        # the earlier 400 MiB peak is not reported
