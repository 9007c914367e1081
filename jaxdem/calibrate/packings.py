"""The response of a lab test to trial parameters, over M packings prepared once.

:class:`PreparedPackings` runs the preparation stages (every stage before ``split``, the stage
that switches to the shearing values) once per seed, as one batched ensemble, and keeps the
prepared protocols. :meth:`PreparedPackings.evaluate` forks every packing for every trial point
(:meth:`~jaxdem.lab.protocol.Protocol.fork`: the config at that point, the state and the
bookkeeping of the preparation) and runs the rest of the protocol as one batched ensemble
(:class:`~jaxdem.lab.ensemble.EnsembleProtocol`), so that all trial points see the same
packings (common random numbers) and each member follows its protocol exactly as
``jaxdem run`` would on that config.

A calibration may match several lab tests at once (a dense and a loose sample, several
confining stresses): every test has packings of its own (the same seeds, its own preparation)
and all of them run in the same batch. The measures of a test other than the first are named
``NAME.peak_friction_angle_deg`` … (:attr:`PreparedPackings.measure_names`).
"""
from __future__ import annotations

import time
from dataclasses import replace

import numpy as np

from jaxdem.calibrate.objective import MEASURES, measures, peak_bias
from jaxdem.calibrate.pathwise import run_blocks
from jaxdem.lab import report
from jaxdem.lab.ensemble import EnsembleProtocol
from jaxdem.lab.protocol import with_contact_parameter


class PreparedPackings:
    """M packings prepared once, evaluated at trial parameters.

    Args:
        cfg_at: ``cfg_at(test, seed, values) -> config`` of test number ``test`` at ``values``
            (parameter name → value); configs of one test and seed agree on every stage before
            ``split``.
        scene_of: ``scene_of(cfg) -> (scene, ke_limit)``, the generated sample and its
            kinetic-energy limit.
        seeds: the packings' seeds.
        parameters: the parameter names, in the order of a trial point's entries.
        initial: the values the preparation configs are taken at (they do not act before ``split``).
        split: index of the first stage the parameters act on.
        temperature, residual_fraction: of the measures (:mod:`jaxdem.calibrate.objective`).
        tests: the tests' names, the first None (the config's own test): one packing per test and seed.
    """

    def __init__(self, cfg_at, scene_of, seeds, parameters, initial, split: int, *, temperature: float,
                 residual_fraction: float, progress: bool = True, devices=None, tests=(None,)):
        self.cfg_at, self.seeds, self.parameters = cfg_at, list(seeds), list(parameters)
        self.split, self.temperature, self.residual_fraction = split, temperature, residual_fraction
        self.progress, self.devices, self.tests = progress, devices, list(tests)
        self.keys = [(t, s) for t in range(len(self.tests)) for s in self.seeds]   # test-major, as the members
        self.measure_names = [m if name is None else f"{name}.{m}" for name in self.tests for m in MEASURES]
        started = time.perf_counter()
        cfgs = [cfg_at(t, s, dict(zip(parameters, initial))) for t, s in self.keys]
        built = [scene_of(c) for c in cfgs]
        self.prepared = EnsembleProtocol(cfgs, [b[0] for b in built], progress=progress,
                                         ke_limit=[b[1] for b in built], devices=devices)
        self.prepared.run_stages(0, split)
        self.preparation_s = time.perf_counter() - started
        self.evaluations: list[dict] = []
        self.n_measures = len(self.measure_names)

    @property
    def n_packings(self) -> int:
        """Packings per test (the measures of one seed's packings of every test form one row)."""
        return len(self.seeds)

    def forward_equivalents(self, points: int) -> float:
        """Cost of ``points`` trial points: one forward run of the ensemble each."""
        return float(points)

    def members(self, thetas):
        """Forked protocols, trial point after trial point, test after test, packing after packing."""
        out = []
        for theta in np.atleast_2d(np.asarray(thetas, float)):
            values = dict(zip(self.parameters, map(float, theta)))
            for (test, seed), proto in zip(self.keys, self.prepared.members):
                out.append(proto.fork(self.cfg_at(test, seed, values)))
        return out

    def run(self, thetas) -> list:
        """The finished member protocols of every trial point on every packing."""
        protos = self.members(thetas)
        ens = EnsembleProtocol.of(protos, progress=self.progress, ke_limit=[p.ke_limit for p in protos],
                                  devices=self.devices)
        ens.run_stages(self.split)
        return ens.members

    def shear_curve(self, proto):
        """Axial strain and mobilised friction angle of a member's (first) shear stage."""
        h = proto.history()
        k = next(i["index"] for i in proto.stage_info if i["kind"] == "shear")
        axis = proto.cfg["stages"][k]["axis"]
        rows = h["stage"] == k
        return h["strain"][rows][:, axis, axis], h["mobilised_friction_angle_deg"][rows]

    def evaluate(self, thetas) -> np.ndarray:
        """Measures (:attr:`measure_names`: :data:`~jaxdem.calibrate.objective.MEASURES` of every
        test) of every trial point on every packing: an array (K, M, n), row m the m-th seed's
        packings."""
        thetas = np.atleast_2d(np.asarray(thetas, float))
        started = time.perf_counter()
        done = self.run(thetas)
        k, m, per = len(thetas), self.n_packings, len(MEASURES)
        out = np.empty((k, m, self.n_measures))
        bias, reached = np.empty((k, len(self.keys))), True
        for j, proto in enumerate(done):
            point, r = divmod(j, len(self.keys))
            test, row = divmod(r, m)                 # the keys are test-major
            strain, phi = self.shear_curve(proto)
            ms = measures(strain, phi, temperature=self.temperature, residual_fraction=self.residual_fraction)
            out[point, row, test * per:(test + 1) * per] = [float(ms[name]) for name in MEASURES]
            bias[point, r] = float(peak_bias(phi, self.temperature))
            reached &= all(i.get("reached", True) for i in proto.stage_info)
        self.evaluations.append({"thetas": thetas.tolist(), "wall_time_s": time.perf_counter() - started,
                                 "members": len(done), "peak_bias_deg_mean": float(bias.mean()),
                                 "peak_bias_deg_min": float(bias.min()), "stages_reached": bool(reached)})
        return out

    # ----------------------------------------------------------------- pathwise (forward mode)
    def jvp_equivalents(self, d: int) -> float:
        """Cost of d calls of :meth:`jvp`, in forward runs of the ensemble, as the last call measured:
        its forward run (1) plus the wall time of its JVP scans over that of its forward shear."""
        last = next(e for e in reversed(self.evaluations) if e.get("pathwise"))
        return d * (1.0 + last["jvp_s"] / last["forward_shear_s"])

    def jvp(self, theta, direction, *, alpha: float = 0.5):
        """Each packing's measures at ``theta`` and their truncated forward-mode derivative along
        ``direction``: arrays (M, n) and (M, n).

        The stages before the shear (the equilibration at θ) run batched and are not
        differentiated: with the state's tangent scaled by ``alpha`` at every record of the shear
        (every ``record_every`` steps), what happened more than a few hundred steps before the
        peak weighs α^(steps/record_every), far below the round-off of the rest. The shear runs
        batched once (its records give each packing's step count), then from the same start as
        one ``lax.scan`` per packing (:func:`~jaxdem.calibrate.pathwise.run_blocks`) under
        ``jax.jvp``, θ traced in the pair tables; the scan's primal is the batched shear's
        measures to round-off (the sums of one member alone are ordered as in the batch)."""
        import jax
        import jax.numpy as jnp

        from jaxdem.engine.ensemble import Batch
        from jaxdem.engine.forces import evaluate
        from jaxdem.engine.step import cell_stress
        from jaxdem.measure.conventions import mobilised_friction_angle_deg

        if len(self.tests) > 1:
            raise ValueError("the pathwise derivative differentiates one test: use crn_differences or "
                             "antithetic_smoothing with several tests")
        started = time.perf_counter()
        theta = np.asarray(theta, float)
        protos = self.members(theta[None])
        stages = protos[0].cfg["stages"]
        shear = next(k for k in range(self.split, len(stages)) if stages[k]["kind"] == "shear")
        ens = EnsembleProtocol.of(protos, progress=self.progress, ke_limit=[p.ke_limit for p in protos],
                                  devices=self.devices)
        ens.run_stages(self.split, shear)
        starts = [m.fork(m.cfg) for m in ens.members]
        t_shear = time.perf_counter()
        ens.run_stages(shear, shear + 1)            # the numeric shear: each packing's records
        t_shear = time.perf_counter() - t_shear
        st = stages[shear]
        every, axis = st["record_every"], st["axis"]
        for p in starts:
            p.begin_stage(shear, st)
        batch = Batch.of([p.scene for p in starts])
        scene0 = batch.scene
        step, features, space = scene0.step_fn(), scene0.features, scene0.space
        names = list(self.parameters)

        def record(params, state):
            c = evaluate(features, space, params, state, virial=True)
            return cell_stress(features, params, state, c), state.box.T

        def response(th, params, state, box0, n_records):
            sc = replace(scene0, params=params)
            for i, name in enumerate(names):
                sc = with_contact_parameter(sc, name, th[i])
            _, (stress, boxes) = run_blocks(step, sc.params, state, n_records, every, alpha, record)
            strain = report.stage_strains(boxes, box0, xp=jnp)[:, axis, axis]
            ms = measures(strain, mobilised_friction_angle_deg(stress), temperature=self.temperature,
                          residual_fraction=self.residual_fraction)
            return jnp.stack([ms[name] for name in MEASURES])

        tangent_of = jax.jit(lambda th, d, params, state, box0, n: jax.jvp(
            lambda t: response(t, params, state, box0, n), (th,), (d,)), static_argnums=5)
        values, tangents, primal_gap = [], [], []
        t_jvp = time.perf_counter()
        for k, (start, done) in enumerate(zip(starts, ens.members)):
            n_records = done.stage_info[-1]["steps"] // every
            member = batch.member(k)
            v, t = tangent_of(jnp.asarray(theta), jnp.asarray(direction, float), member.params, member.state,
                              jnp.asarray(start.stage_box0[shear]), n_records)
            strain, phi = self.shear_curve(done)
            ms = measures(strain, phi, temperature=self.temperature, residual_fraction=self.residual_fraction)
            primal_gap.append(float(np.max(np.abs(np.asarray(v) - np.array([float(ms[m]) for m in MEASURES])))))
            values.append(np.asarray(v))
            tangents.append(np.asarray(t))
        t_jvp = time.perf_counter() - t_jvp
        self.evaluations.append({"thetas": [theta.tolist()], "pathwise": True, "alpha": alpha,
                                 "forward_shear_s": t_shear, "jvp_s": t_jvp,
                                 "primal_gap_deg_max": max(primal_gap), "members": len(starts),
                                 "wall_time_s": time.perf_counter() - started})
        return np.stack(values), np.stack(tangents)
