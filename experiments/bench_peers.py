"""jaxdem against its peers (YADE, LIGGGHTS, LAMMPS) on one scene, in one run, on one machine.

The scene (configs/bench/periodic_3d.toml): N quartz spheres (d = 0.5 mm, G = 29 GPa, nu = 0.2,
rho = 2650 kg/m^3) on a periodic simple-cubic lattice, each overlapping its 6 neighbours by
0.1 % of d; Hertz normal contact with Mindlin tangential history, friction 0.5, no damping of any
kind, no gravity, dt = 0.25 x the Rayleigh time step. Every code gets the same positions, the same
small random translational velocities (--v0 m/s per component, zero net momentum; 0 = at rest),
the same dt, the same neighbor skin and the same number of steps per timed block, and runs on
--threads cores (jaxdem: XLA's thread pool; YADE: OpenMP, yade -jT; LIGGGHTS and LAMMPS: T MPI
processes). Only the stepping is timed: jaxdem's run time without compilation, YADE's O.run(n, True)
after a 10-step warm-up, the "Loop time" of LIGGGHTS and LAMMPS after a 10-step warm-up. The
short-running MPI codes run --mpi-blocks timed blocks (median reported). A peer whose binary is
absent gets a "not installed" row (apt-get install yade liggghts lammps on Debian/Ubuntu).

jaxdem runs twice: "jaxdem" with its default sphere-sphere pass (run.pair_kernel = "auto": the
fused CPU loop of jaxdem/engine/fused.py) and "jaxdem-xla" with the jax.numpy pass; the ratios of
the peers are those of the "jaxdem" row (the "jaxdem-xla" row's ratio is fused over xla). Both
take the scene as a user's explicit scene: renumbered along space inside the engine
(neighbors.order = "auto"); "jaxdem-input" runs it in the numbering it was given.

--numbering sets that numbering for every code: "generated" (the lattice row by row, the packing
along a Z-order curve), "shuffled" (a random permutation, --seed), "space" (a Z-order curve).
LIGGGHTS and LAMMPS sort their atoms in space themselves (atom_modify sort, on by default: every
1,000 steps).

Checks printed beside the speed: contacts per particle as each code counts them (lattice: 3, i.e.
6 neighbours) and the mean pressure over the Hertz value F/a^2, F = 4/3 E* sqrt(R*) delta^1.5.

    .venv/bin/python experiments/bench_peers.py                      # N = 8000, ~3 min on a quiet machine
    .venv/bin/python experiments/bench_peers.py --n 1000 --steps 200 --only jaxdem lammps
    .venv/bin/python experiments/bench_peers.py --scene random --rounds 3 --only jaxdem liggghts lammps
    .venv/bin/python experiments/bench_peers.py --numbering shuffled --rounds 3 \
        --only jaxdem jaxdem-input liggghts lammps

Writes experiments/results/peers.json and peers.png (with --only: peers_<codes>.*); generated
input files go to a temporary folder (--keep prints and keeps it).

Measure on a quiet machine: with other jobs on the cores, MPI ranks and OpenMP threads that
busy-wait for each other lose far more than XLA's thread pool, so the ratios grow with the load
(--polite makes the peers' idle waits yield, which narrows but does not remove that bias).
"""
from __future__ import annotations

import argparse
import datetime as _dt
import json
import math
import os
import platform
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
CONFIG = ROOT / "configs" / "bench" / "periodic_3d.toml"
RANDOM_CONFIG = ROOT / "configs" / "bench" / "random_3d.toml"

CODES = ("jaxdem", "jaxdem-xla", "jaxdem-input", "yade", "liggghts", "lammps")
#: run.pair_kernel of each jaxdem row: the default (the fused CPU pass) and the jax.numpy pass
JAXDEM_KERNELS = {"jaxdem": "auto", "jaxdem-xla": "xla", "jaxdem-input": "auto"}
#: neighbors.order of each jaxdem row: "auto" renumbers the given scene along space inside the engine
#: (what a [particles] table gets), "input" runs it in the numbering it was given
JAXDEM_ORDERS = {"jaxdem": "auto", "jaxdem-xla": "auto", "jaxdem-input": "input"}
#: --numbering: how the scene's particles are numbered when handed to every code
NUMBERINGS = ("generated", "shuffled", "space")
BINARIES = {"yade": ("yade", "yadedaily", "yade-double"), "liggghts": ("liggghts", "lmp_liggghts"),
            "lammps": ("lmp", "lmp_serial", "lmp_mpi", "lammps")}
DEBIAN_PACKAGE = {"yade": "yade", "liggghts": "liggghts", "lammps": "lammps"}
#: particle-steps/s the issue measured on a quiet machine of this type (for the plot only).
ISSUE_REFERENCE = {"yade": 1.4e6, "liggghts": 1.1e7, "lammps": 1.1e7}
MARK = "PEERS_RESULT "


# ----------------------------------------------------------------------------- scene
def _material(cfg) -> dict:
    from jaxdem.app.scenes import materials_from_config
    (name, mat), = materials_from_config(cfg).items()
    return {"young": mat.young_modulus, "shear": mat.shear_modulus, "poisson": mat.poisson_ratio,
            "density": mat.density, "friction": mat.friction, "restitution": mat.restitution, "material": name}


def _velocities(shape, v0: float, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    velocity = rng.normal(0.0, v0, shape) if v0 > 0 else np.zeros(shape)
    return velocity - velocity.mean(axis=0)


def lattice_scene(n: int, v0: float, seed: int) -> dict:
    """Lattice, velocities, dt and material of the lattice scene, from the jaxdem config."""
    import jaxdem
    from jaxdem.app.scenes import sample_arrays
    from jaxdem.physics.timestep import rayleigh_time_step
    cfg = jaxdem.load_config(CONFIG, [f"sample.n_particles={n}"])
    box, position, radius = sample_arrays(cfg)
    m = _material(cfg)
    d = 2.0 * float(radius[0])
    dt = cfg["run"]["dt_factor"] * rayleigh_time_step(radius, m["density"], m["shear"], m["poisson"])
    e_star = m["young"] / (2.0 * (1.0 - m["poisson"] ** 2))
    a = float(box[0, 0]) / round(len(radius) ** (1 / 3))
    delta = d - a
    f_hertz = 4.0 / 3.0 * e_star * math.sqrt(0.25 * d) * delta ** 1.5
    return {"name": "lattice", "n": len(radius), "box": [float(box[0, 0])] * 3, "position": position,
            "radius": radius, "velocity": _velocities(position.shape, v0, seed), "dt": float(dt),
            "diameter": d, "spacing": a, "overlap": delta, **m,
            "skin": cfg["neighbors"]["skin"] * d, "v0": v0, "seed": seed,
            "reference_contacts_per_particle": 3.0, "reference_pressure": f_hertz / a ** 2,
            "reference": "6 touching neighbours; Hertz pressure F/a^2, F = 4/3 E* sqrt(R*) delta^1.5",
            "description": "periodic simple-cubic lattice, overlap 0.1 % d"}


def random_packing_path(n: int) -> Path:
    """Where the dense random packing of n spheres is kept (8,000: the committed one)."""
    return HERE / "results" / ("peers_random_packing.npz" if n == 8000 else f"peers_random_packing_n{n}.npz")


def random_packing(n: int, path: Path) -> dict:
    """Positions, radii and cell of the dense random packing, from ``path`` or made by jaxdem
    (configs/bench/random_3d.toml: ~14 min for 8,000 spheres on 2 cores) and saved there."""
    if path.exists():
        data = dict(np.load(path))
        if len(data["radius"]) == n:
            return data
        print(f"{path} holds {len(data['radius'])} spheres, not {n}: making it again", flush=True)
    import h5py
    import jaxdem
    print(f"making the dense random packing of {n} spheres with {RANDOM_CONFIG.name} "
          "(~14 min for 8,000 spheres on 2 cores) ...", flush=True)
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "packing.h5"
        jaxdem.run(RANDOM_CONFIG, out, [f"sample.n_particles={n}", "run.progress=false"])
        with h5py.File(out) as f:
            data = {k: f[f"final/{k}"][...] for k in ("position", "radius", "cell")}
    cell = data["cell"]
    if np.any(np.abs(cell - np.diag(np.diag(cell))) > 0):
        raise RuntimeError("the packing's cell is not rectangular; the peers' inputs assume it is")
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, **data)
    return data


def random_scene(n: int, v0: float, seed: int, packing: Path) -> dict:
    """The dense random packing with the lattice scene's material, law, dt rule and skin."""
    import jaxdem
    from jaxdem.physics.timestep import rayleigh_time_step
    from jaxdem.space.order import spatial_order
    cfg = jaxdem.load_config(CONFIG, [])
    data = random_packing(n, packing)
    position, radius = np.asarray(data["position"], float), np.asarray(data["radius"], float)
    lengths = [float(x) for x in np.diag(data["cell"])]
    position = np.mod(position, lengths)
    # numbered along a Z-order curve of cells, as jaxdem numbers the samples it generates
    # (the packing file keeps its compaction's numbering); every code gets this numbering
    order = spatial_order(position, 2.0 * float(radius.max()), np.diag(lengths))
    position, radius = position[order], radius[order]
    m = _material(cfg)
    dt = cfg["run"]["dt_factor"] * rayleigh_time_step(radius, m["density"], m["shear"], m["poisson"])
    contacts, pressure = _jaxdem_initial_state(position, radius, lengths, cfg)
    sizes, counts = np.unique(np.round(2.0 * radius, 12), return_counts=True)
    return {"name": "random", "n": len(radius), "box": lengths, "position": position, "radius": radius,
            "velocity": _velocities(position.shape, v0, seed), "dt": float(dt),
            "diameter": float(2.0 * radius.max()), "diameters": {f"{d:.4g}": int(c) for d, c in zip(sizes, counts)},
            "void_ratio": float(np.prod(lengths) / np.sum(4.0 / 3.0 * np.pi * radius ** 3) - 1.0), **m,
            "skin": cfg["neighbors"]["skin"] * float(2.0 * radius.max()), "v0": v0, "seed": seed,
            "reference_contacts_per_particle": contacts / len(radius), "reference_pressure": pressure,
            "reference": "contacts and mean pressure of the packing at the start (jaxdem, before any step)",
            "description": f"dense random packing ({RANDOM_CONFIG.name}), 3 sizes"}


def _jaxdem_initial_state(position, radius, lengths, cfg) -> tuple[float, float]:
    """Contacts and mean pressure (Pa) of a packing before any step, from jaxdem's force pass."""
    import jax
    from jaxdem.app.scenes import scene_kwargs
    from jaxdem.engine import make_scene
    from jaxdem.engine.forces import evaluate
    from jaxdem.measure.contacts import love_stress
    scene = make_scene(position=position, radius=radius, species=np.zeros(len(radius), np.int32),
                       box_rows=np.diag(lengths), **scene_kwargs(cfg))
    c = jax.jit(lambda p, st: evaluate(scene.features, scene.space, p, st))(scene.params, scene.state)
    stress = np.asarray(love_stress(c.pairs, float(np.prod(lengths))))
    return float(np.sum(np.asarray(c.pairs.active))), abs(float(np.trace(stress))) / 3.0


def renumbered(s: dict, numbering: str, seed: int) -> dict:
    """The scene with its particles numbered by ``numbering`` (:data:`NUMBERINGS`)."""
    if numbering == "generated":
        return s
    if numbering == "shuffled":
        order = np.random.default_rng(1000 + seed).permutation(s["n"])
    else:
        from jaxdem.space.order import spatial_order
        order = spatial_order(s["position"], 2.0 * float(np.max(s["radius"])), np.diag(s["box"]))
    return dict(s, **{k: np.asarray(s[k])[order] for k in ("position", "radius", "velocity")})


# ----------------------------------------------------------------------------- jaxdem
def jaxdem_case(scene_file: str, steps: int, kernel: str = "auto", order: str = "auto") -> dict:
    """Run jaxdem on the scene in this process (called in a subprocess by the driver), as a
    ``[particles]`` scene: ``order`` is its ``neighbors.order``."""
    import jax
    import jaxdem
    from jaxdem.app.scenes import particle_order, scene_kwargs
    from jaxdem.engine import make_scene, run
    s = json.loads(Path(scene_file).read_text())
    cfg = jaxdem.load_config(CONFIG, [f"sample.n_particles={s['n']}", f"run.steps={steps}",
                                      f"run.pair_kernel={kernel}", f"neighbors.order={order}"])
    data = np.load(Path(scene_file).with_suffix(".npz"))
    n = len(data["radius"])
    scene = make_scene(position=data["position"], radius=data["radius"], species=np.zeros(n, np.int32),
                       velocity=data["velocity"], box_rows=np.diag(s["box"]),
                       order=particle_order(cfg, n, users=True), **scene_kwargs(cfg))
    out = run(scene, steps, record_every=steps, chunk_steps=steps, progress=False)
    h = out.history
    stress = np.asarray(h["stress"][-1])
    contacts = float(h["contacts"][-1])
    return {"steps": int(out.steps), "blocks_s": [out.run_time_s], "compile_s": out.compile_time_s,
            "contacts": contacts, "contacts_per_particle": contacts / n,
            "pressure": abs(float(np.trace(stress))) / 3.0,
            "mean_normal_force": float(h["mean_normal_force"][-1]), "dt": scene.info["dt"],
            "neighbor_rebuilds": int(out.scene.state.rebuilds), "processes": 1,
            "threads": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count(),
            "version": f"jaxdem {getattr(jaxdem, '__version__', '?')}, jax {jax.__version__}, "
                       f"{scene.dtype.__name__ if hasattr(scene.dtype, '__name__') else scene.dtype}, "
                       f"{'fused' if scene.features.fused_pairs else 'xla'} pair pass",
            "pair_kernel": "fused" if scene.features.fused_pairs else "xla",
            "engine_numbering": "input" if scene.order is None else "space",
            "device": str(jax.devices()[0])}


# ----------------------------------------------------------------------------- inputs
def g(x) -> str:
    """A float as LAMMPS reads it back exactly."""
    return repr(float(x))


def write_data_file(path: Path, s: dict, atom_line) -> None:
    """LAMMPS/LIGGGHTS data file: atom_style sphere/granular (id type diameter density x y z)."""
    L = s["box"]
    lines = [f"jaxdem bench_peers {s['name']}", "", f"{s['n']} atoms", "1 atom types", "",
             f"0 {g(L[0])} xlo xhi", f"0 {g(L[1])} ylo yhi", f"0 {g(L[2])} zlo zhi", "", "Atoms", ""]
    for i, (x, r) in enumerate(zip(s["position"], s["radius"]), 1):
        lines.append(atom_line(i, 2.0 * r, s["density"], x))
    lines += ["", "Velocities", ""]
    for i, v in enumerate(s["velocity"], 1):
        lines.append(f"{i} {g(v[0])} {g(v[1])} {g(v[2])} 0 0 0")
    path.write_text("\n".join(lines) + "\n")


def _atom_sphere(i, d, rho, x):
    return f"{i} 1 {g(d)} {g(rho)} {g(x[0])} {g(x[1])} {g(x[2])}"


def _tail(steps: int, blocks: int, stress_atom: str) -> str:
    """Warm-up, timed blocks, then a zero-step run that counts contacts and pressure."""
    return "\n".join([
        "thermo 1000000000", "thermo_style custom step atoms ke",
        "run 10",
        *[f"run {steps}" for _ in range(blocks)],
        # contact/atom counts touching neighbours; the pressure from the per-atom virial
        # (LIGGGHTS has no 'press' thermo keyword)
        "compute cc all contact/atom", "compute csum all reduce sum c_cc",
        f"compute sa all {stress_atom}", "compute ssum all reduce sum c_sa[1] c_sa[2] c_sa[3]",
        "thermo_style custom step atoms c_csum c_ssum[1] c_ssum[2] c_ssum[3] vol ke", "run 0",
        "variable zc equal c_csum", "variable pp equal -(c_ssum[1]+c_ssum[2]+c_ssum[3])/(3*vol)",
        'print "PEERSTAT contacts ${zc} pressure ${pp}"', ""])


def lammps_input(s: dict, steps: int, blocks: int) -> str:
    mu = s["friction"]
    return "\n".join([
        "# generated by experiments/bench_peers.py", "units si", "atom_style sphere", "boundary p p p",
        "newton off", "comm_modify vel yes", "read_data data.lattice",
        f"neighbor {g(s['skin'])} bin", "neigh_modify delay 0 every 1 check yes",
        # E, normal damping eta_n0 = 0, nu; Mindlin k_t = 8 G* a (NULL: from E, nu), tangential
        # damping 0, mu. mindlin/force keeps the elastic tangential force and increments it by
        # -k_t dxi (jaxdem's and YADE's scheme); 'mindlin' keeps the displacement instead.
        "pair_style granular",
        f"pair_coeff * * hertz/material {g(s['young'])} 0.0 {g(s['poisson'])} "
        f"tangential mindlin/force NULL 0.0 {g(mu)} damping viscoelastic",
        f"timestep {g(s['dt'])}", "fix integrate all nve/sphere", _tail(steps, blocks, "stress/atom NULL")])


def liggghts_input(s: dict, steps: int, blocks: int) -> str:
    return "\n".join([
        "# generated by experiments/bench_peers.py", "atom_style granular", "atom_modify map array",
        "boundary p p p", "newton off", "communicate single vel yes", "units si", "hard_particles yes",
        "read_data data.lattice",
        f"neighbor {g(s['skin'])} bin", "neigh_modify delay 0 every 1 check yes",
        f"fix m1 all property/global youngsModulus peratomtype {g(s['young'])}",
        f"fix m2 all property/global poissonsRatio peratomtype {g(s['poisson'])}",
        # restitution 1: the Hertz dashpot coefficient is ln(e) = 0, i.e. no damping
        "fix m3 all property/global coefficientRestitution peratomtypepair 1 1.0",
        f"fix m4 all property/global coefficientFriction peratomtypepair 1 {g(s['friction'])}",
        "pair_style gran model hertz tangential history", "pair_coeff * *",
        f"timestep {g(s['dt'])}", "fix integrate all nve/sphere", _tail(steps, blocks, "stress/atom")])


YADE_SCRIPT = r'''# generated by experiments/bench_peers.py
import json, math, time
import numpy as np
from yade import utils
P = json.load(open("scene.json"))
x = np.loadtxt("lattice.txt")
O.periodic = True
O.cell.setBox(*P["box"])
mat = O.materials.append(FrictMat(young=P["young"], poisson=P["poisson"], density=P["density"],
                                  frictionAngle=math.atan(P["friction"])))
bodies = []
for row in x:
    b = utils.sphere((row[0], row[1], row[2]), row[3], material=mat)
    b.state.vel = Vector3(row[4], row[5], row[6])
    bodies.append(b)
O.bodies.append(bodies)
O.engines = [
    ForceResetter(),
    # Bo1 enlarges each box by verletDist: pairs closer than 2 verletDist = skin are detected
    InsertionSortCollider([Bo1_Sphere_Aabb()], verletDist=0.5 * P["skin"]),
    InteractionLoop([Ig2_Sphere_Sphere_ScGeom()], [Ip2_FrictMat_FrictMat_MindlinPhys()],
                    [Law2_ScGeom_MindlinPhys_Mindlin()]),
    NewtonIntegrator(damping=0.0, gravity=(0, 0, 0)),
]
O.dt = P["dt"]
O.run(10, True)
blocks = []
for _ in range(P["blocks"]):
    t0 = time.perf_counter()
    O.run(P["steps"], True)
    blocks.append(time.perf_counter() - t0)
real = [i for i in O.interactions if i.isReal]
fn = [i.phys.normalForce.norm() for i in real]
st = utils.getStress()
out = {"blocks_s": blocks, "steps": P["steps"], "contacts": float(len(real)),
       "pressure": abs(st[0, 0] + st[1, 1] + st[2, 2]) / 3.0,
       "mean_normal_force": float(sum(fn) / max(len(fn), 1)),
       "threads": int(getattr(O, "numThreads", -1)), "version": "yade " + str(yade.config.version)}
print("PEERS_RESULT " + json.dumps(out), flush=True)
'''


# ----------------------------------------------------------------------------- runners
class TimedOut(Exception):
    """A code ran past --timeout; ``partial`` holds what its log had by then (or None)."""

    def __init__(self, timeout: float, partial: dict | None = None):
        super().__init__(f"timed out after {timeout:.0f} s")
        self.partial = partial


def _run(cmd: list[str], timeout: float, **kw) -> subprocess.CompletedProcess:
    """subprocess.run in its own session, so a timeout ends the whole group (mpirun and its ranks)."""
    import signal
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True, **kw)
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        for sig in (signal.SIGTERM, signal.SIGKILL):
            try:
                os.killpg(proc.pid, sig)
            except ProcessLookupError:
                break
            try:
                proc.communicate(timeout=10)
                break
            except subprocess.TimeoutExpired:
                continue
        raise
    return subprocess.CompletedProcess(cmd, proc.returncode, out, err)


def _pin(cmd: list[str], threads: int) -> list[str]:
    """Restrict to the first `threads` CPUs where the machine has more (same cores for every code)."""
    if (os.cpu_count() or 1) > threads and shutil.which("taskset"):
        return ["taskset", "-c", f"0-{threads - 1}", *cmd]
    return cmd


def _mpi_prefix(threads: int, polite: bool = False) -> tuple[list[str], int, str]:
    """mpirun prefix for `threads` processes, or none (serial, 1 process) when mpirun is absent."""
    if threads <= 1:
        return [], 1, "serial"
    mpirun = shutil.which("mpirun") or shutil.which("mpiexec")
    if not mpirun:
        return [], 1, "serial (no mpirun found)"
    ver = subprocess.run([mpirun, "--version"], capture_output=True, text=True).stdout
    extra = []
    if "Open MPI" in ver or "OpenRTE" in ver:
        extra = ["--bind-to", "none", "--oversubscribe"]
        if polite:
            extra += ["--mca", "mpi_yield_when_idle", "1"]
        if os.geteuid() == 0:
            extra.append("--allow-run-as-root")
    return [mpirun, "-np", str(threads), *extra], threads, (ver.splitlines() or ["mpirun"])[0].strip()


def _debian_version(code: str) -> str | None:
    if not shutil.which("dpkg-query"):
        return None
    p = subprocess.run(["dpkg-query", "-W", "-f=${Version}", DEBIAN_PACKAGE[code]], capture_output=True, text=True)
    return (p.stdout.strip() or None) if p.returncode == 0 else None


def _parse_lammps_log(text: str, steps: int, blocks: int) -> dict:
    loops = [(float(t), int(p), int(k)) for t, p, k in
             re.findall(r"Loop time of ([0-9.eE+-]+) on (\d+) procs for (\d+) steps", text)]
    timed = [t for t, _, k in loops if k == steps][-blocks:]
    if len(timed) != blocks:
        raise RuntimeError(f"found {len(timed)} timed loops of {steps} steps, expected {blocks}")
    m = re.search(r"PEERSTAT contacts ([0-9.eE+-]+) pressure ([0-9.eE+-]+)", text)
    builds = [int(b) for b in re.findall(r"Neighbor list builds\s*=\s*(\d+)", text)]
    head = text.strip().splitlines()[0] if text.strip() else ""
    return {"blocks_s": timed, "processes": loops[-1][1] if loops else None,
            "contact_atom_sum": float(m.group(1)) if m else None,
            "pressure": abs(float(m.group(2))) if m else None,
            "neighbor_rebuilds": sum(builds[1:1 + blocks]) if len(builds) > blocks else None,
            "version": head}


def run_mpi_code(code: str, exe: str, s: dict, steps: int, blocks: int, threads: int, work: Path,
                 timeout: float, polite: bool = False) -> dict:
    d = work / code
    d.mkdir()
    write_data_file(d / "data.lattice", s, _atom_sphere)
    script = (lammps_input if code == "lammps" else liggghts_input)(s, steps, blocks)
    (d / "in.bench").write_text(script)
    prefix, procs, mpi = _mpi_prefix(threads, polite)
    cmd = _pin([*prefix, exe, "-in", "in.bench", "-log", "log.bench"], threads)
    env = dict(os.environ, OMP_NUM_THREADS="1")
    try:
        p = _run(cmd, timeout, cwd=d, env=env)
    except subprocess.TimeoutExpired:
        # keep the timed blocks that finished (the log is written as the run goes)
        log = (d / "log.bench").read_text() if (d / "log.bench").exists() else ""
        loops = [float(x) for x in re.findall(rf"Loop time of ([0-9.eE+-]+) on \d+ procs for {steps} steps", log)]
        partial = {"blocks_s": loops, "steps": steps, "processes": procs, "threads": 1, "mpi": mpi,
                   "command": " ".join(cmd), "input": script, "version": log.strip().splitlines()[0] if log else ""}
        raise TimedOut(timeout, partial if loops else None)
    text = p.stdout + "\n" + p.stderr
    (d / "stdout.txt").write_text(text)
    if p.returncode != 0:
        err = [ln for ln in text.splitlines() if "ERROR" in ln] or text.strip().splitlines()[-3:]
        raise RuntimeError(f"exit {p.returncode}: {' | '.join(err[:3])}")
    r = _parse_lammps_log(text, steps, blocks)
    r["contacts"] = None if r["contact_atom_sum"] is None else r["contact_atom_sum"] / 2.0
    r["threads"] = 1
    r["mpi"] = mpi
    r["command"] = " ".join(cmd)
    r["steps"] = steps
    r["input"] = script
    return r


def run_yade(exe: str, s: dict, steps: int, blocks: int, threads: int, work: Path, timeout: float,
             polite: bool = False) -> dict:
    d = work / "yade"
    d.mkdir()
    keys = ("box", "young", "poisson", "density", "friction", "dt", "skin")
    (d / "scene.json").write_text(json.dumps({**{k: s[k] for k in keys}, "steps": steps, "blocks": blocks}))
    np.savetxt(d / "lattice.txt", np.column_stack([s["position"], s["radius"], s["velocity"]]), fmt="%.17g")
    (d / "bench.py").write_text(YADE_SCRIPT)
    cmd = _pin([exe, f"-j{threads}", "-n", "-x", "bench.py"], threads)
    env = dict(os.environ, OMP_NUM_THREADS=str(threads))
    if polite:
        env["OMP_WAIT_POLICY"] = "PASSIVE"
    env.pop("DISPLAY", None)
    try:
        p = _run(cmd, timeout, cwd=d, env=env)
    except subprocess.TimeoutExpired:
        raise TimedOut(timeout) from None
    text = p.stdout + "\n" + p.stderr
    (d / "stdout.txt").write_text(text)
    line = next((ln for ln in text.splitlines() if ln.startswith(MARK)), None)
    if p.returncode != 0 or line is None:
        raise RuntimeError(f"exit {p.returncode}: {' | '.join(text.strip().splitlines()[-3:])}")
    r = json.loads(line[len(MARK):])
    r["processes"] = 1
    r["command"] = " ".join(cmd)
    r["input"] = YADE_SCRIPT
    return r


def run_jaxdem(s: dict, steps: int, threads: int, work: Path, timeout: float, kernel: str = "auto",
               order: str = "auto") -> dict:
    d = work / f"jaxdem-{kernel}-{order}"
    d.mkdir()
    meta = {"n": s["n"], "box": s["box"]}
    (d / "scene.json").write_text(json.dumps(meta))
    np.savez(d / "scene.npz", position=s["position"], radius=s["radius"], velocity=s["velocity"])
    cmd = _pin([sys.executable, __file__, "--jaxdem-case", str(d / "scene.json"), str(steps), kernel, order],
               threads)
    try:
        p = _run(cmd, timeout)
    except subprocess.TimeoutExpired:
        raise TimedOut(timeout) from None
    if p.returncode != 0:
        raise RuntimeError(f"exit {p.returncode}: {' | '.join(p.stderr.strip().splitlines()[-3:])}")
    r = json.loads(p.stdout.strip().splitlines()[-1])
    if abs(r["dt"] - s["dt"]) > 1e-9 * s["dt"]:
        raise RuntimeError(f"jaxdem dt {r['dt']} differs from the peers' dt {s['dt']}")
    r["command"] = " ".join(cmd)
    return r


# ----------------------------------------------------------------------------- machine
def machine_info() -> dict:
    info = {"platform": platform.platform(), "python": platform.python_version(), "cpus": os.cpu_count()}
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, env=dict(os.environ, LC_ALL="C")).stdout
        for key in ("Model name", "CPU(s)", "Thread(s) per core", "Core(s) per socket", "Socket(s)",
                    "CPU max MHz", "L3 cache"):
            m = re.search(rf"^{re.escape(key)}:\s*(.+)$", out, re.M)
            if m:
                info[key.lower().replace("(s)", "s").replace(" ", "_")] = m.group(1).strip()
    except OSError:
        pass
    if "model_name" not in info:
        try:
            m = re.search(r"^model name\s*:\s*(.+)$", Path("/proc/cpuinfo").read_text(), re.M)
            if m:
                info["model_name"] = m.group(1).strip()
        except OSError:
            pass
    try:
        info["memory_gib"] = round(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30, 1)
    except (ValueError, OSError):
        pass
    return info


def git_state() -> str | None:
    """Commit of the jaxdem checkout, with '+dirty' when it has uncommitted changes."""
    from jaxdem.app.run import source_revision
    rev = source_revision()
    return None if rev["commit"] is None else rev["commit"] + ("+dirty" if rev["dirty"] else "")


def loadavg() -> list[float] | None:
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return None


# ----------------------------------------------------------------------------- output
def plot(rows: list[dict], meta: dict, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(6.4, 4.4))
    xs = np.arange(len(rows))
    vals = [r.get("particle_steps_per_s") or np.nan for r in rows]
    colour = {"jaxdem": "tab:red", "jaxdem-xla": "tab:orange", "jaxdem-input": "tab:pink"}
    ax.bar(xs, vals, width=0.6, color=[colour.get(r["code"], "tab:blue") for r in rows])
    lattice = meta["scene"].get("name", "lattice") == "lattice"  # the issue's numbers are for the lattice
    ref = [ISSUE_REFERENCE.get(r["code"], np.nan) if lattice else np.nan for r in rows]
    ax.set_yscale("log")
    finite = [v for v in vals + ref if np.isfinite(v)]
    lo, hi = (min(finite) / 5, max(finite) * 8) if finite else (1e4, 1e8)
    ax.set_ylim(lo, hi)
    if any(np.isfinite(ref)):
        ax.plot(xs, ref, "k_", markersize=30, mew=1.5, label="issue's numbers (quiet machine)")
        ax.legend(loc="upper left", fontsize=8)
    for x, r, v, top in zip(xs, rows, vals, ref):
        if np.isfinite(v):
            y = max(v, top) if np.isfinite(top) else v   # the label sits above the bar and the reference mark
            label = f"{v:.2g}"
            if r.get("jaxdem_over_peer"):
                label += f"\njaxdem/{r['code']}\n= {r['jaxdem_over_peer']:.2g}"
            ax.text(x, y * 1.15, label, ha="center", va="bottom", fontsize=8)
        else:
            ax.text(x, lo * 1.3, r["status"][:40], ha="center", va="bottom", fontsize=8, rotation=90)
    ticks = []
    for r in rows:
        layout = f"{r['processes']} x {r['threads']}" if r.get("processes") and r.get("threads") else ""
        ticks.append(f"{r['code']}\n{layout}")
    ax.set_xticks(xs, ticks)
    ax.set_ylabel("particle-steps per second")
    ax.set_xlabel("code (processes x threads)", fontsize=8)
    m = meta["machine"]
    loads = [r["load_before"][0] for r in rows if r.get("load_before")]
    what = ("lattice" if lattice else "dense random packing") + (
        f", numbered {meta['numbering']}" if meta.get("numbering", "generated") != "generated" else "")
    ax.set_title(f"N = {meta['scene']['n']} periodic Hertz-Mindlin {what}, {meta['threads']} cores, "
                 f"{meta['date'][:10]}\n{m.get('model_name', '?')}, load average "
                 f"{min(loads) if loads else '?'}-{max(loads) if loads else '?'}", fontsize=9)
    ax.grid(alpha=0.3, which="both", axis="y")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scene", choices=("lattice", "random"), default="lattice",
                    help="lattice: simple-cubic lattice (configs/bench/periodic_3d.toml); random: the dense random "
                         "packing of configs/bench/random_3d.toml, read from experiments/results/"
                         "peers_random_packing.npz (N = 8000; other N: peers_random_packing_nN.npz), made and "
                         "saved there when absent")
    ap.add_argument("--n", type=int, default=8000, help="particles (lattice: rounded to k^3)")
    ap.add_argument("--steps", type=int, default=4000, help="steps per timed block, the same for every code")
    ap.add_argument("--mpi-blocks", type=int, default=7,
                    help="timed blocks for LIGGGHTS and LAMMPS (jaxdem and YADE: 1); the median is reported")
    ap.add_argument("--threads", type=int, default=2, help="threads (jaxdem, YADE) / MPI processes per code")
    ap.add_argument("--only", nargs="+", choices=CODES, help="run only these codes (in the given order)")
    ap.add_argument("--v0", type=float, default=0.01,
                    help="std of the random initial velocity components (m/s); 0 = at rest")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--polite", action="store_true",
                    help="idle waits yield the CPU (YADE: OMP_WAIT_POLICY=PASSIVE; Open MPI: mpi_yield_when_idle 1): "
                         "fairer on a loaded machine; default: each code's own defaults (busy waiting)")
    ap.add_argument("--rounds", type=int, default=1,
                    help="run every code this many times in rotation and report the median rate of each "
                         "(and each round's ratio): on a machine whose speed drifts, a fairer comparison")
    ap.add_argument("--timeout", type=float, default=900.0, help="seconds per code")
    ap.add_argument("--out", help="output stem (default experiments/results/peers[_CODES])")
    ap.add_argument("--keep", action="store_true", help="keep the generated inputs and logs")
    ap.add_argument("--numbering", choices=NUMBERINGS, default="generated",
                    help="how the scene's particles are numbered when handed to every code (see above)")
    ap.add_argument("--jaxdem-case", nargs=4, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.jaxdem_case:
        print(json.dumps(jaxdem_case(a.jaxdem_case[0], int(a.jaxdem_case[1]), a.jaxdem_case[2], a.jaxdem_case[3])))
        return 0

    codes = list(a.only) if a.only else list(CODES)
    stem = "peers" if a.scene == "lattice" else "peers_random"
    if a.numbering != "generated":
        stem += "_" + a.numbering
    out = Path(a.out) if a.out else HERE / "results" / (stem if not a.only else stem + "_" + "_".join(codes))
    s = lattice_scene(a.n, a.v0, a.seed) if a.scene == "lattice" else random_scene(a.n, a.v0, a.seed, random_packing_path(a.n))
    s = renumbered(s, a.numbering, a.seed)
    work = Path(tempfile.mkdtemp(prefix="jaxdem_bench_peers_"))
    meta = {"date": _dt.datetime.now().astimezone().isoformat(timespec="seconds"), "machine": machine_info(),
            "jaxdem_git": git_state(),
            "threads": a.threads, "steps_per_block": a.steps, "mpi_blocks": a.mpi_blocks, "polite": a.polite,
            "rounds": a.rounds,
            "scene": {k: v for k, v in s.items() if k not in ("position", "radius", "velocity")},
            "numbering": a.numbering,
            "description": s["description"] + ", Hertz + Mindlin tangential history, "
                           "mu 0.5, no damping, no gravity, dt = 0.25 Rayleigh; random initial velocities "
                           "(v0 per component, zero mean), no initial spin; only the stepping is timed",
            "issue_reference_particle_steps_per_s": ISSUE_REFERENCE, "work_dir": str(work) if a.keep else None}
    print(f"scene {s['name']}: N = {s['n']}, dt = {s['dt']:.4g} s, {a.steps} steps/block, {a.threads} threads/processes, "
          f"v0 = {a.v0} m/s, machine: {meta['machine'].get('model_name', '?')} ({os.cpu_count()} CPUs)",
          flush=True)

    rounds = []
    for rnd in range(a.rounds):
        if a.rounds > 1:
            print(f"round {rnd + 1} of {a.rounds}", flush=True)
        wk = work if a.rounds == 1 else work / f"round_{rnd + 1}"   # each round's own inputs and logs
        wk.mkdir(exist_ok=True)
        rounds.append([_measure(code, s, a, wk) for code in codes])
    rows = rounds[0] if a.rounds == 1 else _combine_rounds(rounds)

    jax_rate = next((r["particle_steps_per_s"] for r in rows if r["code"] == "jaxdem" and r["status"] == "ok"), None)
    for r in rows:
        if r["code"] != "jaxdem" and r["status"] == "ok" and jax_rate:
            r["jaxdem_over_peer"] = jax_rate / r["particle_steps_per_s"]
    if a.rounds > 1:   # the ratio of each round, the codes measured minutes apart at most
        for r in rows:
            if r["code"] != "jaxdem" and r["status"] == "ok":
                per = [rj["particle_steps_per_s"] / rp["particle_steps_per_s"]
                       for rj, rp in ((next(x for x in rd if x["code"] == "jaxdem"),
                                       next(x for x in rd if x["code"] == r["code"])) for rd in rounds)
                       if rj.get("status") == "ok" and rp.get("status") == "ok"]
                r["jaxdem_over_peer_rounds"] = per

    return _report(rows, s, a, meta, out, work)


def _measure(code: str, s: dict, a, work: Path) -> dict:
    """One timed run of one code on the scene: its row of the table."""
    row = {"code": code, "load_before": loadavg()}
    t0 = time.perf_counter()
    try:
        if code in JAXDEM_KERNELS:
            r = run_jaxdem(s, a.steps, a.threads, work, a.timeout, JAXDEM_KERNELS[code], JAXDEM_ORDERS[code])
        else:
            exe = next((shutil.which(b) for b in BINARIES[code] if shutil.which(b)), None)
            if exe is None:
                row.update(status="not installed", load_after=loadavg())
                print(f"{code:>9}: not installed (apt-get install {DEBIAN_PACKAGE[code]})", flush=True)
                return row
            row["binary"] = exe
            row["debian_package"] = _debian_version(code)
            if code == "yade":
                r = run_yade(exe, s, a.steps, 1, a.threads, work, a.timeout, a.polite)
            else:
                r = run_mpi_code(code, exe, s, a.steps, a.mpi_blocks, a.threads, work, a.timeout, a.polite)
        row.update(r)
        t = statistics.median(r["blocks_s"])
        row.update(status="ok", timed_s=t, particle_steps_per_s=s["n"] * r["steps"] / t,
                   contacts_per_particle=(r["contacts"] / s["n"]) if r.get("contacts") is not None else None,
                   pressure_over_reference=(r["pressure"] / s["reference_pressure"]) if r.get("pressure") else None)
    except TimedOut as exc:
        if exc.partial:  # the timed blocks that finished still measure the rate
            r = exc.partial
            row.update(r)
            t = statistics.median(r["blocks_s"])
            row.update(status="ok", timed_s=t, particle_steps_per_s=s["n"] * r["steps"] / t,
                       note=f"{exc}: {len(r['blocks_s'])} of {a.mpi_blocks} timed blocks finished; "
                            f"no contact count")
        else:
            row.update(status=str(exc))
    except Exception as exc:  # noqa: BLE001 - a failed peer must not stop the others
        row.update(status=f"failed: {exc}"[:400])
    row["wall_s"] = time.perf_counter() - t0
    row["load_after"] = loadavg()
    if row["status"] == "ok":
        print(f"{code:>9}: {row['particle_steps_per_s']:.3g} particle-steps/s "
              f"({row['timed_s']:.1f} s timed, {row['wall_s']:.0f} s wall)", flush=True)
    else:
        print(f"{code:>9}: {row['status']}", flush=True)
    return row


def _combine_rounds(rounds: list) -> list:
    """Per code, the round with the median rate (its counts and versions), with every round's rate."""
    rows = []
    for k, first in enumerate(rounds[0]):
        runs = [rd[k] for rd in rounds]
        ok = [r for r in runs if r.get("status") == "ok"]
        if not ok:
            rows.append(first)
            continue
        ok.sort(key=lambda r: r["particle_steps_per_s"])
        row = dict(ok[(len(ok) - 1) // 2])
        row["particle_steps_per_s"] = statistics.median(r["particle_steps_per_s"] for r in ok)
        row["rounds_particle_steps_per_s"] = [r["particle_steps_per_s"] if r.get("status") == "ok" else None
                                              for r in runs]
        row["load_before"] = runs[0].get("load_before")
        row["load_after"] = runs[-1].get("load_after")
        rows.append(row)
    return rows


def _report(rows: list, s: dict, a, meta: dict, out: Path, work: Path) -> int:
    """The table on stdout, the JSON and the figure."""
    print()
    hdr = (f"{'code':>9} {'procs':>5} {'thr':>3} {'steps':>11} {'timed s':>8} {'part-steps/s':>12} {'jaxdem/peer':>11} "
           f"{'contacts/p':>10} {'p/p_ref':>9} {'load before -> after':>22}  version")
    print(hdr)
    for r in rows:
        la = lambda x: "?" if not x else f"{x[0]:.2f}"
        load = f"{la(r.get('load_before'))} -> {la(r.get('load_after'))}"
        if r["status"] != "ok":
            print(f"{r['code']:>9} {'':>5} {'':>3} {'':>11} {'':>8} {r['status'][:40]:<36} {load:>22}")
            continue
        nb = len(r["blocks_s"])
        steps = f"{nb}x{r['steps']}" if nb > 1 else str(r["steps"])
        ratio = f"{r['jaxdem_over_peer']:.3g}" if r.get("jaxdem_over_peer") else "-"
        cpp = f"{r['contacts_per_particle']:.3f}" if r.get("contacts_per_particle") is not None else "?"
        ph = f"{r['pressure_over_reference']:.4f}" if r.get("pressure_over_reference") else "?"
        ver = r.get("version", "")
        if r.get("debian_package"):
            ver += f" (deb {r['debian_package']})"
        print(f"{r['code']:>9} {r.get('processes') or '?':>5} {r.get('threads') or '?':>3} {steps:>11} {r['timed_s']:>8.2f} "
              f"{r['particle_steps_per_s']:>12.3g} {ratio:>11} {cpp:>10} {ph:>9} {load:>22}  {ver}")
    if a.rounds > 1:
        print(f"rates: median of {a.rounds} rounds (each round runs every code once, in order); jaxdem/peer "
              f"of each round:")
        for r in rows:
            if r.get("jaxdem_over_peer_rounds"):
                per = r["jaxdem_over_peer_rounds"]
                print(f"  {r['code']:>9}: " + ", ".join(f"{x:.3g}" for x in per)
                      + f"  (median {statistics.median(per):.3g}, range {min(per):.3g}-{max(per):.3g})")
    print(f"(contacts/p: contact pairs per particle at the end, {s['reference_contacts_per_particle']:.3f} at the "
          f"start; p/p_ref: mean pressure at the end over the reference {s['reference_pressure']:.6g} Pa "
          f"({s['reference']}); procs: MPI ranks, thr: threads per rank)")

    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps({"meta": meta, "rows": rows}, indent=1, default=float))
    try:
        plot(rows, meta, out.with_suffix(".png"))
    except Exception as exc:  # noqa: BLE001 - the JSON is the result; the picture is a convenience
        print(f"plot failed: {exc}")
    print(f"wrote {out.with_suffix('.json')} and {out.with_suffix('.png')}")
    if a.keep:
        print(f"inputs and logs kept in {work}")
    else:
        shutil.rmtree(work, ignore_errors=True)
    failed = [r["code"] for r in rows if r["status"] not in ("ok", "not installed")]
    return 1 if failed else 0


if __name__ == "__main__":
    import importlib
    importlib.import_module("jaxdem")  # first: it sets XLA_FLAGS before jax starts its backend
    import jax
    jax.config.update("jax_enable_x64", True)  # float64 scenes: 64-bit JAX is this program's choice
    sys.exit(main())
