"""Semantic classes: the urban class names and the fixed colours of class indices.

One table for the generated scenes (``synth``), Blender's class passes (``addon``) and the files
(``io``: PLY face colours), so a class keeps its index and colour everywhere. Pure numpy.
"""
from __future__ import annotations

import colorsys

import numpy as np

# Index 0 is free space; the occupied classes of the urban priors (core.fusion.wulff) follow.
URBAN_CLASS_NAMES = ("free", "ground", "building", "roof", "vegetation")

# Colours 1-4 follow URBAN_CLASS_NAMES.
_BASE = np.array([
    (0, 0, 0), (150, 120, 90), (190, 190, 190), (200, 70, 60), (60, 160, 60),
    (70, 110, 200), (230, 180, 40), (150, 80, 190), (60, 190, 190), (230, 120, 170),
], np.uint8)
_GOLDEN = 0.618033988749895


def class_colors(n: int) -> np.ndarray:
    """(n, 3) uint8 sRGB colours for class indices 0..n-1; beyond the base table, hues follow the
    golden ratio so neighbouring indices stay distinguishable."""
    extra = [tuple(round(255 * c) for c in colorsys.hsv_to_rgb((i * _GOLDEN) % 1.0, 0.65, 0.9))
             for i in range(max(0, n - len(_BASE)))]
    table = np.concatenate([_BASE, np.array(extra, np.uint8).reshape(-1, 3)])
    return table[:n]
