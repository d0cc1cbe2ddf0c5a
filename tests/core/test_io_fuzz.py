"""Short fuzzing run of the views-folder, COLMAP, PLY and OBJ readers (tools/fuzz_readers.py runs the long one)."""
import importlib.util
import pathlib
import struct
import sys

import pytest

from hifi3d.core import InputError

_SPEC = importlib.util.spec_from_file_location(
    "hifi3d_fuzz_readers", pathlib.Path(__file__).resolve().parents[2] / "tools" / "fuzz_readers.py")
fuzz_readers = importlib.util.module_from_spec(_SPEC)
sys.modules[_SPEC.name] = fuzz_readers  # dataclasses look their module up there
_SPEC.loader.exec_module(fuzz_readers)

EXAMPLES = 250


@pytest.mark.parametrize("reader", ["views", "colmap", "ply", "obj"])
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
