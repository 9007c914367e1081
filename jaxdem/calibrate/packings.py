"""The response of a lab test to trial parameters, over M packings prepared once.

:class:`PreparedPackings` runs the preparation stages (every stage before ``split``, the stage
that switches to the shearing values) once per seed, as one batched ensemble, and keeps the
prepared protocols. :meth:`PreparedPackings.evaluate` forks every packing for every trial point
(:meth:`~jaxdem.lab.protocol.Protocol.fork`: the config at that point, the state and the
bookkeeping of the preparation) and runs the rest of the protocol as one batched ensemble
(:class:`~jaxdem.lab.ensemble.EnsembleProtocol`), so that all trial points see the same
packings (common random numbers) and each member follows its protocol exactly as
``jaxdem run`` would on that config.
"""
from __future__ import annotations

import time

import numpy as np

from jaxdem.calibrate.objective import MEASURES, measures, peak_bias
from jaxdem.lab.ensemble import EnsembleProtocol


class PreparedPackings:
    """M packings prepared once, evaluated at trial parameters.

    Args:
        cfg_at: ``cfg_at(seed, values) -> config`` of the test at ``values`` (parameter name →
            value); configs of one seed agree on every stage before ``split``.
        scene_of: ``scene_of(cfg) -> (scene, ke_limit)``, the generated sample and its
            kinetic-energy limit.
        seeds: the packings' seeds.
        parameters: the parameter names, in the order of a trial point's entries.
        initial: the values the preparation configs are taken at (they do not act before ``split``).
        split: index of the first stage the parameters act on.
        temperature, residual_fraction: of the measures (:mod:`jaxdem.calibrate.objective`).
    """

    def __init__(self, cfg_at, scene_of, seeds, parameters, initial, split: int, *, temperature: float,
                 residual_fraction: float, progress: bool = True, devices=None):
        self.cfg_at, self.seeds, self.parameters = cfg_at, list(seeds), list(parameters)
        self.split, self.temperature, self.residual_fraction = split, temperature, residual_fraction
        self.progress, self.devices = progress, devices
        started = time.perf_counter()
        cfgs = [cfg_at(s, dict(zip(parameters, initial))) for s in self.seeds]
        built = [scene_of(c) for c in cfgs]
        self.prepared = EnsembleProtocol(cfgs, [b[0] for b in built], progress=progress,
                                         ke_limit=[b[1] for b in built], devices=devices)
        self.prepared.run_stages(0, split)
        self.preparation_s = time.perf_counter() - started
        self.evaluations: list[dict] = []
        self.n_measures = len(MEASURES)

    @property
    def n_packings(self) -> int:
        return len(self.seeds)

    def forward_equivalents(self, points: int) -> float:
        """Cost of ``points`` trial points: one forward run of the ensemble each."""
        return float(points)

    def members(self, thetas):
        """Forked protocols, trial point after trial point, packing after packing."""
        out = []
        for theta in np.atleast_2d(np.asarray(thetas, float)):
            values = dict(zip(self.parameters, map(float, theta)))
            for seed, proto in zip(self.seeds, self.prepared.members):
                out.append(proto.fork(self.cfg_at(seed, values)))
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
        """Measures (:data:`~jaxdem.calibrate.objective.MEASURES`) of every trial point on every
        packing: an array (K, M, n)."""
        thetas = np.atleast_2d(np.asarray(thetas, float))
        started = time.perf_counter()
        done = self.run(thetas)
        k, m = len(thetas), self.n_packings
        out = np.empty((k, m, self.n_measures))
        bias, steps, reached = np.empty((k, m)), 0, True
        for j, proto in enumerate(done):
            strain, phi = self.shear_curve(proto)
            ms = measures(strain, phi, temperature=self.temperature, residual_fraction=self.residual_fraction)
            out[j // m, j % m] = [float(ms[name]) for name in MEASURES]
            bias[j // m, j % m] = float(peak_bias(phi, self.temperature))
            steps += proto.steps
            reached &= all(i.get("reached", True) for i in proto.stage_info)
        self.evaluations.append({"thetas": thetas.tolist(), "wall_time_s": time.perf_counter() - started,
                                 "members": len(done), "peak_bias_deg_mean": float(bias.mean()),
                                 "peak_bias_deg_min": float(bias.min()), "stages_reached": bool(reached)})
        return out
