"""A lab config with ``[ensemble]``: its members run as one batched program; one result file.

The result file follows the single-run layout with a member axis:

* ``/history/*``: every member's rows one after the other, with a ``member`` column;
* ``/final/*``: stacked, ``position`` (M, N, d), ``cell`` (M, d, d), ...;
* the ``summary`` attribute: ``members`` (one entry per member: its values ``friction``,
  ``rolling_friction``, ``rotation_blocked``, ``seed``, ``restitution`` and
  ``tangential_stiffness_ratio`` where the ensemble lists them, and every ``set`` key, and its test's
  measures: ``peak_friction_angle_deg``, ``residual_friction_angle_deg``,
  ``dilatancy_angle_deg``, ``critical_void_ratio``, ...), ``by_point`` (members that differ
  only in their seed: the mean and the standard error of the mean of each measure over the
  seeds), ``stages`` (per stage: groups run, batch steps, rebuild steps, wall time).
"""
from __future__ import annotations

import time

import numpy as np

from jaxdem.app.budget import check_time_step, default_ke_limit, energy_budget
from jaxdem.app.scenes import build_lab_scene, final_arrays
from jaxdem.engine.runner import RunInterrupted
from jaxdem.io.config.ensemble import members as ensemble_members
from jaxdem.lab.ensemble import EnsembleProtocol
from jaxdem.measure.criteria import fit_criteria

#: Measures of a member's test averaged over seeds in ``by_point``.
POINT_MEASURES = ("peak_friction_angle_deg", "residual_friction_angle_deg", "dilatancy_angle_deg",
                  "critical_void_ratio", "initial_void_ratio", "axial_strain_at_peak",
                  "mean_unbalanced_force_index", "max_unbalanced_force_index", "lateral_stress_min_ratio")

#: Per-member summary keys copied into ``members``.
MEMBER_KEYS = POINT_MEASURES + ("isotropic_stress_pa", "initial_coordination_number", "final_void_ratio",
                                "steps", "confinement_lost")


def by_point(entries: list[dict], value_keys: list[str]) -> list[dict]:
    """Members grouped by their values other than ``seed``: per group the values, the seeds, and
    for each measure its mean and standard error over the seeds (``*_se``: sample standard
    deviation / sqrt(n); None with one seed)."""
    groups: dict = {}
    for e in entries:
        key = tuple((k, e[k]) for k in value_keys if k != "seed")
        groups.setdefault(key, []).append(e)
    out = []
    for key, es in groups.items():
        point = dict(key)
        point["seeds"] = [e["seed"] for e in es]
        point["n"] = len(es)
        if any("confinement_lost" in e for e in es):
            point["confinement_lost_seeds"] = [e["seed"] for e in es if e.get("confinement_lost")]
        for m in POINT_MEASURES:
            x = np.asarray([e.get(m, np.nan) for e in es], float)
            x = x[np.isfinite(x)]
            point[m] = float(np.mean(x)) if x.size else None
            point[f"{m}_se"] = float(np.std(x, ddof=1) / np.sqrt(x.size)) if x.size > 1 else None
        out.append(point)
    return out


#: Measures of a member's stress path averaged over seeds in ``limit_points``.
LIMIT_MEASURES = ("mean_stress_pa", "s_ii_over_i1", "lode_angle_deg", "b", "deviatoric_strain", "friction_angle_deg")


def _mean_se(x):
    x = np.asarray(x, float)
    mean = np.mean(x, axis=0)
    se = np.std(x, axis=0, ddof=1) / np.sqrt(len(x)) if len(x) > 1 else None
    tolist = lambda a: a.tolist() if isinstance(a, np.ndarray) else (None if a is None else float(a))
    return tolist(mean), tolist(se)


def limit_points(entries: list[dict], value_keys: list[str]) -> dict:
    """The failure criterion of an ensemble of stress paths (paper Fig. 12): per point (the members that
    differ only in their seed) the seed mean and standard error of its limit point, and the fits of the
    Mohr–Coulomb, Lade–Duncan and CJS criteria to the seed-mean principal stresses."""
    groups: dict = {}
    for e in entries:
        if e.get("stress_path") is None:
            continue
        key = tuple((k, e[k]) for k in value_keys if k != "seed")
        groups.setdefault(key, []).append(e)
    points = []
    for key, es in groups.items():
        lps = [e["stress_path"]["limit_point"] for e in es]
        point = {**dict(key), "direction_deg": es[0]["stress_path"]["direction_deg"],
                 "path_b": es[0]["stress_path"]["b"], "seeds": [e["seed"] for e in es], "n": len(es)}
        for m in LIMIT_MEASURES:
            point[m], point[f"{m}_se"] = _mean_se([lp[m] for lp in lps])
        point["principal_stresses_pa"], point["principal_stresses_pa_se"] = _mean_se(
            [np.sort(lp["principal_stresses_pa"])[::-1] for lp in lps])
        for m in ("b_max_deviation", "b_max_deviation_smoothed", "mean_stress_max_deviation",
                  "mean_stress_max_deviation_smoothed", "mean_unbalanced_force_index",
                  "max_unbalanced_force_index", "residual_s_ii_over_i1"):
            point[m] = float(np.max([e["stress_path"][m] for e in es]) if m != "residual_s_ii_over_i1"
                             else np.mean([e["stress_path"][m] for e in es]))
        points.append(point)
    out = {"limit_points": points}
    if len(points) >= 2:
        fit = fit_criteria(np.array([p["principal_stresses_pa"] for p in points]))
        out["criterion_fit"] = fit
        out["criterion_fit_error"] = {name: f["rms_relative_error"] for name, f in fit.items()}
        out["criterion_fit_convention"] = ("least squares on the relative error of S_II/I_1 at each point's Lode "
                                           "angle, fitted to the seed-mean principal stresses; rms over the points")
    return out


def run_ensemble(cfg: dict, *, devices=None, checkpoint_path=None, resume=None):
    """Run the members of ``cfg["ensemble"]``; returns (history, final, trajectory, summary, extra).

    ``checkpoint_path``: where the running stage is checkpointed every ``run.checkpoint_every`` steps
    and on an interruption (None = nowhere); ``resume``: an ensemble checkpoint of this config to
    continue from (the result is bitwise that of the uninterrupted ensemble). An interruption raises
    :class:`jaxdem.engine.runner.RunInterrupted` after the checkpoint; no partial result is written.

    Under ``jax.distributed`` (several processes) each process runs a contiguous share of the
    members (``n_all * i // P`` to ``n_all * (i + 1) // P`` for process i of P) on its own devices;
    ``members`` lists that share (``member`` keeps the index in the whole ensemble)."""
    import jax
    started = time.perf_counter()
    members = ensemble_members(cfg)
    n_all = len(members)
    if jax.process_count() > 1:
        # several processes (jax.distributed): each runs a contiguous share of the members on its devices
        lo, hi = (n_all * jax.process_index()) // jax.process_count(), (n_all * (jax.process_index() + 1)) // \
            jax.process_count()
        members = members[lo:hi]
    scenes, ke_limits, crits = [], [], []
    for m in members:
        scene, crit, _ = check_time_step(m.cfg, build_lab_scene(m.cfg))
        scenes.append(scene)
        crits.append(crit)
        ke_limits.append(default_ke_limit(m.cfg, energy_budget(m.cfg, scene, 0)))
    snap = None
    if resume is not None:
        from jaxdem.io.checkpoint import check_resume_config, load_ensemble_checkpoint, read_ensemble_checkpoint
        data = read_ensemble_checkpoint(resume)
        check_resume_config(data["config"], cfg, resume)
        snap = load_ensemble_checkpoint(resume, scenes, data)
    on_checkpoint = None
    if checkpoint_path is not None:
        from jaxdem.io.checkpoint import save_ensemble_checkpoint
        from jaxdem.io.config import dump_toml
        text = dump_toml(cfg)
        on_checkpoint = lambda s: save_ensemble_checkpoint(checkpoint_path, s, text)  # noqa: E731
    ens = EnsembleProtocol([m.cfg for m in members], scenes, progress=cfg["run"]["progress"], ke_limit=ke_limits,
                           devices=devices, checkpoint_every=cfg["run"]["checkpoint_every"], on_checkpoint=on_checkpoint)
    try:
        ens.run_all(resume=snap)
    except RunInterrupted as err:
        if checkpoint_path is not None:
            err.checkpoint = str(checkpoint_path)
        raise
    varied = [k for k in ("restitution", "tangential_stiffness_ratio") if cfg["ensemble"].get(k) is not None]
    value_keys = (["friction", "rolling_friction", *varied, "rotation_blocked", "seed"]
                  + list((cfg["ensemble"].get("set") or {})))
    entries, rows, finals = [], [], []
    for m, proto in zip(members, ens.members):
        h = proto.history()
        s = proto.summary(h)
        entry = {"member": m.index, **{k: m.values.get(k) for k in value_keys}}
        entry.update({k: s.get(k) for k in MEMBER_KEYS if k in s})
        if "stress_path" in s:
            entry["stress_path"] = s["stress_path"]
        entry["stages_reached"] = all(i.get("reached", True) for i in s["stages"])
        entries.append(entry)
        rows.append({**h, "member": np.full(len(h["step"]), m.index, np.int32)})
        finals.append(final_arrays(proto.scene))
    history = {k: np.concatenate([r[k] for r in rows]) for k in rows[0]}
    final = {k: np.stack([f[k] for f in finals]) for k in finals[0]}
    wall = time.perf_counter() - started
    n = scenes[0].n
    member_steps = sum(p.steps for p in ens.members)
    # the stages' wall times add up every session of a resumed ensemble, as the members' steps do
    stages_wall = float(sum(s.get("wall_time_s", 0.0) for s in ens.stage_stats))
    summary = {
        "experiment": cfg["experiment"], "dim": cfg["dim"], "ensemble": True, "n_members": len(members),
        "n_members_all": n_all, "process": [jax.process_index(), jax.process_count()],
        "n_particles": n, "precision": cfg["precision"], "zip": bool(cfg["ensemble"].get("zip", False)),
        "members": entries, "by_point": by_point(entries, value_keys), "stages": ens.stage_stats,
        "steps": int(sum(s["batch_steps"] for s in ens.stage_stats)), "member_steps": int(member_steps),
        "critical_dt_s": min(crits), "wall_time_s": wall,
        # particle-steps of the members' own protocols per second of the batch's stages (all sessions)
        "particle_steps_per_s": n * member_steps / (stages_wall if stages_wall > 0 else wall),
        "complete": all(e["stages_reached"] for e in entries), "interrupted": False,
        "stages_wall_time_s": stages_wall,
    }
    if snap is not None:
        summary["resumed_in_stage"] = snap.stage
    if any("stress_path" in e for e in entries):
        summary.update(limit_points(entries, value_keys))
    extra = {"fabric": {f"member{p_i:04d}_rose_{k}_{part}": v[part] for p_i, proto in enumerate(ens.members)
                        for k, v in proto.roses.items() for part in ("edges", "density")}}
    return history, final, None, summary, extra
