r"""Stage kinds of a lab protocol: one registry entry each.

A stage kind says how a stage drives the periodic cell and when it is done (its servo
:class:`~jaxdem.engine.state.Control` and its traced :class:`~jaxdem.lab.goals.Goal`),
and how far it has come (:attr:`StageKind.progress`: a line such as
``p 41.2 → 76.0 kPa`` and a fraction of the way, from which the progress bar's ETA is
estimated). Stages change only traced values, so every stage of a protocol runs on
one compiled step. Adding a kind is one function pair and one entry in
:data:`STAGE_KINDS` (and its model in the config schema).

Kinds (reference paper §3–§4):

``compaction``  isotropic: with ``target_stress``, every axis is stress controlled
                (servo, |rate| ≤ ``strain_rate``) until the stress is within 1 % of
                the target and the unbalanced-force index is below
                ``unbalanced_force_tol``; with ``target_void_ratio``, every axis shortens
                at ``strain_rate`` until the void ratio reaches the target.
``equilibrate`` hold the current stresses until the unbalanced-force index is small.
``set_friction`` change the friction coefficient of every material (no steps).
``shear``       biaxial (2D) / axisymmetric triaxial (3D) compression: ``axis``
                shortens at ``strain_rate``, the other axes hold the isotropic stress
                of the preparation (or ``target_stress``), until ``axial_strain``.
``unload``      the axis lengthens at ``strain_rate``, lateral stresses held, until
                the axial stress is back at the lateral one (isotropic state).
``stress_path`` (3D) a radial path in the deviatoric plane at constant mean stress, in the
                direction ``direction_deg`` (or the paper's ``b`` with s0 ≥ s1 ≥ s2;
                :mod:`jaxdem.measure.deviatoric`): the axis with the largest share of the
                path's deviator is strained at ``strain_rate`` (shortened, or lengthened when
                it carries the minor stress, :func:`path_servo`), the servo holds the two
                others at the stresses that keep the path on its ray (targets coupled to the
                measured stress of the strain-controlled axis), until e_II reaches
                ``deviatoric_strain``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import jax.numpy as jnp
import numpy as np

from jaxdem.engine.state import Control
from jaxdem.lab.goals import (GOAL_AXIAL_STRAIN, GOAL_DEVIATORIC_STRAIN, GOAL_STRESS, GOAL_UNLOADED,
                              GOAL_VOID_RATIO, Goal)
from jaxdem.measure.conventions import mobilised_friction_angle_deg
from jaxdem.measure.deviatoric import b_value, direction_of_b, path_direction, stress_ratio

#: Relative tolerance on the stress of a stress goal.
STRESS_TOL = 0.01


@dataclass(frozen=True)
class StageContext:
    """What a stage's targets and progress depend on besides its own config table."""

    dim: int
    dtype: object
    servo_gain: float
    servo_max_rate: float
    iso_stress: float | None     # isotropic stress of the preparation (Pa), once a compaction set it
    box0: np.ndarray             # (dim, dim) cell at the stage start (columns are cell vectors)
    solids: float                # solids volume (3D) / area (2D)

    def control(self, stress_mask, target, rate, max_rate, coupling=None, gain=None) -> Control:
        """The servo's traced settings (``gain``: the stage's ``servo_gain``, absent ``servo.gain``)."""
        f = lambda a: jnp.asarray(np.broadcast_to(np.asarray(a, float), (self.dim,)), self.dtype)
        c = np.zeros((self.dim, self.dim)) if coupling is None else coupling
        g = self.servo_gain if gain is None else gain
        return Control(f(stress_mask), f(target), f(rate), jnp.asarray(g, self.dtype),
                       jnp.asarray(max_rate, self.dtype), jnp.asarray(c, self.dtype))

    def held_axes_bound(self, st: dict) -> float:
        """The bound of the stress-held axes' rate while another axis is driven at ``strain_rate``
        (shear, unload, stress path): the stage's ``servo_max_strain_rate``, absent
        ``servo.max_strain_rate``, and at least 4 × ``strain_rate`` (the held axes must be able
        to outrun the driven one: dilatancy)."""
        bound = st.get("servo_max_strain_rate")
        return max(self.servo_max_rate if bound is None else bound, 4.0 * st["strain_rate"])

    def goal(self, kind, *, void_ratio=0.0, stress=0.0, ufi_tol=0.01, axis=0, axial_strain=0.0) -> Goal:
        f = lambda a: jnp.asarray(a, self.dtype)
        mask = np.zeros(self.dim)
        mask[axis] = 1.0
        return Goal(jnp.asarray(kind, jnp.int32), f(void_ratio), f(np.broadcast_to(stress, (self.dim,))),
                    f(STRESS_TOL), f(ufi_tol), f(mask), f(axial_strain), jnp.asarray(self.box0, self.dtype),
                    f(self.solids))

    def confining(self, st: dict) -> float:
        """The lateral stress a stage holds: its ``target_stress``, else the preparation's."""
        return st.get("target_stress", self.iso_stress)

    def void_ratio(self, row) -> float:
        return float((abs(np.linalg.det(row["box"])) - self.solids) / self.solids)

    def axial_strain(self, row, axis: int) -> float:
        return float(1.0 - np.linalg.norm(row["box"][axis]) / np.linalg.norm(self.box0[:, axis]))


@dataclass(frozen=True)
class StageKind:
    """One kind of stage.

    Attributes:
        targets: ``(ctx, st) -> (Control, Goal)``; None for a kind that takes no steps.
        progress: ``(ctx, st, first_row, row) -> (text, fraction)``: how far the stage is
            towards its goal, from a history row (numpy) and the stage's first one.
        rose_before / rose_after: contact-orientation roses stored before / after it.
    """

    targets: Callable | None
    progress: Callable | None = None
    rose_before: str | None = None
    rose_after: str | None = None


def _approach(x0: float, x: float, target: float) -> float:
    """Fraction of the way from ``x0`` to ``target`` that ``x`` has come (0 to 1)."""
    span = abs(x0 - target)
    return 1.0 if span == 0 else min(1.0, max(0.0, 1.0 - abs(x - target) / span))


def _log_approach(x0: float, x: float, target: float) -> float:
    """As :func:`_approach` on a log scale (for a quantity that decays, e.g. the unbalanced-force index)."""
    if not (x0 > target > 0) or not x > 0:
        return 1.0 if x <= target else 0.0
    return min(1.0, max(0.0, math.log(x0 / x) / math.log(x0 / target)))


def _mean_stress(row) -> float:
    return float(np.mean(np.diagonal(row["stress"])))


# ----------------------------------------------------------------------------- compaction

def _compaction_targets(ctx: StageContext, st: dict):
    rate = st["strain_rate"]
    if "target_stress" in st:
        return (ctx.control(1.0, st["target_stress"], 0.0, rate, gain=st.get("servo_gain")),
                ctx.goal(GOAL_STRESS, stress=st["target_stress"], ufi_tol=st["unbalanced_force_tol"]))
    return ctx.control(0.0, 0.0, -rate, rate), ctx.goal(GOAL_VOID_RATIO, void_ratio=st["target_void_ratio"])


def _compaction_progress(ctx: StageContext, st: dict, first, row):
    if "target_stress" in st:
        return _stress_progress(ctx, st["target_stress"], st, first, row)
    e0, e, target = ctx.void_ratio(first), ctx.void_ratio(row), st["target_void_ratio"]
    return f"e {e:.4f} → {target:.4f}", _approach(e0, e, target)


def _stress_progress(ctx: StageContext, target: float, st: dict, first, row):
    p0, p = _mean_stress(first), _mean_stress(row)
    ufi, tol = float(row["unbalanced_force_index"]), st["unbalanced_force_tol"]
    return (f"p {p / 1e3:.1f} → {target / 1e3:.1f} kPa, UFI {ufi:.3f} → {tol:.3f}",
            _approach(p0, p, target))


# ----------------------------------------------------------------------------- equilibrate

def _equilibrate_targets(ctx: StageContext, st: dict):
    target = ctx.confining(st)
    return (ctx.control(1.0, target, 0.0, st["strain_rate"], gain=st.get("servo_gain")),
            ctx.goal(GOAL_STRESS, stress=target, ufi_tol=st["unbalanced_force_tol"]))


def _equilibrate_progress(ctx: StageContext, st: dict, first, row):
    u0, u, tol = float(first["unbalanced_force_index"]), float(row["unbalanced_force_index"]), \
        st["unbalanced_force_tol"]
    p = _mean_stress(row)
    return f"UFI {u:.3f} → {tol:.3f}, p {p / 1e3:.1f} kPa", _log_approach(u0, u, tol)


# ----------------------------------------------------------------------------- shear and unload

def _axial_control(ctx: StageContext, st: dict, sign: float) -> Control:
    """The loading axis strained at ``sign`` × ``strain_rate``, the others at the confining stress."""
    rate, axis = st["strain_rate"], st["axis"]
    lateral = np.ones(ctx.dim)
    lateral[axis] = 0.0
    return ctx.control(lateral, ctx.confining(st), sign * rate * (1 - lateral), ctx.held_axes_bound(st),
                       gain=st.get("servo_gain"))


def _shear_targets(ctx: StageContext, st: dict):
    return (_axial_control(ctx, st, -1.0),
            ctx.goal(GOAL_AXIAL_STRAIN, axis=st["axis"], axial_strain=st["axial_strain"]))


def _shear_progress(ctx: StageContext, st: dict, first, row):
    axis = st["axis"]
    eps, target = ctx.axial_strain(row, axis), st["axial_strain"]
    phi = float(mobilised_friction_angle_deg(row["stress"]))
    return f"ε{axis + 1} {100 * eps:.2f} / {100 * target:.1f} %, φ {phi:.1f}°", min(1.0, max(0.0, eps / target))


def _deviator(row, axis: int) -> float:
    s = np.diagonal(row["stress"])
    return float(s[axis] - np.mean(np.delete(s, axis)))


def _unload_targets(ctx: StageContext, st: dict):
    return _axial_control(ctx, st, 1.0), ctx.goal(GOAL_UNLOADED, axis=st["axis"])


def _unload_progress(ctx: StageContext, st: dict, first, row):
    q0, q = _deviator(first, st["axis"]), _deviator(row, st["axis"])
    return f"q {q / 1e3:.1f} → 0.0 kPa", _approach(q0, q, 0.0)


# ----------------------------------------------------------------------------- stress path

def path_direction_deg(st: dict) -> float:
    """θ of a stress-path stage: its ``direction_deg``, else that of its ``b`` (first sextant)."""
    return st["direction_deg"] if st.get("direction_deg") is not None else direction_of_b(st["b"])


def path_servo(direction_deg: float, mean_stress: float):
    """How a radial path at constant mean stress p is driven: ``(axis, sign, target, coupling)``.

    On the ray σ = p 1 + λ d (d the unit deviatoric direction), the stress of every axis is
    affine in that of one axis a: σ_k = p (1 − d_k/d_a) + (d_k/d_a) σ_a. Axis a is strain
    controlled, shortened (``sign`` −1) where d_a > 0 and lengthened (+1) where d_a < 0, and the
    servo's targets of the others are that affine map. Axis a is the one with the largest |d_a|
    (compression along it for b < 0.5, extension of the minor axis for b > 0.5, compression at
    b = 0.5): the servo-controlled axes then move against the driven one, never with it, so that
    straining them does not raise their own targets (driving b = 1 by compressing one of its two
    equal major axes is unstable)."""
    d = path_direction(direction_deg)
    a = max(range(3), key=lambda k: (round(abs(d[k]), 12), d[k] > 0))
    ratio = d / d[a]
    coupling = np.zeros((3, 3))
    coupling[:, a] = ratio
    coupling[a, a] = 0.0
    target = mean_stress * (1.0 - ratio)
    target[a] = 0.0
    return a, (-1.0 if d[a] > 0 else 1.0), target, coupling


def _path_targets(ctx: StageContext, st: dict):
    a, sign, target, coupling = path_servo(path_direction_deg(st), ctx.confining(st))
    rate = st["strain_rate"]
    stress_mask = np.ones(3)
    stress_mask[a] = 0.0
    return (ctx.control(stress_mask, target, sign * rate * (1 - stress_mask), ctx.held_axes_bound(st), coupling,
                        gain=st.get("servo_gain")),
            ctx.goal(GOAL_DEVIATORIC_STRAIN, axis=a, axial_strain=st["deviatoric_strain"]))


def _deviatoric_strain(ctx: StageContext, row) -> float:
    eps = np.array([ctx.axial_strain(row, k) for k in range(ctx.dim)])
    return float(np.linalg.norm(eps - eps.mean()))


def _path_progress(ctx: StageContext, st: dict, first, row):
    e_ii, target = _deviatoric_strain(ctx, row), st["deviatoric_strain"]
    s = np.diagonal(row["stress"])
    b = float(b_value(s))
    return (f"e_II {100 * e_ii:.2f} / {100 * target:.1f} %, S_II/I1 {float(stress_ratio(s)):.3f}, b {b:.3f}",
            min(1.0, max(0.0, e_ii / target)))


#: Every stage kind, by its config name (``[[stages]] kind = ...``).
STAGE_KINDS: dict[str, StageKind] = {
    "compaction": StageKind(_compaction_targets, _compaction_progress),
    "equilibrate": StageKind(_equilibrate_targets, _equilibrate_progress),
    "set_friction": StageKind(None),
    "shear": StageKind(_shear_targets, _shear_progress, rose_before="after_compaction",
                       rose_after="end_of_loading"),
    "unload": StageKind(_unload_targets, _unload_progress, rose_after="after_unloading"),
    "stress_path": StageKind(_path_targets, _path_progress, rose_before="before_path", rose_after="end_of_path"),
}
