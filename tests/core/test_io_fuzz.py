"""Short fuzzing run of the views-folder, COLMAP, PLY, OBJ and EXR readers (tools/fuzz_readers.py runs the long one)."""
import importlib.util
import pathlib
import struct
import sys

import numpy as np
import pytest

from hifi3d.core import InputError
from hifi3d.core.io.exr import read_exr_channels

_SPEC = importlib.util.spec_from_file_location(
    "hifi3d_fuzz_readers", pathlib.Path(__file__).resolve().parents[2] / "tools" / "fuzz_readers.py")
fuzz_readers = importlib.util.module_from_spec(_SPEC)
sys.modules[_SPEC.name] = fuzz_readers  # dataclasses look their module up there
_SPEC.loader.exec_module(fuzz_readers)

EXAMPLES = 250


@pytest.mark.parametrize("reader", ["views", "colmap", "ply", "obj", "exr"])
def test_readers_raise_only_input_errors(tmp_path, reader):
    stats = fuzz_readers.Stats()
    fuzz_readers.fuzz(reader, EXAMPLES, tmp_path, stats)
    assert stats.examples == EXAMPLES
    assert stats.input_errors + stats.accepted == EXAMPLES
    assert stats.input_errors > EXAMPLES // 2  # the mutations do break the files
    assert stats.slowest_s < fuzz_readers.HANG_SECONDS


def test_harness_reports_other_exceptions(tmp_path):
    """A reader that leaks a raw struct.error on some inputs is caught by the harness."""
    path = tmp_path / "data.bin"
    path.write_bytes(struct.pack("<Q", 7))

    def leaky_reader(p):
        (n,) = struct.unpack("<Q", p.read_bytes())  # struct.error on any other length
        if n != 7:
            raise InputError("wrong count")

    target = fuzz_readers.Target("leaky", [path], [leaky_reader])
    with pytest.raises(struct.error):
        fuzz_readers.fuzz_test(target, fuzz_readers.Stats(), 200)()
    assert path.read_bytes() == struct.pack("<Q", 7)  # the seed file is restored after every example


def test_exr_seed_reads_back_exactly(tmp_path):
    """The EXR seeds hold what they were written with: every channel, its dtype and the row order."""
    passes = fuzz_readers.sample_exr_channels(seed=3)
    fuzz_readers.write_exr(tmp_path / "p.exr", passes, origin=(4, -3))
    back = read_exr_channels(tmp_path / "p.exr")
    assert list(back) == sorted(passes)
    for name, values in passes.items():
        assert back[name].dtype == values.dtype
        np.testing.assert_array_equal(back[name], values)


def test_exr_scanline_outside_the_data_window_is_refused(tmp_path):
    """A chunk naming a row outside the window (numpy would wrap a negative index) is an InputError."""
    path = tmp_path / "z.exr"
    fuzz_readers.write_exr(path, {"Z": np.ones((2, 3), np.float32)})
    data = bytearray(path.read_bytes())
    first = struct.unpack_from("<Q", data, len(data) - 2 * (8 + 12) - 16)[0]
    struct.pack_into("<i", data, first, -1)
    path.write_bytes(bytes(data))
    with pytest.raises(InputError, match=r"claims row -1 .* rows 0\.\.1"):
        read_exr_channels(path)
