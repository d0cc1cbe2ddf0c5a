"""The camera blur estimate (core/texture/blur.py) on generated views of known blur."""
from hifi3d.core.synth.textures import procedural_texture
from hifi3d.core.texture.blur import estimate_blur
from hifi3d.core.texture.formation import render_view
from hifi3d.core.texture.pipeline import _lr_blend, native_scale
from hifi3d.core.training.texture_scenes import add_noise, patch_geometry
from hifi3d.core.types import View


class _Quiet:
    def __call__(self, *args):
        pass

    def sub(self, *args):
        return self


def _estimate(seed: int, sigma: float, texels: int = 256, family=None):
    """Eight views of a relief patch at x4 from varied distances and angles, blurred by box ⊛ Gaussian(sigma)."""
    texture = None if family is None else procedural_texture(texels, seed, family)
    gt, mesh, cams, rng = patch_geometry(seed, texels, 4, 8, texture)
    views = [View(str(k), c, image=add_noise(render_view(mesh, c, gt, 8, blur=sigma), rng)) for k, c in enumerate(cams)]
    eff = native_scale(mesh, cams, texels)
    _, seen, detail = _lr_blend(mesh, views, texels // 4, _Quiet())
    return estimate_blur(mesh, views, min(texels, max(16, int(round(2 * texels / eff)))), detail, seen)


def test_estimate_recovers_a_known_sigma():
    sigma = 0.7
    estimate = _estimate(8422, sigma)
    assert estimate.how == "estimated" and abs(estimate.sigma - sigma) <= 0.15
    assert min(e for _, e in estimate.tried) == 1.0 and len(estimate.tried) <= 15
