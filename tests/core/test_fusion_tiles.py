"""Tiled fusion: the split, the per-tile extraction and the weld, and tiles on a Dask cluster."""
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

torch = pytest.importorskip("torch")
torch.set_num_threads(1)   # shared cores: threads only add contention in tests

from hifi3d.core import Cancelled, InputError, SemanticMesh, ViewSet  # noqa: E402
from hifi3d.core.classes import URBAN_CLASS_NAMES  # noqa: E402
from hifi3d.core.cli import main  # noqa: E402
from hifi3d.core.cluster import tile_runner  # noqa: E402
from hifi3d.core.fusion import FusionSettings  # noqa: E402
from hifi3d.core.fusion import tile_job  # noqa: E402
from hifi3d.core.fusion.domain import Lattice  # noqa: E402
from hifi3d.core.fusion.grid import extract_grid  # noqa: E402
from hifi3d.core.fusion.pipeline import FusionProblem  # noqa: E402
from hifi3d.core.fusion.tiling import neighbours, parse_tiles, split, tile_surface, weld  # noqa: E402
from hifi3d.core.io import read_scene, write_views_folder  # noqa: E402
from hifi3d.core.synth.primitive_views import (Box, GroundPlane, look_at_camera, orbit_cameras,  # noqa: E402
                                               primitive_viewset)

BOUNDS = ((-3.2, -3.2, -0.5), (3.2, 3.2, 2.3))
TINY = dict(resolution=2000, bounds=BOUNDS, iterations=40)


def _four_boxes():
    """Four buildings on the ground, one per quadrant, seen from an orbit and from above."""
    prims = (GroundPlane(0.0, 1),) + tuple(
        Box((x - 0.8, y - 0.8, 0.0), (x + 0.8, y + 0.8, h), 2, 3)
        for (x, y), h in zip([(-1.5, -1.5), (1.5, -1.5), (-1.5, 1.5), (1.5, 1.5)], [1.2, 1.8, 1.5, 1.0]))
    cams = (orbit_cameras(8, (0, 0, 0.5), 7.0, 5.0, 48, 36, fov_deg=60.0, phase=0.3)
            + orbit_cameras(4, (0, 0, 0), 2.0, 8.0, 48, 36, fov_deg=60.0))
    return primitive_viewset(prims, cams, URBAN_CLASS_NAMES, depth_noise=0.005, wrong_class_fraction=0.1, seed=1)


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    folder = tmp_path_factory.mktemp("four") / "views"
    write_views_folder(folder, _four_boxes())
    return folder


def _blob_field(shape, rng):
    """A smooth random two-label solution (free / one class) with its band distance, on a lattice."""
    grid = np.stack(np.meshgrid(*[np.arange(n) + 0.5 for n in shape], indexing="ij"), -1)
    occ = np.zeros(shape)
    for _ in range(6):
        c, r = rng.uniform(0, shape), rng.uniform(2, 5)
        occ = np.maximum(occ, 1 - np.linalg.norm((grid - c) / [1, 1, 0.7], axis=-1) / r)
    occ = np.clip(occ + 0.5 * (grid[..., 2] < 1.5), 0, 1).astype(np.float32)
    x = np.stack([1 - occ, occ * 0.7, occ * 0.3], -1).astype(np.float32)
    return x, (occ - 0.5).astype(np.float64)


def _tile_blocks(tile, tiles, x, sdf):
    by_index = {t.index: t for t in tiles}
    blocks = []
    for n in neighbours(tiles)(tile):
        if n is not None:
            (a, b), (c, d) = by_index[n].core
            blocks.append(((a, c), x[a:b, c:d], sdf[a:b, c:d]))
    return blocks


# -- split, crop, extraction and weld -----------------------------------------------------------

def test_split_cores_cover_the_lattice_once_and_overlaps_are_clipped():
    tiles = split((31, 20, 7), (3, 2), 4)
    assert len(tiles) == 6
    owner = np.zeros((31, 20), int)
    for t in tiles:
        (x0, x1), (y0, y1) = t.core
        owner[x0:x1, y0:y1] += 1
        assert t.solved == ((max(0, x0 - 4), min(31, x1 + 4)), (max(0, y0 - 4), min(20, y1 + 4)))
        crop_x, crop_y = t.crop()
        assert (crop_x.start + t.solved[0][0], crop_x.stop + t.solved[0][0]) == t.core[0]
        assert (crop_y.start + t.solved[1][0], crop_y.stop + t.solved[1][0]) == t.core[1]
    assert (owner == 1).all()
    widths = {t.core[0][1] - t.core[0][0] for t in tiles} | set()
    assert max(widths) - min(widths) <= 1


def test_tiles_parse_and_refuse_bad_counts():
    assert parse_tiles("auto") == "auto" and parse_tiles("3x2") == (3, 2) and parse_tiles((1, 1)) == (1, 1)
    for bad in ("0x2", "2", "2x2x2", "axb", "65x1"):
        with pytest.raises(ValueError, match="tiles must be"):
            parse_tiles(bad)


@pytest.mark.parametrize("counts", [(1, 1), (2, 3), (7, 5)])
def test_tile_surfaces_weld_into_the_untiled_extraction(counts):
    rng = np.random.default_rng(3)
    shape, h, origin = (21, 17, 9), 0.3, np.array([-1.0, 2.0, 0.5])
    x, sdf = _blob_field(shape, rng)
    names = ["free", "ground", "roof"]
    ref, ref_shares = extract_grid(x.reshape(-1, 3), shape, names, h, origin, sdf.reshape(-1))
    tiles = split(shape, counts, 2)
    pieces = [tile_surface(t, shape, _tile_blocks(t, tiles, x, sdf), names, h, origin) for t in tiles]
    mesh, shares = weld(pieces, names)
    assert mesh.is_watertight() and ref.is_watertight()
    assert len(mesh.faces) == len(ref.faces) and len(mesh.vertices) == len(ref.vertices)
    # The same surface: the same points, and the same faces (as point triples) with the same shares.
    def faces_of(m, s):
        corners = np.sort(m.vertices[m.faces].reshape(-1, 3).view("f4,f4,f4").reshape(-1, 3), 1)
        return {tuple(c.tolist()): tuple(v) for c, v in zip(corners, s.round(5).tolist())}

    assert np.array_equal(mesh.vertices[np.lexsort(mesh.vertices.T)], ref.vertices[np.lexsort(ref.vertices.T)])
    assert faces_of(mesh, shares) == faces_of(ref, ref_shares)


def test_weld_of_two_hand_made_tiles_merges_equal_keys_only():
    # A unit cube's 12 triangles split into the halves x < 1/2 and x > 1/2, each with its own vertices.
    corners = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)], float)
    faces = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1], [2, 3, 7], [2, 7, 6],
                      [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    cube = SemanticMesh(corners, faces, face_labels=np.arange(12) % 2 + 1, class_names=["free", "a", "b"])
    assert cube.is_watertight()
    left = corners[faces].mean(1)[:, 0] < 0.5

    def piece(mask, keys):   # the corners as one tile's vertices, keyed by ``keys`` (a lattice edge each)
        used, inverse = np.unique(faces[mask], return_inverse=True)
        return (SemanticMesh(corners[used], inverse.reshape(-1, 3), face_labels=cube.face_labels[mask],
                             class_names=cube.class_names), np.ones((mask.sum(), 2)), np.asarray(keys)[used])

    mesh, shares = weld([piece(left, np.arange(8)), piece(~left, np.arange(8))], cube.class_names)
    assert len(mesh.vertices) == 8 and len(mesh.faces) == 12 and mesh.is_watertight() and len(shares) == 12
    assert sorted(map(tuple, np.sort(mesh.vertices[mesh.faces], 1).reshape(12, -1).tolist())) == \
        sorted(map(tuple, np.sort(corners[faces], 1).reshape(12, -1).tolist()))
    other = np.arange(8)
    other[2] = 99                # a seam point of another lattice edge stays a vertex of its own: a crack
    mesh, _ = weld([piece(left, np.arange(8)), piece(~left, other)], cube.class_names)
    assert len(mesh.vertices) == 9 and not mesh.is_watertight()


def test_a_tile_problem_sits_on_the_jobs_lattice(scene):
    viewset = read_scene(scene)
    settings = FusionSettings(**TINY)
    job = FusionProblem(viewset, settings, torch.device("cpu"))
    lattice = tile_job.job_lattice(job, settings)
    assert isinstance(lattice, Lattice) and lattice.size == tuple(int(n) for n in job.size)
    tile = split(lattice.size, (2, 2), 3)[3]
    (sx, sy), nz = tile.solved, lattice.size[2]
    block = lattice.cells((sx[0], sy[0], 0), (sx[1], sy[1], nz))
    some = [viewset.views[i] for i in tile_job.views_meeting(viewset, lattice, tile, settings)]
    part = FusionProblem(type(viewset)(some[:3], viewset.class_names), settings, torch.device("cpu"), block)
    # The job's cells, frame and floor class, whatever the tile's few views would choose.
    assert part.h == job.h and part.floor == job.floor
    assert np.array_equal(part.origin, job.origin + np.array([sx[0], sy[0], 0]) * job.h)
    assert tuple(part.size) == (sx[1] - sx[0], sy[1] - sy[0], nz)
    assert np.array_equal(part.world_origin, job.world_origin)


def test_a_tile_loads_only_the_views_whose_frusta_meet_it(scene):
    viewset = read_scene(scene)
    # and a narrow nadir view of the (-x, -y) corner's ground, without sky
    narrow = primitive_viewset((GroundPlane(0.0, 1),), [look_at_camera((-2.6, -2.6, 4.0), (-2.6, -2.5, 0.0), 48, 36,
                                                                       fov_deg=15.0)], URBAN_CLASS_NAMES)
    viewset = ViewSet(viewset.views + narrow.views, viewset.class_names)
    settings = FusionSettings(**TINY)
    lattice = tile_job.job_lattice(FusionProblem(viewset, settings, torch.device("cpu")), settings)
    tiles = split(lattice.size, (3, 3), 1)
    seen = [tile_job.views_meeting(viewset, lattice, t, settings) for t in tiles]
    assert all(seen)
    # Each view's valid pixels back-project into the tiles that load it, and no view is loaded by none.
    for k, v in enumerate(viewset.views):
        pts = v.camera.unproject(v.camera.pixel_grid()[v.valid_depth()], v.depth[v.valid_depth()])
        cells = np.floor((pts - lattice.world_origin - lattice.origin) / lattice.h).astype(int)
        for t, views in zip(tiles, seen):
            (x0, x1), (y0, y1) = t.solved
            inside = (cells[:, 0] >= x0) & (cells[:, 0] < x1) & (cells[:, 1] >= y0) & (cells[:, 1] < y1)
            if inside.any():
                assert k in views, (k, t.name)
    assert len(viewset) - 1 in seen[0] and len(viewset) - 1 not in seen[-1]


# -- the tiled job --------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def in_process(scene):
    return tile_job.fuse_tiles(read_scene(scene), scene, FusionSettings(**TINY), (2, 2), overlap=3)


def test_a_tiled_run_is_watertight_labelled_and_reports_its_tiles(in_process):
    mesh = in_process
    assert mesh.is_watertight() and mesh.face_labels.min() >= 1
    _, counts = mesh.edge_counts()
    assert (counts == 2).all()
    assert len(np.unique(np.sort(mesh.faces, 1), axis=0)) == len(mesh.faces)
    assert mesh.info["tiles"] == [2, 2] and mesh.info["overlap_cells"] == 3
    assert len(mesh.info["per_tile_seconds"]) == len(mesh.info["per_tile_peak_mb"]) == 4


def test_the_labelling_evidence_summed_over_groups_of_views_is_that_of_all_views(scene, in_process, monkeypatch):
    from hifi3d.core.cluster import InProcess
    from hifi3d.core.fusion.face_labels import class_evidence

    monkeypatch.setattr(tile_job, "_LABEL_MIN_VIEWS", 5)                # 12 views: groups of 5, 5 and 2
    assert [len(g) for g in tile_job.label_groups(12)] == [5, 5, 2]
    problem = FusionProblem(read_scene(scene), FusionSettings(**TINY), torch.device("cpu"))
    lattice = tile_job.job_lattice(problem, FusionSettings(**TINY))
    local = (in_process.vertices.astype(np.float64) + in_process.offset - lattice.world_origin) @ lattice.rotation.T
    grouped = tile_job.evidence_on(InProcess(), lattice, str(scene), 12)(local, in_process.faces, 0.1, 0.2, 0.1)
    whole = class_evidence(local, in_process.faces, problem.viewset, 0.1, 0.2, depth_agreement=0.1)
    assert whole[1].sum() > 0.5 * len(in_process.faces)
    np.testing.assert_allclose(grouped[0], whole[0], rtol=1e-9, atol=1e-9)
    np.testing.assert_array_equal(grouped[1], whole[1])


def test_the_labelling_tasks_depend_on_the_number_of_views_alone():
    assert [len(g) for g in tile_job.label_groups(32)] == [8, 8, 8, 8]       # a city: both workers get some
    assert [len(g) for g in tile_job.label_groups(512)] == [32] * 16          # a district: 16 tasks
    groups = tile_job.label_groups(1000)
    assert len(groups) == 16 and sum(groups, []) == list(range(1000))


@pytest.fixture(scope="module")
def cluster():
    pytest.importorskip("distributed")
    with tile_runner(workers=2) as runner:
        yield runner


def test_a_local_cluster_gives_the_in_process_mesh_bit_for_bit(scene, in_process, cluster):
    mesh = tile_job.fuse_tiles(read_scene(scene), scene, FusionSettings(**TINY), (2, 2), overlap=3, runner=cluster)
    assert np.array_equal(mesh.vertices, in_process.vertices) and np.array_equal(mesh.faces, in_process.faces)
    assert np.array_equal(mesh.face_labels, in_process.face_labels)


def test_a_worker_killed_mid_run_is_replaced_and_the_mesh_is_unchanged(scene, in_process, cluster):
    killed = []

    def kill_once(fraction, message):
        if not killed and fraction > 0.02:
            pid = next(iter(cluster.client.run(os.getpid).values()))
            os.kill(pid, signal.SIGKILL)
            killed.append(pid)

    mesh = tile_job.fuse_tiles(read_scene(scene), scene, FusionSettings(**TINY), (2, 2), overlap=3, runner=cluster,
                               progress=kill_once)
    assert killed
    assert np.array_equal(mesh.vertices, in_process.vertices) and np.array_equal(mesh.face_labels,
                                                                                 in_process.face_labels)


def test_a_cancel_stops_the_run_and_leaves_no_task_on_the_cluster(scene, cluster):
    calls = []

    def cancel(fraction, message):
        calls.append(message)
        if len(calls) > 1:
            raise Cancelled("Esc")

    with pytest.raises(Cancelled):
        tile_job.fuse_tiles(read_scene(scene), scene, FusionSettings(**TINY), (3, 3), overlap=3, runner=cluster,
                            progress=cancel)
    deadline = time.perf_counter() + 10
    while any(cluster.client.processing().values()) and time.perf_counter() < deadline:
        time.sleep(0.2)
    assert not any(cluster.client.processing().values())


def test_an_existing_cluster_is_used_by_address_after_its_workers_read_the_scene(scene, tmp_path, cluster):
    address = cluster.client.scheduler.address
    with pytest.raises(InputError, match=r"not readable from worker tcp://.*filesystem they share"):
        with tile_runner(scheduler=address, source=tmp_path / "elsewhere"):
            pass
    with tile_runner(scheduler=address, source=scene) as runner:
        assert runner.memory_per_worker() > 0


# -- the command line -----------------------------------------------------------------------------

def test_an_unreachable_scheduler_exits_2_at_once_naming_it(tmp_path, scene):
    pytest.importorskip("distributed")
    out = tmp_path / "mesh.ply"
    start = time.perf_counter()
    res = subprocess.run([sys.executable, "-m", "hifi3d", "fuse", str(scene), "--output", str(out), "--tiles", "2x2",
                          "--scheduler", "tcp://127.0.0.1:9"], capture_output=True, text=True)
    assert time.perf_counter() - start < 10
    assert res.returncode == 2
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "tcp://127.0.0.1:9" in lines[0], res.stderr
    assert list(tmp_path.iterdir()) == []


def test_a_failing_tile_fails_the_run_with_its_message_and_writes_nothing(tmp_path, scene, monkeypatch, capsys):
    read, calls = tile_job.read_tile_views, []

    def fail_second(source, indices):      # tiles are solved (1, 1), (1, 0), ... : the second is (1, 0)
        calls.append(indices)
        if len(calls) == 2:
            raise InputError("views[3].depth: the file went away")
        return read(source, indices)

    monkeypatch.setattr(tile_job, "read_tile_views", fail_second)
    out = tmp_path / "mesh.ply"
    assert main(["--quiet", "fuse", str(scene), "--output", str(out), "--tiles", "2x2", "--cell-size", "0.5"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "tile (" in err[0] and "the file went away" in err[0], err
    assert list(tmp_path.iterdir()) == []
