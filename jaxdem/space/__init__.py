"""Spaces (free, periodic deformable cell) and neighbor lists, on jax-md."""
from jaxdem.space.cell import Space, make_space
from jaxdem.space.neighbors import (NeighborSetup, allocate, error_bits, needs_rebuild,
                                    remap_pair_history, describe_error)

__all__ = ["Space", "make_space", "NeighborSetup", "allocate", "error_bits", "needs_rebuild",
           "remap_pair_history", "describe_error"]
