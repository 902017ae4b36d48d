"""A float64 NumPy transcription of per-example t-Adam / At-Adam, for the tests.

Written from the equations in the docstring of ``atmom.optim.per_example`` (which extend Algorithm
1 of Ilboudo, Kobayashi & Sugimoto, IROS 2021, to a batch of per-example gradients), one leaf and
one example at a time, with plain loops and nothing taken from ``atmom``. The initial statistics
are Algorithm 1's as ``tests/algorithm1.py`` fills them: ``W_0 = b1 / (1 - b1)``,
``z_mean_0 = 0``, ``z_var_0 = 2 (k0 + 2) / k0^2 + trigamma(d / 2)``.
"""

from __future__ import annotations

import math

import numpy as np
import scipy.special


def per_example_adam(grads, lr, b1, b2, eps, k0, lam=None):
    """Per-example t-Adam (``lam=None``, fixed dof factor ``k0``) or At-Adam (decay ``lam``) in
    float64 on a fixed stream: ``grads`` is a list of leaves, each ``(steps, B, *shape)``.

    Returns ``{"params", "W", "z_mean", "z_var", "k", "w"}``, each a list (one per leaf) of arrays
    with one row per step (``w``: the examples' weights, ``(steps, B)``).
    """
    out = {"params": [], "W": [], "z_mean": [], "z_var": [], "k": [], "w": []}
    for g_all in grads:
        n_steps, batch = g_all.shape[:2]
        shape = g_all.shape[2:]
        d = float(np.prod(shape))
        psi = float(scipy.special.polygamma(1, d / 2.0))
        m, v, s, p = (np.zeros(shape) for _ in range(4))
        W = b1 / (1.0 - b1)
        k = k0
        z_mean = 0.0
        z_var = 2.0 * (k0 + 2.0) / k0**2 + psi if lam is not None else 0.0
        rec = {key: [] for key in out}
        for t in range(1, n_steps + 1):
            g = g_all[t - 1].astype(np.float64)
            # D_b = sum_j (g_bj - m_j)^2 / (s_j + eps), against the previous m and s
            D = [float(np.sum((g[b] - m) ** 2 / (s + eps))) for b in range(batch)]
            if lam is not None:
                z = [math.log(D[b] + eps) for b in range(batch)]
                z_batch = sum(z) / batch
                spread = sum((z[b] - z_batch) ** 2 for b in range(batch)) / batch
                # the batch pooled as one group of weight 1 - lam, the previous z_mean
                z_var = (lam * z_var + (1.0 - lam) * spread
                         + lam * (1.0 - lam) * (z_batch - z_mean) ** 2)
                z_mean = lam * z_mean + (1.0 - lam) * z_batch
                b_ = max(eps, z_var - psi)
                k = (1.0 + math.sqrt(1.0 + 4.0 * b_)) / b_
            nu = k * d
            w = [1.0 if math.isinf(nu) else (nu + d) / (nu + D[b]) for b in range(batch)]
            w_bar = sum(w) / batch
            g_bar = sum(w[b] * g[b] for b in range(batch)) / sum(w)
            beta_w = W / (W + w_bar)
            m = beta_w * m + (1.0 - beta_w) * g_bar
            W = b1 * (W + w_bar)
            v = b2 * v + (1.0 - b2) * g_bar**2
            s = b2 * s + (1.0 - b2) * sum(g[b] ** 2 for b in range(batch)) / batch
            p = p - lr * (m / (1.0 - b1**t)) / (np.sqrt(v / (1.0 - b2**t)) + eps)
            for key, val in (("params", p), ("W", W), ("z_mean", z_mean), ("z_var", z_var),
                             ("k", k), ("w", np.asarray(w))):
                rec[key].append(np.copy(val))
        for key in out:
            out[key].append(np.stack(rec[key]))
    return out


def contaminated_stream(seed, shapes, steps, batch, rate=0.1, scale=30.0):
    """Per-example gradients ``(steps, batch, *shape)`` per leaf, float32: a per-leaf offset plus
    unit Gaussian noise, with a fraction ``rate`` of the examples (whole examples, every leaf)
    shifted by ``scale`` in a random direction."""
    rng = np.random.default_rng(seed)
    bad = rng.random((steps, batch)) < rate
    out = []
    for shape in shapes:
        offset = rng.normal(size=shape)
        noise = rng.normal(size=(steps, batch, *shape))
        kick = scale * rng.choice([-1.0, 1.0], size=(steps, batch, *shape))
        mask = bad.reshape(steps, batch, *([1] * len(shape)))
        out.append((offset + noise + np.where(mask, kick, 0.0)).astype(np.float32))
    return out
