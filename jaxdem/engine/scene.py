"""A scene: static features, space, neighbor list, traced parameters and initial state.

``make_scene`` is the single constructor; config files, generated samples and
Python users all end up here with plain arrays in SI units.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import jax
import jax.numpy as jnp
import numpy as np

from jaxdem.engine import fused
from jaxdem.engine import segments as segments_mod
from jaxdem.engine.memory import return_free_memory
from jaxdem.engine.servo import strain_rate_control
from jaxdem.engine.state import Features, Params, State
from jaxdem.engine.step import make_step
from jaxdem.physics import timestep
from jaxdem.physics.contact import NormalLaw
from jaxdem.physics.materials import MaterialTable, mix_pairs, mix_walls
from jaxdem.physics.restitution import min_restitution
from jaxdem.physics.vector import angular_size, zeros_angular
from jaxdem.space.cell import make_space
from jaxdem.space.neighbors import NeighborSetup, allocate, resolve_neighbor_build
from jaxdem.space.order import spatial_order


@dataclass(frozen=True)
class Material:
    """One material (SI). ``shear_modulus`` defaults from E = 2G(1 + ν). ``rolling_friction`` is
    μ_r of the rolling model (dimensionless, read only when rolling resistance is compiled in)."""

    young_modulus: float
    poisson_ratio: float
    density: float
    friction: float = 0.0
    restitution: float = 1.0
    rolling_friction: float = 0.0

    @property
    def shear_modulus(self) -> float:
        return self.young_modulus / (2.0 * (1.0 + self.poisson_ratio))


@dataclass(frozen=True)
class Wall:
    """An infinite plane (a line in 2D); ``normal`` points into the domain."""

    point: tuple
    normal: tuple
    material: str = "rigid"


@dataclass(frozen=True)
class Segment:
    """A finite wall from ``start`` to ``end`` (a line segment in 2D), acting on both faces;
    ``on`` False starts it switched off (a gate opened later, :attr:`Params.segment_on`)."""

    start: tuple
    end: tuple
    material: str = "rigid"
    on: bool = True


@dataclass(frozen=True)
class Triangle:
    """A finite wall in 3D: the triangle of corners ``a``, ``b``, ``c``, acting on both faces
    (:mod:`jaxdem.geometry.triangles`); corners that coincide with another triangle's (within 10⁻⁹ of
    the mesh's size) make them neighbours of a mesh. ``on`` False starts it switched off."""

    a: tuple
    b: tuple
    c: tuple
    material: str = "rigid"
    on: bool = True


@dataclass(frozen=True)
class Capillary:
    """Pendular liquid bridges (:mod:`jaxdem.physics.capillary`): ``law`` ``"willett"`` or
    ``"rabinovich"``, surface tension γ (N/m), contact angle θ (rad), water content w (mass of
    water / mass of solids), liquid density (kg/m³), nominal bridges per grain n_b."""

    water_content: float
    surface_tension: float = 0.0727
    contact_angle: float = 0.0
    liquid_density: float = 1000.0
    bridges_per_grain: float = 4.0
    law: str = "willett"


def segment_partners(starts, ends, tol: float):
    """``(start_partner, end_partner)``: for each segment end, the other segment having an end within
    ``tol`` of it (W where none). A vertex shared by more than two segments is an error."""
    starts, ends = np.asarray(starts, float), np.asarray(ends, float)
    w = len(starts)
    ends_all = [(k, 0, starts[k]) for k in range(w)] + [(k, 1, ends[k]) for k in range(w)]
    partner = np.full((2, w), w, np.int32)
    for k, side, p in ends_all:
        others = [q for q, _, pq in ends_all if q != k and np.linalg.norm(pq - p) <= tol]
        if len(others) > 1:
            raise ValueError(f"segment walls {sorted({k, *others})} meet at one point {p.tolist()}: at most two "
                             f"segments may share an end")
        if others:
            partner[side, k] = others[0]
    return partner[0], partner[1]


@dataclass
class Scene:
    """Everything needed to step a system; ``params`` and ``state`` are pytrees.

    ``order``: None when the particles are numbered as given; else the permutation the
    scene renumbered them by (``make_scene(order="space")``): the scene's particle k is the
    caller's particle ``order[k]``. :meth:`to_user` and :meth:`user_id` map back."""

    features: Features
    space: object
    setup: NeighborSetup
    neighbor_fns: object
    params: Params
    state: State
    species_names: tuple
    dtype: object
    alloc_box_factor: float = 1.0
    info: dict = field(default_factory=dict)
    order: object = None

    def to_user(self, a, axis: int = 0) -> np.ndarray:
        """Per-particle values ``a`` (along ``axis``, in the scene's numbering) in the caller's numbering."""
        a = np.asarray(a)
        if self.order is None:
            return a
        out = np.empty_like(a)
        where = [slice(None)] * a.ndim
        where[axis] = self.order
        out[tuple(where)] = a
        return out

    def user_id(self, k):
        """The caller's id of the scene's particle ``k`` (None stays None)."""
        return k if self.order is None or k is None else int(self.order[int(k)])

    @property
    def n(self) -> int:
        return int(self.params.radius.shape[0])

    @property
    def dim(self) -> int:
        return self.features.dim

    def step_fn(self):
        return make_step(self.features, self.space, self.neighbor_fns, self.setup.r_contact, self.setup.skin)

    def with_features(self, **changes) -> "Scene":
        return replace(self, features=replace(self.features, **changes))


def _dtype(precision: str):
    """The floating dtype of ``precision``; float64 needs JAX's 64-bit mode, switched on by the caller
    (a process-wide JAX setting is the program's choice, not a scene's)."""
    if precision == "float64":
        if not jax.config.jax_enable_x64:
            raise ValueError("precision 'float64' needs JAX's 64-bit mode: call "
                             "jax.config.update('jax_enable_x64', True) at the start of the program, or build and "
                             "run the scene inside `with jax.enable_x64(True):` (jaxdem.run does this itself)")
        return jnp.float64
    if precision == "float32":
        return jnp.float32
    raise ValueError(f"precision must be 'float32' or 'float64', got {precision!r}")


def critical_time_step(law: NormalLaw, materials, species, radius, mass, walls_e_star=None,
                       linear_stiffness: float = 0.0) -> float:
    """Critical step of the stiffest/lightest two-body system (see :mod:`jaxdem.physics.timestep`)."""
    radius = np.asarray(radius)
    mats = [materials[s] for s in np.unique(species)]
    if law is NormalLaw.HERTZ:
        return min(timestep.rayleigh_time_step(radius[species == k], materials[k].density,
                                               materials[k].shear_modulus, materials[k].poisson_ratio)
                   for k in np.unique(species))
    e_max = max(m.young_modulus / (1 - m.poisson_ratio**2) for m in mats)  # against a rigid wall
    k = linear_stiffness if linear_stiffness > 0 else 2.0 * e_max * radius.max()
    return timestep.linear_critical_time_step(np.min(mass) / 2.0, k)


def use_fused_pairs(pair_kernel: str) -> bool:
    """Resolve ``run.pair_kernel``: whether the sphere–sphere pass runs fused."""
    if pair_kernel not in ("auto", "fused", "xla"):
        raise ValueError(f"run.pair_kernel must be 'auto', 'fused' or 'xla', got {pair_kernel!r}")
    on_cpu = jax.default_backend() == "cpu"
    if pair_kernel == "fused":
        if not fused.available():
            raise ValueError("run.pair_kernel = 'fused' needs numba (pip install numba); use 'xla' or 'auto'")
        if not on_cpu:
            raise ValueError(f"run.pair_kernel = 'fused' runs on the CPU only; jax runs on "
                             f"{jax.default_backend()} here: use 'xla' or 'auto'")
        return True
    return pair_kernel == "auto" and on_cpu and fused.available()


def make_scene(*, dim: int, position, radius, species, materials: dict[str, Material], species_names,
               velocity=None, angular_velocity=None, box_rows=None, walls=(), model="hertz_mindlin",
               rotation=True, tangential=True, dashpot=True, rolling=False, rotation_blocked=False,
               linear_stiffness=0.0, stiffness_ratio=None,
               dt=None, dt_factor=0.2, damping=0.0, local_damping=0.0, gravity=None,
               thickness=None, deforming=False, skin_ratio=0.1, capacity_multiplier=1.5,
               precision="float64", alloc_box_factor=1.0, pair_kernel="auto", segments=(), triangles=(),
               capillary: Capillary | None = None, exit_level=None, park_position=None, domain=None,
               min_pair_capacity: int = 0, min_pair_width: int = 0, neighbor_build: str = "auto",
               order: str = "input") -> Scene:
    """Build a scene from plain arrays (SI units).

    Args:
        position: ``(n, dim)`` real positions (m); wrapped into the cell if periodic.
        radius: ``(n,)`` (m).
        species: ``(n,)`` int index into ``species_names``.
        materials: name -> :class:`Material`; ``species_names`` orders them.
        box_rows: ``(dim, dim)`` cell vectors as rows, or None for free space.
        walls: :class:`Wall` list.
        dt: time step (s), or None for ``dt_factor`` × critical step.
        damping: Cundall global damping α (1/s). local_damping: Cundall local coefficient.
        deforming: compile the servo-driven cell deformation in.
        skin_ratio: neighbor skin as a fraction of the largest diameter.
        alloc_box_factor: cells are sized for the box scaled by this factor (< 1 when
            the cell will be compressed), until a reallocation sizes them anew.
        rotation, tangential, dashpot: compile rotations, tangential springs with Coulomb
            sliders, and normal dashpots in (the config's ``contact.rotation``,
            ``contact.tangential``, ``contact.dashpot``). A feature is compiled out only by
            its switch, never because a value is zero: friction 0 with ``tangential``
            on is a frictional law at μ = 0 (a batch or a gradient may move μ off 0).
        rolling: compile rolling resistance in (``contact.rolling``; each material's
            ``rolling_friction`` μ_r, traced); needs rotation and tangential.
        rotation_blocked: start with rotations blocked (``contact.rotation_blocked``): the
            traced ``Params.rotation_blocked`` (1.0 or 0.0), so blocked and free scenes share one
            compiled step; needs ``rotation``.
        gravity: ``(dim,)`` (m/s²) compiles the body force in (zeros included); None leaves it out.
        segments: :class:`Segment` list (finite walls in 2D, :mod:`jaxdem.engine.segments`).
        triangles: :class:`Triangle` list (finite walls in 3D: a mesh, or separate triangles).
        capillary: :class:`Capillary` compiles liquid bridges in (None: dry, compiled out); the
            neighbor skin is widened to cover the largest rupture distance.
        exit_level, park_position: compile the discharge in: a sphere whose centre falls below
            ``exit_level`` (m, along the last axis) is parked at rest at its ``park_position``
            (``(n, dim)``, sites farther apart than the neighbor-list radius and below the level).
        domain: free space only, ``(dim,)`` extent of the region the particles stay in
            (coordinates in [0, domain)): sizes the neighbor cell grid.
        neighbor_build: ``"jax_md"``, ``"binned"`` or ``"auto"`` (``neighbors.build``; see
            :func:`jaxdem.space.neighbors.resolve_neighbor_build`).
        order: ``"input"`` numbers the particles as given; ``"space"`` renumbers them along a
            Z-order curve of cells (:func:`jaxdem.space.order.spatial_order`), so that
            neighbours sit close in memory. The scene's state, params and lists are then in
            the new numbering; :attr:`Scene.order` holds the permutation, and
            :meth:`Scene.to_user` / :meth:`Scene.user_id` map back (the runner's guards name
            the caller's ids).
        min_pair_capacity, min_pair_width: the neighbor list's pair capacity and slot-map width at
            least (a scene that will densify, such as a filling, allocates for its packed state
            once instead of growing, and recompiling, several times).

    Global and local damping are always compiled in: they cost O(n) per step, and at
    α = 0 (c_l = 0) their arithmetic is the identity, so results are bitwise those of a
    step without them (tested).
        pair_kernel: ``"fused"`` (the compiled CPU loops of :mod:`jaxdem.engine.fused`),
            ``"xla"`` (the ``jax.numpy`` pass), or ``"auto"``: fused when jax runs on the
            CPU and numba is installed (see :func:`use_fused_pairs`).
    """
    dtype = _dtype(precision)
    fused_pairs = use_fused_pairs(pair_kernel)
    if fused_pairs:
        fused.compile_driver_aside(dtype)   # on a machine that has not compiled it yet: on another core
    law = NormalLaw(model)
    position = np.asarray(position, float).reshape(-1, dim)
    n = position.shape[0]
    radius = np.asarray(radius, float).reshape(n)
    species = np.asarray(species, np.int32).reshape(n)
    perm = None
    if order == "space":
        perm = spatial_order(position, 2.0 * float(radius.max()), box_rows)
        position, radius, species = position[perm], radius[perm], species[perm]
        if velocity is not None:
            velocity = np.asarray(velocity, float).reshape(n, dim)[perm]
        if angular_velocity is not None:
            angular_velocity = np.asarray(angular_velocity, float).reshape((n,) if dim == 2 else (n, 3))[perm]
        if park_position is not None:
            park_position = np.asarray(park_position, float).reshape(n, dim)[perm]
    elif order != "input":
        raise ValueError(f"order must be 'input' or 'space', got {order!r}")
    mats = [materials[name] for name in species_names]
    density = np.array([m.density for m in mats])[species]
    mass = 4.0 / 3.0 * np.pi * radius**3 * density
    inertia = 0.4 * mass * radius**2

    table = MaterialTable(*(jnp.asarray(np.array(v), dtype) for v in (
        [m.young_modulus for m in mats], [m.poisson_ratio for m in mats], [m.shear_modulus for m in mats],
        [m.density for m in mats], [m.friction for m in mats], [m.restitution for m in mats],
        [m.rolling_friction for m in mats])))
    for m in mats:
        if m.restitution < min_restitution(law.exponent):
            raise ValueError(f"restitution {m.restitution} below the smallest supported "
                             f"{min_restitution(law.exponent):.3f}")
    wall_species = np.array([-1 if w.material == "rigid" else species_names.index(w.material) for w in walls],
                            np.int32)
    pairs = mix_pairs(table, law.exponent, stiffness_ratio)
    wall_pairs = mix_walls(table, jnp.asarray(wall_species), law.exponent, stiffness_ratio)

    periodic = box_rows is not None
    box = np.asarray(box_rows, float).T if periodic else np.eye(dim)
    if periodic:
        frac = np.linalg.solve(box, position.T).T
        frac = frac - np.floor(frac)
        pos_internal = frac
    else:
        pos_internal = position
    space = make_space(periodic, jnp.asarray(box, dtype))

    if dt is None:
        dt = dt_factor * critical_time_step(law, {i: m for i, m in enumerate(mats)}, species, radius, mass,
                                            linear_stiffness=linear_stiffness)
    if not dashpot and any(m.restitution < 1 for m in mats):
        raise ValueError("a restitution below 1 needs the normal dashpot (dashpot=True)")
    rotates = bool(rotation) and bool(tangential)
    if rolling and not rotates:
        raise ValueError("rolling resistance (contact.rolling) needs rotation and tangential on "
                         "(contact.rotation and contact.tangential)")
    if rotation_blocked and not rotates:
        raise ValueError("rotation_blocked (contact.rotation_blocked) needs rotation and tangential on: with "
                         "rotation compiled out there is nothing to block")
    features = Features(
        dim=dim, law=law, rotation=rotates, tangential=bool(tangential),
        normal_damping=bool(dashpot), n_walls=len(walls), gravity=gravity is not None,
        periodic=periodic, deforming=bool(deforming), global_damping=True, local_damping=True,
        fused_pairs=fused_pairs, rolling=bool(rolling),
        n_segments=len(segments) + len(triangles), capillary="" if capillary is None else capillary.law,
        discharge=exit_level is not None)

    r_contact = 2.0 * float(radius.max())
    skin = skin_ratio * r_contact
    share, s_c = None, 0.0
    if capillary is not None:
        from jaxdem.physics import capillary as cap_law
        share = cap_law.bridge_share(capillary.water_content, density, capillary.liquid_density,
                                     4.0 / 3.0 * np.pi * radius**3, capillary.bridges_per_grain)
        s_c = float(cap_law.rupture_distance(2.0 * share.max(), capillary.contact_angle))
        skin = max(skin, 1.1 * s_c)   # a bridge is in the list until it breaks (it forms at contact)
    use_cells = n >= 64
    setup = NeighborSetup(r_contact, skin, capacity_multiplier, periodic, use_cells,
                          resolve_neighbor_build(neighbor_build, n))
    f = lambda a: jnp.asarray(a, dtype)
    box_j = f(box)
    # jax-md sizes its cell grid from the box; in free space it must be the vector of side lengths
    # (with a matrix its test "cell < box / 3" fails on the zeros off the diagonal: no cell list)
    grid_box = f(np.asarray(domain, float)) if domain is not None and not periodic else box_j
    fns = setup.make_pair_list(space, grid_box, radius,
                               extent=None if domain is None or periodic else np.asarray(domain, float))
    nbrs = allocate(fns, f(pos_internal), box_j * alloc_box_factor, periodic, min_capacity=min_pair_capacity,
                    min_width=min_pair_width)
    cap = nbrs.idx.shape[1]

    if velocity is None:
        velocity = np.zeros((n, dim))
    omega = zeros_angular(n, dim, dtype) if angular_velocity is None else \
        f(np.asarray(angular_velocity, float).reshape((n,) if dim == 2 else (n, 3)))
    if walls:
        wpoint = np.array([w.point for w in walls], float).reshape(-1, dim)
        wnorm = np.array([w.normal for w in walls], float).reshape(-1, dim)
        wnorm = wnorm / np.linalg.norm(wnorm, axis=1, keepdims=True)
    else:
        wpoint = np.zeros((0, dim))
        wnorm = np.zeros((0, dim))
    if thickness is None:
        thickness = 2.0 * float(radius.mean())
    seg_kw, seg_state = {}, {}
    if segments and dim != 2:
        raise ValueError("segment walls are 2D walls; in 3D give triangles")
    if triangles and dim != 3:
        raise ValueError("triangle walls are 3D walls; in 2D give segments")
    if triangles and capillary is not None:
        raise ValueError("liquid bridges with triangle walls are not supported: a bridge would not follow a "
                         "sphere from one triangle of a mesh to the next (segment walls in 2D have them)")
    if triangles:
        from jaxdem.geometry.triangles import mesh_topology
        corners = np.array([[tr.a, tr.b, tr.c] for tr in triangles], float).reshape(-1, 3, 3)
        verts, vid, nbrs_t = mesh_topology(corners, 1e-9 * max(1.0, float(np.abs(corners).max())))
        seg_kw = dict(triangle_vertices=f(verts), triangle_vertex_id=jnp.asarray(vid),
                      triangle_neighbors=jnp.asarray(nbrs_t))
        edges = np.roll(verts, -1, axis=1) - verts
        areas = 0.5 * np.linalg.norm(np.cross(verts[:, 1] - verts[:, 0], verts[:, 2] - verts[:, 0]), axis=1)
        features = replace(features, segment_capacity=min(n * len(triangles), segments_mod.capacity_for(
            np.linalg.norm(edges, axis=2).sum(1), 2.0 * float(radius.min()), capacity_multiplier, areas=areas)))
    if segments:
        starts = np.array([sg.start for sg in segments], float).reshape(-1, dim)
        ends = np.array([sg.end for sg in segments], float).reshape(-1, dim)
        lengths = np.linalg.norm(ends - starts, axis=1)
        if np.any(lengths <= 0):
            raise ValueError(f"segment walls {np.flatnonzero(lengths <= 0).tolist()} have zero length")
        sp, ep = segment_partners(starts, ends, 1e-9 * max(1.0, float(np.abs(starts).max())))
        seg_kw = dict(segment_start=f(starts), segment_end=f(ends),
                      segment_start_partner=jnp.asarray(sp), segment_end_partner=jnp.asarray(ep))
        features = replace(features, segment_capacity=segments_mod.capacity_for(
            lengths, 2.0 * float(radius.min()), capacity_multiplier))
    finite = tuple(segments) + tuple(triangles)
    if finite:   # what both kinds of finite wall carry: on/off, their material, the candidates' reach
        wall_species = np.array([-1 if fw.material == "rigid" else species_names.index(fw.material)
                                 for fw in finite], np.int32)
        seg_kw.update(segment_on=f([1.0 if fw.on else 0.0 for fw in finite]),
                      segment_pairs=mix_walls(table, jnp.asarray(wall_species), law.exponent, stiffness_ratio),
                      segment_reach=f(skin + s_c))
    if capillary is not None:
        seg_kw.update(gamma_cos=f(capillary.surface_tension * np.cos(capillary.contact_angle)),
                      contact_angle=f(capillary.contact_angle), bridge_share=f(share))
    if exit_level is not None:
        seg_kw.update(exit_level=f(exit_level), park_position=f(np.asarray(park_position, float).reshape(n, dim)))
    params = Params(
        dt=f(dt), damping=f(damping), local_damping=f(local_damping), radius=f(radius), mass=f(mass),
        inv_mass=f(1.0 / mass), inv_inertia=f(1.0 / inertia), species=jnp.asarray(species),
        pairs=pairs, walls=wall_pairs, wall_point=f(wpoint), wall_normal=f(wnorm),
        linear_stiffness=f(linear_stiffness), gravity=f(np.zeros(dim) if gravity is None else gravity),
        thickness=f(thickness), control=strain_rate_control(dim, 0.0, dtype),
        rotation_blocked=f(1.0 if rotation_blocked else 0.0), **seg_kw)
    if finite:
        lst = segments_mod.build(params, f(pos_internal), features.segment_capacity)
        c = features.segment_capacity
        seg_state = dict(segments=lst, segment_history=jnp.zeros((c, dim), dtype),
                         segment_bridge=jnp.zeros((c, 1), dtype) if capillary is not None else None,
                         segment_rolling=jnp.zeros((c, angular_size(dim)), dtype) if rolling else None)
    if capillary is not None:
        seg_state["pair_bridge"] = jnp.zeros((cap, 1), dtype)
    state = State(
        position=f(pos_internal), velocity=f(velocity), angular_velocity=omega, box=box_j,
        strain_rate=jnp.zeros((dim, dim), dtype), neighbors=nbrs, pair_history=jnp.zeros((cap, dim), dtype),
        wall_history=jnp.zeros((n, len(walls), dim), dtype), reference_position=f(pos_internal),
        reference_box=box_j, step=jnp.asarray(0, jnp.int32), time=f(0.0), rebuilds=jnp.asarray(0, jnp.int32),
        pair_rolling=jnp.zeros((cap, angular_size(dim)), dtype) if rolling else None,
        wall_rolling=jnp.zeros((n, len(walls), angular_size(dim)), dtype) if rolling else None, **seg_state)
    info = {"dt": float(dt), "critical_dt_factor": dt_factor, "cell_box": np.asarray(box_j * alloc_box_factor)}
    if min_pair_capacity or min_pair_width:   # kept by every reallocation
        info["neighbor_alloc"] = {"position": np.asarray(pos_internal), "box": np.asarray(box_j * alloc_box_factor),
                                  "extra_capacity": 0, "count_box": np.asarray(box_j),
                                  "min_capacity": int(min_pair_capacity), "min_width": int(min_pair_width)}
    return_free_memory()   # the set-up's temporaries, freed into the C heap
    return Scene(features, space, setup, fns, params, state, tuple(species_names), dtype, alloc_box_factor,
                 info=info, order=perm)
