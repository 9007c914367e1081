r"""Silo geometry: walls, the gate, the exit level, the parking lattice, the filling.

The silo (reference paper Fig. 19) is 2D and symmetric: two vertical side walls a width L apart,
a bottom inclined at ``bottom_angle`` to the horizontal on each side, falling towards a central
orifice of width b, and a gate across the orifice that is removed to start the discharge.
Coordinates: x across, y up, the orifice at height ``y_orifice`` centred on x = L/2::

    |                      |   side walls: x = 0 and x = L, from the bottom's outer ends up to H
    |                      |
     \\____          ____/     bottom: from (0, y_o + h) to (L/2 − b/2, y_o), h = (L/2 − b/2) tan(angle)
           ‾‾gate‾‾            gate: (L/2 − b/2, y_o) to (L/2 + b/2, y_o)

Grains that fall below the exit level (``exit_depth`` below the orifice) leave the silo and are
parked, each on its own site of a square lattice below the exit level whose spacing exceeds the
neighbor-list radius, so a parked grain has no neighbors (:attr:`jaxdem.engine.state.Features.discharge`).
All coordinates are non-negative (the neighbor grid covers [0, domain)).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class SiloGeometry:
    """A silo's walls and levels (m). ``segments``: (start, end) pairs in the order left side, right
    side, left bottom, right bottom, gate."""

    width: float
    height: float
    opening: float
    bottom_angle_deg: float
    y_orifice: float
    exit_level: float
    domain: tuple

    GATE = 4

    @property
    def bottom_rise(self) -> float:
        return (0.5 * self.width - 0.5 * self.opening) * math.tan(math.radians(self.bottom_angle_deg))

    @property
    def segments(self) -> list[tuple[tuple[float, float], tuple[float, float]]]:
        L, H, b, y0, h = self.width, self.height, self.opening, self.y_orifice, self.bottom_rise
        left, right = 0.5 * (L - b), 0.5 * (L + b)
        return [((0.0, y0 + h), (0.0, H)), ((L, y0 + h), (L, H)),
                ((0.0, y0 + h), (left, y0)), ((L, y0 + h), (right, y0)),
                ((left, y0), (right, y0))]

    def floor_height(self, x):
        """Height of the bottom (gate closed) under ``x``."""
        x = np.asarray(x, float)
        h = self.bottom_rise
        half = 0.5 * self.width - 0.5 * self.opening
        dist = np.clip(np.minimum(x, self.width - x), 0.0, half)    # distance from the nearer side
        return self.y_orifice + h * (1.0 - dist / half)


def silo_geometry(width: float, height: float, opening: float, bottom_angle_deg: float, exit_depth: float,
                  n_park: int, spacing: float) -> tuple[SiloGeometry, np.ndarray]:
    """The geometry and the parking sites (``(n_park, 2)``) of a silo.

    The parking lattice has ``floor(width / spacing)`` columns and as many rows as needed, from
    ``spacing`` above y = 0 up to below the exit level; the orifice sits above it."""
    cols = max(1, int(width // spacing))
    rows = math.ceil(n_park / cols)
    k = np.arange(n_park)
    park = np.stack([(k % cols + 0.5) * spacing, (k // cols + 1.0) * spacing], axis=1)
    exit_level = (rows + 1.0) * spacing
    y_orifice = exit_level + exit_depth
    geom = SiloGeometry(width, y_orifice + height, opening, bottom_angle_deg, y_orifice, exit_level,
                        (width * (1.0 + 1e-9) + spacing, y_orifice + height + spacing))
    return geom, park


def random_diameters(n: int, d_min: float, d_max: float, seed: int) -> np.ndarray:
    """``n`` diameters drawn uniformly in [d_min, d_max] (the seed's stream 0)."""
    rng = np.random.default_rng([seed, 0])
    return rng.uniform(d_min, d_max, n)


def fill_positions(geom: SiloGeometry, radius: np.ndarray, gap: float, seed: int, max_tries: int = 200):
    """Random sequential insertion: centres of non-overlapping discs of ``radius`` in the silo above
    its bottom, layer by layer from the bottom up (each disc at least ``gap`` from the walls and from
    every other disc, so the filling starts without contacts). Returns ``(n, 2)`` positions; raises
    if the silo is too short for them.

    Each disc is tried at up to ``max_tries`` random x in the current band; the band (one largest
    diameter high) moves up when a disc does not fit."""
    rng = np.random.default_rng([seed, 1])
    n = len(radius)
    r_max = float(radius.max())
    cell = 2.0 * r_max + gap
    grid: dict = {}
    out = np.zeros((n, 2))
    y_band = geom.y_orifice + r_max + gap
    for k in range(n):
        r = radius[k]
        placed = False
        while not placed:
            for _ in range(max_tries):
                x = rng.uniform(r + gap, geom.width - r - gap)
                y = y_band + rng.uniform(0.0, cell)
                if y < geom.floor_height(x) + _slope_clearance(geom, r + gap):
                    continue
                if y + r > geom.height:
                    raise ValueError(f"the silo is too short for {n} grains: grain {k} does not fit below "
                                     f"its top (raise silo.height_ratio)")
                ci, cj = int(x // cell), int(y // cell)
                ok = True
                for di in (-1, 0, 1):
                    for dj in (-1, 0, 1):
                        for q in grid.get((ci + di, cj + dj), ()):
                            if (out[q, 0] - x) ** 2 + (out[q, 1] - y) ** 2 < (radius[q] + r + gap) ** 2:
                                ok = False
                                break
                        if not ok:
                            break
                    if not ok:
                        break
                if ok:
                    out[k] = (x, y)
                    grid.setdefault((ci, cj), []).append(k)
                    placed = True
                    break
            if not placed:
                y_band += cell
    return out


def _slope_clearance(geom: SiloGeometry, d: float) -> float:
    """Vertical clearance above an inclined bottom for a disc at distance ``d`` from it."""
    return d / math.cos(math.radians(geom.bottom_angle_deg))
