"""The procedural city block: seeded, closed outward meshes, every class, cameras that see it."""
import numpy as np
import pytest

from hifi3d.core import InputError
from hifi3d.core.classes import URBAN_CLASS_NAMES
from hifi3d.core.synth import CITY_SIZES, aerial_cameras, generate_city
from hifi3d.core.synth.city import convex_solid, roof_points


def signed_volume(mesh) -> float:
    v = mesh.vertices.astype(np.float64)[mesh.faces]
    return float(np.einsum("ij,ij->i", v[:, 0], np.cross(v[:, 1], v[:, 2])).sum() / 6)


def test_same_seed_same_city_other_seed_differs():
    a, b, c = generate_city(7, "MEDIUM"), generate_city(7, "MEDIUM"), generate_city(8, "MEDIUM")
    assert [o.name for o in a.objects] == [o.name for o in b.objects]
    for oa, ob in zip(a.objects, b.objects):
        np.testing.assert_array_equal(oa.mesh.vertices, ob.mesh.vertices)
        np.testing.assert_array_equal(oa.mesh.faces, ob.mesh.faces)
    np.testing.assert_array_equal(a.bounds, b.bounds)
    np.testing.assert_array_equal(a.focus_bounds, b.focus_bounds)
    assert not np.array_equal(a.objects[1].mesh.vertices, c.objects[1].mesh.vertices)


@pytest.mark.parametrize("size", sorted(CITY_SIZES))
def test_meshes_are_closed_outward_and_every_class_is_present(size):
    city = generate_city(3, size)
    assert {o.class_name for o in city.objects} == set(URBAN_CLASS_NAMES[1:])
    for obj in city.objects:
        assert obj.mesh.is_watertight(), obj.name
        assert signed_volume(obj.mesh) > 0.01, obj.name  # positive volume = normals point outward
    lo, hi = city.bounds
    all_vertices = np.vstack([o.mesh.vertices for o in city.objects])
    np.testing.assert_allclose(all_vertices.min(0), lo, atol=1e-5)
    np.testing.assert_allclose(all_vertices.max(0), hi, atol=1e-5)
    focus = city.focus_bounds
    # The terrain reaches beyond what the cameras frame.
    assert (focus[0, :2] > lo[:2] + 2).all() and (focus[1, :2] < hi[:2] - 2).all() and focus[1, 2] == hi[2]
    buildings = [o for o in city.objects if o.class_name == "building"]
    assert len(buildings) >= 3 and hi[2] <= CITY_SIZES[size].max_height + 8.0


def test_sizes_grow_from_smoke_scene_to_city():
    counts = [len(generate_city(0, s).objects) for s in ("SMALL", "MEDIUM", "LARGE")]
    assert counts[0] < counts[1] < counts[2]
    assert CITY_SIZES["SMALL"].recommended_views == 4 and CITY_SIZES["LARGE"].recommended_views == 60
    roofs = {o.name.rsplit("_", 1)[1] for o in generate_city(0, "SMALL").objects if o.class_name == "roof"}
    assert roofs == {"flat", "gabled", "hipped"}


def test_roof_shapes_have_the_expected_volume():
    # 8 x 4 footprint, rise 2: gable = prism 8*4*2/2; hip = prism along the 4 m ridge (4*4*2/2) plus
    # its two ends, which together form a 4 x 4 pyramid (4*4*2/3).
    centre = np.zeros(2)
    gable = convex_solid(roof_points("gabled", centre, 8.0, 4.0, 0.0, 3.0, 2.0))
    hip = convex_solid(roof_points("hipped", centre, 8.0, 4.0, 0.0, 3.0, 2.0))
    flat = convex_solid(roof_points("flat", centre, 8.0, 4.0, 0.3, 3.0, 0.5))
    assert signed_volume(gable) == pytest.approx(32.0, rel=1e-5)
    assert signed_volume(hip) == pytest.approx(16.0 + 32.0 / 3, rel=1e-5)
    assert signed_volume(flat) == pytest.approx(16.0, rel=1e-5)
    assert len(gable.vertices) == 6 and len(hip.vertices) == 6
    with pytest.raises(InputError, match="roof shape"):
        roof_points("domed", centre, 8.0, 4.0, 0.0, 3.0, 2.0)


def test_semantic_mesh_labels_follow_object_classes():
    city = generate_city(1, "SMALL")
    mesh = city.as_semantic_mesh()
    assert mesh.class_names == list(URBAN_CLASS_NAMES)
    expected = {name: sum(len(o.mesh.faces) for o in city.objects if o.class_name == name)
                for name in URBAN_CLASS_NAMES[1:]}
    assert {name: int((mesh.face_labels == i).sum()) for i, name in enumerate(URBAN_CLASS_NAMES) if i} == expected
    assert (mesh.face_labels > 0).all()


@pytest.mark.parametrize("size", sorted(CITY_SIZES))
def test_aerial_cameras_see_the_whole_block(size):
    city = generate_city(2, size)
    n = CITY_SIZES[size].recommended_views
    cameras = aerial_cameras(n, 320, 240, city.focus_bounds, seed=5)
    assert len(cameras) == n
    lo, hi = city.focus_bounds
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    nadir = 0
    for cam in cameras:
        uv, z = cam.project(city.focus_bounds.mean(0)[None])
        assert z[0] > 0
        assert abs(uv[0, 0] - 159.5) < 32 and abs(uv[0, 1] - 119.5) < 24  # centre near the image centre
        uv, z = cam.project(corners)
        assert (z > 0).all() and (uv >= 0).all() and (uv[:, 0] <= 319).all() and (uv[:, 1] <= 239).all()
        gap = np.minimum(uv + 0.5, [320, 240] - (uv + 0.5)) / [320, 240]
        assert gap.min() == pytest.approx(0.03, abs=1e-3)  # as close as framing allows (3 % margin)
        assert cam.center[2] > hi[2]  # above the rooftops
        if cam.forward[2] < -0.99:
            nadir += 1
            assert cam.world_from_camera[:3, 0] @ [1, 0, 0] > 0.99  # north up: image x is world x
    assert 1 <= nadir <= max(1, round(n / 5))
    assert nadir < n or n == 1
    again = aerial_cameras(n, 320, 240, city.focus_bounds, seed=5)
    np.testing.assert_array_equal(again[-1].world_from_camera, cameras[-1].world_from_camera)
    with pytest.raises(InputError, match="n_views"):
        aerial_cameras(0, 320, 240, city.bounds)
