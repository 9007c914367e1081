"""Calibration of contact parameters against target friction angles, with estimated gradients.

* :mod:`.objective` — the measures matched: the softmax peak and the residual angle of a shear curve;
* :mod:`.estimators` — gradients of the ensemble-mean response: common-random-number central
  differences, antithetic Gaussian smoothing, pathwise forward mode, behind one
  :class:`~.estimators.Estimate`;
* :mod:`.pathwise` — truncated derivative propagation through a time loop;
* :mod:`.loop` — the response as a JAX function with a custom JVP (so ``jax.grad`` and optax see
  the estimated gradient), the optax loop and its stopping rule;
* :mod:`.packings` — the lab test's response over packings prepared once.

The layer sits beside :mod:`jaxdem.io` (above :mod:`jaxdem.lab`, below :mod:`jaxdem.app`):
it runs protocols but reads no config; :mod:`jaxdem.app.calibrate` builds it from one.
"""
