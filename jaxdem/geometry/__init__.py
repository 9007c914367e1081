"""Contact geometry (YADE's Ig2): where two bodies touch, written once for every user.

Each body pair is one module: :mod:`jaxdem.geometry.spheres` (sphere–sphere) and
:mod:`jaxdem.geometry.planes` (sphere–plane). A function of a pair module returns the
quantities a contact law needs (distance, overlap, unit normal, lever arms or contact
point) for arrays of contacts; the force pass (:mod:`jaxdem.engine.forces`), the
runtime guards (:mod:`jaxdem.engine.guards`) and the energy budget
(:mod:`jaxdem.app.budget`) all call them, so a new wall type is one new module here
plus its law call in the force pass. :class:`ContactSet` (the per-slot record of the
sphere–sphere contacts) lives here too, below both the engine that builds it and the
measures that read it.
"""
from jaxdem.geometry.contact_set import ContactSet
from jaxdem.geometry.planes import SpherePlane, sphere_plane
from jaxdem.geometry.spheres import SpherePair, levers, sphere_pairs

__all__ = ["ContactSet", "SpherePair", "SpherePlane", "levers", "sphere_pairs", "sphere_plane"]
