"""Discretisation 'auto': the band above the measured crossover of grid cells, the grid below it and
wherever the band cannot run, decided before any data term; OUT.json names the one that ran."""
import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")
torch.set_num_threads(1)   # shared cores: threads only add contention in tests

from hifi3d.core import cli  # noqa: E402
from hifi3d.core.fusion import FusionSettings, domain, pipeline  # noqa: E402
from hifi3d.core.fusion.pipeline import FusionProblem  # noqa: E402
from hifi3d.core.io import write_views_folder  # noqa: E402
from hifi3d.core.synth.primitive_views import box_on_ground  # noqa: E402

BOUNDS = ((-2.2, -2.2, -0.5), (2.2, 2.2, 2.0))
CPU = torch.device("cpu")


@pytest.fixture(scope="module")
def box_views():
    return box_on_ground(6, 32, 24, depth_noise=0.005, wrong_class_fraction=0.1, seed=1)


def _problem(views, **settings):
    return FusionProblem(views, FusionSettings(discretisation="auto", bounds=BOUNDS, **settings), CPU)


def test_auto_takes_the_grid_on_a_small_domain_and_the_band_above_the_crossover(box_views, monkeypatch):
    small = _problem(box_views, resolution=4000)
    cells = int(np.prod(small.size))
    assert cells < domain.BAND_FROM_CELLS and small.settings.discretisation == "grid"
    assert small.info["discretisation"] == "grid" and small.info["discretisation_choice"].startswith("automatic")
    monkeypatch.setattr(domain, "BAND_FROM_CELLS", cells - 1)
    large = _problem(box_views, resolution=4000)
    assert large.settings.discretisation == "band" and large.info["discretisation"] == "band"
    assert f"{cells:,} grid cells" in large.info["discretisation_choice"]
    # at the grid's own h_min and lattice
    assert large.h == small.h and np.array_equal(large.size, small.size) and np.array_equal(large.origin, small.origin)


def test_auto_takes_the_grid_wherever_the_band_cannot_run(box_views, monkeypatch):
    monkeypatch.setattr(domain, "BAND_FROM_CELLS", 1000)
    assert _problem(box_views, resolution=4000, prior_model="non-metric").settings.discretisation == "grid"
    monkeypatch.setattr(pipeline, "usable_bytes", lambda: 1)     # the grid would be tiled or refused
    assert _problem(box_views, resolution=4000).settings.discretisation == "grid"
    monkeypatch.undo()
    # a grid over max_elements at a chosen cell size is refused as the grid refuses it, naming the size that fits
    with pytest.raises(cli.InputError, match="max_elements.*cell_size of"):
        _problem(box_views, cell_size=0.05, max_elements=1000)


def test_the_explicit_choices_are_kept(box_views, monkeypatch):
    monkeypatch.setattr(domain, "BAND_FROM_CELLS", 1000)
    for choice in ("grid", "band", "fem"):
        problem = FusionProblem(box_views, FusionSettings(discretisation=choice, bounds=BOUNDS, resolution=4000), CPU)
        assert problem.settings.discretisation == choice and "discretisation_choice" not in problem.info


def test_out_json_names_the_discretisation_that_ran(box_views, tmp_path, monkeypatch):
    write_views_folder(tmp_path / "box", box_views)
    monkeypatch.setattr(domain, "BAND_FROM_CELLS", 1000)
    out = tmp_path / "mesh.ply"
    assert cli.main(["--quiet", "fuse", str(tmp_path / "box"), "--output", str(out), "--discretisation", "auto",
                     "--max-elements", "3000", "--iterations", "20", "--labels", "volume"]) == 0
    info = json.loads(out.with_suffix(".json").read_text())
    assert info["discretisation"] == "band" and info["discretisation_choice"].startswith("automatic: ")
    assert info["levels"][0]["cells"] < info["levels"][1]["cells"]          # the band's coarse grid, then its band


def test_a_split_asked_for_solves_its_tiles_on_the_grid(box_views, tmp_path, monkeypatch):
    from hifi3d.core.fusion.tile_job import fuse_tiles

    write_views_folder(tmp_path / "box", box_views)
    monkeypatch.setattr(domain, "BAND_FROM_CELLS", 1000)      # one solve would take the band
    settings = FusionSettings(discretisation="auto", bounds=BOUNDS, resolution=4000, iterations=20, labels="volume")
    mesh = fuse_tiles(box_views, tmp_path / "box", settings, "2x1")
    assert mesh.info["tiles"] == [2, 1] and mesh.info["discretisation"] == "grid"
    assert mesh.info["discretisation_choice"] == "automatic: tiles are solved on the grid"
