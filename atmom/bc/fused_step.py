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
does. The optimizer's update is written out here, so only the optimizers below are supported:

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

import functools
import inspect
import math
from collections.abc import Callable, Mapping
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as plgpu

from atmom.bc.policy import Policy
from atmom.optim import tmomentum
from atmom.optim.optimizers import optimizer_by_name

FUSED_OPTIMIZERS = ("adam", "t_adam", "at_adam")
_ALLOWED_KWARGS = {
    "adam": {"b1", "b2", "eps"},
    "t_adam": {"b1", "b2", "eps", "k_dof", "weight_rule"},
    "at_adam": {"b1", "b2", "eps", "k_init", "dof_decay", "weight_rule"},
}
# flax.linen.LayerNorm's default.
_LN_EPS = 1e-6
# Triton's dot needs every tile dimension >= 16.
_MIN_TILE = 16
_F32_MAX = float(np.finfo(np.float32).max)
_HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)
# Rows of a weight's gradient built and applied at a time in the backward pass.
_ROW_CHUNK = 32
# Warps per program of the forward kernel and of the per-layer backward kernels: the most that
# ptxas fits in registers without spilling for sm_90 (8: 248 registers; 16 would cap it at 128
# and spill; the layers need 124 at 16 warps, 173 at 8), measured with
# benchmarks/fused_step_registers.py (docs/benchmarks.md).
FORWARD_WARPS = 8
LAYER_WARPS = 16


class _Hyper(NamedTuple):
    name: str
    lr: float
    b1: float
    b2: float
    eps: float
    dof_decay: float | None
    weight_rule: str


class _Chunks(NamedTuple):
    """``count`` tiles of one leaf, the ``c``-th given by ``piece(c) -> (tile, grad)`` for a
    traced ``c``: walked by a loop in the kernel rather than unrolled."""
    count: int
    piece: Callable


def _fold(pieces, body, carry):
    """``body(carry, tile, grad) -> carry`` over a leaf's gradient tiles: unrolled for a list of
    ``(tile, grad_fn)``, a ``fori_loop`` for :class:`_Chunks`. Triton's coalescing pass grows
    much faster than linearly with the number of loads and stores in a straight-line kernel
    (it walks the dependence slice of each one), so the weights' row chunks stay a loop."""
    if isinstance(pieces, _Chunks):
        return jax.lax.fori_loop(0, pieces.count,
                                 lambda c, acc: body(acc, *pieces.piece(c)), carry)
    for tile, grad in pieces:
        carry = body(carry, tile, grad())
    return carry


def _pow2(n: int) -> int:
    return max(_MIN_TILE, 1 << (int(n) - 1).bit_length())


def unsupported_reason(optimizer: Any, optimizer_kwargs: Mapping[str, Any]) -> str | None:
    """Why the fused step cannot run this optimizer, or ``None`` when it can."""
    if not isinstance(optimizer, str) or optimizer not in FUSED_OPTIMIZERS:
        name = optimizer if isinstance(optimizer, str) else type(optimizer).__name__
        return f"the fused step supports the optimizers {FUSED_OPTIMIZERS}, not {name!r}"
    extra = sorted(set(optimizer_kwargs) - _ALLOWED_KWARGS[optimizer])
    if extra:
        return (f"the fused step supports {optimizer} with {sorted(_ALLOWED_KWARGS[optimizer])}, "
                f"not {extra}")
    for key, value in optimizer_kwargs.items():
        if key != "weight_rule" and not isinstance(value, int | float):
            return f"the fused step needs {key} as a Python number, got {type(value).__name__}"
    return None


def _hyper(optimizer: str, optimizer_kwargs: Mapping[str, Any], lr: float) -> _Hyper:
    # The factory's own defaults, so the kernel cannot drift from the optimizer it stands for.
    params = inspect.signature(optimizer_by_name(optimizer)).parameters
    kw = {name: params[name].default for name in _ALLOWED_KWARGS[optimizer]}
    kw.update(optimizer_kwargs)
    adaptive = optimizer == "at_adam"
    return _Hyper(optimizer, float(lr), float(kw["b1"]), float(kw["b2"]), float(kw["eps"]),
                  float(kw["dof_decay"]) if adaptive else None,
                  # Adam has no weight rule; any valid one keeps the type simple.
                  kw.get("weight_rule", tmomentum.WEIGHT_RULES[0]))


def _leaf_index(net: dict) -> dict[tuple[str, str], int]:
    paths = jax.tree_util.tree_flatten_with_path(net)[0]
    return {(p[0].key, p[1].key): i for i, (p, _) in enumerate(paths)}


def _first_row(start, size: int, dim: int):
    """Where a ``size``-row window that covers rows ``start:`` of ``dim`` begins. A window that
    would run past the end is moved back to end at ``dim`` (Pallas rejects out-of-bounds slices
    that do not start at 0, and its interpreter clamps dynamic ones); rows before ``start`` are
    then masked. ``start`` is a Python int or, inside a chunk loop, a traced one."""
    if not isinstance(start, int):
        return jnp.minimum(start, max(dim - size, 0))
    if start == 0 or start + size <= dim:
        return start
    return dim - size


def _grid_tile(shape, pad, part=None, start=0):
    """``(indexer, mask)`` of a masked load of a leaf of natural ``shape`` (1-D or 2-D) as a
    tile of the power-of-two shape ``pad`` covering the rows (entries) from ``start`` on: a row
    chunk of a matrix, a window of a vector (see :func:`_first_row`). With ``part = j`` the leaf
    is viewed as ``(..., 2, n)`` (the head's mean and log-std halves) and the tile is half
    ``j``. Tiles starting at 0 run past the leaf's end, masked, the usual Pallas-on-Triton way to
    pad."""
    first = _first_row(start, pad[0], shape[0])
    r = first + jnp.arange(pad[0])
    rows = (r >= start) & (r < shape[0])
    if len(shape) == 1:
        idx, mask = (pl.ds(first, pad[0]),), rows
    else:
        c = jnp.arange(pad[1])[None, :]
        idx, mask = (pl.ds(first, pad[0]), pl.ds(0, pad[1])), rows[:, None] & (c < shape[1])
    if part is not None:
        idx = (*idx[:-1], jnp.int32(part), idx[-1])
    return idx, mask


def _load(ref, tile):
    idx, mask = tile
    return plgpu.load(ref.at[idx], mask=mask, other=0.0)


def _store(ref, tile, value):
    idx, mask = tile
    plgpu.store(ref.at[idx], value, mask=mask)


def _dense(layer: int, name: str) -> tuple[str, str]:
    return (f"Dense_{layer}", name)


def _norm(layer: int, name: str) -> tuple[str, str]:
    return (f"LayerNorm_{layer}", name)


def _pick(vec, i):
    """Entry ``i`` of a small vector as a scalar (Triton has no dynamic scalar indexing of
    tensors)."""
    return jnp.sum(jnp.where(jnp.arange(vec.shape[0]) == i, vec, 0.0))


def _put(vec, i, value):
    return jnp.where(jnp.arange(vec.shape[0]) == i, value, vec)


def make_fused_step(policy: Policy, optimizer: str, optimizer_kwargs: Mapping[str, Any],
                    learning_rate: float, batch_size: int, *,
                    interpret: bool | None = None) -> Callable:
    """``(net, opt_state, obs, actions) -> (net, opt_state, loss)``: one optimizer step of one
    model on a batch of *normalised* observations ``(B, ds)`` and actions ``(B, da)``.

    ``interpret=None`` runs the Triton kernel on a GPU and Pallas' interpreter elsewhere; ``False``
    forces the kernel, e.g. to lower it for a GPU on a machine without one.

    ``opt_state`` is the state of ``atmom.bc.train``'s optimizer for the same name and kwargs
    (optax's
    ``adam`` or ``atmom.t_adam`` / ``atmom.at_adam``, chained with the learning rate). Raises
    ``ValueError`` when the optimizer is not one the kernel implements.
    """
    reason = unsupported_reason(optimizer, optimizer_kwargs)
    if reason is not None:
        raise ValueError(reason)
    hp = _hyper(optimizer, optimizer_kwargs, learning_rate)
    tmomentum.check_weight_rule(hp.weight_rule)
    t_family = optimizer != "adam"
    adaptive = hp.dof_decay is not None
    hidden = tuple(policy.hidden_sizes)
    n_hidden = len(hidden)
    ds, da = policy.obs_dim, policy.action_dim
    net_shapes = jax.eval_shape(policy.init_net, jax.random.PRNGKey(0))
    where = _leaf_index(net_shapes)
    n_leaves = len(where)
    n_stats = _pow2(n_leaves)
    sizes = tmomentum.leaf_sizes(jax.tree.leaves(net_shapes))
    trigamma = tmomentum.trigamma_half(sizes)
    bp = _pow2(batch_size)
    dims = (ds, *hidden)
    pads = tuple(_pow2(d) for d in dims)
    ap = _pow2(da)
    span = policy.log_std_max - policy.log_std_min
    head_k, head_b = _dense(n_hidden, "kernel"), _dense(n_hidden, "bias")
    head = (head_k, head_b)
    acts_width = max(pads[1:])

    def layer_keys(layer):
        return (_dense(layer, "kernel"), _dense(layer, "bias"),
                _norm(layer, "scale"), _norm(layer, "bias"))

    # Leaves in the kernels' order: per hidden layer kernel, bias, LN scale, LN bias; then the head.
    order = [key for layer in range(n_hidden) for key in layer_keys(layer)] + list(head)
    # The per-leaf vectors of the optimizer's state that the kernels carry, by field name (t-Adam's
    # fixed k is read from the state as optax does).
    stat_names = (("weight_sum", "z_mean", "z_var", "k") if adaptive
                  else ("weight_sum", "k") if t_family else ())

    def dense_tiles(layer):
        shape = (dims[layer], dims[layer + 1])
        return (_grid_tile(shape, (pads[layer], pads[layer + 1])),
                _grid_tile((dims[layer + 1],), (pads[layer + 1],)))

    def const(g):
        return lambda: g

    def begin(ins):
        """The bias corrections and the per-leaf statistics, as every kernel starts."""
        bc_vec = plgpu.load(ins["bc"].at[pl.ds(0, 2)])
        stats = {name: _load(ins[name], stat_tile()) for name in stat_names}
        return _pick(bc_vec, 0), _pick(bc_vec, 1), stats

    def stat_tile():
        return _grid_tile((n_leaves,), (n_stats,))

    def finish(outs, stats):
        for name, vec in stats.items():
            _store(outs[name], stat_tile(), vec)

    def updater(ins, outs, bc1, bc2):
        def update(key, pieces, stats, p=None):
            """Optimizer step of one leaf from its gradient tiles (``[(tile, grad_fn), ...]``
            or :class:`_Chunks`): t-momentum's ``D`` needs the whole leaf before any tile can
            move, and recomputing a tile is cheaper than keeping them all live. A leaf of one
            tile keeps its gradient and moments from the first pass, and its parameter ``p``
            when the caller has it loaded."""
            li = where[key]
            m_ref, v_ref, p_ref = ins[("m", key)], ins[("v", key)], ins[("p", key)]
            single = isinstance(pieces, list) and len(pieces) == 1
            if single:
                tile, grad = pieces[0]
                g, m_old, v_old = grad(), _load(m_ref, tile), _load(v_ref, tile)
                pieces = [(tile, const(g))]
            if t_family:
                def add_dist(dist, tile, g):
                    m, v = (m_old, v_old) if single else (_load(m_ref, tile), _load(v_ref, tile))
                    return dist + jnp.sum(tmomentum.mahalanobis_terms(g, m, v, hp.eps))

                dist = jnp.minimum(_fold(pieces, add_dist, jnp.float32(0.0)), _F32_MAX)
                weight_sum = _pick(stats["weight_sum"], li)
                # The elementwise maths of atmom.optim.tmomentum on this leaf's scalars, so the two
                # backends cannot drift apart.
                if adaptive:
                    z_mean, z_var = _pick(stats["z_mean"], li), _pick(stats["z_var"], li)
                    z_mean, z_var, k = tmomentum.aeschliman_step(
                        z_mean, z_var, dist, float(trigamma[li]), hp.dof_decay, hp.eps)
                else:
                    k = _pick(stats["k"], li)
                w = tmomentum.student_t_weight(dist, k, float(sizes[li]))
                beta, one_minus, new_w = tmomentum.momentum_coefficients(
                    weight_sum, w, k, hp.b1, hp.weight_rule)
                new = {"weight_sum": new_w}
                if adaptive:
                    new.update(z_mean=z_mean, z_var=z_var, k=k)
                stats = {**stats, **{name: _put(stats[name], li, value)
                                     for name, value in new.items()}}
            else:
                beta, one_minus = hp.b1, 1.0 - hp.b1

            # A chunk's m and v are read again rather than kept from the sums above: fewer
            # live tiles, and the second read comes from the cache.
            def apply(carry, tile, g):
                m_prev = m_old if single else _load(m_ref, tile)
                v_prev = v_old if single else _load(v_ref, tile)
                p_prev = _load(p_ref, tile) if p is None else p
                m = one_minus * g + beta * m_prev
                v = jnp.minimum((1.0 - hp.b2) * (g * g) + hp.b2 * v_prev, _F32_MAX)
                step = (m / bc1) / (jnp.sqrt(v / bc2) + hp.eps)
                _store(outs[("p", key)], tile, p_prev - hp.lr * step)
                _store(outs[("m", key)], tile, m)
                _store(outs[("v", key)], tile, v)
                return carry

            _fold(pieces, apply, jnp.int32(0))
            return stats

        return update

    def forward_kernel(ins, outs):
        """The forward pass, the NLL, the head's gradients and update, and the gradient that
        reaches the last hidden layer. Each layer's normalised pre-activation and inverse std go
        to memory for the backward kernels."""
        bc1, bc2, stats = begin(ins)
        update = updater(ins, outs, bc1, bc2)
        x = _load(ins["x"], _grid_tile((batch_size, ds), (bp, pads[0])))
        for layer in range(n_hidden):
            w_tile, b_tile = dense_tiles(layer)
            kernel_k, bias_k, scale_k, shift_k = layer_keys(layer)
            width = float(dims[layer + 1])
            cols = jnp.arange(pads[layer + 1])[None, :] < dims[layer + 1]
            h = plgpu.dot(x, _load(ins[("p", kernel_k)], w_tile))
            h = h + _load(ins[("p", bias_k)], b_tile)[None, :]
            mean = jnp.sum(h, axis=1) / width
            var = jnp.maximum(jnp.sum(h * h, axis=1) / width - mean * mean, 0.0)
            rstd = jax.lax.rsqrt(var + _LN_EPS)
            xhat = jnp.where(cols, (h - mean[:, None]) * rstd[:, None], 0.0)
            plgpu.store(outs["acts"].at[jnp.int32(layer), pl.ds(0, bp), pl.ds(0, pads[layer + 1])],
                        xhat)
            plgpu.store(outs["rstd"].at[jnp.int32(layer), pl.ds(0, bp)], rstd)
            scale = _load(ins[("p", scale_k)], b_tile)
            shift = _load(ins[("p", shift_k)], b_tile)
            x = jnp.maximum(xhat * scale[None, :] + shift[None, :], 0.0)

        # Head: mean and bounded log-std from two column windows of the last Dense.
        hpad = pads[-1]
        km_tile = _grid_tile((dims[-1], da), (hpad, ap), part=0)
        ks_tile = _grid_tile((dims[-1], da), (hpad, ap), part=1)
        bm_tile = _grid_tile((da,), (ap,), part=0)
        bs_tile = _grid_tile((da,), (ap,), part=1)
        w_mean, w_ls = _load(ins[("p", head_k)], km_tile), _load(ins[("p", head_k)], ks_tile)
        mean = plgpu.dot(x, w_mean) + _load(ins[("p", head_b)], bm_tile)[None, :]
        raw = plgpu.dot(x, w_ls) + _load(ins[("p", head_b)], bs_tile)[None, :]
        act_tile = _grid_tile((batch_size, da), (bp, ap))
        actions = _load(ins["a"], act_tile)
        valid = act_tile[1]
        t = jnp.tanh(raw)
        log_std = policy.log_std_min + 0.5 * span * (t + 1.0)
        inv_std = jnp.exp(-log_std)
        z = (actions - mean) * inv_std
        nll = jnp.where(valid, 0.5 * z * z + log_std + _HALF_LOG_2PI, 0.0)
        loss = jnp.sum(nll) / batch_size
        plgpu.store(outs["loss"].at[pl.ds(0, 1)], jnp.full((1,), loss, jnp.float32))
        d_mean = jnp.where(valid, -(z * inv_std) / batch_size, 0.0)
        d_raw = jnp.where(valid, (1.0 - z * z) / batch_size * (0.5 * span) * (1.0 - t * t), 0.0)
        dx = (plgpu.dot(d_mean, w_mean, trans_b=True)
              + plgpu.dot(d_raw, w_ls, trans_b=True))
        plgpu.store(outs["dx"].at[pl.ds(0, bp), pl.ds(0, hpad)], dx)
        stats = update(head_k, [(km_tile, const(plgpu.dot(x, d_mean, trans_a=True))),
                                (ks_tile, const(plgpu.dot(x, d_raw, trans_a=True)))], stats)
        stats = update(head_b, [(bm_tile, const(jnp.sum(d_mean, axis=0))),
                                (bs_tile, const(jnp.sum(d_raw, axis=0)))], stats)
        finish(outs, stats)

    def layer_kernel(layer, ins, outs):
        """Backward through hidden layer ``layer`` (its ReLU, LayerNorm and Dense) from the
        gradient at its output, the update of its four leaves, and the gradient at its input."""
        bc1, bc2, stats = begin(ins)
        update = updater(ins, outs, bc1, bc2)
        w_tile, b_tile = dense_tiles(layer)
        kernel_k, bias_k, scale_k, shift_k = layer_keys(layer)
        width = float(dims[layer + 1])
        cols = jnp.arange(pads[layer + 1])[None, :] < dims[layer + 1]
        scale = _load(ins[("p", scale_k)], b_tile)
        shift = _load(ins[("p", shift_k)], b_tile)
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
                        plgpu.dot(d_h, _load(ins[("p", kernel_k)], w_tile), trans_b=True))
        stats = update(scale_k, [(b_tile, const(jnp.sum(dy * xhat, axis=0)))], stats, p=scale)
        stats = update(shift_k, [(b_tile, const(jnp.sum(dy, axis=0)))], stats, p=shift)

        def layer_input(start, rows):
            """Columns ``start:`` of the layer's input in a window of ``rows`` (as the rows of
            its weight's tile from :func:`_grid_tile`, masked alike): the observations, or the
            ReLU of the LayerNorm below (its parameters not yet updated) from the stored
            normalised activations."""
            first = _first_row(start, rows, dims[layer])
            if layer == 0:
                r = jnp.arange(bp)[:, None]
                c = first + jnp.arange(rows)[None, :]
                return _load(ins["x"], ((pl.ds(0, bp), pl.ds(first, rows)),
                                        (r < batch_size) & (c >= start) & (c < ds)))
            # Masked entries of the LayerNorm's scale and shift zero the columns outside.
            window = _grid_tile((dims[layer],), (rows,), start=start)
            below_scale = _load(ins[("below", _norm(layer - 1, "scale"))], window)
            below_shift = _load(ins[("below", _norm(layer - 1, "bias"))], window)
            below = plgpu.load(ins["acts"].at[jnp.int32(layer - 1), pl.ds(0, bp),
                                              pl.ds(first, rows)])
            return jnp.maximum(below * below_scale[None, :] + below_shift[None, :], 0.0)

        rows = min(_ROW_CHUNK, pads[layer])

        def chunk(c):
            start = c * rows
            tile = _grid_tile((dims[layer], dims[layer + 1]), (rows, pads[layer + 1]), start=start)
            return tile, plgpu.dot(layer_input(start, rows), d_h, trans_a=True)

        stats = update(kernel_k, _Chunks(-(-dims[layer] // rows), chunk), stats)
        stats = update(bias_k, [(b_tile, const(jnp.sum(d_h, axis=0)))], stats)
        finish(outs, stats)

    def view(key, x):
        # The head's columns are [mean | log-std]; a (..., 2, da) view lets the kernel load each
        # half as a tile that starts at 0.
        return x.reshape(*x.shape[:-1], 2, da) if key in head else x

    def call(body, name, inputs, outputs, interpreted, warps):
        """One ``pallas_call`` of ``body(ins, outs)`` over dicts of named refs; outputs named
        like an input update it in place."""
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

    def like(a):
        return jax.ShapeDtypeStruct(a.shape, a.dtype)

    def step(net, opt_state, obs, actions):
        inner = opt_state[0]
        count = optax.safe_increment(inner.count)
        bc = jnp.stack([1 - hp.b1 ** count, 1 - hp.b2 ** count]).astype(jnp.float32)
        stats = {name: getattr(inner, name) for name in stat_names}
        trees = zip("pmv", (net, inner.mu, inner.nu), strict=True)
        leaves = {(kind, key): view(key, tree[key[0]][key[1]])
                  for kind, tree in trees for key in order}
        obs = obs.astype(jnp.float32)
        interpreted = jax.default_backend() != "gpu" if interpret is None else interpret
        f32 = functools.partial(jax.ShapeDtypeStruct, dtype=jnp.float32)

        def own_leaves(keys):
            return {(kind, key): leaves[(kind, key)] for key in keys for kind in "pmv"}

        own = own_leaves(head)
        inputs = {"x": obs, "a": actions.astype(jnp.float32), "bc": bc, **stats,
                  **{("p", key): leaves[("p", key)] for key in order if key not in head}, **own}
        out = call(forward_kernel, "bc_step_forward", inputs,
                   {"loss": f32((1,)), **{n: like(a) for n, a in stats.items()},
                    **{n: like(a) for n, a in own.items()},
                    "acts": f32((n_hidden, bp, acts_width)), "rstd": f32((n_hidden, bp)),
                    "dx": f32((bp, pads[-1]))}, interpreted, FORWARD_WARPS)
        loss, acts, rstd, dx = out["loss"][0], out["acts"], out["rstd"], out["dx"]
        leaves.update({n: out[n] for n in own})
        stats = {n: out[n] for n in stats}
        for layer in reversed(range(n_hidden)):
            own = own_leaves(layer_keys(layer))
            inputs = {"bc": bc, **stats, "dx": dx, "acts": acts, "rstd": rstd, **own}
            outputs = {**{n: like(a) for n, a in stats.items()},
                       **{n: like(a) for n, a in own.items()}}
            if layer > 0:
                inputs.update({("below", key): leaves[("p", key)]
                               for key in layer_keys(layer - 1)[2:]})
                outputs["dx_below"] = f32((bp, pads[layer]))
            else:
                inputs["x"] = obs
            out = call(functools.partial(layer_kernel, layer), f"bc_step_layer{layer}", inputs,
                       outputs, interpreted, LAYER_WARPS)
            dx = out.get("dx_below")
            leaves.update({n: out[n] for n in own})
            stats = {n: out[n] for n in stats}

        new_net = jax.tree.map(lambda x: x, net)
        mu = jax.tree.map(lambda x: x, inner.mu)
        nu = jax.tree.map(lambda x: x, inner.nu)
        for key in order:
            for kind, tree in zip("pmv", (new_net, mu, nu), strict=True):
                tree[key[0]][key[1]] = leaves[(kind, key)].reshape(tree[key[0]][key[1]].shape)
        return new_net, (inner._replace(count=count, mu=mu, nu=nu, **stats), *opt_state[1:]), loss

    return step
