"""KAPLAN completion with the shipped weights: the output contract, a known hole, bad input."""
import numpy as np
import pytest
from scipy.spatial import cKDTree

from hifi3d.core import InputError
from hifi3d.core.completion import CompletionSettings, complete, descriptor
from hifi3d.core.synth import shapes
from hifi3d.core.training import completion_eval


# Bars for the shipped weights and default settings (measured 0.97 / 1.00 / 0.00).
HOLE_RECALL_BAR, PRECISION_BAR, STRAY_BAR = 0.95, 0.95, 0.02


def _holed(seed, family, **sample):
    """completion_eval.holed_sample of a generated shape of ``family``, all drawn from ``seed``."""
    rng = np.random.default_rng(seed)
    return completion_eval.holed_sample(shapes.random_shape(rng, family), rng, **sample)


@pytest.fixture(scope="module")
def holed_blob():
    """A generated blob (never trained on: other seed) at 20k points with two holes of radius 0.05-0.06."""
    return _holed(11, "blob", points=20_000, hole_count=2, radius_range=(0.05, 0.06))


@pytest.fixture(scope="module")
def small_cloud():
    """4k points of a superquadric with one wide hole, at an arbitrary scale and position."""
    rng = np.random.default_rng(21)
    mesh = shapes.random_shape(rng, "superquadric")
    observed = completion_eval.holed_sample(mesh, rng, points=4000, hole_count=1, radius_range=(0.12, 0.12))[0]
    cloud = observed[rng.permutation(len(observed))] * 37.0 + np.float32([1000, -20, 5])
    return cloud.astype(np.float32)


def _ablation(setting, values, observed, removed, gt, dense, **others):
    """hole_metrics of the completion with ``setting`` at each of ``values`` (and ``others`` set)."""
    metrics = {}
    for value in values:
        points, is_new = complete(observed, CompletionSettings(**{setting: value}, **others))
        metrics[value] = completion_eval.hole_metrics(points, is_new, removed, gt, dense)
    return metrics


def test_known_hole_is_filled_on_the_surface(holed_blob):
    observed, removed, gt, dense = holed_blob
    points, is_new = complete(observed, CompletionSettings())
    m = completion_eval.hole_metrics(points, is_new, removed, gt, dense)
    before = completion_eval.hole_metrics(observed, np.zeros(len(observed), bool), removed, gt, dense)
    assert before["hole_recall@1%"] < 0.4
    assert m["hole_recall@1%"] >= HOLE_RECALL_BAR
    assert m["new_precision@1%"] >= PRECISION_BAR
    assert m["stray"] <= STRAY_BAR


def test_queries_look_only_near_hole_rims(monkeypatch, holed_blob):
    # a neighbourhood without a rim has no missing surface: the first pass of a level queries within a
    # level radius of the rims, later passes near the previous pass's fill
    from hifi3d.core.completion import descriptor, pipeline

    observed, removed, gt, dense = holed_blob
    asked, everywhere = [], []
    predict = pipeline._predict_new

    def spy(model, cfg, settings, support, base, queries, radius, *rest):
        asked.append(cKDTree(removed).query(queries)[0] / radius)
        everywhere.append(len(descriptor.voxel_subsample(support, radius / 2)))
        return predict(model, cfg, settings, support, base, queries, radius, *rest)

    monkeypatch.setattr(pipeline, "_predict_new", spy)
    complete(observed)
    distance = np.concatenate(asked)
    assert np.mean(distance < 2) > 0.9
    assert len(distance) < 0.5 * sum(everywhere)


def test_points_floating_beside_thin_wings_are_dropped():
    # a generated airplane (never trained on: other seed): without the floating test most new points
    # sit beside the thin wings (measured precision 0.17 / 0.79 without / with it)
    observed, removed, gt, dense = _holed(5, "airplane", points=12_000, hole_count=3)
    default = CompletionSettings().max_float
    metrics = _ablation("max_float", (0.0, default), observed, removed, gt, dense)
    assert metrics[0.0]["new_precision@1%"] < 0.4
    assert metrics[default]["new_precision@1%"] > 0.7


def test_an_amputated_wing_tip_is_continued():
    # a generated airplane (never trained on: other seed) whose wing tip lies in a hole: the points
    # past the stump are not enclosed by observed surface, but the far face of the thin wing ends at
    # the same rim (measured recall 0.72 and precision 0.99 with the rim path; the test shows < 0.4 without)
    rng = np.random.default_rng(7)
    mesh = shapes.normalise_mesh(shapes.random_shape(rng, "airplane"))
    scan, _ = shapes.sample_surface(mesh, 20_000, rng)
    dense, _ = shapes.sample_surface(mesh, completion_eval.DENSE_POINTS, rng)
    gt, _ = shapes.sample_surface(mesh, completion_eval.GT_POINTS, rng)
    span = np.argmax(scan.max(0) - scan.min(0))
    removed = np.linalg.norm(scan - scan[np.argmax(scan[:, span])], axis=1) < 0.06
    default = CompletionSettings().rim_votes
    metrics = _ablation("rim_votes", (0, default), scan[~removed], scan[removed], gt, dense)
    assert metrics[0]["hole_recall@1%"] < 0.4
    assert metrics[default]["hole_recall@1%"] > 0.7
    assert metrics[default]["new_precision@1%"] >= PRECISION_BAR


def test_a_sparse_cloud_is_completed_at_the_coarse_trained_radius():
    # 2k points: the default levels' cells are finer than the sampling gaps; the sparse level fills
    # the holes (measured: output within 3 % of 99.5 % of the removed surface, from 25 %; precision 1.00)
    rng = np.random.default_rng(5)
    mesh = shapes.random_shape(rng, "superquadric")
    observed, removed, gt, dense = completion_eval.holed_sample(mesh, np.random.default_rng(6), points=2000,
                                                                radius_range=(0.1, 0.15))
    points, is_new = complete(observed, CompletionSettings())
    covered = cKDTree(points).query(removed)[0] < 0.03
    assert np.mean(cKDTree(observed).query(removed)[0] < 0.03) < 0.4
    assert covered.mean() > 0.9
    assert completion_eval.hole_metrics(points, is_new, removed, gt, dense)["new_precision@1%"] > 0.9


def test_isolated_fills_of_sampling_gaps_are_dropped_but_a_hole_region_is_kept():
    from hifi3d.core.completion.pipeline import _drop_small_regions

    u, v = np.meshgrid(np.arange(10.0), np.arange(10.0))
    hole = np.stack([u.ravel(), v.ravel(), np.zeros(100)], 1)            # one region, spacing 1
    gaps = np.float32([[30, 0, 0], [60, 0, 0], [61, 0, 0]])               # a single fill and a pair
    points = np.concatenate([hole, gaps]).astype(np.float32)
    kept = _drop_small_regions(points, 3.0, 15)
    assert np.array_equal(kept, hole.astype(np.float32))
    assert len(_drop_small_regions(points, 3.0, 0)) == len(points)


def test_the_sparse_half_of_an_unevenly_sampled_cloud_keeps_its_sampling_gaps(monkeypatch):
    # a generated blob (never trained on: other seed) with 70 % of one half thinned away: measured by a
    # cloud-wide spacing that half's sampling gaps look like holes (stray 0.71 / 0.27 with the global /
    # local gap test)
    from hifi3d.core.completion import pipeline

    observed, removed, gt, dense = _holed(2101, "blob", points=20_000, hole_count=2)
    thinned = (observed[:, 0] > np.median(observed[:, 0])) & (np.random.default_rng(0).random(len(observed)) > 0.3)
    stray = {}
    for uneven in (np.inf, pipeline.UNEVEN):
        monkeypatch.setattr(pipeline, "UNEVEN", uneven)
        points, is_new = complete(observed[~thinned])
        stray[uneven] = completion_eval.hole_metrics(points, is_new, removed, gt, dense)["stray"]
    assert stray[np.inf] > 0.5
    assert stray[pipeline.UNEVEN] < 0.5 * stray[np.inf]


def test_filled_holes_are_numbered_largest_first_and_input_points_are_zero():
    from hifi3d.core.completion import hole_regions

    u, v = np.meshgrid(np.arange(10.0), np.arange(10.0))
    patch = np.stack([u.ravel(), v.ravel(), np.zeros(100)], 1)
    observed = patch + [0, 0, 5]
    small, large = patch[:30] + [50, 0, 0], patch                      # two fills, 30 and 100 points
    points = np.concatenate([observed, small, large])
    is_new = np.arange(len(points)) >= len(observed)
    ids = hole_regions(points, is_new)
    assert ids.dtype == np.int32 and not ids[~is_new].any()
    assert set(ids[100:130]) == {2} and set(ids[130:]) == {1}


def test_a_sparse_cloud_gets_few_points_outside_its_holes():
    # 5k points of a generated superquadric (never trained on: other seed) at the 0.1 level, whose cells
    # are near the sampling spacing: random sampling leaves gaps that look like holes to the network;
    # most are never queried (no rim near them), the region filter drops the fills of the rest
    # (measured stray 0.021 / 0.00 without / with it, hole recall 0.84 both)
    observed, removed, gt, dense = _holed(1701, "superquadric", points=5000, hole_count=2)
    default = CompletionSettings().min_hole_points
    metrics = _ablation("min_hole_points", (0, default), observed, removed, gt, dense, radii=(0.1,), passes=(4,))
    base, filtered = metrics[0], metrics[default]
    assert base["stray"] > 0.01
    assert filtered["stray"] < 0.5 * base["stray"]
    assert filtered["hole_recall@1%"] >= base["hole_recall@1%"] - 0.02


@pytest.mark.parametrize("count, radii", [(2000, [0.2]), (5000, [0.1]), (45000, [0.2, 0.1, 0.05])])
def test_the_levels_follow_the_sampling_density(count, radii):
    # a level runs where its cells are wider than the sampling gaps (1.3 spacings: at 1.5 the 45k-point
    # blob would skip the fine level, which fills holes on thin parts); the 0.2 level runs only above a
    # finer one; a 2k-point cloud runs the coarse trained radius alone
    from hifi3d.core.completion.pipeline import _levels, load_model, point_spacing

    mesh = shapes.normalise_mesh(shapes.random_shape(np.random.default_rng(3), "blob"))
    cloud, _ = shapes.sample_surface(mesh, count, np.random.default_rng(4))
    settings = CompletionSettings()
    cfg = load_model(settings.weights, "cpu")[1]
    levels = _levels(settings, cfg, point_spacing(cloud, cKDTree(cloud)))
    assert [r for r, _ in levels] == radii


def _sphere_with_a_cap_hole(seed: int, n: int, radius: float, cap_degrees: float):
    """(the removed cap's points, the input around it subsampled at a 0.1 level's cell, each cap point's
    distance to that input)."""
    rng = np.random.default_rng(seed)
    directions = rng.normal(size=(n, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    in_cap = directions[:, 2] > np.cos(np.radians(cap_degrees))
    sphere = radius * directions
    base = sphere[~in_cap][descriptor.voxel_subsample(sphere[~in_cap], 0.1 / 16)]
    return sphere[in_cap], base, cKDTree(base).query(sphere[in_cap])[0]


def test_fill_that_drifted_off_a_smooth_surface_in_the_middle_of_a_wide_hole_is_dropped():
    # a sphere with a cap-shaped hole 0.35 wide: fill on the sphere is kept, fill 2.4 cells above it (as
    # ring-by-ring growth leaves the middle of a wide hole) is dropped; within a snap's fit radius of the
    # rim the level's own snap fitted the fill to the input already, and it is not tested again
    from hifi3d.core.completion.pipeline import _off_input_surface_dropped

    cap, base, depth = _sphere_with_a_cap_hole(12, 40_000, 0.35, 30)
    deep = cap[(depth > 0.03) & (depth < 0.07)]
    rim = cap[depth < 0.005]
    cell = 2 * 0.1 / 16
    candidates = np.concatenate([deep, deep * (1 + 2.4 * cell / 0.35), rim * (1 + 1.5 * cell / 0.35)])
    kept = _off_input_surface_dropped(candidates.astype(np.float32), base, cKDTree(base), 0.1, cell,
                                      CompletionSettings())
    kept_index = cKDTree(candidates).query(kept)[1]
    share = np.bincount(np.searchsorted(np.cumsum([len(deep), len(deep), len(rim)]), kept_index, side="right"),
                        minlength=3) / [len(deep), len(deep), len(rim)]
    assert share[0] > 0.9          # on the surface
    assert share[1] < 0.1          # drifted, deep in the hole
    assert share[2] == 1.0         # near the rim


def test_fill_that_drifted_deeper_than_a_level_radius_into_a_wide_hole_is_dropped(monkeypatch):
    # a sphere with a cap-shaped hole 0.34 wide, fill 0.11-0.15 from its rim: a fit of one level radius
    # (0.1) holds too little of the input there and left fill 3.5 cells above the surface in place
    # (measured: all kept); the fit over twice the distance drops it and keeps the fill on the sphere
    from hifi3d.core.completion import pipeline

    cap, base, depth = _sphere_with_a_cap_hole(13, 80_000, 0.5, 20)
    deep = cap[(depth > 0.11) & (depth < 0.15)]
    deep = deep[descriptor.voxel_subsample(deep, 0.1 / 16)]
    cell = 2 * 0.1 / 16
    candidates = np.concatenate([deep, deep * (1 + 3.5 * cell / 0.5)]).astype(np.float32)

    def kept_shares():
        kept = pipeline._off_input_surface_dropped(candidates, base, cKDTree(base), 0.1, cell, CompletionSettings())
        index = cKDTree(candidates).query(kept)[1]
        return np.mean(index < len(deep)) * len(kept) / len(deep), np.mean(index >= len(deep)) * len(kept) / len(deep)

    on_surface, drifted = kept_shares()
    assert on_surface > 0.9 and drifted < 0.1
    monkeypatch.setattr(pipeline, "DRIFT_SPAN", 1.0)
    assert kept_shares()[1] > 0.9


def test_input_comes_first_bit_exact_at_any_scale_and_position(small_cloud):
    cloud = small_cloud
    points, is_new = complete(cloud)
    assert points.dtype == np.float32 and is_new.dtype == bool and len(points) == len(is_new)
    assert points[:len(cloud)].tobytes() == cloud.tobytes()
    assert not is_new[:len(cloud)].any() and is_new[len(cloud):].all()
    assert is_new.sum() > 0
    lo, hi = cloud.min(0), cloud.max(0)
    assert np.all(points[is_new] > lo - 0.05 * (hi - lo)) and np.all(points[is_new] < hi + 0.05 * (hi - lo))
    again, _ = complete(cloud)
    assert again.tobytes() == points.tobytes()     # deterministic


def test_a_geo_referenced_float64_cloud_keeps_its_precision(tmp_path, small_cloud):
    """In float32 a cloud at UTM coordinates (5e6 m) falls onto a 0.5 m lattice: 4,756 points gained
    49,034 'new' ones. Double in, double out, input bit-exact, and the same fill as at the origin."""
    from hifi3d.core import cli, io

    offset = np.array([452301.25, 5411207.5, 430.0])
    cloud = small_cloud.astype(np.float64) + offset
    src, out = tmp_path / "utm.ply", tmp_path / "out.ply"
    io.write_point_cloud(src, cloud)
    assert "property double x" in src.read_bytes().split(b"end_header")[0].decode()
    assert cli.main(["--quiet", "complete", str(src), "--output", str(out)]) == 0
    result = io.read_point_cloud(out)
    assert result.points.dtype == np.float64 and result.points[:len(cloud)].tobytes() == cloud.tobytes()
    new = result.points[result.attributes["is_new"] == 1] - offset
    points, is_new = complete(small_cloud)
    reference = points[is_new]
    assert abs(len(new) / len(reference) - 1) < 0.1
    assert np.median(cKDTree(reference).query(new)[0]) < 1e-3 * np.linalg.norm(np.ptp(small_cloud, 0))


@pytest.mark.parametrize("points, match", [
    (np.full((500, 3), np.nan, np.float32), "NaN"),
    (np.random.default_rng(0).random((99, 3)), "at least 100"),
    (np.ones((1000, 3)), "identical"),
    (np.zeros((1000, 2)), r"\(N, 3\)"),
])
def test_bad_input_is_an_input_error(points, match):
    with pytest.raises(InputError, match=match):
        complete(points)


def test_cuda_without_gpu_is_an_input_error(small_cloud):
    torch = pytest.importorskip("torch")
    if torch.cuda.is_available():
        pytest.skip("a GPU is present")
    with pytest.raises(InputError, match="cuda"):
        complete(small_cloud, CompletionSettings(device="cuda"))


def test_cli_writes_input_first_then_new_points(tmp_path, small_cloud):
    from hifi3d.core import cli, io

    cloud = small_cloud
    src, out = tmp_path / "in.ply", tmp_path / "out.ply"
    io.write_point_cloud(src, cloud)
    assert cli.main(["--quiet", "complete", str(src), "--output", str(out)]) == 0
    result = io.read_point_cloud(out)
    assert result.points[:len(cloud)].tobytes() == cloud.tobytes()
    flags = result.attributes["is_new"]
    assert flags.dtype == np.uint8 and len(flags) > len(cloud)
    assert flags[:len(cloud)].max() == 0 and flags[len(cloud):].min() == 1


def test_cli_rejects_a_non_ply_file(tmp_path, capsys):
    from hifi3d.core import cli

    bad, out = tmp_path / "notes.ply", tmp_path / "out.ply"
    bad.write_text("this is not a point cloud\n")
    assert cli.main(["complete", str(bad), "--output", str(out)]) == 2
    assert "error" in capsys.readouterr().err
    assert not out.exists()


def test_a_cloud_too_sparse_for_every_trained_radius_is_refused_with_the_density_that_works():
    rng = np.random.default_rng(8)
    cloud, _ = shapes.sample_surface(shapes.deformed_primitive(rng, "uv_sphere"), 300, rng)
    with pytest.raises(InputError, match=r"too sparse.*about [\d,]+ points"):
        complete(cloud)


def test_a_cloud_too_sparse_for_the_default_levels_is_warned_about_before_anything_is_added(small_cloud):
    messages = []
    with pytest.warns(UserWarning, match=r"spacings under [\d.]+, about [\d,]+ points"):
        complete(small_cloud, progress=lambda f, m: messages.append(m))
    assert messages.index(next(m for m in messages if m.startswith("warning"))) < len(messages) - 1
