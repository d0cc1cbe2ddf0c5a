"""The learned bake's variational polish: its own TV weight, and the learned bake above the variational."""
import numpy as np
import pytest
from scipy.ndimage import binary_erosion

torch = pytest.importorskip("torch")

import hifi3d.core.texture.pipeline as pipeline  # noqa: E402
from hifi3d.core.colour import linear_to_srgb  # noqa: E402
from hifi3d.core.texture import TextureSettings, super_resolve  # noqa: E402
from hifi3d.core.texture.formation import render_view  # noqa: E402
from hifi3d.core.texture.layout import uv_layout  # noqa: E402
from hifi3d.core.training.texture_scenes import add_noise, patch_geometry  # noqa: E402
from hifi3d.core.types import View  # noqa: E402

TEXELS = 128


@pytest.fixture(scope="module")
def patch():
    """A generated relief patch seen by 8 views at x4 (our renderer, 8-bit-like noise; a seed no
    training or validation run uses)."""
    gt, mesh, cams, rng = patch_geometry(61003, TEXELS, 4, 8)
    views = [View(str(k), c, image=add_noise(render_view(mesh, c, gt, 6), rng)) for k, c in enumerate(cams)]
    return gt, mesh, views


def _psnr(result, gt, mesh):
    mask = result.observed & binary_erosion(uv_layout(mesh, TEXELS).inside, iterations=4)
    err = (np.round(linear_to_srgb(result.texture, clip=True) * 255) - np.round(linear_to_srgb(gt, clip=True) * 255))
    return 10 * np.log10(255 ** 2 / (err ** 2)[mask].mean())


def _bake(patch, method, **settings):
    gt, mesh, views = patch
    torch.set_num_threads(1)
    result = super_resolve(mesh, views, TEXELS, method, TextureSettings(scale=4, blur=0.0, register=False, **settings))
    return _psnr(result, gt, mesh)


def test_the_polish_uses_its_own_tv_weight(patch, monkeypatch):
    weights = []
    solve = pipeline._solve_tv

    def spy(*args):
        weights.append(args[6])
        return solve(*args)

    monkeypatch.setattr(pipeline, "_solve_tv", spy)
    gt, mesh, views = patch
    small = [views[0]]
    super_resolve(mesh, small, TEXELS, "learned", TextureSettings(scale=4, blur=0.0, polish_iterations=1))
    super_resolve(mesh, small, TEXELS, "learned", TextureSettings(scale=4, blur=0.0, polish_iterations=1,
                                                                   tv_weight=0.05))
    super_resolve(mesh, small, TEXELS, "learned", TextureSettings(scale=4, blur=0.0, polish_iterations=1,
                                                                   polish_tv_weight=0.02))
    super_resolve(mesh, small, TEXELS, "learned", TextureSettings(scale=4, blur=1.0, polish_iterations=1))
    super_resolve(mesh, small, TEXELS, "variational", TextureSettings(scale=4, blur=0.0, iterations=1))
    assert weights == [pipeline.POLISH_TV_WEIGHT[4], pipeline.POLISH_TV_WEIGHT[4], 0.02, pipeline.TV_WEIGHT[4],
                       pipeline.TV_WEIGHT[4]]
    # At x4 the polish stops early from the network's estimate, and a weaker TV keeps its detail;
    # Cycles' default window (a Gaussian of 0.3 px) counts as sharp.
    assert pipeline.POLISH_TV_WEIGHT[4] < pipeline.TV_WEIGHT[4]
    assert 0.3 < pipeline.POLISH_SHARP_BLUR < 1.0


def test_learned_beats_the_variational_and_the_polish_at_the_variationals_weight(patch):
    variational = _bake(patch, "variational")
    learned = _bake(patch, "learned")
    at_variational_weight = _bake(patch, "learned", polish_tv_weight=pipeline.TV_WEIGHT[4])
    # Measured 24.49 / 25.68 / 24.78 dB.
    assert learned > variational + 0.6
    assert learned > at_variational_weight + 0.5
