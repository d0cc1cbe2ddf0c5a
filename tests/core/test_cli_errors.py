"""Hard edges of the command line and the core: bad input, memory guards, atomic writes.

Every bad input to ``python -m hifi3d fuse|complete|texture`` must exit with code 2 and print
exactly one line, ``hifi3d <cmd>: error: ...``, with no traceback; it must write no output (nor a
temporary file, nor the statistics .json) and leave its input files byte for byte as they were.
Output paths are refused before any input is read. Ctrl-C exits with code 130 and one line, and
writes nothing. Inputs are tiny, so every row fails in about a second.
"""
import hashlib
import json
import re
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from hifi3d.core import InputError
from hifi3d.core import memory
from hifi3d.core.completion.pipeline import WEIGHTS as KAPLAN_WEIGHTS
from hifi3d.core.io import write_obj, write_point_cloud, write_texture_png, write_views_folder
from hifi3d.core.synth.primitive_views import box_on_ground
from hifi3d.core.synth.textures import procedural_texture
from hifi3d.core.texture.formation import render_view
from hifi3d.core.types import Camera, TriMesh, View, ViewSet, look_at

QUAD_V = np.array([[-.5, -.5, 0], [.5, -.5, 0], [.5, .5, 0], [-.5, .5, 0]], np.float32)
QUAD_F = np.array([[0, 1, 2], [0, 2, 3]])
QUAD_UV = (QUAD_V[:, :2] + 0.5)[QUAD_F]
PHOTO = 72                   # photo side; about 64 px across the quad: a 256 texture is x4 super-resolved


def _cuda_available() -> bool:
    import torch

    return torch.cuda.is_available()


def _quad_views(n: int) -> ViewSet:
    """``n`` calibrated photos of a textured unit quad (depth unknown)."""
    gt = procedural_texture(128, 3)
    mesh = TriMesh(QUAD_V, QUAD_F, QUAD_UV)
    f = 2.0 * 64
    views = []
    for i in range(n):
        cam = Camera(np.array([[f, 0, (PHOTO - 1) / 2 + 0.4 * i], [0, f, (PHOTO - 1) / 2], [0, 0, 1]]),
                     look_at(np.array([0.04 * i, 0.0, 2.0]), np.zeros(3), up=(0, 1, 0)), PHOTO, PHOTO)
        views.append(View(f"q{i}", cam, depth=np.zeros((PHOTO, PHOTO), np.float32),
                          image=render_view(mesh, cam, gt, 2)))
    return ViewSet(views)


def _edit_views_json(folder: Path, edit) -> None:
    doc = json.loads((folder / "views.json").read_text())
    edit(doc)
    (folder / "views.json").write_text(json.dumps(doc))  # json writes float("nan") as NaN


def _colmap_text(folder: Path, camera_line: str) -> None:
    (folder / "sparse").mkdir(parents=True)
    (folder / "sparse" / "cameras.txt").write_text(f"# Camera list\n{camera_line}\n")
    (folder / "sparse" / "images.txt").write_text("1 1 0 0 0 0 0 3 1 a.png\n\n")


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    """Every input file of the table, built once; the tests check that none of them changes."""
    root = tmp_path_factory.mktemp("hard_edges_inputs")
    write_views_folder(root / "box", box_on_ground(3, 16, 12, seed=1))

    shutil.copytree(root / "box", root / "box_nan_pose")
    _edit_views_json(root / "box_nan_pose",
                     lambda d: d["views"][1]["world_from_camera"][0].__setitem__(3, float("nan")))
    shutil.copytree(root / "box", root / "box_bad_depth")
    np.save(root / "box_bad_depth" / "depth" / "0000.npy", np.ones((12, 15), np.float32))
    shutil.copytree(root / "box", root / "box_inf_depth")
    depth = np.load(root / "box" / "depth" / "0001.npy")
    depth[3, 4] = np.inf
    np.save(root / "box_inf_depth" / "depth" / "0001.npy", depth)
    shutil.copytree(root / "box", root / "box_blind")
    for p in (root / "box_blind" / "depth").iterdir():
        np.save(p, np.zeros((12, 16), np.float32))

    (root / "junk").mkdir()
    (root / "junk" / "notes.txt").write_text("holiday photos\n")
    (root / "notes.txt").write_text("not a mesh, not a point cloud\n")
    (root / "taken" / "m.json").mkdir(parents=True)  # a folder where fusion's statistics file would go
    _colmap_text(root / "colmap_full_opencv", "1 FULL_OPENCV 16 12 20 20 8 6 0.1 0 0 0 0 0 0 0")
    _colmap_text(root / "colmap_fisheye", "1 OPENCV_FISHEYE 16 12 20 20 8 6 0.1 0 0 0")

    rng = np.random.default_rng(7)
    cloud = rng.normal(size=(500, 3)).astype(np.float32)
    write_point_cloud(root / "cloud.ply", cloud)
    with_nan = cloud.copy()
    with_nan[17, 1] = np.nan
    write_point_cloud(root / "cloud_nan.ply", with_nan)
    write_point_cloud(root / "cloud_few.ply", cloud[:50])
    write_point_cloud(root / "cloud_same.ply", np.tile(cloud[:1], (300, 1)))

    write_views_folder(root / "quad_views", _quad_views(2))
    write_obj(root / "quad.obj", TriMesh(QUAD_V, QUAD_F, QUAD_UV))
    write_obj(root / "quad_no_vt.obj", TriMesh(QUAD_V, QUAD_F))
    write_obj(root / "quad_y_up.obj", TriMesh(QUAD_V[:, [0, 2, 1]] * [1, 1, -1], QUAD_F, QUAD_UV))  # Blender's Y up
    write_obj(root / "quad_flat.obj", TriMesh(np.zeros((4, 3), np.float32), QUAD_F, QUAD_UV))
    (root / "quad_nan.obj").write_text((root / "quad.obj").read_text().replace("v -0.5 -0.5 0", "v nan -0.5 0"))
    return root


def _tree_digest(root: Path) -> dict:
    """Relative path -> SHA-256 of every file under ``root`` (new or removed files show up too)."""
    return {p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


FAST_FUSE = ["--discretisation", "grid", "--max-elements", "1000", "--iterations", "10"]
NOT_SHIPPED = "the KAPLAN weights and their card are not in core/completion/weights yet"

# (id, argv with {in} = the inputs folder and {out} = an empty output folder, regex the message must match,
#  needs): needs 'weights' = the completion network must load first; 'no-gpu' = the machine has no CUDA;
#  'output' = the output is refused before any input is read (the readers fail the test if called);
#  'proc' = the machine has a /proc file system (where no file can be created).
ROWS = [
    # fuse
    ("fuse-missing-folder", ["fuse", "{in}/nowhere", "--output", "{out}/m.ply"],
     r"nowhere: scene folder does not exist", ()),
    ("fuse-not-a-scene", ["fuse", "{in}/junk", "--output", "{out}/m.ply"],
     r"junk: neither a views folder .*nor a COLMAP", ()),
    ("fuse-a-file", ["fuse", "{in}/notes.txt", "--output", "{out}/m.ply"], r"notes.txt", ()),
    ("fuse-nan-pose", ["fuse", "{in}/box_nan_pose", "--output", "{out}/m.ply"],
     r"views.json: views\[1\]\.world_from_camera: contains NaN", ()),
    ("fuse-wrong-depth-shape", ["fuse", "{in}/box_bad_depth", "--output", "{out}/m.ply"],
     r"0000.npy: views\[0\]\.depth must have shape 12x16, got 12x15", ()),
    ("fuse-inf-depth", ["fuse", "{in}/box_inf_depth", "--output", "{out}/m.ply"], r"0001.npy.*infinite", ()),
    ("fuse-no-valid-depth", ["fuse", "{in}/box_blind", "--output", "{out}/m.ply"],
     r"box_blind: no view has a valid depth", ()),
    ("fuse-colmap-unsupported-lens", ["fuse", "{in}/colmap_full_opencv", "--output", "{out}/m.ply"],
     r"cameras.txt: camera 1 \(FULL_OPENCV\): this camera model is not supported.*image_undistorter", ()),
    ("fuse-colmap-fisheye", ["fuse", "{in}/colmap_fisheye", "--output", "{out}/m.ply"],
     r"camera 1 \(OPENCV_FISHEYE\): this camera model is not supported", ()),
    ("fuse-max-elements-10", ["fuse", "{in}/box", "--max-elements", "10", "--output", "{out}/m.ply"],
     r"--max-elements must be at least 1000, got 10", ()),
    ("fuse-max-elements-negative", ["fuse", "{in}/box", "--max-elements", "-5", "--output", "{out}/m.ply"],
     r"--max-elements must be at least 1000, got -5", ()),
    ("fuse-cell-size-0", ["fuse", "{in}/box", "--cell-size", "0", "--output", "{out}/m.ply"],
     r"--cell-size must be a positive, finite size in metres, got 0.0; leave it unset for the automatic size", ()),
    ("fuse-cell-size-negative", ["fuse", "{in}/box", "--cell-size=-0.5", "--output", "{out}/m.ply"],
     r"--cell-size must be a positive, finite size in metres, got -0.5", ()),
    ("fuse-cell-size-nan", ["fuse", "{in}/box", "--cell-size", "nan", "--output", "{out}/m.ply"],
     r"--cell-size must be a positive, finite size in metres, got nan", ()),
    ("fuse-cell-size-inf", ["fuse", "{in}/box", "--cell-size", "inf", "--output", "{out}/m.ply"],
     r"--cell-size must be a positive, finite size in metres, got inf", ()),
    ("fuse-cell-size-over-memory", ["fuse", "{in}/box", "--cell-size", "1e-4", "--output", "{out}/m.ply"],
     r"semantic fusion \([\d,]+ elements, 5 labels\) needs about [\d,]+ MiB .*; a --cell-size of [\d.]+ m or more "
     r"fits$", ()),
    ("fuse-cell-size-over-budget", ["fuse", "{in}/box", "--cell-size", "0.01", "--max-elements", "1000", "--output",
                                    "{out}/m.ply"],
     r"--cell-size 0.01 m gives [\d,]+ grid cells, over --max-elements \(1,000\); a --cell-size of [\d.]+ m or "
     r"more fits, or raise --max-elements", ()),
    ("fuse-fem-cell-size-over-budget", ["fuse", "{in}/box", "--discretisation", "fem", "--cell-size", "0.01",
                                        "--max-elements", "1000", "--output", "{out}/m.ply"],
     r"coarsest tetrahedral mesh .* over --max-elements \(1,000\); a --cell-size of [\d.]+ m or more fits", ()),
    ("fuse-fem-cell-size-over-memory", ["fuse", "{in}/box", "--discretisation", "fem", "--cell-size", "1e-4",
                                        "--output", "{out}/m.ply"],
     r"FEM vertex search .* needs about [\d,]+ MiB .*; a --cell-size of [\d.]+ m or more fits$", ()),
    ("fuse-iterations-0", ["fuse", "{in}/box", "--iterations", "0", "--output", "{out}/m.ply"],
     r"iterations must be positive", ()),
    ("fuse-cuda", ["fuse", "{in}/box", "--device", "cuda", "--output", "{out}/m.ply"], r"cuda.*device to 'cpu'",
     ("no-gpu",)),
    ("fuse-output-is-a-folder", ["fuse", "{in}/box", *FAST_FUSE, "--output", "{out}"],
     r"out: is a folder; name a \.ply file for the mesh", ("output",)),
    ("fuse-output-not-ply", ["fuse", "{in}/box", *FAST_FUSE, "--output", "{out}/m.obj"],
     r"m\.obj: the mesh is written as \.ply, so its name must end in \.ply \(got '\.obj'\)", ("output",)),
    ("fuse-output-no-extension", ["fuse", "{in}/box", *FAST_FUSE, "--output", "{out}/mesh"],
     r"mesh: the mesh is written as \.ply.*\(got no extension\)", ("output",)),
    ("fuse-output-under-a-file", ["fuse", "{in}/box", *FAST_FUSE, "--output", "{in}/notes.txt/m.ply"],
     r"cannot create the folder .*notes\.txt: .*notes\.txt is a file", ("output",)),
    ("fuse-output-under-proc", ["fuse", "{in}/box", *FAST_FUSE, "--output", "/proc/hifi3d/m.ply"],
     r"/proc/hifi3d/m\.ply: cannot create a file in the folder /proc", ("output", "proc")),
    ("fuse-statistics-is-a-folder", ["fuse", "{in}/box", *FAST_FUSE, "--output", "{in}/taken/m.ply"],
     r"taken/m\.json: is a folder; name a \.json file for the statistics", ("output",)),
    # complete
    ("complete-missing-file", ["complete", "{in}/nowhere.ply", "--output", "{out}/c.ply"],
     r"nowhere.ply: PLY file does not exist", ()),
    ("complete-not-ply", ["complete", "{in}/notes.txt", "--output", "{out}/c.ply"], r"notes.txt: not a PLY file", ()),
    ("complete-a-folder", ["complete", "{in}/junk", "--output", "{out}/c.ply"], r"junk", ()),
    ("complete-nan", ["complete", "{in}/cloud_nan.ply", "--output", "{out}/c.ply"], r"cloud_nan.ply.*NaN", ()),
    ("complete-50-points", ["complete", "{in}/cloud_few.ply", "--output", "{out}/c.ply"],
     r"50 points; completion needs at least 100", ()),
    ("complete-identical-points", ["complete", "{in}/cloud_same.ply", "--output", "{out}/c.ply"],
     r"all points are identical", ()),
    ("complete-a-mesh-obj", ["complete", "{in}/quad.obj", "--output", "{out}/c.ply"], r"quad.obj: not a PLY file", ()),
    ("complete-cuda", ["complete", "{in}/cloud.ply", "--device", "cuda", "--output", "{out}/c.ply"],
     r"cuda.*device to 'cpu'", ("no-gpu", "weights")),
    ("complete-output-not-ply", ["complete", "{in}/cloud.ply", "--output", "{out}/c.xyz"],
     r"c\.xyz: the point cloud is written as \.ply", ("output",)),
    ("complete-output-under-a-file", ["complete", "{in}/cloud.ply", "--output", "{in}/notes.txt/c.ply"],
     r"cannot create the folder .*notes\.txt is a file", ("output",)),
    ("complete-output-under-proc", ["complete", "{in}/cloud.ply", "--output", "/proc/c.ply"],
     r"/proc/c\.ply: cannot create a file in the folder /proc", ("output", "proc")),
    # texture
    ("texture-missing-mesh", ["texture", "{in}/nowhere.obj", "{in}/quad_views", "--size", "256", "--output",
                              "{out}/t.png"], r"nowhere.obj: OBJ file does not exist", ()),
    ("texture-missing-views", ["texture", "{in}/quad.obj", "{in}/nowhere", "--size", "256", "--output",
                               "{out}/t.png"], r"nowhere: scene folder does not exist", ()),
    ("texture-not-a-scene", ["texture", "{in}/quad.obj", "{in}/junk", "--size", "256", "--output", "{out}/t.png"],
     r"neither a views folder", ()),
    ("texture-not-obj", ["texture", "{in}/notes.txt", "{in}/quad_views", "--size", "256", "--output", "{out}/t.png"],
     r"notes.txt: OBJ file has no faces", ()),
    ("texture-obj-without-vt", ["texture", "{in}/quad_no_vt.obj", "{in}/quad_views", "--size", "256", "--method",
                                "blend", "--output", "{out}/t.png"], r"quad_no_vt.obj.*(vt|UV|texture coord)", ()),
    ("texture-nan-vertex", ["texture", "{in}/quad_nan.obj", "{in}/quad_views", "--size", "256", "--output",
                            "{out}/t.png"], r"quad_nan.obj: line \d+: 'v' contains NaN", ()),
    ("texture-zero-area", ["texture", "{in}/quad_flat.obj", "{in}/quad_views", "--size", "256", "--output",
                           "{out}/t.png"], r"quad_flat.obj: the mesh has zero surface area", ()),
    ("texture-views-without-photos", ["texture", "{in}/quad.obj", "{in}/box", "--size", "256", "--output",
                                      "{out}/t.png"], r"view '0000' has no photo", ()),
    ("texture-colmap-unsupported-lens", ["texture", "{in}/quad.obj", "{in}/colmap_full_opencv", "--size", "256",
                                         "--output", "{out}/t.png"], r"FULL_OPENCV\): this camera model", ()),
    ("texture-colmap-fisheye", ["texture", "{in}/quad.obj", "{in}/colmap_fisheye", "--size", "256", "--output",
                                "{out}/t.png"],
     r"^(?!.*fused).*OPENCV_FISHEYE\): this camera model is not supported", ()),
    ("texture-blur-negative", ["texture", "{in}/quad.obj", "{in}/quad_views", "--size", "256", "--blur", "gaussian:-1",
                               "--output", "{out}/t.png"], r"blur sigma -1 is out of range; choose 0 \(box\) to 2", ()),
    ("texture-blur-junk", ["texture", "{in}/quad.obj", "{in}/quad_views", "--size", "256", "--blur", "soft", "--output",
                           "{out}/t.png"], r"blur 'soft' is not understood; use auto, box or gaussian:SIGMA", ()),
    ("texture-mesh-exported-y-up", ["texture", "{in}/quad_y_up.obj", "{in}/quad_views", "--size", "256", "--output",
                                    "{out}/t.png"], r"rotated by 90 degrees about X: was it exported with Y up\?", ()),
    ("texture-size-0", ["texture", "{in}/quad.obj", "{in}/quad_views", "--size", "0", "--output", "{out}/t.png"],
     r"texture size 0 is out of range; choose 16 to 8192", ()),
    ("texture-size-negative", ["texture", "{in}/quad.obj", "{in}/quad_views", "--size", "-5", "--output",
                               "{out}/t.png"], r"texture size -5 is out of range", ()),
    ("texture-size-100000", ["texture", "{in}/quad.obj", "{in}/quad_views", "--size", "100000", "--output",
                             "{out}/t.png"], r"texture size 100000 is out of range", ()),
    ("texture-cuda", ["texture", "{in}/quad.obj", "{in}/quad_views", "--size", "256", "--device", "cuda",
                      "--output", "{out}/t.png"], r"cuda.*device to 'cpu'", ("no-gpu",)),
    ("texture-output-jpg", ["texture", "{in}/quad.obj", "{in}/quad_views", "--size", "256", "--method", "blend",
                            "--output", "{out}/t.jpg"],
     r"t\.jpg: the texture is written as \.png, so its name must end in \.png \(got '\.jpg'\)", ("output",)),
    ("texture-output-under-a-file", ["texture", "{in}/quad.obj", "{in}/quad_views", "--size", "256", "--method",
                                     "blend", "--output", "{in}/notes.txt/t.png"],
     r"cannot create the folder .*notes\.txt is a file", ("output",)),
    ("texture-output-is-a-folder", ["texture", "{in}/quad.obj", "{in}/quad_views", "--size", "256", "--method",
                                    "blend", "--output", "{in}/junk"], r"junk: is a folder; name a \.png file",
     ("output",)),
    ("texture-output-under-proc", ["texture", "{in}/quad.obj", "{in}/quad_views", "--size", "256", "--method",
                                   "blend", "--output", "/proc/t.png"], r"cannot create a file in the folder /proc",
     ("output", "proc")),
]
# Rows that also run as ``python -m hifi3d`` subprocesses (without --quiet: they fail before any progress).
SUBPROCESS_ROWS = ("fuse-nan-pose", "complete-nan", "texture-size-0", "texture-output-jpg")


def _argv(row_argv, inputs: Path, out: Path):
    return [a.replace("{in}", str(inputs)).replace("{out}", str(out)) for a in row_argv]


def _skip_unmet(needs):
    if "proc" in needs and not Path("/proc/self").is_dir():
        pytest.skip("no /proc file system")
    if "no-gpu" in needs and _cuda_available():
        pytest.skip("a CUDA GPU is present")
    if "weights" in needs and not (KAPLAN_WEIGHTS.exists() and KAPLAN_WEIGHTS.with_suffix(".json").exists()):
        pytest.skip(NOT_SHIPPED)


def _check_error(cmd: str, rc: int, stderr: str, pattern: str):
    lines = stderr.splitlines()
    assert "Traceback" not in stderr, stderr
    assert rc == 2, f"exit code {rc}; stderr:\n{stderr}"
    assert len(lines) == 1, f"expected one line on stderr, got {len(lines)}:\n{stderr}"
    prefix = f"hifi3d {cmd}: error: "
    assert lines[0].startswith(prefix), lines[0]
    assert re.search(pattern, lines[0]), f"{lines[0]!r} does not match {pattern!r}"


def _check_nothing_written(inputs: Path, before: dict, out: Path):
    assert not list(out.iterdir()), f"written: {[p.name for p in out.iterdir()]}"
    assert _tree_digest(inputs) == before


@pytest.mark.parametrize("row_id, argv, pattern, needs", ROWS, ids=[r[0] for r in ROWS])
def test_bad_cli_input_exits_2_with_one_line_and_writes_nothing(inputs, tmp_path, capfd, monkeypatch, row_id, argv,
                                                               pattern, needs):
    from hifi3d.core import cli, io

    _skip_unmet(needs)
    if "output" in needs:
        def reader(*args, **kwargs):
            raise AssertionError("an input was read before the output path was checked")
        for name in ("read_scene", "read_point_cloud", "read_obj"):
            monkeypatch.setattr(io, name, reader)
    out = tmp_path / "out"
    out.mkdir()
    before = _tree_digest(inputs)
    capfd.readouterr()
    try:
        rc = cli.main(["--quiet", *_argv(argv, inputs, out)])
    except SystemExit as exit_:             # argparse refusals
        rc = exit_.code
    except Exception as err:  # noqa: BLE001  (an escaped exception is exactly what the table must catch)
        pytest.fail(f"{row_id}: escaped as {type(err).__name__}: {err}")
    _check_error(argv[0], rc, capfd.readouterr().err, pattern)
    _check_nothing_written(inputs, before, out)


@pytest.mark.parametrize("row_id", SUBPROCESS_ROWS)
def test_bad_input_through_python_m_hifi3d(inputs, tmp_path, row_id):
    _, argv, pattern, needs = next(r for r in ROWS if r[0] == row_id)
    _skip_unmet(needs)
    out = tmp_path / "out"
    out.mkdir()
    before = _tree_digest(inputs)
    proc = subprocess.run([sys.executable, "-m", "hifi3d", *_argv(argv, inputs, out)], cwd=tmp_path,
                          capture_output=True, text=True, timeout=120)
    assert proc.stdout == ""
    _check_error(argv[0], proc.returncode, proc.stderr, pattern)
    _check_nothing_written(inputs, before, out)


def test_a_failed_job_keeps_the_previous_output(inputs, tmp_path, capfd, monkeypatch):
    """Outputs are replaced only by a successful run. Here fusion succeeds but the disk fills up while
    its statistics file is written: the previous mesh and statistics must still be there, unchanged."""
    from hifi3d.core import cli, io

    def disk_full(path, obj):
        Path(path).write_bytes(b"half a file")
        raise OSError(28, "No space left on device")
    monkeypatch.setattr(io, "write_json", disk_full)
    (tmp_path / "m.ply").write_bytes(b"the previous mesh")
    (tmp_path / "m.json").write_bytes(b"the previous statistics")
    rc = cli.main(["--quiet", "fuse", str(inputs / "box"), *FAST_FUSE, "--output", str(tmp_path / "m.ply")])
    _check_error("fuse", rc, capfd.readouterr().err, r"m\.ply and .*m\.json: cannot write the files: No space left")
    assert (tmp_path / "m.ply").read_bytes() == b"the previous mesh"
    assert (tmp_path / "m.json").read_bytes() == b"the previous statistics"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.json", "m.ply"]


def test_the_cell_size_a_refusal_quotes_fuses_and_is_recorded(inputs, tmp_path, capfd):
    """``fuse --cell-size`` too fine for ``--max-elements`` names the size that fits; that size then fuses
    within the budget, and OUT.json records it as cell_size = h_min = h_max with the pixel footprint."""
    from hifi3d.core import cli

    argv = ["--quiet", "fuse", str(inputs / "box"), "--max-elements", "1000", "--iterations", "10", "--output",
            str(tmp_path / "m.ply")]
    rc = cli.main([*argv, "--cell-size", "0.02"])
    message = capfd.readouterr().err
    _check_error("fuse", rc, message, r"a --cell-size of [\d.]+ m or more fits")
    assert list(tmp_path.iterdir()) == []
    fit = re.search(r"a --cell-size of ([\d.]+) m", message).group(1)
    assert cli.main([*argv, "--cell-size", fit]) == 0
    stats = json.loads((tmp_path / "m.json").read_text())
    assert stats["cell_size"] == stats["h_min"] == stats["h_max"] == float(fit)
    assert 500 < stats["elements"] <= 1000 and 0 < stats["pixel_footprint"] < float(fit)


def test_output_check_creates_nothing(tmp_path):
    """The check accepts any case of the suffix and a folder that does not exist yet, and leaves no
    probe file and no new folder behind."""
    from hifi3d.core.io.atomic import check_output

    check_output(tmp_path / "M.PLY", (".ply",))
    check_output(tmp_path / "new" / "deeper" / "m.ply", (".ply",))
    assert list(tmp_path.iterdir()) == []


# ------------------------------------------------------------------------------------- Ctrl-C

INTERRUPTED = r"interrupted; nothing was written"


def _interrupt_midway(path, *args, **kwargs):
    """A writer that writes half a file to the path it was given, then is interrupted."""
    Path(path).write_bytes(b"half a file")
    raise KeyboardInterrupt


def _interrupt_now(*args, **kwargs):
    raise KeyboardInterrupt


# (id, argv, (module, attribute) replaced by an interrupted stand-in)
INTERRUPT_ROWS = [
    ("fuse-while-fusing", ["fuse", "{in}/box", *FAST_FUSE, "--output", "{out}/m.ply"],
     ("hifi3d.core.fusion", "fuse", _interrupt_now)),
    ("fuse-while-writing-the-mesh", ["fuse", "{in}/box", *FAST_FUSE, "--output", "{out}/m.ply"],
     ("hifi3d.core.io", "write_semantic_mesh", _interrupt_midway)),
    ("fuse-while-writing-the-statistics", ["fuse", "{in}/box", *FAST_FUSE, "--output", "{out}/m.ply"],
     ("hifi3d.core.io", "write_json", _interrupt_midway)),
    ("texture-while-writing", ["texture", "{in}/quad.obj", "{in}/quad_views", "--size", "256", "--method", "blend",
                               "--output", "{out}/t.png"],
     ("PIL.Image", "Image.save", lambda self, fp, *a, **k: _interrupt_midway(fp))),
]


@pytest.mark.parametrize("row_id, argv, patch", INTERRUPT_ROWS, ids=[r[0] for r in INTERRUPT_ROWS])
def test_interrupt_exits_130_with_one_line_and_writes_nothing(inputs, tmp_path, capfd, monkeypatch, row_id, argv,
                                                              patch):
    import importlib

    from hifi3d.core import cli

    module, attribute, stand_in = patch
    owner = importlib.import_module(module)
    for part in attribute.split(".")[:-1]:
        owner = getattr(owner, part)
    monkeypatch.setattr(owner, attribute.split(".")[-1], stand_in)
    out = tmp_path / "out"
    out.mkdir()
    before = _tree_digest(inputs)
    capfd.readouterr()
    try:
        rc = cli.main(["--quiet", *_argv(argv, inputs, out)])
    except KeyboardInterrupt:
        pytest.fail("the interrupt escaped cli.main")
    err = capfd.readouterr().err
    assert rc == 130 and err.splitlines() == [f"hifi3d {argv[0]}: interrupted; nothing was written"], (rc, err)
    _check_nothing_written(inputs, before, out)


def test_ctrl_c_during_a_fusion_exits_130_without_a_traceback(tmp_path):
    """SIGINT to a real ``python -m hifi3d fuse`` once its first progress line shows: exit code 130,
    one line after the progress lines, and no output or temporary file in the output folder."""
    scene, out = tmp_path / "scene", tmp_path / "out"
    write_views_folder(scene, box_on_ground(4, 64, 48, seed=1))  # a few seconds of fusion after the data term
    before = _tree_digest(scene)
    proc = subprocess.Popen([sys.executable, "-m", "hifi3d", "fuse", str(scene), "--output", str(out / "m.ply")],
                            cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        first = proc.stderr.readline()
        assert "data term" in first, first
        proc.send_signal(signal.SIGINT)
        stdout, rest = proc.communicate(timeout=60)
    finally:
        proc.kill()
    lines = [line for line in rest.splitlines() if not re.match(r"\[\s*\d+%\] ", line)]
    assert proc.returncode == 130, rest
    assert stdout == "" and lines == ["hifi3d fuse: interrupted; nothing was written"], rest
    assert not out.exists() or not list(out.rglob("*"))
    assert _tree_digest(scene) == before


# ------------------------------------------------------------------------------------- memory guards


class _TooSlow(Exception):
    pass


def _assert_refused(call, what: str, instruction: str, limit_s: float = 2.0):
    """``call`` must raise the memory guard's InputError within ``limit_s`` (an alarm stops it otherwise)."""
    def alarm(signum, frame):
        raise _TooSlow()
    previous = signal.signal(signal.SIGALRM, alarm)
    signal.setitimer(signal.ITIMER_REAL, limit_s)
    try:
        call()
    except InputError as err:
        message = str(err)
    except _TooSlow:
        pytest.fail(f"not refused within {limit_s} s: the memory guard must run before the big allocations")
    else:
        pytest.fail("the job was not refused")
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)
    assert re.search(rf"{what} needs about [\d,]+ MiB but only [\d,]+ MiB is available", message), message
    assert instruction in message, message


def _small_memory(monkeypatch, mib: int):
    monkeypatch.setattr(memory, "available_bytes", lambda: mib << 20)


def test_grid_fusion_too_fine_is_refused_before_allocating():
    from hifi3d.core.fusion import FusionSettings, fuse

    views = box_on_ground(3, 16, 12, seed=1)
    _assert_refused(lambda: fuse(views, FusionSettings(discretisation="grid", resolution=10**11)),
                    r"semantic fusion \([\d,]+ elements, 5 labels\)", "or more fits")


def test_the_cell_size_the_memory_guard_quotes_fits(monkeypatch):
    """In 64 MiB the grid is refused below some cell size; the size the message quotes passes the guard
    and 10 % less does not."""
    from hifi3d.core.fusion import FusionSettings, fuse

    views = box_on_ground(3, 16, 12, seed=1)
    _small_memory(monkeypatch, 64)
    settings = dict(discretisation="grid", iterations=2, smoothing_steps=0)
    with pytest.raises(InputError, match="MiB") as refused:
        fuse(views, FusionSettings(cell_size=0.01, **settings))
    fit = float(re.search(r"a cell_size of ([\d.]+) m or more fits$", str(refused.value)).group(1))
    assert fuse(views, FusionSettings(cell_size=fit, **settings)).info["cell_size"] == fit
    with pytest.raises(InputError, match="MiB"):
        fuse(views, FusionSettings(cell_size=0.9 * fit, **settings))


def test_fem_fusion_over_memory_is_refused_with_the_estimate(monkeypatch):
    from hifi3d.core.fusion import FusionSettings, fuse

    views = box_on_ground(3, 16, 12, seed=1)
    _small_memory(monkeypatch, 1)
    _assert_refused(lambda: fuse(views, FusionSettings(discretisation="fem", resolution=3000)),
                    r"semantic fusion \([\d,]+ elements, 5 labels\)", "m or more fits")


FEM_ABSURD = """
import sys
from hifi3d.core import InputError
from hifi3d.core.fusion import FusionSettings, fuse
from hifi3d.core.synth.primitive_views import box_on_ground
try:
    fuse(box_on_ground(3, 16, 12, seed=1), FusionSettings(discretisation="fem", resolution=10**9, max_elements=400_000))
except InputError as err:
    print(err)
    sys.exit(2)
"""


def test_fem_fusion_at_an_absurd_resolution_is_refused_before_meshing(tmp_path):
    """The operator's resolution goes up to 2**31: the element budget / memory guard must refuse a
    billion cells before the adaptive mesh is built. Run in a child process capped at 4 GiB and 15 s,
    so a missing guard fails this test instead of exhausting the machine."""
    import resource

    def cap():
        resource.setrlimit(resource.RLIMIT_AS, (4 << 30, 4 << 30))
    try:
        proc = subprocess.run([sys.executable, "-c", FEM_ABSURD], capture_output=True, text=True, timeout=15,
                              preexec_fn=cap, cwd=tmp_path)
    except subprocess.TimeoutExpired:
        pytest.fail("FEM fusion at resolution 1e9 was not refused within 15 s (it builds the mesh before the guard)")
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert re.search(r"MiB|max_elements|budget", proc.stdout), proc.stdout


def test_completion_of_a_million_points_in_little_memory_is_refused(monkeypatch):
    from hifi3d.core.completion import complete

    points = np.random.default_rng(3).normal(size=(1_000_000, 3)).astype(np.float32)
    _small_memory(monkeypatch, 256)
    calls = []
    _assert_refused(lambda: complete(points, progress=lambda f, m: calls.append(m)), "completing 1,000,000 points",
                    "subsample the cloud first")
    assert calls == []  # refused before the network is loaded


def test_completion_weights_without_their_card_are_an_input_error(tmp_path):
    """A half-installed model (the .pt without its JSON card) names the file instead of a traceback."""
    from hifi3d.core.completion import CompletionSettings, complete

    (tmp_path / "kaplan_unet.pt").write_bytes(b"not loaded: the card is read first")
    points = np.random.default_rng(4).normal(size=(200, 3)).astype(np.float32)
    with pytest.raises(InputError, match="kaplan_unet.json"):
        complete(points, CompletionSettings(weights=str(tmp_path / "kaplan_unet.pt")))


def test_completion_above_the_point_limit_says_how_far_to_subsample():
    from hifi3d.core.completion import complete
    from hifi3d.core.completion.pipeline import MAX_POINTS

    points = np.broadcast_to(np.float32([0.0, 1.0, 2.0]), (MAX_POINTS + 1, 3))  # no memory: a broadcast view
    with pytest.raises(InputError, match=r"5,000,001 points; subsample it below 5,000,000"):
        complete(points)


def test_large_texture_from_many_views_is_refused_quickly(monkeypatch):
    from hifi3d.core.texture import super_resolve

    views = _quad_views(24).views
    mesh = TriMesh(QUAD_V, QUAD_F, QUAD_UV)
    _small_memory(monkeypatch, 512)
    _assert_refused(lambda: super_resolve(mesh, views, 8192, "learned"),
                    r"a 8192x8192 learned texture from 24 views", "choose a smaller texture size, fewer views")


def test_texture_in_little_memory_is_refused(monkeypatch):
    from hifi3d.core.texture import super_resolve

    views = _quad_views(2).views
    _small_memory(monkeypatch, 4)
    _assert_refused(lambda: super_resolve(TriMesh(QUAD_V, QUAD_F, QUAD_UV), views, 256, "variational"),
                    r"a 256x256 variational texture from 2 views", "smaller photos")


# ------------------------------------------------------------------------------------- atomic writes


def _fail_midway(monkeypatch, module, name, exc):
    """Replace ``module.name`` by a writer that writes half a file to the path it was given, then fails."""
    def writer(*args, **kwargs):
        target = next(a for a in list(args) + list(kwargs.values()) if isinstance(a, (str, Path)))
        Path(target).write_bytes(b"half a file")
        raise exc
    monkeypatch.setattr(module, name, writer)


@pytest.mark.parametrize("exc", [OSError(28, "No space left on device"), RuntimeError("writer crashed")],
                         ids=["disk-full", "crash"])
def test_writers_failing_midway_leave_no_target_and_no_temporary(tmp_path, monkeypatch, exc):
    import builtins

    import plyfile
    from PIL import Image

    from hifi3d.core.io import ply, write_json, write_semantic_mesh
    from hifi3d.core.types import SemanticMesh

    expected = InputError if isinstance(exc, OSError) else RuntimeError
    message = "No space left on device" if isinstance(exc, OSError) else "writer crashed"
    _fail_midway(monkeypatch, plyfile.PlyData, "write", exc)
    with pytest.raises(expected, match=message):
        write_point_cloud(tmp_path / "cloud.ply", np.zeros((4, 3), np.float32))
    def open_failing_after_one_write(path, mode="r", *args, **kwargs):
        f = builtins.open(path, mode, *args, **kwargs)
        real_write = f.write

        def write(data):
            f.write = lambda _: (_ for _ in ()).throw(exc)
            return real_write(data)
        f.write = write
        return f
    monkeypatch.setattr(ply, "open", open_failing_after_one_write, raising=False)
    mesh = SemanticMesh(QUAD_V, QUAD_F, face_labels=np.ones(2, np.int64), class_names=["free", "thing"])
    with pytest.raises(expected, match=message):
        write_semantic_mesh(tmp_path / "mesh.ply", mesh)

    def save(self, fp, *args, **kwargs):
        Path(fp).write_bytes(b"half a png")
        raise exc
    monkeypatch.setattr(Image.Image, "save", save)
    with pytest.raises(expected, match=message):
        write_texture_png(tmp_path / "t.png", np.zeros((4, 4, 3), np.float32))
    _fail_midway(monkeypatch, Path, "write_text", exc)
    with pytest.raises(expected, match=message):
        write_obj(tmp_path / "m.obj", TriMesh(QUAD_V, QUAD_F, QUAD_UV))
    with pytest.raises(expected, match=message):
        write_json(tmp_path / "m.json", {"faces": 2})
    assert list(tmp_path.iterdir()) == []


def test_views_folder_is_unreadable_until_complete(tmp_path, monkeypatch):
    """A views folder whose writing fails midway has no views.json, so no reader takes it for a scene."""
    from hifi3d.core.io import read_scene, views_folder

    calls = []

    def failing_png(path, image):
        calls.append(path)
        if len(calls) == 2:
            raise InputError(f"{path}: cannot write the file: No space left on device")
        write_texture_png(path, image)
    monkeypatch.setattr(views_folder, "write_texture_png", failing_png)
    with pytest.raises(InputError, match="No space left"):
        write_views_folder(tmp_path / "v", _quad_views(3))
    assert not (tmp_path / "v" / "views.json").exists()
    assert not [p for p in (tmp_path / "v").rglob("*") if ".tmp" in p.name]
    with pytest.raises(InputError, match="neither a views folder"):
        read_scene(tmp_path / "v")

