r"""One BC training step of the Gaussian MLP policy as a few Pallas kernels.

:func:`make_fused_step` builds what ``atmom.bc.train`` calls once per optimizer step of one model:
the forward pass of the policy (:mod:`atmom.bc.policy`), its Gaussian NLL, the backward pass and the
Adam, t-Adam or At-Adam update of every leaf. One kernel runs the forward pass, the NLL and the
head's gradient and update; then one kernel per hidden layer, from the last down, runs that
layer's backward pass and updates its four leaves. Between them only small per-model arrays go
through memory: each LayerNorm's normalised activations and inverse std, and the gradient at a
layer's output. Every gradient stays on chip. Under ``jax.vmap`` over seeds each kernel gains a
grid axis, one program per model. The XLA step writes each gradient to memory and reads it back
twice (for the Mahalanobis sums :math:`D` and for the update) and moves the activations of
every LayerNorm and ReLU between kernels; the fused step reads each parameter, first and second
moment once and writes them once, so on a GPU it should move about half the bytes per step
(``docs/benchmarks.md``). One kernel per layer rather than one for the whole step: Triton's
coalescing pass grows much faster than linearly with a kernel's loads and stores: the whole step
as one kernel took 14 minutes to compile (Triton 3.9, one core of a 2-core CPU), the per-layer
kernels about 22 s in all, and they fit in registers without spilling.

It computes the same mathematics as ``atmom.bc.train``'s XLA step with the same optimizer, reading
and writing the same ``net`` and optax state, so checkpoints, ``atmom.dof_factors`` and every
other tool see no difference. Results agree to float32 rounding, not bit for bit: sums run in
another order, and on a GPU the matmuls run on tensor cores in TF32 as XLA's default precision
does. Each leaf's update calls the elementwise functions of :mod:`atmom.optim.tmomentum`
(``mahalanobis_terms``, ``aeschliman_step``, ``student_t_weight``, ``momentum_coefficients``,
``mix_moment``) and Adam's of :mod:`atmom.optim.optimizers` (``adam_second_moment``,
``adam_direction``), as the XLA step does, but their sequence over tiles is the kernels' own, so
only the optimizers below are supported:

* ``"adam"`` (optax's), with ``b1``, ``b2``, ``eps``;
* ``"t_adam"`` and ``"at_adam"`` (:mod:`atmom.optim.optimizers`), with ``b1``, ``b2``, ``eps``,
  ``k_dof`` / ``k_init``, ``dof_decay`` and ``weight_rule`` (``mu_dtype`` must stay ``None``).

Per leaf the update is the one of :mod:`atmom.optim.tmomentum` and ``optax.scale_by_adam``:

.. math::

    D = \sum_j (g_j - m_j)^2 / (v_j + \epsilon), \quad (k \text{ by Aeschliman's estimator}),
    \quad m \leftarrow \tfrac{W}{W+w} m + \tfrac{w}{W+w} g, \quad
    v \leftarrow (1-\beta_2) g^2 + \beta_2 v, \quad
    \theta \leftarrow \theta - \alpha \frac{m / (1-\beta_1^t)}{\sqrt{v/(1-\beta_2^t)} + \epsilon}

with Adam's :math:`w/(W+w) = 1-\beta_1`. Triton needs power-of-two tiles, so every dimension is
padded on chip (100 units to 128) with masked loads and stores; the arrays in memory keep their
natural shapes. Off a GPU the kernels run in Pallas' interpreter: correct but slow, for tests.

References: the update equations are those of Ilboudo, Kobayashi, Sugimoto (IROS 2021,
Algorithm 1) and Kingma & Ba (2015); LayerNorm as in flax (``epsilon = 1e-6``, variance as
:math:`E[h^2] - E[h]^2`).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable, Mapping
from typing import Any

import jax
import jax.numpy as jnp
import optax
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as plgpu

from atmom.bc import _pallas_tiles as tiles
from atmom.bc.policy import Policy
from atmom.bc.step_optimizers import STEP_OPTIMIZERS, StepHyper, step_hyper
from atmom.bc.step_optimizers import unsupported_reason as step_unsupported
from atmom.optim import tmomentum
from atmom.optim.optimizers import adam_direction, adam_second_moment

FUSED_OPTIMIZERS = STEP_OPTIMIZERS
# flax.linen.LayerNorm's default.
_LN_EPS = 1e-6
_HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)
# Rows of a weight's gradient built and applied at a time in the backward pass.
_ROW_CHUNK = 32
# Warps per program of the forward kernel and of the per-layer backward kernels: the most that
# ptxas fits in registers without spilling for sm_90 (8: 248 registers; 16 would cap it at 128
# and spill; the layers need 124 at 16 warps, 173 at 8), measured with
# benchmarks/fused_step_registers.py (docs/benchmarks.md).
FORWARD_WARPS = 8
LAYER_WARPS = 16


def _dense(layer: int, name: str) -> tuple[str, str]:
    return (f"Dense_{layer}", name)


def _norm(layer: int, name: str) -> tuple[str, str]:
    return (f"LayerNorm_{layer}", name)


@dataclasses.dataclass(frozen=True)
class _Layout:
    """Everything static about one fused step: the optimizer's hyperparameters, the network's
    leaves and natural dimensions, and the power-of-two tiles they are padded to on chip. The
    kernels and the wrapper are plain functions of it."""

    hp: StepHyper
    # Leaf keys ``(module, name)`` in ``jax.tree.leaves`` order: a leaf's entry in the optimizer's
    # per-leaf statistics vectors, with its size d and psi_1(d / 2).
    leaves: tuple[tuple[str, str], ...]
    sizes: tuple[float, ...]
    trigamma: tuple[float, ...]
    dims: tuple[int, ...]  # (obs_dim, *hidden_sizes)
    action_dim: int
    batch: int
    log_std_min: float
    log_std_max: float

    @property
    def n_hidden(self) -> int:
        return len(self.dims) - 1

    @property
    def pads(self) -> tuple[int, ...]:
        return tuple(tiles.pow2(d) for d in self.dims)

    @property
    def action_pad(self) -> int:
        return tiles.pow2(self.action_dim)

    @property
    def batch_pad(self) -> int:
        return tiles.pow2(self.batch)

    @property
    def stats_pad(self) -> int:
        return tiles.pow2(len(self.leaves))

    @property
    def acts_width(self) -> int:
        return max(self.pads[1:])

    @property
    def t_family(self) -> bool:
        return self.hp.name != "adam"

    @property
    def adaptive(self) -> bool:
        return self.hp.dof_decay is not None

    @property
    def stat_names(self) -> tuple[str, ...]:
        """The per-leaf vectors of the optimizer's state that the kernels carry, by field name
        (t-Adam's fixed k is read from the state as optax does)."""
        if self.adaptive:
            return ("weight_sum", "z_mean", "z_var", "k")
        return ("weight_sum", "k") if self.t_family else ()

    @property
    def head(self) -> tuple[tuple[str, str], tuple[str, str]]:
        return _dense(self.n_hidden, "kernel"), _dense(self.n_hidden, "bias")

    def layer_keys(self, layer: int) -> tuple[tuple[str, str], ...]:
        return (_dense(layer, "kernel"), _dense(layer, "bias"),
                _norm(layer, "scale"), _norm(layer, "bias"))

    @property
    def order(self) -> list[tuple[str, str]]:
        """Leaves in the kernels' order: per hidden layer kernel, bias, LN scale, LN bias; then
        the head."""
        return ([key for layer in range(self.n_hidden) for key in self.layer_keys(layer)]
                + list(self.head))


def unsupported_reason(optimizer: Any, optimizer_kwargs: Mapping[str, Any]) -> str | None:
    """Why the fused step cannot run this optimizer, or ``None`` when it can."""
    return step_unsupported(optimizer, optimizer_kwargs, "the fused step")


def _layout(policy: Policy, hp: StepHyper, batch_size: int) -> _Layout:
    net_shapes = jax.eval_shape(policy.init_net, jax.random.PRNGKey(0))
    paths = jax.tree_util.tree_flatten_with_path(net_shapes)[0]
    sizes = tmomentum.leaf_sizes(jax.tree.leaves(net_shapes))
    return _Layout(
        hp=hp, leaves=tuple((p[0].key, p[1].key) for p, _ in paths),
        sizes=tuple(float(d) for d in sizes),
        trigamma=tuple(float(t) for t in tmomentum.trigamma_half(sizes)),
        dims=(policy.obs_dim, *policy.hidden_sizes), action_dim=policy.action_dim,
        batch=batch_size, log_std_min=policy.log_std_min, log_std_max=policy.log_std_max)


def _dense_tiles(lay: _Layout, layer: int):
    """The tiles of hidden layer ``layer``'s weight and of its bias (also the LayerNorm's)."""
    dims, pads = lay.dims, lay.pads
    shape = (dims[layer], dims[layer + 1])
    return (tiles.grid_tile(shape, (pads[layer], pads[layer + 1])),
            tiles.grid_tile((dims[layer + 1],), (pads[layer + 1],)))


def _stat_tile(lay: _Layout):
    return tiles.grid_tile((len(lay.leaves),), (lay.stats_pad,))


# --- The optimizer step of one leaf, inside a kernel --------------------------------------------


def _begin(lay: _Layout, ins):
    """The bias corrections and the per-leaf statistics, as every kernel starts."""
    bc_vec = plgpu.load(ins["bc"].at[pl.ds(0, 2)])
    stats = {name: tiles.load(ins[name], _stat_tile(lay)) for name in lay.stat_names}
    return (tiles.pick(bc_vec, 0), tiles.pick(bc_vec, 1)), stats


def _finish(lay: _Layout, outs, stats):
    for name, vec in stats.items():
        tiles.store(outs[name], _stat_tile(lay), vec)


def _t_coefficients(lay: _Layout, li: int, pieces, moments, stats):
    """``(beta, one_minus_beta, stats)`` of leaf ``li``'s t-momentum: its ``D`` over every
    gradient tile (``moments(tile) -> (m, v)``), then the elementwise maths of
    :mod:`atmom.optim.tmomentum` on its scalars, so the two backends cannot drift apart."""
    hp = lay.hp

    def add_dist(dist, tile, g):
        m, v = moments(tile)
        return dist + jnp.sum(tmomentum.mahalanobis_terms(g, m, v, hp.eps))

    dist = tmomentum.saturate(tiles.fold(pieces, add_dist, jnp.float32(0.0)))
    weight_sum = tiles.pick(stats["weight_sum"], li)
    if lay.adaptive:
        z_mean, z_var = tiles.pick(stats["z_mean"], li), tiles.pick(stats["z_var"], li)
        z_mean, z_var, k = tmomentum.aeschliman_step(
            z_mean, z_var, dist, lay.trigamma[li], hp.dof_decay, hp.eps)
    else:
        k = tiles.pick(stats["k"], li)
    w = tmomentum.student_t_weight(dist, k, lay.sizes[li])
    beta, one_minus, new_w = tmomentum.momentum_coefficients(
        weight_sum, w, k, hp.b1, hp.weight_rule)
    new = {"weight_sum": new_w}
    if lay.adaptive:
        new.update(z_mean=z_mean, z_var=z_var, k=k)
    return beta, one_minus, {**stats, **{name: tiles.put(stats[name], li, value)
                                         for name, value in new.items()}}


def _update_leaf(lay: _Layout, ins, outs, bc, key, pieces, stats, p=None):
    """Optimizer step of one leaf from its gradient tiles (``[(tile, grad_fn), ...]`` or
    ``tiles.Chunks``); returns the new per-leaf statistics. t-momentum's ``D`` needs the whole
    leaf before any tile can move, and recomputing a tile is cheaper than keeping them all live.
    A leaf of one tile keeps its gradient and moments from the first pass, and its parameter
    ``p`` when the caller has it loaded."""
    hp, (bc1, bc2) = lay.hp, bc
    m_ref, v_ref, p_ref = ins[("m", key)], ins[("v", key)], ins[("p", key)]
    if isinstance(pieces, list) and len(pieces) == 1:
        tile, grad = pieces[0]
        g, m_old, v_old = grad(), tiles.load(m_ref, tile), tiles.load(v_ref, tile)
        pieces = [(tile, tiles.const(g))]

        def moments(tile):
            return m_old, v_old
    else:
        # A chunk's m and v are read again in the second pass rather than kept from the first:
        # fewer live tiles, and the second read comes from the cache.
        def moments(tile):
            return tiles.load(m_ref, tile), tiles.load(v_ref, tile)

    if lay.t_family:
        beta, one_minus, stats = _t_coefficients(lay, lay.leaves.index(key), pieces, moments,
                                                 stats)
    else:
        beta, one_minus = hp.b1, 1.0 - hp.b1

    def apply(carry, tile, g):
        m_prev, v_prev = moments(tile)
        p_prev = tiles.load(p_ref, tile) if p is None else p
        m = tmomentum.mix_moment(g, m_prev, beta, one_minus)
        v = adam_second_moment(g, v_prev, hp.b2)
        tiles.store(outs[("p", key)], tile, p_prev - hp.lr * adam_direction(m, v, bc1, bc2, hp.eps))
        tiles.store(outs[("m", key)], tile, m)
        tiles.store(outs[("v", key)], tile, v)
        return carry

    tiles.fold(pieces, apply, jnp.int32(0))
    return stats


# --- The kernels ---------------------------------------------------------------------------------


def _hidden_forward(lay: _Layout, ins, outs):
    """The hidden layers' forward pass from the observations; each layer's normalised
    pre-activation and inverse std go to memory for the backward kernels. Returns the last
    hidden activation."""
    dims, pads, bp = lay.dims, lay.pads, lay.batch_pad
    x = tiles.load(ins["x"], tiles.grid_tile((lay.batch, dims[0]), (bp, pads[0])))
    for layer in range(lay.n_hidden):
        w_tile, b_tile = _dense_tiles(lay, layer)
        kernel_k, bias_k, scale_k, shift_k = lay.layer_keys(layer)
        width = float(dims[layer + 1])
        cols = jnp.arange(pads[layer + 1])[None, :] < dims[layer + 1]
        h = plgpu.dot(x, tiles.load(ins[("p", kernel_k)], w_tile))
        h = h + tiles.load(ins[("p", bias_k)], b_tile)[None, :]
        mean = jnp.sum(h, axis=1) / width
        var = jnp.maximum(jnp.sum(h * h, axis=1) / width - mean * mean, 0.0)
        rstd = jax.lax.rsqrt(var + _LN_EPS)
        xhat = jnp.where(cols, (h - mean[:, None]) * rstd[:, None], 0.0)
        plgpu.store(outs["acts"].at[jnp.int32(layer), pl.ds(0, bp), pl.ds(0, pads[layer + 1])],
                    xhat)
        plgpu.store(outs["rstd"].at[jnp.int32(layer), pl.ds(0, bp)], rstd)
        scale = tiles.load(ins[("p", scale_k)], b_tile)
        shift = tiles.load(ins[("p", shift_k)], b_tile)
        x = jnp.maximum(xhat * scale[None, :] + shift[None, :], 0.0)
    return x


def _forward_kernel(lay: _Layout, ins, outs):
    """The forward pass, the NLL, the head's gradients and update, and the gradient that
    reaches the last hidden layer."""
    bc, stats = _begin(lay, ins)
    update = functools.partial(_update_leaf, lay, ins, outs, bc)
    x = _hidden_forward(lay, ins, outs)
    # Head: mean and bounded log-std from two column windows of the last Dense.
    head_k, head_b = lay.head
    da, ap, bp, hpad = lay.action_dim, lay.action_pad, lay.batch_pad, lay.pads[-1]
    km_tile = tiles.grid_tile((lay.dims[-1], da), (hpad, ap), part=0)
    ks_tile = tiles.grid_tile((lay.dims[-1], da), (hpad, ap), part=1)
    bm_tile = tiles.grid_tile((da,), (ap,), part=0)
    bs_tile = tiles.grid_tile((da,), (ap,), part=1)
    w_mean, w_ls = tiles.load(ins[("p", head_k)], km_tile), tiles.load(ins[("p", head_k)], ks_tile)
    mean = plgpu.dot(x, w_mean) + tiles.load(ins[("p", head_b)], bm_tile)[None, :]
    raw = plgpu.dot(x, w_ls) + tiles.load(ins[("p", head_b)], bs_tile)[None, :]
    act_tile = tiles.grid_tile((lay.batch, da), (bp, ap))
    actions = tiles.load(ins["a"], act_tile)
    valid = act_tile[1]
    span = lay.log_std_max - lay.log_std_min
    t = jnp.tanh(raw)
    log_std = lay.log_std_min + 0.5 * span * (t + 1.0)
    inv_std = jnp.exp(-log_std)
    z = (actions - mean) * inv_std
    nll = jnp.where(valid, 0.5 * z * z + log_std + _HALF_LOG_2PI, 0.0)
    loss = jnp.sum(nll) / lay.batch
    plgpu.store(outs["loss"].at[pl.ds(0, 1)], jnp.full((1,), loss, jnp.float32))
    d_mean = jnp.where(valid, -(z * inv_std) / lay.batch, 0.0)
    d_raw = jnp.where(valid, (1.0 - z * z) / lay.batch * (0.5 * span) * (1.0 - t * t), 0.0)
    dx = (plgpu.dot(d_mean, w_mean, trans_b=True)
          + plgpu.dot(d_raw, w_ls, trans_b=True))
    plgpu.store(outs["dx"].at[pl.ds(0, bp), pl.ds(0, hpad)], dx)
    stats = update(head_k, [(km_tile, tiles.const(plgpu.dot(x, d_mean, trans_a=True))),
                            (ks_tile, tiles.const(plgpu.dot(x, d_raw, trans_a=True)))], stats)
    stats = update(head_b, [(bm_tile, tiles.const(jnp.sum(d_mean, axis=0))),
                            (bs_tile, tiles.const(jnp.sum(d_raw, axis=0)))], stats)
    _finish(lay, outs, stats)


def _layer_input(lay: _Layout, layer: int, ins, start, rows: int):
    """Columns ``start:`` of hidden layer ``layer``'s input in a window of ``rows`` (as the rows
    of its weight's tile from ``tiles.grid_tile``, masked alike): the observations, or the ReLU
    of the LayerNorm below (its parameters not yet updated) from the stored normalised
    activations."""
    dims, bp = lay.dims, lay.batch_pad
    first = tiles.first_row(start, rows, dims[layer])
    if layer == 0:
        r = jnp.arange(bp)[:, None]
        c = first + jnp.arange(rows)[None, :]
        return tiles.load(ins["x"], ((pl.ds(0, bp), pl.ds(first, rows)),
                                (r < lay.batch) & (c >= start) & (c < dims[0])))
    # Masked entries of the LayerNorm's scale and shift zero the columns outside.
    window = tiles.grid_tile((dims[layer],), (rows,), start=start)
    below_scale = tiles.load(ins[("below", _norm(layer - 1, "scale"))], window)
    below_shift = tiles.load(ins[("below", _norm(layer - 1, "bias"))], window)
    below = plgpu.load(ins["acts"].at[jnp.int32(layer - 1), pl.ds(0, bp), pl.ds(first, rows)])
    return jnp.maximum(below * below_scale[None, :] + below_shift[None, :], 0.0)


def _layer_kernel(lay: _Layout, layer: int, ins, outs):
    """Backward through hidden layer ``layer`` (its ReLU, LayerNorm and Dense) from the
    gradient at its output, the update of its four leaves, and the gradient at its input."""
    dims, pads, bp = lay.dims, lay.pads, lay.batch_pad
    bc, stats = _begin(lay, ins)
    update = functools.partial(_update_leaf, lay, ins, outs, bc)
    w_tile, b_tile = _dense_tiles(lay, layer)
    kernel_k, bias_k, scale_k, shift_k = lay.layer_keys(layer)
    width = float(dims[layer + 1])
    cols = jnp.arange(pads[layer + 1])[None, :] < dims[layer + 1]
    scale = tiles.load(ins[("p", scale_k)], b_tile)
    shift = tiles.load(ins[("p", shift_k)], b_tile)
    here = (jnp.int32(layer), pl.ds(0, bp))
    xhat = plgpu.load(ins["acts"].at[(*here, pl.ds(0, pads[layer + 1]))])
    rstd = plgpu.load(ins["rstd"].at[here])[:, None]
    dx = plgpu.load(ins["dx"].at[pl.ds(0, bp), pl.ds(0, pads[layer + 1])])
    y = xhat * scale[None, :] + shift[None, :]
    dy = jnp.where(y > 0.0, dx, 0.0)
    d_xhat = dy * scale[None, :]
    d_h = rstd * (d_xhat - jnp.sum(d_xhat, axis=1, keepdims=True) / width
                  - xhat * (jnp.sum(d_xhat * xhat, axis=1, keepdims=True) / width))
    d_h = jnp.where(cols, d_h, 0.0)
    if layer > 0:
        plgpu.store(outs["dx_below"].at[pl.ds(0, bp), pl.ds(0, pads[layer])],
                    plgpu.dot(d_h, tiles.load(ins[("p", kernel_k)], w_tile), trans_b=True))
    stats = update(scale_k, [(b_tile, tiles.const(jnp.sum(dy * xhat, axis=0)))], stats, p=scale)
    stats = update(shift_k, [(b_tile, tiles.const(jnp.sum(dy, axis=0)))], stats, p=shift)
    rows = min(_ROW_CHUNK, pads[layer])

    def chunk(c):
        start = c * rows
        tile = tiles.grid_tile((dims[layer], dims[layer + 1]), (rows, pads[layer + 1]), start=start)
        return tile, plgpu.dot(_layer_input(lay, layer, ins, start, rows), d_h, trans_a=True)

    stats = update(kernel_k, tiles.Chunks(-(-dims[layer] // rows), chunk), stats)
    stats = update(bias_k, [(b_tile, tiles.const(jnp.sum(d_h, axis=0)))], stats)
    _finish(lay, outs, stats)


# --- The step: the kernels' calls and the optax state around them -------------------------------


def _call(body, name, inputs, outputs, interpreted, warps):
    """One ``pallas_call`` of ``body(ins, outs)`` over dicts of named refs; outputs named like an
    input update it in place."""
    in_names, out_names = list(inputs), list(outputs)

    def kernel(*refs):
        body(dict(zip(in_names, refs[:len(in_names)], strict=True)),
             dict(zip(out_names, refs[len(in_names):], strict=True)))

    aliases = {in_names.index(n): i for i, n in enumerate(out_names) if n in inputs}
    results = pl.pallas_call(
        kernel,
        out_shape=[outputs[n] for n in out_names],
        input_output_aliases=aliases,
        interpret=interpreted,
        compiler_params=plgpu.CompilerParams(num_warps=warps, num_stages=1),
        name=name,
    )(*[inputs[n] for n in in_names])
    return dict(zip(out_names, results, strict=True))


def _like(a):
    return jax.ShapeDtypeStruct(a.shape, a.dtype)


def _f32(shape):
    return jax.ShapeDtypeStruct(shape, jnp.float32)


def _own_leaves(leaves, keys):
    return {(kind, key): leaves[(kind, key)] for key in keys for kind in "pmv"}


def _forward_call(lay: _Layout, leaves, stats, bc, obs, actions, interpreted):
    head = lay.head
    own = _own_leaves(leaves, head)
    inputs = {"x": obs, "a": actions.astype(jnp.float32), "bc": bc, **stats,
              **{("p", key): leaves[("p", key)] for key in lay.order if key not in head}, **own}
    outputs = {"loss": _f32((1,)), **{n: _like(a) for n, a in stats.items()},
               **{n: _like(a) for n, a in own.items()},
               "acts": _f32((lay.n_hidden, lay.batch_pad, lay.acts_width)),
               "rstd": _f32((lay.n_hidden, lay.batch_pad)),
               "dx": _f32((lay.batch_pad, lay.pads[-1]))}
    return _call(functools.partial(_forward_kernel, lay), "bc_step_forward", inputs, outputs,
                 interpreted, FORWARD_WARPS), own


def _layer_call(lay: _Layout, layer, leaves, stats, bc, obs, fwd, dx, interpreted):
    own = _own_leaves(leaves, lay.layer_keys(layer))
    inputs = {"bc": bc, **stats, "dx": dx, "acts": fwd["acts"], "rstd": fwd["rstd"], **own}
    outputs = {**{n: _like(a) for n, a in stats.items()}, **{n: _like(a) for n, a in own.items()}}
    if layer > 0:
        inputs.update({("below", key): leaves[("p", key)]
                       for key in lay.layer_keys(layer - 1)[2:]})
        outputs["dx_below"] = _f32((lay.batch_pad, lay.pads[layer]))
    else:
        inputs["x"] = obs
    return _call(functools.partial(_layer_kernel, lay, layer), f"bc_step_layer{layer}", inputs,
                 outputs, interpreted, LAYER_WARPS), own


def _step(lay: _Layout, interpret: bool | None, net, opt_state, obs, actions):
    hp, head, da = lay.hp, lay.head, lay.action_dim
    inner = opt_state[0]
    count = optax.safe_increment(inner.count)
    bc = jnp.stack([1 - hp.b1 ** count, 1 - hp.b2 ** count]).astype(jnp.float32)
    stats = {name: getattr(inner, name) for name in lay.stat_names}

    def view(key, x):
        # The head's columns are [mean | log-std]; a (..., 2, da) view lets the kernel load each
        # half as a tile that starts at 0.
        return x.reshape(*x.shape[:-1], 2, da) if key in head else x

    trees = zip("pmv", (net, inner.mu, inner.nu), strict=True)
    leaves = {(kind, key): view(key, tree[key[0]][key[1]])
              for kind, tree in trees for key in lay.order}
    obs = obs.astype(jnp.float32)
    interpreted = jax.default_backend() != "gpu" if interpret is None else interpret
    out, own = _forward_call(lay, leaves, stats, bc, obs, actions, interpreted)
    loss, dx = out["loss"][0], out["dx"]
    leaves.update({n: out[n] for n in own})
    stats = {n: out[n] for n in stats}
    fwd = out
    for layer in reversed(range(lay.n_hidden)):
        out, own = _layer_call(lay, layer, leaves, stats, bc, obs, fwd, dx, interpreted)
        dx = out.get("dx_below")
        leaves.update({n: out[n] for n in own})
        stats = {n: out[n] for n in stats}

    new_net = jax.tree.map(lambda x: x, net)
    mu = jax.tree.map(lambda x: x, inner.mu)
    nu = jax.tree.map(lambda x: x, inner.nu)
    for key in lay.order:
        for kind, tree in zip("pmv", (new_net, mu, nu), strict=True):
            tree[key[0]][key[1]] = leaves[(kind, key)].reshape(tree[key[0]][key[1]].shape)
    return new_net, (inner._replace(count=count, mu=mu, nu=nu, **stats), *opt_state[1:]), loss


def make_fused_step(policy: Policy, optimizer: str, optimizer_kwargs: Mapping[str, Any],
                    learning_rate: float, batch_size: int, *,
                    interpret: bool | None = None) -> Callable:
    """``(net, opt_state, obs, actions) -> (net, opt_state, loss)``: one optimizer step of one
    model on a batch of *normalised* observations ``(B, ds)`` and actions ``(B, da)``.

    ``interpret=None`` runs the Triton kernel on a GPU and Pallas' interpreter elsewhere; ``False``
    forces the kernel, e.g. to lower it for a GPU on a machine without one.

    ``opt_state`` is the state of ``atmom.bc.train``'s optimizer for the same name and kwargs
    (optax's ``adam`` or ``atmom.t_adam`` / ``atmom.at_adam``, chained with the learning rate).
    Raises ``ValueError`` when the optimizer is not one the kernel implements.
    """
    reason = unsupported_reason(optimizer, optimizer_kwargs)
    if reason is not None:
        raise ValueError(reason)
    hp = step_hyper(optimizer, optimizer_kwargs, learning_rate)
    return functools.partial(_step, _layout(policy, hp, batch_size), interpret)
