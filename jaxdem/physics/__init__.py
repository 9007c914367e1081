"""Contact physics for one contact and one particle: pure functions, no scene, no loops.

Layering (imports only go downwards):

    physics   vector helpers, material pair mixing (Ip2), contact laws (Law2),
              the centred-difference integrator, time-step estimates
    space     periodic/free spaces and neighbor lists (jax-md), history remap
    measure   Love stress, coordination, fabric, void ratio (pure jnp)
    engine    scene -> step function -> chunked lax.scan runner
    lab       sample generation, cell servo, preparation and test protocols
    io        TOML configs and HDF5 output
    cli       the `jaxdem` command
"""
