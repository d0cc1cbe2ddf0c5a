"""End-to-end semantic fusion on analytic scenes: a box on a ground plane and a geometry-only sphere."""
import numpy as np
import pytest

torch = pytest.importorskip("torch")

from hifi3d.core import InputError, SemanticMesh, View, ViewSet  # noqa: E402
from hifi3d.core.classes import URBAN_CLASS_NAMES  # noqa: E402
from hifi3d.core.fusion import FusionSettings, fuse  # noqa: E402
from hifi3d.core.synth.primitive_views import (BOX_ON_GROUND, SPHERE, GroundPlane, Sphere, box_on_ground,  # noqa: E402
                                               distance_to_surface, floating_sphere, orbit_cameras,
                                               primitive_viewset)

BOX_BOUNDS = ((-2.2, -2.2, -0.5), (2.2, 2.2, 2.0))
SMALL = dict(resolution=4000, bounds=BOX_BOUNDS, iterations=200, fem_refinements=1)


@pytest.fixture(scope="module")
def box_views():
    return box_on_ground(8, 64, 48, depth_noise=0.005, wrong_class_fraction=0.1, seed=1)


@pytest.fixture(scope="module")
def box_meshes(box_views):
    """The solver's own labels (labels='volume'): the view labels are tested on their own below."""
    torch.set_num_threads(1)
    return {d: fuse(box_views, FusionSettings(discretisation=d, labels="volume", **SMALL)) for d in ("grid", "fem")}


def _regions(mesh):
    c = mesh.vertices[mesh.faces].mean(1)
    roof = (c[:, 2] > 1.3) & (np.abs(c[:, :2]).max(1) < 0.8)
    wall = (c[:, 2] > 0.3) & (c[:, 2] < 1.2) & (np.abs(c[:, :2]).max(1) < 1.3)
    ground = (np.abs(c[:, 2]) < 0.3) & (np.abs(c[:, :2]).max(1) > 1.4) & (np.abs(c[:, :2]).max(1) < 2.0)
    return c, roof, wall, ground


@pytest.mark.parametrize("disc", ["grid", "fem"])
def test_box_on_ground_is_watertight_labelled_and_close(box_meshes, disc):
    mesh = box_meshes[disc]
    assert mesh.is_watertight()
    assert list(mesh.class_names) == ["free", "ground", "building", "roof", "vegetation"]
    assert mesh.face_labels.min() >= 1
    c, roof, wall, ground = _regions(mesh)
    n = mesh.face_normals() * mesh.face_areas()[:, None]
    n /= np.linalg.norm(n, axis=1).mean()
    assert roof.sum() > 50 and wall.sum() > 100 and ground.sum() > 200
    assert (mesh.face_labels[roof] == 3).mean() > 0.95
    assert (mesh.face_labels[wall] == 2).mean() > 0.95
    assert (mesh.face_labels[ground] == 1).mean() > 0.95
    # Normals point into free space: up on the roof and on the ground, outwards on the walls.
    assert n[roof, 2].sum() > 0.7 * np.linalg.norm(n[roof], axis=1).sum()   # MT on tets is faceted
    assert n[ground, 2].sum() > 0.7 * np.linalg.norm(n[ground], axis=1).sum()
    outward = (n[wall, :2] * c[wall, :2]).sum(1) > 0
    assert outward.mean() > 0.9
    h = mesh.info["cell_size"]
    observed = c[:, 2] > -0.3
    d = distance_to_surface(c[observed], BOX_ON_GROUND)
    assert np.median(d) < 0.6 * h and np.percentile(d, 95) < 2 * h
    for key in ("elements", "unknowns", "iterations", "gap", "seconds", "peak_memory_mb", "state_memory_mb"):
        assert key in mesh.info
    assert mesh.info["peak_memory_mb"] > mesh.info["state_memory_mb"] > 0     # the process holds more than the state
    assert 0 < mesh.info["iterations"] and mesh.info["gap"] < 0.05


def _area_share(mesh, select, label):
    a = mesh.face_areas()[select]
    return float((a * (mesh.face_labels[select] == label)).sum() / a.sum())


def test_faces_at_class_corners_are_labelled_by_their_orientation(box_meshes):
    """Within one cell of the roof edge and of the wall foot a cell holds two classes; the faces'
    normals split them (the argmax of the cells' class got FEM 0.99 and 0.896, grid 1.0 and 0.935)."""
    for disc, roof_edge, wall_foot in (("fem", 0.95, 0.92), ("grid", 0.95, 0.95)):
        mesh = box_meshes[disc]
        c, h = mesh.vertices[mesh.faces].mean(1), mesh.info["cell_size"]
        r = np.abs(c[:, :2]).max(1)
        assert _area_share(mesh, (c[:, 2] > 1.4) & (r > 1 - h) & (r < 0.95), 3) > roof_edge
        assert _area_share(mesh, (c[:, 2] > 0.05) & (c[:, 2] < h) & (r > 0.9) & (r < 1.1), 2) > wall_foot


@pytest.mark.parametrize("floor", [-0.5, -0.56, -0.625])
def test_grid_labels_do_not_depend_on_where_the_bounds_put_the_ground(box_views, floor):
    """The grid's vertical layers follow the ground (domain.aligned_floor): with the layers fixed
    to the bounds, these floors gave wall-foot shares of 0.73 / 0.99 / 0.38 (a layer on the ground)."""
    torch.set_num_threads(1)
    mesh = fuse(box_views, FusionSettings(discretisation="grid", voxel_size=0.25, iterations=200, labels="volume",
                                          bounds=((-2.2, -2.2, floor), (2.2, 2.2, 2.0))))
    c, h = mesh.vertices[mesh.faces].mean(1), mesh.info["cell_size"]
    r = np.abs(c[:, :2]).max(1)
    assert _area_share(mesh, (c[:, 2] > 0.05) & (c[:, 2] < h) & (r > 0.9) & (r < 1.1), 2) > 0.95
    centre_heights = mesh.info["domain_min"][2] + (np.arange(20) + 0.5) * h
    assert np.min(np.abs(centre_heights - 0.25 * h)) < 0.05 * h     # a quarter cell above the ground


def test_fem_and_grid_agree(box_meshes):
    from scipy.spatial import cKDTree

    grid, fem = box_meshes["grid"], box_meshes["fem"]
    cg, cf = grid.vertices[grid.faces].mean(1), fem.vertices[fem.faces].mean(1)
    dist, nearest = cKDTree(cg).query(cf)
    h = grid.info["cell_size"]
    assert np.median(dist) < 0.75 * h and np.percentile(dist, 95) < 2 * h
    top = cf[:, 2] > -0.3
    assert (fem.face_labels[top] == grid.face_labels[nearest[top]]).mean() > 0.9
    assert abs(grid.face_areas()[cg[:, 2] > -0.3].sum() / fem.face_areas()[top].sum() - 1) < 0.25


def test_fem_refines_near_the_surface_only(box_meshes):
    levels = box_meshes["fem"].info["levels"]
    assert len(levels) == 2 and levels[1]["vertices"] > 2 * levels[0]["vertices"]


def test_fem_keeps_objects_smaller_than_two_cells():
    """Nine 0.3 m "trees" (1.4 cells across) on the ground: the data term sampled at the vertices keeps
    them all (random quadrature splatted over the one-ring kept 4 of 9)."""
    torch.set_num_threads(1)
    centres = np.array([(x, y, 0.3) for x in (-1.2, 0.0, 1.2) for y in (-1.2, 0.0, 1.2)])
    prims = (GroundPlane(0.0, 1),) + tuple(Sphere(tuple(c), 0.15, 4) for c in centres)
    cams = orbit_cameras(8, (0, 0, 0.3), 5.0, 3.5, 64, 48, fov_deg=55.0, phase=0.3)
    views = primitive_viewset(prims, cams, URBAN_CLASS_NAMES, depth_noise=0.005, wrong_class_fraction=0.1, seed=1)
    mesh = fuse(views, FusionSettings(discretisation="fem", resolution=4000, iterations=200, fem_refinements=1,
                                      bounds=((-2.2, -2.2, -0.5), (2.2, 2.2, 1.5))))
    assert mesh.info["cell_size"] > 0.2
    c = mesh.vertices[mesh.faces].mean(1)[mesh.face_labels == 4]
    per_tree = (np.linalg.norm(c[:, None] - centres[None], axis=2) < 0.25).sum(0)
    assert per_tree.min() >= 15, per_tree


def test_fem_ground_on_the_domain_bound_is_flat():
    """Bounds just under the ground (as the lowest observed points give them): the FEM lattice, half a
    cell off the bounds like the grid's cell centres, keeps the noisy ground flat (a vertex layer on
    the ground itself gave p90 |z| 0.24 cells and median 0.064 here)."""
    torch.set_num_threads(1)
    views = box_on_ground(8, 64, 48, depth_noise=0.01, wrong_class_fraction=0.1, seed=1)
    mesh = fuse(views, FusionSettings(discretisation="fem", resolution=4000, iterations=200, fem_refinements=1,
                                      bounds=((-2.2, -2.2, -0.02), (2.2, 2.2, 2.0))))
    c, h = mesh.vertices[mesh.faces].mean(1), mesh.info["cell_size"]
    assert np.isclose(mesh.info["domain_min"][2], -0.02 - 2.5 * h, atol=1e-3)
    r = np.abs(c[:, :2]).max(1)
    z = np.abs(c[(r > 1.2) & (r < 2.0) & (c[:, 2] < 0.6), 2]) / h
    assert len(z) > 1000 and np.median(z) < 0.045 and np.percentile(z, 90) < 0.12


def test_geometry_only_sphere():
    torch.set_num_threads(1)
    views = floating_sphere(8, 48, 40, depth_noise=0.003, seed=2)
    assert views.labels == ["free", "occupied"]
    mesh = fuse(views, FusionSettings(discretisation="fem", resolution=4000, iterations=200, fem_refinements=1,
                                      bounds=((-1.4, -1.4, -1.4), (1.4, 1.4, 1.4))))
    assert mesh.is_watertight()
    assert set(np.unique(mesh.face_labels)) == {1}
    c = mesh.vertices[mesh.faces].mean(1)
    assert np.percentile(distance_to_surface(c, SPHERE), 90) < mesh.info["cell_size"]
    outward = (mesh.face_normals() * c).sum(1) > 0
    assert mesh.face_areas()[outward].sum() > 0.95 * mesh.face_areas().sum()
    volume = (np.einsum("ij,ij->i", mesh.vertices[mesh.faces[:, 0]],
                        np.cross(mesh.vertices[mesh.faces[:, 1]], mesh.vertices[mesh.faces[:, 2]]))).sum() / 6
    assert abs(volume / (4 / 3 * np.pi) - 1) < 0.1


def test_classes_are_found_by_index_not_by_name(box_views):
    """Any names: index 0 is free space whatever it is called, and the class seen lowest takes the
    domain's floor (the grid labelled this ground 'b' when only a class named 'ground' got it)."""
    torch.set_num_threads(1)
    names = ["background", "a", "b", "c", "d"]
    mesh = fuse(ViewSet(box_views.views, names), FusionSettings(discretisation="grid", **SMALL))
    assert mesh.class_names == names and mesh.is_watertight()
    c, roof, wall, ground = _regions(mesh)
    for region, label in ((roof, 3), (wall, 2), (ground, 1)):
        assert (mesh.face_labels[region] == label).mean() > 0.95
    with pytest.raises(InputError, match="'free' cannot name an occupied class"):
        fuse(ViewSet(box_views.views, ["sky", "free", "b", "c", "d"]), FusionSettings(**SMALL))


def test_views_without_depth_are_left_out(box_views, box_meshes):
    """A COLMAP workspace often lacks the depth maps of some images; those views carry no evidence."""
    torch.set_num_threads(1)
    photo_only = [View(v.name + "_photo", v.camera) for v in box_views.views[:2]]
    mesh = fuse(ViewSet(box_views.views + photo_only, box_views.class_names),
                FusionSettings(discretisation="grid", labels="volume", **SMALL))
    assert mesh.info["views_without_depth"] == 2
    assert np.array_equal(mesh.face_labels, box_meshes["grid"].face_labels)


def test_element_sizes_and_the_pixel_footprint_are_reported(box_views, box_meshes):
    """h_min = h_max = cell_size on the grid; the FEM's spacings run from about the cell size near the
    surface to its coarse lattice (2^fem_coarse_level cells) away from it."""
    from hifi3d.core.fusion.domain import pixel_footprint

    grid, fem = box_meshes["grid"].info, box_meshes["fem"].info
    assert grid["h_min"] == grid["h_max"] == grid["cell_size"]
    h = fem["cell_size"]
    assert 0.2 * h < fem["h_min"] < h and 2 * h < fem["h_max"] <= 8 * h
    assert grid["pixel_footprint"] == fem["pixel_footprint"] == pytest.approx(pixel_footprint(box_views), abs=1e-6)
    depth = np.concatenate([v.depth[v.valid_depth()] for v in box_views.views])     # one focal length for all
    assert grid["pixel_footprint"] == pytest.approx(np.median(depth) / box_views.views[0].camera.K[0, 0], rel=0.15)


FLAT = ((-2.2, -2.2, -0.5), (2.2, 2.2, 0.5))


@pytest.mark.parametrize("budget", [1000, 5000])
def test_the_automatic_grid_coarsens_to_fit_its_element_budget(box_views, budget):
    """The margin cells do not shrink with the cell size: on this flat domain one cube-root rescale
    gave 2,268 cells for a budget of 1,000 (domain.grid_cell_size)."""
    torch.set_num_threads(1)
    mesh = fuse(box_views, FusionSettings(discretisation="grid", bounds=FLAT, iterations=50, max_elements=budget))
    assert 0.3 * budget < mesh.info["elements"] <= budget


def test_a_chosen_cell_size_over_the_budget_is_refused_with_the_size_that_fits(box_views):
    """max_elements guards a chosen cell size: refused before any work, and the size it quotes fits."""
    import re

    torch.set_num_threads(1)
    settings = dict(discretisation="grid", bounds=FLAT, iterations=5, max_elements=2000)
    with pytest.raises(InputError, match=r"cell_size 0.05 m gives [\d,]+ grid cells, over max_elements \(2,000\)") \
            as refused:
        fuse(box_views, FusionSettings(cell_size=0.05, **settings))
    fit = float(re.search(r"a cell_size of ([\d.]+) m or more fits", str(refused.value)).group(1))
    assert 0.1 < fit < 1.0
    mesh = fuse(box_views, FusionSettings(cell_size=fit, **settings))
    assert mesh.info["cell_size"] == mesh.info["h_min"] == mesh.info["h_max"] == fit
    assert 1000 < mesh.info["elements"] <= 2000
    with pytest.raises(InputError, match="max_elements"):
        fuse(box_views, FusionSettings(cell_size=0.9 * fit, **settings))


def _moved(viewset, rotation, shift):
    """The views of a world moved by x -> rotation x + shift."""
    from hifi3d.core.types import Camera

    views = []
    for v in viewset.views:
        pose = v.camera.world_from_camera.copy()
        pose[:3, :3], pose[:3, 3] = rotation @ pose[:3, :3], rotation @ pose[:3, 3] + shift
        views.append(View(v.name, Camera(v.camera.K, pose, v.camera.width, v.camera.height), v.depth, v.classes))
    return ViewSet(views, viewset.class_names)


def test_a_geo_referenced_scene_is_solved_near_zero_and_written_in_double(tmp_path, box_views, box_meshes):
    """In float32 a scene at UTM coordinates (5e6 m) lands on a 0.5 m lattice; the problem is solved
    around a local origin and the mesh keeps its world position in ``offset``."""
    from scipy.spatial import cKDTree

    from hifi3d.core import io

    torch.set_num_threads(1)
    utm = np.array([452301.25, 5411207.5, 430.0])
    settings = dict(SMALL, bounds=tuple(tuple(np.add(b, utm)) for b in BOX_BOUNDS))
    mesh = fuse(_moved(box_views, np.eye(3), utm), FusionSettings(discretisation="grid", labels="volume", **settings))
    assert np.abs(mesh.offset - utm).max() < 100 and np.abs(mesh.vertices).max() < 200
    reference = box_meshes["grid"]
    d, nearest = cKDTree(reference.vertices).query(mesh.vertices.astype(np.float64) + mesh.offset - utm)
    assert np.percentile(d, 99) < 1e-3
    c = mesh.vertices[mesh.faces].mean(1) + mesh.offset - utm
    _, face = cKDTree(reference.vertices[reference.faces].mean(1)).query(c)
    assert (mesh.face_labels == reference.face_labels[face]).mean() > 0.99
    io.write_semantic_mesh(tmp_path / "utm.ply", mesh)
    assert b"property double x" in (tmp_path / "utm.ply").read_bytes()[:400]
    from plyfile import PlyData
    x = PlyData.read(str(tmp_path / "utm.ply"))["vertex"].data
    world = np.stack([x[k] for k in "xyz"], 1)
    assert np.abs(world - (mesh.vertices.astype(np.float64) + mesh.offset)).max() < 1e-9


def test_a_y_up_scene_is_solved_with_its_up_from_the_cameras(box_views):
    """The priors assume z up; a y-up export took ground 0.96 -> 0.83 and roofs 0.62 -> 0.54 (helper
    scene). Solved in the frame the cameras give, it fuses exactly like the z-up original."""
    torch.set_num_threads(1)
    settings = FusionSettings(discretisation="grid", resolution=4000, iterations=200)
    z_up = fuse(box_views, settings)
    y_up = np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]])      # z -> y
    mesh = fuse(_moved(box_views, y_up, np.zeros(3)), settings)
    assert z_up.info["up"] == [0, 0, 1] and np.allclose(mesh.info["up"], [0, 1, 0], atol=1e-6)
    assert mesh.is_watertight() and np.array_equal(mesh.face_labels, z_up.face_labels)
    assert np.abs(mesh.vertices @ y_up - z_up.vertices).max() < 1e-4


def test_cameras_of_one_heading_do_not_tell_the_up_direction():
    """Forward-facing hand-held cameras (one heading, a few degrees of roll) leave a plane of
    candidates, and noise picks one (here 84° from +z): keep +z."""
    from hifi3d.core.fusion.domain import estimated_up
    from hifi3d.core.synth.primitive_views import look_at_camera
    from hifi3d.core.types import Camera

    rng = np.random.default_rng(3)
    views = []
    for i, x in enumerate(np.linspace(-2, 2, 8)):
        cam = look_at_camera(np.array([x, -10.0, 2.0]), np.array([x, 0.0, 1.0]), 64, 48)
        a = np.radians(rng.normal(0, 3))
        pose = cam.world_from_camera.copy()
        pose[:3, :3] = pose[:3, :3] @ np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
        views.append(View(str(i), Camera(cam.K, pose, 64, 48)))
    assert estimated_up(ViewSet(views)) is None


def test_malformed_sources_are_input_errors(box_views):
    with pytest.raises(InputError, match="empty"):
        fuse(ViewSet([]), FusionSettings(**SMALL))
    blind = ViewSet([View(v.name, v.camera, depth=np.zeros_like(v.depth)) for v in box_views.views[:2]])
    with pytest.raises(InputError, match="valid depth"):
        fuse(blind, FusionSettings(**SMALL))
    v = box_views.views[0]
    wrong = ViewSet([View(v.name, v.camera, depth=v.depth, classes=np.full(v.depth.shape + (2,), 0.5, np.float32))],
                    box_views.class_names)
    with pytest.raises(InputError, match="2 channels"):
        fuse(wrong, FusionSettings(**SMALL))
    with pytest.raises(InputError, match="discretisation"):
        fuse(box_views, FusionSettings(discretisation="octree"))
    with pytest.raises(InputError, match="MiB"):
        fuse(box_views, FusionSettings(discretisation="grid", cell_size=1e-3, bounds=BOX_BOUNDS))
    for bad in (0.0, -0.3, float("nan"), float("inf")):
        with pytest.raises(InputError, match=f"cell_size must be a positive, finite size in metres, got {bad}"):
            fuse(box_views, FusionSettings(cell_size=bad))
    with pytest.raises(InputError, match="voxel_size must be a positive"):
        fuse(box_views, FusionSettings(voxel_size=float("nan")))
    with pytest.raises(InputError, match=r"cell_size \(0.3\) and voxel_size, its earlier name \(0.2\), differ"):
        fuse(box_views, FusionSettings(cell_size=0.3, voxel_size=0.2))


def test_voxel_size_is_the_earlier_name_of_cell_size():
    assert FusionSettings(voxel_size=0.25).chosen_cell_size == 0.25
    assert FusionSettings(cell_size=0.25, voxel_size=0.25).chosen_cell_size == 0.25
    assert FusionSettings().chosen_cell_size is None


def test_label_preserving_decimation_keeps_the_surface_closed_labelled_and_close(box_views, box_meshes):
    full = box_meshes["grid"]
    mesh = fuse(box_views, FusionSettings(discretisation="grid", decimation=0.25, labels="volume", **SMALL))
    assert mesh.is_watertight() and mesh.info["watertight"]
    assert 0.2 * len(full.faces) < len(mesh.faces) < 0.35 * len(full.faces)   # class borders stay locked
    c, roof, wall, ground = _regions(mesh)
    assert (mesh.face_labels[roof] == 3).mean() > 0.95
    assert (mesh.face_labels[wall] == 2).mean() > 0.95
    assert (mesh.face_labels[ground] == 1).mean() > 0.95
    # Area per class and the distance to the truth hardly change.
    for k in (1, 2, 3):
        a, b = mesh.face_areas()[mesh.face_labels == k].sum(), full.face_areas()[full.face_labels == k].sum()
        assert abs(a / b - 1) < 0.05
    observed = c[:, 2] > -0.3
    d = distance_to_surface(c[observed], BOX_ON_GROUND)
    assert np.median(d) < 0.6 * full.info["cell_size"]
    with pytest.raises(InputError, match="decimation"):
        fuse(box_views, FusionSettings(decimation=0.0, **SMALL))


def test_non_metric_prior_fuses_the_box_like_the_metric_one(box_views, box_meshes):
    metric = box_meshes["grid"]
    mesh = fuse(box_views, FusionSettings(discretisation="grid", prior_model="non-metric", **SMALL))
    assert mesh.is_watertight()
    c, roof, wall, ground = _regions(mesh)
    assert (mesh.face_labels[roof] == 3).mean() > 0.95
    assert (mesh.face_labels[wall] == 2).mean() > 0.95
    assert (mesh.face_labels[ground] == 1).mean() > 0.95
    d = distance_to_surface(c[c[:, 2] > -0.3], BOX_ON_GROUND)
    assert np.median(d) < 0.6 * mesh.info["cell_size"]
    assert mesh.info["gap"] < 0.01
    # Per voxel 3 L^2 couplings, 6 L marginal duals and all 10 pairs' Wulff duals, against 3 L gradient
    # duals and 9 pairs' jumps (ground|roof is implied by ground|building + building|roof) when metric.
    n = metric.info["elements"]
    assert mesh.info["unknowns"] == n * 5 + n * 3 * (25 + 10 + 10)
    assert metric.info["unknowns"] == n * 5 + n * 3 * (5 + 9)
    with pytest.raises(InputError, match="prior_model"):
        fuse(box_views, FusionSettings(prior_model="closure", **SMALL))


def test_view_labels_keep_the_geometry_and_label_as_well_as_the_volume(box_views):
    torch.set_num_threads(1)
    meshes = {s: fuse(box_views, FusionSettings(labels=s, **SMALL)) for s in ("volume", "views")}
    volume, views = meshes["volume"], meshes["views"]
    np.testing.assert_array_equal(views.faces, volume.faces)
    np.testing.assert_allclose(views.vertices, volume.vertices)
    assert views.is_watertight() and views.info["label_seconds"] > 0 and "label_seconds" not in volume.info
    _, roof, wall, ground = _regions(views)
    right = {s: sum(((m.face_labels[r] == c).sum() for r, c in ((roof, 3), (wall, 2), (ground, 1))))
             for s, m in meshes.items()}
    assert right["views"] >= 0.99 * right["volume"] and right["views"] > 0.95 * (roof.sum() + wall.sum() + ground.sum())


def test_a_fused_mesh_takes_the_same_class_evidence_from_its_front_faces_alone(box_views, box_meshes):
    """Closed and oriented outwards, a fused mesh hides every face turned away from a view behind one
    turned towards it: rasterising the front faces alone (closed=True) changes no face's evidence."""
    from hifi3d.core.fusion.face_labels import class_evidence

    mesh = box_meshes["grid"]
    verts, h = mesh.vertices.astype(np.float64) + mesh.offset, mesh.info["cell_size"]
    full, culled = (class_evidence(verts, mesh.faces, box_views, h, 0.2, depth_agreement=h, closed=closed)
                    for closed in (False, True))
    assert full[1].sum() > 0
    for a, b in zip(full, culled):
        np.testing.assert_array_equal(a, b)
    # Turned inwards, the same faces all count as turned away: the culling does act.
    inward = class_evidence(verts, mesh.faces[:, ::-1], box_views, h, 0.2, depth_agreement=h, closed=True)
    assert not np.array_equal(inward[1], full[1])


def test_the_views_prepared_once_give_every_call_the_same_data_term(box_views):
    from hifi3d.core.fusion.data_term import DataTermParameters, sample_costs, view_evidence

    lo, hi = (np.asarray(b) for b in BOX_BOUNDS)
    pts = np.random.default_rng(4).uniform(lo, hi, (5000, 3))
    params = DataTermParameters()
    evidence = view_evidence(box_views, 5, params)
    assert all(v.classes is not None for v in evidence)
    fresh = sample_costs(pts, box_views, 5, 0.1, params)
    for _ in range(2):
        for a, b in zip(fresh, sample_costs(pts, box_views, 5, 0.1, params, evidence=evidence)):
            np.testing.assert_array_equal(a, b)
    assert (fresh[1] > 0).mean() > 0.5


def test_face_class_shares_sum_the_one_ring_of_their_tets_occupied_vertices():
    """marching_tetrahedra's shares against a direct sum: per face, over its tet's occupied vertices, the
    occupied vertices of their one-ring (each neighbour once) and their class scores."""
    from scipy.spatial import Delaunay

    from hifi3d.core.fusion.extraction import marching_tetrahedra

    rng = np.random.default_rng(8)
    points = rng.uniform(-1, 1, (400, 3))
    tets = Delaunay(points).simplices.astype(np.int64)
    occupancy = (np.linalg.norm(points, axis=1) < 0.6).astype(float)
    scores = rng.uniform(0, 1, (len(points), 3))
    mesh, shares = marching_tetrahedra(points, tets, occupancy, scores, ["free", "a", "b", "c"])
    inside = occupancy > 0.5
    ring = [set() for _ in points]
    for tet in tets:
        for v in tet:
            ring[v].update(tet.tolist())
    crossing = tets[(inside[tets].sum(1) > 0) & (inside[tets].sum(1) < 4)]
    expected = []
    for tet in crossing:
        total = sum(scores[u] * inside[u] for v in tet if inside[v] for u in ring[v])
        expected.append(total / total.sum())
    assert len(mesh.faces) > 100 and mesh.is_watertight()
    # A tet with 2 occupied vertices yields 2 faces: compare the set of distinct rows.
    np.testing.assert_allclose(np.unique(shares.round(12), axis=0), np.unique(np.round(expected, 12), axis=0))
