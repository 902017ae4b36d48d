"""Masked power-of-two tiles for Pallas on Triton: how :mod:`atmom.bc.fused_step` loads and
stores leaves of any natural shape. Triton needs power-of-two tiles (and every dot dimension
>= 16), so a leaf is read as a padded tile whose entries past its end are masked; the arrays in
memory keep their natural shapes. Internal to the fused step; names may change."""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as plgpu

# Triton's dot needs every tile dimension >= 16.
MIN_TILE = 16


def pow2(n: int) -> int:
    return max(MIN_TILE, 1 << (int(n) - 1).bit_length())


class Chunks(NamedTuple):
    """``count`` tiles of one leaf, the ``c``-th given by ``piece(c) -> (tile, grad)`` for a
    traced ``c``: walked by a loop in the kernel rather than unrolled."""
    count: int
    piece: Callable


def fold(pieces, body, carry):
    """``body(carry, tile, grad) -> carry`` over a leaf's gradient tiles: unrolled for a list of
    ``(tile, grad_fn)``, a ``fori_loop`` for :class:`Chunks`. Triton's coalescing pass grows
    much faster than linearly with the number of loads and stores in a straight-line kernel
    (it walks the dependence slice of each one), so the weights' row chunks stay a loop."""
    if isinstance(pieces, Chunks):
        return jax.lax.fori_loop(0, pieces.count,
                                 lambda c, acc: body(acc, *pieces.piece(c)), carry)
    for tile, grad in pieces:
        carry = body(carry, tile, grad())
    return carry


def const(g):
    return lambda: g


def first_row(start, size: int, dim: int):
    """Where a ``size``-row window that covers rows ``start:`` of ``dim`` begins. A window that
    would run past the end is moved back to end at ``dim`` (Pallas rejects out-of-bounds slices
    that do not start at 0, and its interpreter clamps dynamic ones); rows before ``start`` are
    then masked. ``start`` is a Python int or, inside a chunk loop, a traced one."""
    if not isinstance(start, int):
        return jnp.minimum(start, max(dim - size, 0))
    if start == 0 or start + size <= dim:
        return start
    return dim - size


def grid_tile(shape, pad, part=None, start=0):
    """``(indexer, mask)`` of a masked load of a leaf of natural ``shape`` (1-D or 2-D) as a
    tile of the power-of-two shape ``pad`` covering the rows (entries) from ``start`` on: a row
    chunk of a matrix, a window of a vector (see :func:`first_row`). With ``part = j`` the leaf
    is viewed as ``(..., 2, n)`` (the head's mean and log-std halves) and the tile is half
    ``j``. Tiles starting at 0 run past the leaf's end, masked, the usual Pallas-on-Triton way to
    pad."""
    first = first_row(start, pad[0], shape[0])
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


def load(ref, tile):
    idx, mask = tile
    return plgpu.load(ref.at[idx], mask=mask, other=0.0)


def store(ref, tile, value):
    idx, mask = tile
    plgpu.store(ref.at[idx], value, mask=mask)


def pick(vec, i):
    """Entry ``i`` of a small vector as a scalar (Triton has no dynamic scalar indexing of
    tensors)."""
    return jnp.sum(jnp.where(jnp.arange(vec.shape[0]) == i, vec, 0.0))


def put(vec, i, value):
    return jnp.where(jnp.arange(vec.shape[0]) == i, value, vec)

