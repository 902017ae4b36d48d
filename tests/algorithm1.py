"""A float64 NumPy transcription of At-Adam, written from the paper's text, for the tests.

Ilboudo, Kobayashi, Sugimoto, "Adaptive t-momentum-based optimization for unknown ratio of
outliers in amateur data in imitation learning" (IROS 2021). Each line below cites the line of
Algorithm 1 (``alg:atema``) or the equation it transcribes; nothing here is taken from
``atmom``, so a misreading in the library cannot hide in its reference.

The paper leaves three things open, filled as the authors' code does and as ``atmom`` documents:
``log(D + eps)`` rather than ``log D`` (Algorithm 1 line 3; ``D`` is 0 for a zero gradient),
``z_mean_0 = 0`` and ``z_var_0 = 2 (k0 + 2) / k0^2 + trigamma(d / 2)`` (the initial dof factor is
then exactly ``k0``), and ``W_0 = b1 / (1 - b1)``. The dof is ``nu = k d`` with ``k`` from
Aeschliman's formula (the note after Algorithm 1: "the degrees of freedom is obtained using the
equation nu_t = k_t . dim[g_t]"), i.e. line 7 read as ``nu = d (1 + sqrt(1 + 4 b)) / b``.
The second moment and the update are Adam's (Kingma & Ba), with ``sigma^2_{t-1}`` in line 2 being
the previous ``v``, not bias-corrected.
"""

from __future__ import annotations

import math

import numpy as np
import scipy.special


def heavy_stream(seed, shapes, steps):
    """Student-t(2) noise with 3 % gross spikes (x1e3) around a per-leaf offset, float32."""
    rng = np.random.default_rng(seed)
    out = []
    for s in shapes:
        offset = rng.normal(size=s)
        noise = rng.standard_t(2.0, size=(steps, *s))
        spikes = np.where(rng.random((steps, *s)) < 0.03, 1e3, 1.0)
        out.append((offset + noise * spikes).astype(np.float32))
    return out


def at_adam(grads, lr, b1, b2, eps, k0, lam, rule="iros2021"):
    """At-Adam in float64, one leaf at a time, on a fixed gradient stream.

    ``rule="iros2021"`` is Algorithm 1 line 11 (Eq. tadam_modW); ``"tnnls2020"`` replaces only
    that line by the original rule, Eq. (tadam_W): ``W <- (2 b1 - 1) / b1 W + w``.

    Returns ``{"params", "W", "z_mean", "z_var", "k"}``, each a list (one per leaf) of arrays
    with one row per step.
    """
    n_steps = grads[0].shape[0]
    out = {"params": [], "W": [], "z_mean": [], "z_var": [], "k": []}
    for g_all in grads:
        shape = g_all.shape[1:]
        d = float(np.prod(shape))  # line 1: d <- dim[g_t]
        psi = float(scipy.special.polygamma(1, d / 2.0))  # trigamma(d / 2) of line 6
        m = np.zeros(shape)
        v = np.zeros(shape)
        p = np.zeros(shape)
        W = b1 / (1.0 - b1)
        z_mean = 0.0
        z_var = 2.0 * (k0 + 2.0) / k0**2 + psi
        rec = {key: [] for key in out}
        for t in range(1, n_steps + 1):
            g = g_all[t - 1].astype(np.float64)
            D = float(np.sum((g - m) ** 2 / (v + eps)))  # line 2, sigma^2_{t-1} = v_{t-1}
            z = math.log(D + eps)  # line 3
            z_var = lam * z_var + lam * (1.0 - lam) * (z - z_mean) ** 2  # line 4 (previous mean)
            z_mean = lam * z_mean + (1.0 - lam) * z  # line 5
            b = max(eps, z_var - psi)  # line 6
            k = (1.0 + math.sqrt(1.0 + 4.0 * b)) / b  # line 7, nu = k d
            nu = k * d
            w = (nu + d) / (nu + D)  # line 8
            beta_w = W / (W + w)  # line 9
            m = beta_w * m + (1.0 - beta_w) * g  # line 10
            if rule == "iros2021":
                W = b1 * (W + w)  # line 11
            elif rule == "tnnls2020":
                W = (2.0 * b1 - 1.0) / b1 * W + w  # Eq. (tadam_W)
            else:
                raise ValueError(rule)
            v = b2 * v + (1.0 - b2) * g * g  # Adam's second moment
            m_hat = m / (1.0 - b1**t)
            v_hat = v / (1.0 - b2**t)
            p = p - lr * m_hat / (np.sqrt(v_hat) + eps)
            for key, val in (("params", p), ("W", W), ("z_mean", z_mean), ("z_var", z_var),
                             ("k", k)):
                rec[key].append(np.copy(val))
        for key in out:
            out[key].append(np.stack(rec[key]))
    return out


def assert_matches(got, ref, k_rtol=1e-3):
    """float32 trajectories ``(params, W, z_mean, z_var, k)`` against :func:`at_adam`.

    The statistics are smooth functions of D, so relative errors stay near 1e-5 (k, through
    b = z_var - trigamma(d/2), up to ``k_rtol``); params move by ~lr per step.
    """
    params, W, z_mean, z_var, k = got
    for i in range(len(params)):
        np.testing.assert_allclose(W[:, i], ref["W"][i], rtol=1e-4)
        np.testing.assert_allclose(z_mean[:, i], ref["z_mean"][i], rtol=1e-4, atol=1e-4)
        np.testing.assert_allclose(z_var[:, i], ref["z_var"][i], rtol=1e-4)
        np.testing.assert_allclose(k[:, i], ref["k"][i], rtol=k_rtol)
        np.testing.assert_allclose(params[i], ref["params"][i], rtol=1e-4, atol=3e-5)


def run_with_stats(tx, grads):
    """Feed an optax transform the fixed stream ``grads`` from zero params; return its float32
    trajectories ``(params, W, z_mean, z_var, k)`` (``tx``'s first state must carry them)."""
    import jax
    import jax.numpy as jnp
    import optax

    def step(carry, g):
        p, s = carry
        u, s = tx.update(list(g), s, p)
        p = optax.apply_updates(p, u)
        inner = s[0]
        return (p, s), (p, inner.weight_sum, inner.z_mean, inner.z_var, inner.k)

    p0 = [jnp.zeros(g.shape[1:], jnp.float32) for g in grads]
    _, hist = jax.jit(lambda p, gs: jax.lax.scan(step, (p, tx.init(p)), gs))(
        p0, [jnp.asarray(g) for g in grads]
    )
    return [np.asarray(x) if i else [np.asarray(y) for y in x] for i, x in enumerate(hist)]
