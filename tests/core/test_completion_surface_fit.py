"""The geometric filters of new points: the sheet-locking snap and the enclosure test."""
import numpy as np
from scipy.spatial import cKDTree

from hifi3d.core.completion import surface_fit


def _plate(z, spacing=0.004, extent=0.15, hole=0.0):
    a = np.arange(-extent, extent, spacing)
    x, y = (g.ravel() for g in np.meshgrid(a, a))
    keep = np.hypot(x, y) >= hole
    return np.stack([x[keep], y[keep], np.full(keep.sum(), z)], 1).astype(np.float32)


def _fit(points, candidates, **kw):
    tree = cKDTree(points)
    return surface_fit.project(np.float32(candidates), points, surface_fit.pca_normals(points, tree), tree,
                               radius=0.05, max_shift=0.0125, **kw)


def test_snap_locks_onto_the_nearer_sheet_of_a_thin_plate():
    # a plate 0.02 thick with a hole of radius 0.03 in its top sheet; predictions in the hole lie
    # near the top sheet's height (as the network's depths do, with an error of ~1/2 cell); the
    # rim-offset test is off here (near a rim it rightly waits for a later growth pass)
    plate = np.concatenate([_plate(0.01, hole=0.03), _plate(-0.01)])
    candidates = [[0.0, 0.02, 0.014], [0.01, -0.015, 0.006], [-0.02, 0.0, 0.012]]
    out, ok, normals = _fit(plate, candidates, max_offset=np.inf)
    assert ok.all()
    assert np.allclose(out[:, 2], 0.01, atol=1e-3)          # on the top sheet, not between the two
    assert np.allclose(np.abs(normals[:, 2]), 1.0, atol=1e-3)


def test_snap_rejects_a_tube_thinner_than_the_fit():
    t = np.linspace(0, 2 * np.pi, 60, endpoint=False)
    z = np.arange(-0.15, 0.15, 0.004)
    tube = np.stack([0.015 * np.cos(t)[:, None].repeat(len(z), 1), 0.015 * np.sin(t)[:, None].repeat(len(z), 1),
                     np.broadcast_to(z, (len(t), len(z)))], -1).reshape(-1, 3).astype(np.float32)
    _, ok, _ = _fit(tube, [[0.016, 0.0, 0.0]], max_bend=1.0, max_residual=1.0)
    _, loose, _ = _fit(tube, [[0.016, 0.0, 0.0]], max_bend=np.inf, max_residual=1.0)
    assert not ok[0] and loose[0]


def test_a_hole_is_enclosed_but_a_point_past_an_edge_is_not():
    holed = _plate(0.0, hole=0.05)
    up = np.float32([[0, 0, 1]] * 3)
    candidates = np.float32([[0.0, 0.0, 0.0], [0.04, 0.0, 0.0], [0.2, 0.0, 0.0]])   # centre, rim, outside
    inside = surface_fit.enclosed(candidates, up, holed, cKDTree(holed), radius=0.15, min_sectors=7)
    assert inside.tolist() == [True, True, False]
    # a sheet 0.1 above is outside the tangent-plane belt and does not enclose the outside point
    roof = _plate(0.1, extent=0.4)
    both = np.concatenate([holed, roof])
    assert not surface_fit.enclosed(candidates[2:], up[2:], both, cKDTree(both), radius=0.15, min_sectors=7)[0]
    assert surface_fit.enclosed(candidates[2:], up[2:], both, cKDTree(both), radius=0.15, min_sectors=7,
                                belt=np.inf)[0]


def test_points_in_a_hole_lie_in_the_rim_plane_but_points_above_a_patch_float():
    holed = _plate(0.0, hole=0.03)
    tree = cKDTree(holed)
    in_hole = np.float32([[0.0, 0.0, 0.0], [0.02, 0.0, 0.0], [0.0, -0.025, 0.001]])
    above = np.float32([[0.1, 0.1, 0.01], [-0.08, 0.05, 0.015]])    # over observed plate, 2.5-4 spacings up
    assert not surface_fit.floating(in_hole, holed, tree, max_height=1.2).any()
    assert surface_fit.floating(above, holed, tree, max_height=1.2).all()
    # the height is relative to the spread of the neighbours: a coarser plate tolerates more
    assert not surface_fit.floating(above[:1], holed, tree, max_height=1.2, neighbours=400)[0]


def test_a_wide_snap_still_locks_onto_one_sheet_with_a_narrow_band():
    # the acceptance distance (max_shift) and the sheet-separating band are separate: a snap may move a
    # point 2 cells while the 0.02-thick plate's two sheets are told apart by a 1-cell band
    plate = np.concatenate([_plate(0.01, hole=0.03), _plate(-0.01)])
    candidates = [[0.0, 0.02, 0.014], [0.01, -0.015, 0.006], [-0.02, 0.0, 0.012]]
    out, ok, _ = _fit(plate, candidates, max_offset=np.inf, max_residual=0.00625)
    assert ok.all() and np.allclose(out[:, 2], 0.01, atol=1e-3)
    tree = cKDTree(plate)
    wide = dict(radius=0.05, max_shift=0.025, max_offset=np.inf, max_residual=0.00625)
    out, ok, _ = surface_fit.project(np.float32(candidates), plate, surface_fit.pca_normals(plate, tree), tree,
                                     band=0.0125, **wide)
    assert ok.all() and np.allclose(out[:, 2], 0.01, atol=1e-3)
    out, ok, _ = surface_fit.project(np.float32(candidates), plate, surface_fit.pca_normals(plate, tree), tree, **wide)
    assert not (ok & (np.abs(out[:, 2] - 0.01) < 1e-3)).all()


def test_a_point_past_a_thin_parts_rim_sees_the_far_face_but_one_past_a_sheets_edge_does_not():
    # a plate 0.02 thick (two sheets) and a single open sheet, both ending at x = 0.15; candidates
    # continue the top sheet past that rim
    up = np.float32([[0, 0, 1]] * 2)
    candidates = np.float32([[0.16, 0.0, 0.01], [0.17, 0.05, 0.01]])
    plate = np.concatenate([_plate(0.01), _plate(-0.01)])
    sheet = _plate(0.01)
    for points, expected in ((plate, True), (sheet, False)):
        tree = cKDTree(points)
        two = surface_fit.two_sided(candidates, up, points, surface_fit.pca_normals(points, tree), tree,
                                    radius=0.05, band=0.005)
        assert two.tolist() == [expected, expected]
    # a sheet curving down (a sphere's cap of radius 0.3 seen from above) is still one sheet
    a = np.arange(-0.15, 0.15, 0.004)
    x, y = (g.ravel() for g in np.meshgrid(a, a))
    cap = np.stack([x, y, np.sqrt(0.3 ** 2 - x ** 2 - y ** 2) - 0.3], 1).astype(np.float32)
    tree = cKDTree(cap)
    assert not surface_fit.two_sided(np.float32([[0.0, 0.0, 0.0]]), up[:1], cap, surface_fit.pca_normals(cap, tree),
                                     tree, radius=0.05, band=0.005)[0]
