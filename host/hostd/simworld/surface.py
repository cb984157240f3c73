"""Surface colour of a material at world points: the solid textures the objects' paints use.

Pure and seeded: an albedo is a function of the points alone (no UV maps), so every view of a
scan sees the same colour at the same place; it never shades or renders.
"""

from __future__ import annotations

import numpy as np

from hostd.simworld.objects import Material
from hostd.simworld.texture import SolidNoise

BAND_MM = 12.0  # height of each band of the print pattern
INK = 0.10  # albedo factor where the print puts ink


class Albedo:
    """Callable: (N, 3) world points in metres -> (N, 3) linear RGB for `material`."""

    def __init__(self, material: Material) -> None:
        self.material = material
        seed = material.texture_seed
        # The gear's look, kept bit for bit: fine noise and colour patches from these two lattices.
        self.texture = SolidNoise(seed)
        self.patches = SolidNoise(seed + 7919, cells_mm=(30.0, 12.0))
        self._a = np.asarray(material.colour_a, dtype=np.float32)
        self._b = np.asarray(material.colour_b, dtype=np.float32)
        if material.pattern == "print":
            c = material.cell_mm
            self.dots = SolidNoise(seed + 104729, cells_mm=(c,))
            self.phase = float(np.random.default_rng(seed).uniform(0.0, BAND_MM))

    def __call__(self, points_m: np.ndarray) -> np.ndarray:
        mm = points_m * 1000.0
        pattern = self.material.pattern
        if pattern == "noise":
            mix = np.clip((self.patches(mm) - 0.5) * 3.0 + 0.5, 0.0, 1.0)[:, None]
            fine = np.clip((self.texture(mm) - 0.5) * 2.6 + 0.5, 0.0, 1.0)[:, None]
            base = self._a * (1.0 - mix) + self._b * mix
            return base * (0.45 + 1.1 * fine)
        if pattern == "paint":  # nearly flat: a faint wash so the surface still has some detail
            mix = np.clip((self.patches(mm) - 0.5) * 1.5 + 0.5, 0.0, 1.0)[:, None]
            fine = self.texture(mm)[:, None]
            return (self._a * (1.0 - mix) + self._b * mix) * (0.94 + 0.12 * fine)
        return self._print(mm)

    def _print(self, mm: np.ndarray) -> np.ndarray:
        """Bands of checker, diagonal stripes and random dots, all at `cell_mm`, in ink over
        colour patches (the patches let views register where the fine print aliases)."""
        c = self.material.cell_mm
        cells = np.floor(mm / c).astype(np.int64)
        checker = (cells.sum(axis=1) & 1).astype(bool)
        stripes = np.mod((mm[:, 0] + mm[:, 1] + mm[:, 2]) / (2.0 * c), 1.0) < 0.5
        dots = self.dots.octave(0, mm) > 0.62
        band = np.floor((mm[:, 2] + self.phase) / BAND_MM).astype(np.int64) % 3
        ink = np.where(band == 0, checker, np.where(band == 1, stripes, dots))
        mix = np.clip((self.patches(mm) - 0.5) * 3.0 + 0.5, 0.0, 1.0)[:, None]
        base = self._a * (1.0 - mix) + self._b * mix
        return base * np.where(ink, np.float32(INK), np.float32(1.0))[:, None]
