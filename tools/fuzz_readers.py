#!/usr/bin/env python
"""Fuzz the views-folder, COLMAP, PLY, OBJ and EXR readers: no exception but InputError, and no hang.

Each reader gets valid seed files (written by our own writers from a synthetic scene; EXR files
by ``write_exr``, in the layout Render Views has Cycles write); every example mutates one of them
-- random byte edits, insertions, truncations and "interesting" values (huge counts, -1, NaN),
token swaps in text files, or structural edits of views.json that keep it valid JSON -- runs the
reader, and restores the file. Generation is driven by
hypothesis with a fixed seed, so a run is reproducible and a failure is shrunk to a minimal case.

    .venv/bin/python tools/fuzz_readers.py --examples 10000      # the long run
    tests/core/test_io_fuzz.py                                   # the short run in the suite
"""
from __future__ import annotations

import argparse
import contextlib
import copy
import json
import signal
import struct
import sys
import tempfile
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Dict, List

import numpy as np
from hypothesis import HealthCheck, Phase, given, seed, settings
from hypothesis import strategies as st

from hifi3d.core import InputError, SemanticMesh, TriMesh
from hifi3d.core import io
from hifi3d.core.io import srgb_to_linear
from hifi3d.core.io.exr import PIXEL_TYPES, read_exr_channels
from hifi3d.core.synth.primitive_views import box_on_ground

HANG_SECONDS = 10.0
SEED = 20261213

INTERESTING_BYTES = [b"\x00", b"\xff", b"\xff\xff\xff\xff", b"\x00\x00\x00\x80", struct.pack("<Q", 2 ** 63),
                     struct.pack("<Q", 2 ** 32 + 1), struct.pack("<i", -1), struct.pack("<d", float("nan")),
                     struct.pack("<d", float("inf")), struct.pack("<f", float("nan")), b"&", b"\n", b"\r\n",
                     b"end_header\n", b"element vertex 1000000000\n", b"property list uint int vertex_indices\n",
                     b"format binary_big_endian 1.0\n"]
INTERESTING_TOKENS = ["nan", "inf", "-inf", "-1", "0", "1e400", "99999999999999999999", "x", "", "PINHOLE",
                      "OPENCV", "FOV", "../x", "1.5", "-0", "3", "uchar", "list", "end_header", "/dev/null"]
JSON_LEAVES = (st.none() | st.booleans() | st.integers(-2 ** 70, 2 ** 70) | st.floats() | st.text(max_size=12)
               | st.sampled_from(["depth/0000.npy", "depth/0001.npy", "images/0000.png", "classes/0000.png",
                                  "classes/0001.npy", "views.json", "", ".", "..", "/dev/null", "depth"]))
JSON_VALUES = st.recursive(JSON_LEAVES, lambda c: st.lists(c, max_size=4) | st.dictionaries(st.text(max_size=8), c,
                                                                                             max_size=4),
                           max_leaves=16)


# ---------------------------------------------------------------------------------------- seeds


@dataclass
class Target:
    """A reader under test: the files an example may mutate and how to read what holds them."""
    name: str
    files: List[Path]
    readers: List[Callable[[Path], object]]  # each is called with the mutated file
    originals: Dict[Path, bytes] = field(default_factory=dict)

    def __post_init__(self):
        self.originals = {f: f.read_bytes() for f in self.files}


def sample_viewset(soft_view: bool = True):
    """Two 8x6 views: labels + photo on the first, probabilities (or labels) on the second."""
    vs = box_on_ground(n_views=2, width=8, height=6, seed=0)
    if soft_view:
        vs.views[1].classes = box_on_ground(n_views=2, width=8, height=6, soft=True, seed=0).views[1].classes
    vs.views[0].image = srgb_to_linear(np.random.default_rng(0).random((6, 8, 3)))
    vs.views[1].depth[0, 0] = np.nan
    return vs


def views_target(root: Path) -> Target:
    folder = root / "views"
    io.write_views_folder(folder, sample_viewset())
    files = sorted(p for p in folder.rglob("*") if p.is_file())
    return Target("views folder", files, [lambda f: io.read_scene(folder)])


def colmap_target(root: Path) -> Target:
    vs = sample_viewset()
    for v in vs:
        v.classes = None
    io.write_colmap(root / "colmap_bin", vs, binary=True)
    io.write_colmap(root / "colmap_txt", vs, binary=False)
    files = sorted(p for ws in ("colmap_bin", "colmap_txt") for p in (root / ws).rglob("*") if p.is_file())

    def read(mutated: Path):
        return io.read_colmap(root / mutated.relative_to(root).parts[0])
    return Target("COLMAP workspace", files, [read])


def ply_target(root: Path) -> Target:
    rng = np.random.default_rng(0)
    mesh = SemanticMesh(rng.normal(size=(6, 3)), rng.integers(0, 6, (5, 3)), face_labels=rng.integers(1, 5, 5),
                        class_names=["free", "ground", "building", "roof", "vegetation"])
    io.write_semantic_mesh(root / "semantic.ply", mesh)
    io.write_point_cloud(root / "cloud.ply", rng.normal(size=(5, 3)),
                         {"is_new": rng.random(5) < 0.5, "w": rng.random(5), "n": np.arange(5, dtype=np.int16)})
    (root / "ascii.ply").write_text(
        "ply\nformat ascii 1.0\ncomment polygons\nelement vertex 5\nproperty float x\nproperty float y\n"
        "property float z\nproperty uchar red\nproperty float s\nproperty float t\nelement face 2\n"
        "property list uchar int vertex_indices\nproperty int label\nend_header\n"
        "0 0 0 1 0 0\n1 0 0 2 1 0\n1 1 0 3 1 1\n0 1 0 4 0 1\n2 2 2 5 .5 .5\n4 0 1 2 3 1\n3 1 2 4 1\n")
    return Target("PLY", [root / "semantic.ply", root / "cloud.ply", root / "ascii.ply"],
                  [io.read_point_cloud, io.read_mesh, io.read_semantic_mesh])


def obj_target(root: Path) -> Target:
    rng = np.random.default_rng(0)
    io.write_obj(root / "uv.obj", TriMesh(rng.normal(size=(5, 3)), rng.integers(0, 5, (4, 3)),
                                          rng.integers(0, 3, (4, 3, 2)) / 2))
    (root / "forms.obj").write_text("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0 1 1 1\nvn 0 0 1\n"
                                    "f 1//1 2//1 3//1 4//1\nf -1 -2 -3\n")
    return Target("OBJ", [root / "uv.obj", root / "forms.obj"], [io.read_obj, io.read_mesh])


def write_exr(path: Path, channels: Dict[str, np.ndarray], origin=(0, 0)) -> None:
    """An uncompressed single-part scanline OpenEXR of (H, W) ``channels`` (uint32, float16 or
    float32), channels in alphabetical order, one scanline per chunk, data window at ``origin``."""
    def attribute(name, kind, value):
        return name.encode() + b"\0" + kind.encode() + b"\0" + struct.pack("<i", len(value)) + value
    names = sorted(channels)
    pixel_type = {dtype: code for code, dtype in PIXEL_TYPES.items()}
    arrays = [np.asarray(channels[n]) for n in names]
    arrays = [a.astype(a.dtype.newbyteorder("<")) for a in arrays]
    height, width = arrays[0].shape
    (x0, y0), x1, y1 = origin, origin[0] + width - 1, origin[1] + height - 1
    chlist = b"".join(n.encode() + b"\0" + struct.pack("<iB3xii", pixel_type[a.dtype], 0, 1, 1)
                      for n, a in zip(names, arrays)) + b"\0"
    window = struct.pack("<iiii", x0, y0, x1, y1)
    header = (struct.pack("<ii", 20000630, 2) + attribute("channels", "chlist", chlist)
              + attribute("compression", "compression", b"\0") + attribute("dataWindow", "box2i", window)
              + attribute("displayWindow", "box2i", window) + attribute("lineOrder", "lineOrder", b"\0")
              + attribute("pixelAspectRatio", "float", struct.pack("<f", 1.0))
              + attribute("screenWindowCenter", "v2f", struct.pack("<ff", 0, 0))
              + attribute("screenWindowWidth", "float", struct.pack("<f", 1.0)) + b"\0")
    rows = [b"".join(a[y].tobytes() for a in arrays) for y in range(height)]
    start = len(header) + 8 * height
    offsets = np.cumsum([start] + [8 + len(r) for r in rows[:-1]]).astype("<u8")
    chunks = b"".join(struct.pack("<ii", y0 + y, len(r)) + r for y, r in enumerate(rows))
    path.write_bytes(header + offsets.tobytes() + chunks)


def sample_exr_channels(seed: int = 0) -> Dict[str, np.ndarray]:
    """Render Views' passes of a 5x4 view (float32), plus a float16 and a uint32 channel."""
    rng = np.random.default_rng(seed)
    passes = {f"ViewLayer.Combined.{c}": rng.random((4, 5), np.float32) for c in "RGBA"}
    passes["ViewLayer.Depth.Z"] = rng.uniform(1, 1e10, (4, 5)).astype(np.float32)
    passes["ViewLayer.Object Index.X"] = rng.integers(0, 5, (4, 5)).astype(np.float32)
    passes["half"] = rng.random((4, 5)).astype(np.float16)
    passes["uint"] = rng.integers(0, 2 ** 32, (4, 5), dtype=np.uint32)
    return passes


def exr_target(root: Path) -> Target:
    write_exr(root / "passes.exr", sample_exr_channels())
    write_exr(root / "offset.exr", {"Z": np.arange(6, dtype=np.float32).reshape(2, 3)}, origin=(-2, 7))
    return Target("EXR", [root / "passes.exr", root / "offset.exr"], [read_exr_channels])


TARGETS = {"views": views_target, "colmap": colmap_target, "ply": ply_target, "obj": obj_target, "exr": exr_target}


# ------------------------------------------------------------------------------------ mutations


@st.composite
def mutated_bytes(draw, original: bytes) -> bytes:
    data = bytearray(original)
    for _ in range(draw(st.integers(1, 4))):
        kind = draw(st.sampled_from(["flip", "insert", "delete", "truncate", "interesting", "garbage"]))
        pos = draw(st.integers(0, len(data)))
        if kind == "flip" and data:
            data[min(pos, len(data) - 1)] = draw(st.integers(0, 255))
        elif kind == "insert":
            data[pos:pos] = draw(st.binary(min_size=1, max_size=16))
        elif kind == "delete":
            del data[pos:pos + draw(st.integers(1, 64))]
        elif kind == "truncate":
            del data[pos:]
        elif kind == "interesting":
            value = draw(st.sampled_from(INTERESTING_BYTES))
            data[pos:pos + len(value)] = value
        elif kind == "garbage":
            data = bytearray(draw(st.binary(max_size=256)))
    return bytes(data)


@st.composite
def mutated_tokens(draw, original: bytes) -> bytes:
    """Swap whitespace-separated tokens of a text file for boundary values, keeping the layout."""
    lines = original.decode("utf-8", errors="replace").split("\n")
    for _ in range(draw(st.integers(1, 3))):
        row = draw(st.integers(0, len(lines) - 1))
        tokens = lines[row].split(" ")
        col = draw(st.integers(0, len(tokens) - 1))
        tokens[col] = draw(st.sampled_from(INTERESTING_TOKENS) | st.text(max_size=6))
        lines[row] = " ".join(tokens)
        if draw(st.booleans()) and len(lines) > 1:
            del lines[draw(st.integers(0, len(lines) - 1))]
    return "\n".join(lines).encode("utf-8", errors="surrogatepass")


def _paths(node, prefix=()):
    yield prefix
    if isinstance(node, dict):
        for k, v in node.items():
            yield from _paths(v, prefix + (k,))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            yield from _paths(v, prefix + (i,))


@st.composite
def mutated_json(draw, original: bytes) -> bytes:
    """Structural edits that keep views.json valid JSON: set, delete or duplicate any node."""
    doc = json.loads(original)
    for _ in range(draw(st.integers(1, 3))):
        path = draw(st.sampled_from(list(_paths(doc))))
        action = draw(st.sampled_from(["set", "delete", "duplicate"]))
        if not path:
            doc = draw(JSON_VALUES) if action == "set" else doc
            continue
        parent = doc
        for key in path[:-1]:
            parent = parent[key]
        if action == "set":
            parent[path[-1]] = draw(JSON_VALUES)
        elif action == "delete":
            del parent[path[-1]]
        elif isinstance(parent, list):
            parent.insert(path[-1], copy.deepcopy(parent[path[-1]]))
    return json.dumps(doc).encode("utf-8", errors="surrogatepass")


# ---------------------------------------------------------------------------------------- runner


class Hang(Exception):
    """A reader ran past HANG_SECONDS."""


@contextlib.contextmanager
def time_limit(seconds: float):
    def on_alarm(signum, frame):
        raise Hang(f"reader still running after {seconds} s")
    previous = signal.signal(signal.SIGALRM, on_alarm)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


@dataclass
class Stats:
    examples: int = 0
    input_errors: int = 0
    accepted: int = 0
    slowest_s: float = 0.0
    slowest_file: str = ""
    total_s: float = 0.0


def fuzz_test(target: Target, stats: Stats, examples: int):
    """A hypothesis test running ``examples`` mutated inputs through ``target``'s reader."""
    @seed(SEED)
    @settings(max_examples=examples, deadline=None, database=None, phases=[Phase.generate, Phase.shrink],
              suppress_health_check=list(HealthCheck))
    @given(st.data())
    def run(data):
        path = data.draw(st.sampled_from(target.files), label="file")
        reader = data.draw(st.sampled_from(target.readers), label="reader")
        original = target.originals[path]
        strategies = [mutated_bytes(original)]
        if path.suffix in (".txt", ".json", ".obj") or original.startswith(b"ply\nformat ascii"):
            strategies.append(mutated_tokens(original))
        if path.suffix == ".json":
            strategies.append(mutated_json(original))
        path.write_bytes(data.draw(st.one_of(strategies), label="contents"))
        start = time.perf_counter()
        try:
            with time_limit(HANG_SECONDS):
                reader(path)
            stats.accepted += 1
        except InputError:
            stats.input_errors += 1
        finally:
            elapsed = time.perf_counter() - start
            path.write_bytes(original)
            stats.examples += 1
            if elapsed > stats.slowest_s:
                stats.slowest_s, stats.slowest_file = elapsed, path.name
            stats.total_s += elapsed
    return run


def fuzz(name: str, examples: int, workdir: Path, stats: Stats) -> None:
    """Fuzz one reader (a key of ``TARGETS``), counting into ``stats``; raises (after
    hypothesis shrank it) on the first exception other than InputError."""
    workdir.mkdir(parents=True, exist_ok=True)
    fuzz_test(TARGETS[name](workdir), stats, examples)()


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--examples", type=int, default=10_000, help="generated inputs per reader (default 10000)")
    p.add_argument("--readers", nargs="+", choices=sorted(TARGETS), default=list(TARGETS))
    args = p.parse_args(argv)
    failed = []
    print(f"{'reader':<8} {'examples':>8} {'InputError':>10} {'accepted':>8} {'mean ms':>8} {'slowest s':>9} {'(file)':<22} result")
    with tempfile.TemporaryDirectory(prefix="hifi3d-fuzz-") as tmp:
        for name in args.readers:
            stats, result = Stats(), "ok"
            try:
                fuzz(name, args.examples, Path(tmp) / name, stats)
            except Exception:  # report every reader, then fail
                result = "FAILED"
                failed.append((name, traceback.format_exc()))
            mean_ms = 1000 * stats.total_s / max(stats.examples, 1)
            print(f"{name:<8} {stats.examples:>8} {stats.input_errors:>10} {stats.accepted:>8} {mean_ms:>8.2f} "
                  f"{stats.slowest_s:>9.3f} {stats.slowest_file:<22} {result}", flush=True)
    for name, tb in failed:
        print(f"\n--- {name} ---\n{tb}", file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
