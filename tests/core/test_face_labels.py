"""Face labels from the views: depth-tested pixels, log-score sums with the volumetric prior, Potts smoothing."""
import numpy as np
import pytest

from hifi3d.core import SemanticMesh
from hifi3d.core.errors import InputError
from hifi3d.core.fusion import FusionSettings
from hifi3d.core.fusion.face_labels import class_evidence, face_adjacency, in_view, view_labels, visible_pixels
from hifi3d.core.texture.raster import rasterize
from hifi3d.core.synth.primitive_views import box_on_ground


def _quads(origin, u, v, n):
    """An n x n grid of quads (two triangles each) spanning origin + [0, 1] u + [0, 1] v."""
    s = np.linspace(0, 1, n + 1)
    a, b = np.meshgrid(s, s, indexing="ij")
    verts = np.asarray(origin) + a.reshape(-1, 1) * np.asarray(u) + b.reshape(-1, 1) * np.asarray(v)
    k = np.arange(n * (n + 1)).reshape(n, n + 1)[:, :n].reshape(-1)
    return verts, np.concatenate([np.c_[k, k + n + 1, k + n + 2], np.c_[k, k + n + 2, k + 1]])


def _box_on_ground_mesh():
    """The scene of ``box_on_ground`` as facets of about 0.1-0.25 m with their true labels
    (1 ground, 2 building, 3 roof); the ground under the box is kept (no view sees it)."""
    parts = [(_quads((-3, -3, 0), (6, 0, 0), (0, 6, 0), 24), 1),
             (_quads((-1, -1, 1.5), (2, 0, 0), (0, 2, 0), 10), 3)]
    for origin, u in (((-1, -1, 0), (2, 0, 0)), ((1, -1, 0), (0, 2, 0)), ((1, 1, 0), (-2, 0, 0)),
                      ((-1, 1, 0), (0, -2, 0))):
        parts.append((_quads(origin, u, (0, 0, 1.5), 10), 2))
    verts, faces, labels, base = [], [], [], 0
    for (v, f), label in parts:
        verts.append(v)
        faces.append(f + base)
        labels.append(np.full(len(f), label))
        base += len(v)
    return np.concatenate(verts), np.concatenate(faces), np.concatenate(labels)


@pytest.fixture(scope="module")
def scene():
    views = box_on_ground(n_views=8, width=96, height=72, wrong_class_fraction=0.15, seed=3)
    verts, faces, truth = _box_on_ground_mesh()
    return views, verts, faces, truth


def test_only_faces_the_view_sees_get_its_pixels(scene):
    views, verts, faces, truth = scene
    centres = verts[faces].mean(1)
    under_box = (truth == 1) & np.all(np.abs(centres[:, :2]) < 0.95, 1)
    for every_pixel in (False, True):
        seen = np.zeros(len(faces), bool)
        for v in views.views:
            f, rows, cols, _ = visible_pixels(verts, faces, v.camera, 0.05, every_pixel)
            assert np.all((rows >= 0) & (rows < v.camera.height) & (cols >= 0) & (cols < v.camera.width))
            seen[f] = True
        assert not seen[under_box].any()
        assert seen[truth == 3].mean() > 0.95


def test_the_view_culling_keeps_every_face_the_view_can_hit_or_round_its_centre_to(scene):
    views, verts, faces, _ = scene
    for v in views.views:
        xy, z = v.camera.project(verts)
        near = in_view(xy, z, faces, v.camera)
        assert 0 < len(near) < len(faces)                       # the 6 m ground reaches out of every view
        raster = rasterize(xy, z, faces, v.camera.height, v.camera.width)
        assert np.isin(np.unique(raster.face[raster.hit]), near).all()
        uv, zc = v.camera.project(verts[faces].mean(1))
        c, r = np.rint(uv[:, 0]), np.rint(uv[:, 1])
        rounds_in = (zc > 0) & (c >= 0) & (c < v.camera.width) & (r >= 0) & (r < v.camera.height)
        assert np.isin(np.nonzero(rounds_in)[0], near).all()
        kept = np.zeros(len(faces), bool)
        kept[near] = True
        outside = ~kept
        assert np.all((xy[faces[outside]][..., 0] < -0.5).all(1) | (xy[faces[outside]][..., 0] > v.camera.width - 0.5).all(1)
                      | (xy[faces[outside]][..., 1] < -0.5).all(1) | (xy[faces[outside]][..., 1] > v.camera.height - 0.5).all(1))


def test_view_labels_fix_a_wrong_volumetric_label_and_keep_it_where_nothing_is_seen(scene):
    views, verts, faces, truth = scene
    centres = verts[faces].mean(1)
    prior = truth.copy()
    prior[(truth == 2) & (centres[:, 2] > 1.0)] = 3        # the top of the walls in the roof's cells
    under_box = (truth == 1) & np.all(np.abs(centres[:, :2]) < 0.95, 1)
    prior[under_box] = 2
    mesh = SemanticMesh(verts, faces, face_labels=prior, class_names=views.class_names)
    scores, count = class_evidence(verts, faces, views, 0.05, floor=0.05)
    seen = count > 0
    raw = 1 + scores.argmax(1)
    labels = view_labels(mesh, views, 0.05)
    assert (labels[seen] == truth[seen]).mean() > 0.97
    assert (labels[seen] == truth[seen]).mean() > (raw[seen] == truth[seen]).mean()   # the smoothing pays
    assert (prior[seen] == truth[seen]).mean() < 0.93
    np.testing.assert_array_equal(labels[under_box], prior[under_box])


def test_pixels_whose_measured_depth_disagrees_with_the_mesh_are_left_out(scene):
    views, verts, faces, truth = scene
    raised = verts.copy()
    roof_vertices = np.unique(faces[truth == 3])
    raised[roof_vertices, 2] += 1.0                      # the roof mesh a metre above the measured roof
    _, everywhere = class_evidence(raised, faces, views, 0.05)
    _, agreeing = class_evidence(raised, faces, views, 0.05, depth_agreement=0.3)
    assert everywhere[truth == 3].min() > 0 and agreeing[truth == 3].max() == 0
    assert agreeing[truth == 1].sum() > 0.9 * everywhere[truth == 1].sum()


def test_face_adjacency_of_a_grid_of_quads():
    verts, faces = _quads((0, 0, 0), (1, 0, 0), (0, 1, 0), 3)
    adjacency = face_adjacency(faces)
    assert adjacency.shape == (18, 18) and (adjacency != adjacency.T).nnz == 0
    degree = np.asarray(adjacency.sum(1)).ravel()
    assert degree.max() == 3 and degree.min() == 1 and adjacency.diagonal().sum() == 0


def test_labels_setting_is_checked():
    FusionSettings(labels="volume").validate()
    with pytest.raises(InputError, match="labels must be 'views'"):
        FusionSettings(labels="pixels").validate()
