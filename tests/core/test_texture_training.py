"""The bench reference's composed pixel filter and the degraded training scenes."""
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.ndimage import gaussian_filter1d

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "bench"))
import texture_reference as reference  # noqa: E402

from hifi3d.core.training.texture_scenes import (CYCLES_WINDOW, Degradation, jpeg, make_degraded_scene,  # noqa: E402
                                                 random_degradation)


def _moments(kind):
    k, w = reference.filter_weights(kind)
    x = (k + 0.5) / reference.SUB - 0.5          # sub-sample centres, pixels from the pixel centre
    mean = float((w * x).sum())
    return float(w.sum()), mean, float((w * (x - mean) ** 2).sum())


@pytest.mark.parametrize("window", ["box", "blackman-harris:1.5"])
@pytest.mark.parametrize("sigma", [0.5, 1.0, 1.5])
def test_lens_kernel_adds_the_gaussian_variance(window, sigma):
    total, mean, var = _moments(f"{window}+lens:{sigma}")
    _, _, var_window = _moments(window)
    j, g = reference.lens_taps(sigma)
    assert total == pytest.approx(1.0, abs=1e-12)
    assert mean == pytest.approx(0.0, abs=1e-12)
    assert var == pytest.approx(var_window + float((g * j * j).sum()), abs=1e-12)   # variances add
    if sigma >= 1:   # taps a pixel apart hold a Gaussian this wide (less the 4-sigma cut's tails)
        assert var == pytest.approx(var_window + sigma ** 2, rel=3e-4)


def test_lens_kernel_is_the_photo_blurred_afterwards():
    """Weighting sub-samples by the composed kernel equals rendering through the window, then
    blurring the photo as bench/texture_conditions.lens_blur_jpeg does (scipy's gaussian_filter)."""
    sub, pixels = reference.SUB, 40
    signal = np.random.default_rng(3).random(sub * pixels)
    k, w = reference.filter_weights("blackman-harris:1.5")
    photo = np.array([sum(wk * signal[sub * p + kk] for kk, wk in zip(k, w) if 0 <= sub * p + kk < signal.size)
                      for p in range(pixels)])
    blurred = gaussian_filter1d(photo, 1.0, mode="constant")
    kc, wc = reference.filter_weights("blackman-harris:1.5+lens:1")
    inner = range(8, pixels - 8)   # where no tap leaves the signal
    direct = [float((wc * signal[sub * p + kc]).sum()) for p in inner]
    np.testing.assert_allclose(direct, blurred[8:pixels - 8], rtol=1e-12, atol=1e-12)


def test_lens_kernel_rejects_junk():
    with pytest.raises(ValueError, match="lens"):
        reference.filter_weights("box+lens:0")


def test_degraded_scene_photos_follow_the_operator():
    """Without noise, JPEG, exposure or pose error, the window-model operator predicts the
    window-rendered photos; with them, the residual grows but stays at the level of the noise."""
    exact = Degradation(window=CYCLES_WINDOW, model_blur=CYCLES_WINDOW, noise=0.0)
    scene = make_degraded_scene(424242, 64, 4, 2, degradation=exact)
    op = scene.hr[0]
    assert hasattr(op.A, "indptr")     # multiplied out into one CSR matrix for batching
    clean = np.abs(op.A @ scene.texture.reshape(-1, 3) - op.y).mean()
    rough = make_degraded_scene(424242, 64, 4, 2, degradation=Degradation(
        window=CYCLES_WINDOW, model_blur=CYCLES_WINDOW, noise=2 / 255, jpeg=80, exposure=0.05, jitter=0.3)).hr[0]
    noisy = np.abs(rough.A @ scene.texture.reshape(-1, 3) - rough.y).mean()
    assert clean < 2e-3 < 1e-2 < noisy < 0.1


def test_random_degradations_span_the_conditions():
    rng = np.random.default_rng(0)
    ds = [random_degradation(rng) for _ in range(200)]
    assert {d.window == 0.0 for d in ds} == {True, False}
    assert max(d.lens for d in ds) > 1.2 and min(d.lens for d in ds if d.lens) < 0.5
    assert all(75 <= d.jpeg <= 95 for d in ds if d.jpeg) and any(d.jpeg is None for d in ds)
    from scipy.ndimage import gaussian_filter

    image = gaussian_filter(np.random.default_rng(1).random((32, 32, 3)), (2, 2, 0)).astype(np.float32)
    assert 0 < np.abs(jpeg(image, 95) - image).mean() < np.abs(jpeg(image, 75) - image).mean() < 0.03
