"""Behavioral cloning with the optimizers of :mod:`atmom.optim` (needs ``atmom[bc]``).

- :mod:`atmom.bc.policy`: the paper's Gaussian MLP policy and its negative log-likelihood.
- :mod:`atmom.bc.data`: demonstration datasets (in memory; HDF5 files in robomimic's layout),
  splits and the training mix.
- :mod:`atmom.bc.export`: a dataset file as a Minari dataset (needs ``atmom[minari]``).
- :mod:`atmom.bc.train`: ``make_train(config, data)`` -> a pure ``train(key)``; many seeds in one
jit.
- :mod:`atmom.bc.fit`: the chunked driver with checkpoints (resumable training).
- :mod:`atmom.bc.checkpoint`: orbax checkpoints with a config fingerprint and checksums.
- :mod:`atmom.bc.evaluate`: closed-loop success of trained policies and interval estimates.
- :mod:`atmom.bc.stats`: paired comparisons, Holm's correction across a study, verdicts, sizing.
- :mod:`atmom.bc.sharding`: spreading seeds over devices and processes.
- :mod:`atmom.bc.step`, :mod:`atmom.bc.arrays`: the optimizer step (and a plug-in's contract),
  the data as the trainer takes them.
- :mod:`atmom.bc.bcnd`: the BCND baseline (self-weighted behavioral cloning).
"""
