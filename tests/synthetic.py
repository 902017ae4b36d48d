"""Synthetic BC data and a tiny training config for the training, checkpoint, fault and sharding
tests (a helper, not a test module).

``synthetic_bc`` draws states ``s = loc + scale * N(0, I)`` and actions
``a = tanh((s - loc) W) + 0.05 N(0, I)`` with ``W ~ N(0, 1) / weight_div``, training and validation
pairs from one generator, as the ``data`` object ``atmom.bc.train.make_train`` takes.
"""

from __future__ import annotations

import types

import numpy as np

# A short training run of a small net (two chunks' worth of checkpoints and validations), the
# TrainConfig fields the training, checkpoint and fault tests share.
TINY_TRAIN = dict(
    learning_rate=3e-3,
    num_steps=300,
    eval_every=50,
    log_dof_every=25,
    chunk_size=100,
    hidden_sizes=(16, 16),
    obs_noise=0.03,
)


def synthetic_bc(n_train: int, n_val: int, *, seed: int, obs_dim: int = 12, act_dim: int = 4,
                 loc: float = 0.0, scale: float = 1.0, weight_div: float = 3.0):
    rng = np.random.default_rng(seed)
    w = rng.normal(size=(obs_dim, act_dim)) / weight_div

    def draw(n):
        obs = loc + scale * rng.normal(size=(n, obs_dim))
        actions = np.tanh((obs - loc) @ w) + 0.05 * rng.normal(size=(n, act_dim))
        return obs.astype(np.float32), actions.astype(np.float32)

    obs, actions = draw(n_train)
    val_obs, val_actions = draw(n_val)
    return types.SimpleNamespace(obs=obs, actions=actions, val_obs=val_obs, val_actions=val_actions)
