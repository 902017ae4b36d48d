"""The optimizers: t-momentum and At-momentum as optax transformations.

Needs only jax, optax, numpy and scipy, and imports nothing of :mod:`atmom.bc`. The public names
are re-exported by :mod:`atmom` (``atmom.t_adam``, ``atmom.at_adam``, ``atmom.dof_factors``, ...).

- :mod:`atmom.optim.tmomentum`: the t-momentum core (Algorithm 1 of the IROS 2021 paper), as an
  optax transformation over the first moment of any base method.
- :mod:`atmom.optim.optimizers`: t-Adam, At-Adam (and their AdamW forms), the optimizer registry
  and ``dof_factors``.
- :mod:`atmom.optim.family`: the same first moment under SGD, AdaBelief, Yogi and RAdam.
- :mod:`atmom.optim.per_example`: t-Adam / At-Adam that weight every example of a batch (from
  per-example gradients).
- :mod:`atmom.optim.adaterm`: AdaTerm, the later all-moments Student-t method.
"""
