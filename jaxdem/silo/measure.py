r"""Measures of a silo discharge: flow rate over the steady part, jam, grains left, velocity field.

Conventions (documented in ``docs/silo.md``):

* **Mass** of a 2D grain is per metre of thickness, ρ π R² (kg/m); the flow rate W is in
  kg/(s·m), the unit of the 2D Beverloo law W = C ρ_b √g (b − k d)^{3/2}.
* **Steady part**: the discharged mass M(t) between 20 % and 80 % of the mass that has left at
  the end of the run; W is the slope of a least-squares line through those records
  (:func:`steady_flow_rate`). Fewer than :data:`MIN_STEADY_RECORDS` records there: no rate (NaN).
* **Jam**: the flow has stopped (no grain left for ``jam_time``) with the kinetic energy below
  its threshold over that time, and grains remain in the orifice column (centre above the
  orifice and |x − L/2| < b/2): at least ⌈b / D0⌉ of them, the fewest that can span the orifice.
  The flow stopping with the orifice column empty (grains left only on the inclined bottom) is
  the end of a discharge, not a jam (:func:`orifice_column`).
"""
from __future__ import annotations

import math

import numpy as np

#: Fractions of the final discharged mass that bound the steady part.
STEADY_WINDOW = (0.2, 0.8)
MIN_STEADY_RECORDS = 5


def steady_flow_rate(time, mass) -> float:
    """Slope (kg/(s·m)) of ``mass`` against ``time`` over :data:`STEADY_WINDOW` of its final value."""
    time, mass = np.asarray(time, float), np.asarray(mass, float)
    if not len(mass) or mass[-1] <= 0:
        return float("nan")
    lo, hi = (f * mass[-1] for f in STEADY_WINDOW)
    sel = (mass >= lo) & (mass <= hi)
    if sel.sum() < MIN_STEADY_RECORDS:
        return float("nan")
    return float(np.polyfit(time[sel], mass[sel], 1)[0])


def orifice_column(position, geom, present) -> int:
    """Grains (present, not discharged) whose centre is above the orifice, within its width."""
    x, y = position[:, 0], position[:, 1]
    half = 0.5 * geom.opening
    inside = (np.abs(x - 0.5 * geom.width) < half) & (y > geom.y_orifice)
    return int(np.sum(inside & present))


def arch_size(geom, mean_diameter: float) -> int:
    """⌈b / D0⌉: the fewest grains in the orifice column that count as an arch."""
    return max(1, math.ceil(geom.opening / mean_diameter - 1e-9))


def velocity_field(position, velocity, present, geom, bin_size: float):
    """Mean velocity of the present grains on a grid of ``bin_size`` squares over the silo:
    ``(x edges, y edges, vx, vy, count)``, NaN where a bin is empty."""
    xe = np.arange(0.0, geom.width + bin_size, bin_size)
    ye = np.arange(geom.y_orifice - bin_size, geom.height + bin_size, bin_size)
    p, v = position[present], velocity[present]
    count, _, _ = np.histogram2d(p[:, 0], p[:, 1], [xe, ye])
    sx, _, _ = np.histogram2d(p[:, 0], p[:, 1], [xe, ye], weights=v[:, 0])
    sy, _, _ = np.histogram2d(p[:, 0], p[:, 1], [xe, ye], weights=v[:, 1])
    with np.errstate(invalid="ignore", divide="ignore"):
        return xe, ye, np.where(count > 0, sx / count, np.nan), np.where(count > 0, sy / count, np.nan), count
