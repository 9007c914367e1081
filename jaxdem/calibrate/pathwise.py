r"""Pathwise derivatives through a time loop, with truncated derivative propagation.

Through a frictional shear of many steps the exact pathwise derivative of one trajectory grows
without bound (the trajectory is chaotic: contacts open and close, stick turns to slip), and
its value says nothing about the derivative of the expected response. Truncated propagation
keeps the physics and tames the tangent: every ``block`` steps the state's tangent is
multiplied by α < 1 (the parameters' own tangent is not), so a perturbation's influence decays
as α^(t/block) and the derivative is a sum over a memory of about block / (1 − α) steps. It is
biased (low, where the influence of earlier steps is what is cut) and finite. α = 1 is the
exact derivative.

:func:`truncate_tangent` is the identity with that JVP; :func:`run_blocks` runs
``n_blocks × block`` steps of a step function in ``lax.scan`` with the truncation between
blocks and one record per block, so ``jax.jvp`` of a function built on it is the truncated
forward-mode derivative at constant memory.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax


@jax.custom_jvp
def truncate_tangent(x, alpha):
    """The identity on ``x`` (any pytree); its JVP multiplies ``x``'s tangent by ``alpha``."""
    return x


@truncate_tangent.defjvp
def _truncate_jvp(primals, tangents):
    x, alpha = primals
    dx, _ = tangents
    def scale(t):
        t = t if getattr(t, "dtype", None) == jax.dtypes.float0 else jnp.asarray(t)
        if t.dtype == jax.dtypes.float0 or not jnp.issubdtype(t.dtype, jnp.inexact):
            return t   # integer leaves (counters, indices) have no tangent
        return (alpha * t).astype(t.dtype)

    return x, jax.tree.map(scale, dx)


def run_blocks(step, params, state, n_blocks: int, block: int, alpha, record):
    """``n_blocks`` blocks of ``block`` steps ``state = step(params, state)``; after each block
    the state's tangent is scaled by ``alpha`` (:func:`truncate_tangent`) and ``record(params,
    state)`` is taken. Returns (final state, records stacked over the blocks)."""

    def one_block(st, _):
        st = lax.fori_loop(0, block, lambda _, s: step(params, s), st)
        st = truncate_tangent(st, alpha)
        return st, record(params, st)

    return lax.scan(one_block, state, None, length=n_blocks)
