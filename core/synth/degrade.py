"""Make clean rendered views look measured: relative depth noise, outliers, wrong class labels and
soft (non-one-hot) class probabilities. The fusion benchmark and the demo use this to test
robustness; every choice comes from the given seed.
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np

from ..errors import InputError
from ..types import ViewSet


def _check_fraction(value: float, name: str) -> float:
    if not 0.0 <= value <= 1.0:
        raise InputError(f"{name} must be a fraction between 0 and 1, got {value}")
    return float(value)


def noisy_depth(depth: np.ndarray, rng: np.random.Generator, relative_noise: float, outliers: float) -> np.ndarray:
    """Multiply valid depths by (1 + relative_noise * N(0, 1)); replace a fraction by uniform outliers
    drawn from half the nearest to one and a half times the farthest valid depth."""
    out = np.array(depth, np.float32, copy=True)
    valid = np.isfinite(out) & (out > 0)
    values = out[valid]
    if values.size == 0:
        return out
    lo, hi = 0.5 * values.min(), 1.5 * values.max()
    values = values * (1.0 + relative_noise * rng.standard_normal(values.size)).astype(np.float32)
    hit = rng.random(values.size) < outliers
    values[hit] = rng.uniform(lo, hi, int(hit.sum()))
    out[valid] = np.maximum(values, 1e-6)
    return out


def wrong_labels(labels: np.ndarray, rng: np.random.Generator, n_classes: int, fraction: float) -> np.ndarray:
    """Give a fraction of the labelled pixels (1..n_classes) another, uniformly chosen, class."""
    out = labels.copy()
    labelled = np.flatnonzero((labels >= 1) & (labels <= n_classes))
    if n_classes < 2 or labelled.size == 0:
        return out
    picked = labelled[rng.random(labelled.size) < fraction]
    shift = rng.integers(1, n_classes, picked.size)  # 1..n-1 steps around the ring: never the same class
    flat = out.reshape(-1)
    flat[picked] = ((flat[picked].astype(np.int64) - 1 + shift) % n_classes + 1).astype(labels.dtype)
    return out


def soft_probabilities(labels: np.ndarray, rng: np.random.Generator, n_classes: int) -> np.ndarray:
    """(H, W, n_classes) probabilities whose argmax is the label: the labelled class gets 0.5-0.9,
    the rest is spread over the others at random. Free/unknown pixels get uniform rows."""
    h, w = labels.shape
    probs = np.full((h * w, n_classes), 1.0 / n_classes, np.float32)
    flat = labels.reshape(-1).astype(np.int64)
    labelled = np.flatnonzero((flat >= 1) & (flat <= n_classes))
    if labelled.size:
        top = rng.uniform(0.5, 0.9, labelled.size)
        rest = rng.dirichlet(np.ones(n_classes), labelled.size)
        rest[np.arange(labelled.size), flat[labelled] - 1] = 0.0
        rest *= ((1.0 - top) / np.maximum(rest.sum(axis=1), 1e-12))[:, None]
        rest[np.arange(labelled.size), flat[labelled] - 1] = top
        probs[labelled] = rest
    return probs.reshape(h, w, n_classes)


def degrade_views(viewset: ViewSet, seed: int, depth_noise: float = 0.0, outliers: float = 0.0,
                  wrong_class: float = 0.0, soft_classes: bool = False) -> ViewSet:
    """A degraded copy of ``viewset`` (class maps must be uint8 label maps for the class options)."""
    if depth_noise < 0:
        raise InputError(f"depth noise must be zero or positive, got {depth_noise}")
    outliers, wrong_class = _check_fraction(outliers, "outliers"), _check_fraction(wrong_class, "wrong-class")
    rng = np.random.default_rng(seed)
    n_classes = len(viewset.class_names) - 1 if viewset.class_names else 0
    views = []
    for view in viewset.views:
        depth = view.depth if view.depth is None else noisy_depth(view.depth, rng, depth_noise, outliers)
        classes = view.classes
        if classes is not None and (wrong_class > 0 or soft_classes):
            if classes.ndim != 2:
                raise InputError(f"view '{view.name}': class degradation needs a label map, got probabilities")
            classes = wrong_labels(classes, rng, n_classes, wrong_class)
            if soft_classes:
                classes = soft_probabilities(classes, rng, n_classes)
        views.append(replace(view, depth=depth, classes=classes))
    return ViewSet(views, viewset.class_names)

