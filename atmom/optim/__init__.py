"""The optimizers: t-momentum and At-momentum as optax transformations (jax, optax, numpy and
scipy only; nothing of :mod:`atmom.bc`), re-exported by :mod:`atmom`: the core
(:mod:`~atmom.optim.tmomentum`, Algorithm 1 of the IROS 2021 paper), t-Adam and At-Adam
(:mod:`~atmom.optim.optimizers`), the same first moment under SGD, AdaBelief, Yogi and RAdam
(:mod:`~atmom.optim.family`), per-example weights (:mod:`~atmom.optim.per_example`) and AdaTerm
(:mod:`~atmom.optim.adaterm`).
"""
