r"""The silo protocol: fill by gravity with the gate closed, open the gate, discharge until the
silo empties, the flow jams, or the time is up.

Both stages are host loops over compiled runs of a fixed duration (``check_interval``): one
compiled step serves the whole protocol (opening the gate changes the traced
``Params.segment_on``, nothing static). Between runs the host decides from the recorded rows:

* **filling** ends when the grains are at rest: the rms grain velocity below ``v_rest`` at two
  consecutive checks, or at ``fill_time`` (the summary says which);
* **discharge** ends when every grain has left, or when the flow has stopped: no grain has left
  for ``jam_time`` and the rms velocity has stayed below ``v_rest`` over that time. It is a jam
  when enough grains remain in the orifice column (:mod:`jaxdem.silo.measure`), otherwise the
  silo has emptied down to the grains resting on its bottom; or at ``discharge_time``.

On the way it keeps frames for an animation (every ``frame_interval``), and one snapshot of the
flow (positions, velocities, contact forces) when a third of the grains have left, or at the jam.
"""
from __future__ import annotations

import functools
import math
import time as _time
from dataclasses import dataclass, field, replace

import jax
import numpy as np

from jaxdem.engine.forces import evaluate
from jaxdem.engine.progress import Progress
from jaxdem.engine.runner import run as run_scene
from jaxdem.silo import measure
from jaxdem.silo.geometry import SiloGeometry

#: Discharged fraction at which the flow snapshot is taken.
SNAPSHOT_FRACTION = 1.0 / 3.0


@dataclass(frozen=True)
class SiloSettings:
    """Durations (s), the rest velocity (m/s) and the recording of a silo protocol."""

    fill_time: float
    discharge_time: float
    jam_time: float
    v_rest: float
    check_interval: float
    frame_interval: float
    record_every: int
    mean_diameter: float
    progress: bool = True


@dataclass
class SiloResult:
    scene: object
    history: dict
    frames: dict
    snapshot: dict
    summary: dict
    stages: list = field(default_factory=list)
    snapshot_label: str = ""
    final_contacts: dict = field(default_factory=dict)


def contact_forces(scene, state) -> dict:
    """``i``, ``j`` and the net normal force of every sphere–sphere contact or bridge of ``state``."""
    fn = _contact_fn(scene.features, scene.space)
    i, j, f = (np.asarray(a) for a in fn(scene.params, state))
    keep = f != 0
    return {"i": i[keep].astype(np.int32), "j": j[keep].astype(np.int32), "normal_force": f[keep]}


@functools.lru_cache(maxsize=8)
def _contact_fn(features, space):
    def fn(params, state):
        p = evaluate(features, space, params, state, contact_set=True).pairs
        return p.i, p.j, p.normal_force
    return jax.jit(fn)


def _rms_velocity(row_ke, mass_present):
    return math.sqrt(2.0 * max(row_ke, 0.0) / max(mass_present, 1e-300))


def _concat(parts: list[dict]) -> dict:
    if not parts:
        return {}
    return {k: np.concatenate([np.asarray(p[k]) for p in parts]) for k in parts[0]}


def flow_stopped(tail: list[dict], t: float, last_out: float, t_open: float, mass_present: float,
                 jam_time: float, v_rest: float) -> bool:
    """Whether the discharge has stopped at time ``t``: the gate has been open for ``jam_time``, no
    grain has left for ``jam_time``, and the rms velocity of the grains still present stayed below
    ``v_rest`` at every recorded row of the last ``jam_time``. ``tail`` holds the last checks'
    records (``time``, ``kinetic_energy``); they must cover the whole window."""
    if t - t_open < jam_time or t - last_out < jam_time:
        return False
    times = np.concatenate([np.asarray(p["time"]) for p in tail])
    ke = np.concatenate([np.asarray(p["kinetic_energy"]) for p in tail])
    if times[0] > t - jam_time:
        raise ValueError("flow_stopped: the records given do not cover the jam_time window")
    return all(_rms_velocity(e, mass_present) < v_rest for e in ke[times >= t - jam_time])


def run_silo(scene, geom: SiloGeometry, s: SiloSettings, ke_limit=None) -> SiloResult:
    """Fill, open the gate, discharge (see the module docstring)."""
    dt = float(scene.params.dt)
    steps = max(s.record_every, int(round(s.check_interval / dt / s.record_every)) * s.record_every)
    frame_stride = max(1, int(round(s.frame_interval / (steps * dt))))
    n_jam_checks = math.ceil(s.jam_time / (steps * dt))  # checks that cover the jam_time window
    mass = np.asarray(scene.params.mass)
    n = scene.n
    t_wall = _time.perf_counter()
    parts, frames, stages = [], {"time": [], "position": []}, []
    compile_s = 0.0

    def advance(scene, label):
        nonlocal compile_s
        out = run_scene(scene, steps, s.record_every, chunk_steps=steps, progress=False, ke_limit=ke_limit,
                        label=label)
        compile_s += out.compile_time_s
        h = dict(out.history)
        h["stage"] = np.full(len(h["time"]), 0 if label == "fill" else 1, np.int32)
        parts.append(h)
        return out.scene, h

    def keep_frame(scene, k):
        if k % frame_stride == 0:
            frames["time"].append(float(scene.state.time))
            frames["position"].append(np.asarray(scene.state.position, np.float32))

    # ---- filling
    bar = Progress("silo fill", 0, 0, progress_fn=lambda a, b: ("", 0.0)) if s.progress else None
    k, calm = 0, 0
    t_start = float(scene.state.time)
    settled = False
    while True:
        scene, h = advance(scene, "fill")
        keep_frame(scene, k)
        k += 1
        v = _rms_velocity(float(h["kinetic_energy"][-1]), mass.sum())
        calm = calm + 1 if v < s.v_rest else 0
        t_fill = float(scene.state.time) - t_start
        if bar is not None:
            # the way to rest: the share of grains slower than the rest velocity
            speed = np.linalg.norm(np.asarray(scene.state.velocity), axis=1)
            at_rest = int(np.sum(speed < s.v_rest))
            bar.update_fraction(f"t {t_fill:.2f} s, {at_rest}/{n} grains at rest, v_rms {v:.2g} m/s "
                                f"(rest below {s.v_rest:.2g})", at_rest / n)
        if calm >= 2:
            settled = True
            break
        if t_fill >= s.fill_time:
            break
    if bar is not None:
        bar.close()
    stages.append({"name": "fill", "time_s": t_fill, "settled": settled, "v_rms_end": v})

    # ---- gate open, discharge
    on = scene.params.segment_on.at[geom.GATE].set(0.0)
    scene = replace(scene, params=replace(scene.params, segment_on=on))
    t_open = float(scene.state.time)
    bar = Progress("silo discharge", 0, 0, progress_fn=lambda a, b: ("", 0.0)) if s.progress else None
    snapshot, last_out, last_count, outcome = {}, t_open, 0, "time limit"
    label = ""
    jammed = False
    while True:
        scene, h = advance(scene, "discharge")
        keep_frame(scene, k)
        k += 1
        t = float(scene.state.time)
        count = int(h["discharged"][-1])
        if count > last_count:
            # the time of the last record at which a grain left
            grew = np.flatnonzero(np.diff(np.concatenate([[last_count], np.asarray(h["discharged"])])) > 0)
            last_out = float(h["time"][grew[-1]])
            last_count = count
        present = mass.sum() - float(h["discharged_mass"][-1])
        v = _rms_velocity(float(h["kinetic_energy"][-1]), present)
        if not snapshot and count >= SNAPSHOT_FRACTION * n:
            snapshot, label = _snapshot(scene), "flow"
        if bar is not None:
            bar.update_fraction(f"{count}/{n} out, t {t - t_open:.2f} s, v_rms {v:.2g} m/s", count / n)
        if count == n:
            outcome = "emptied"
            break
        if flow_stopped(parts[-(n_jam_checks + 1):], t, last_out, t_open, present, s.jam_time, s.v_rest):
            pos = np.asarray(scene.state.position)
            in_column = measure.orifice_column(pos, geom, pos[:, 1] >= geom.exit_level)
            jammed = in_column >= measure.arch_size(geom, s.mean_diameter)
            outcome = "jammed" if jammed else "stopped"
            break
        if t - t_open >= s.discharge_time:
            break
    if bar is not None:
        bar.close()
    if not snapshot or jammed:
        snapshot, label = _snapshot(scene), ("jam" if jammed else "end")
    history = _concat(parts)
    history["time_since_opening"] = history["time"] - t_open
    frames = {"time": np.asarray(frames["time"]), "position": np.stack(frames["position"])}
    pos = np.asarray(scene.state.position)
    present_mask = pos[:, 1] >= geom.exit_level
    m2d = np.asarray(history["discharged_mass_per_m"])
    sel = history["stage"] == 1
    rate = measure.steady_flow_rate(history["time"][sel], m2d[sel])
    stages.append({"name": "discharge", "time_s": float(scene.state.time) - t_open, "outcome": outcome})
    summary = {
        "jammed": bool(jammed), "outcome": outcome,
        "discharged": int(n - present_mask.sum()), "discharged_fraction": float(1.0 - present_mask.mean()),
        "grains_left": int(present_mask.sum()),
        "grains_in_orifice_column": measure.orifice_column(pos, geom, present_mask),
        "mass_flow_rate": rate, "mass_flow_rate_unit": "kg/(s m): 2D grains rho pi R^2 per metre of thickness",
        "discharged_mass_per_m": float(m2d[-1]), "fill_time_s": t_fill, "fill_settled": settled,
        "discharge_time_s": float(scene.state.time) - t_open, "last_exit_time_s": last_out - t_open,
        "wall_time_s": _time.perf_counter() - t_wall, "compile_time_s": compile_s,
    }
    return SiloResult(scene, history, frames, snapshot, summary, stages, label,
                      contact_forces(scene, scene.state))


def _snapshot(scene) -> dict:
    st = scene.state
    out = {"position": np.asarray(st.position), "velocity": np.asarray(st.velocity),
           "time": np.asarray(float(st.time))}
    out.update({f"contact_{k}": v for k, v in contact_forces(scene, st).items()})
    return out
