"""Colour palette of the class tables: one RGB (0..255) triple per class, shared by class name
across datasets (``DatasetInfo.palette``; rendering and figures read it)."""

from __future__ import annotations

from typing import Sequence

import numpy as np

# Colours shared by name across datasets (RGB). SemanticKITTI's official
# colour_map (given there as BGR) for its classes, similar hues for the rest.
_NAMED_COLORS: dict[str, tuple[int, int, int]] = {
    "car": (100, 150, 245),
    "bicycle": (100, 230, 245),
    "motorcycle": (30, 60, 150),
    "truck": (80, 30, 180),
    "other-vehicle": (0, 0, 255),
    "person": (255, 30, 30),
    "pedestrian": (255, 30, 30),
    "bicyclist": (255, 40, 200),
    "motorcyclist": (150, 30, 90),
    "road": (255, 0, 255),
    "parking": (255, 150, 255),
    "sidewalk": (75, 0, 75),
    "other-ground": (175, 0, 75),
    "building": (255, 200, 0),
    "fence": (255, 120, 50),
    "vegetation": (0, 175, 0),
    "trunk": (135, 60, 0),
    "terrain": (150, 240, 80),
    "pole": (255, 240, 150),
    "traffic-sign": (255, 0, 0),
    "signs": (255, 0, 0),
    # nuScenes
    "barrier": (112, 128, 144),
    "bus": (255, 127, 80),
    "construction_vehicle": (233, 150, 70),
    "traffic_cone": (47, 79, 79),
    "trailer": (255, 140, 0),
    "driveable_surface": (0, 207, 191),
    "other_flat": (175, 0, 75),
    "manmade": (222, 184, 135),
    # PandaSet
    "reflection": (200, 200, 255),
    "ground": (150, 240, 80),
    "lane line": (255, 255, 255),
    "stop line": (255, 255, 0),
    # S.MID
    "knife switch": (230, 25, 75),
    "main transformer": (60, 180, 75),
    "arrester": (255, 225, 25),
    "voltage transformer": (0, 130, 200),
    "busbar": (245, 130, 48),
    "switch": (145, 30, 180),
    "current transformer": (70, 240, 240),
    "scaffold": (240, 50, 230),
    "support column": (210, 245, 60),
    "wall": (255, 200, 0),
    "fire shelter": (170, 110, 40),
}


def default_palette(class_names: Sequence[str]) -> tuple[tuple[int, int, int], ...]:
    """Colour per class: by name where known, else a deterministic hue."""
    out = []
    for i, name in enumerate(class_names):
        c = _NAMED_COLORS.get(name) or _NAMED_COLORS.get(name.replace("_", "-"))
        if c is None:
            h = (i * 0.61803398875) % 1.0
            # crude HSV->RGB with s=0.7, v=0.9
            k = np.array([5.0, 3.0, 1.0])
            rgb = 0.9 - 0.9 * 0.7 * np.clip(np.minimum((k + h * 6) % 6, 4 - (k + h * 6) % 6), 0, 1)
            c = tuple(int(round(v * 255)) for v in rgb)
        out.append(tuple(int(v) for v in c))
    return tuple(out)
