"""Many seeds (and models) over many devices, with JAX's own sharding.

Every batched program of atmom (``jax.vmap(train)`` over seed keys, ``evaluate`` over stacked
models) maps over a leading axis whose rows never talk to each other. That axis goes on a
:class:`jax.sharding.Mesh` (``NamedSharding(mesh, P(axis))``), everything else is replicated, and
XLA's partitioner gives each device its own block of rows. ``n`` rows are padded to a multiple of
the device count by repeating the last row (a valid key, model or state), whose results are
dropped again, so any row count works on any device count. Across hosts
(``jax.distributed.initialize()`` first), host arrays are placed with
``jax.make_array_from_callback`` and gathered back with :func:`to_host`. How to use it, and what
is sharded: ``docs/scaling.md``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import multihost_utils
from jax.sharding import Mesh, NamedSharding, PartitionSpec


def seed_mesh(devices: Sequence[jax.Device] | None = None, axis: str = "seeds") -> Mesh:
    """A one-axis mesh over ``devices`` (default: every device of every process), over which the
    rows of a stacked-per-seed pytree are split in the given order."""
    if not isinstance(axis, str) or not axis:
        raise ValueError(f"axis must be a non-empty string, got {axis!r}")
    devices = list(jax.devices() if devices is None else devices)
    if not devices:
        raise ValueError("devices is empty; a mesh needs at least one device")
    if not all(isinstance(d, jax.Device) for d in devices):
        raise ValueError(f"devices must be jax devices, got {[type(d).__name__ for d in devices]}")
    if len({d.id for d in devices}) != len(devices):
        raise ValueError(f"devices has duplicates: {[d.id for d in devices]}")
    return Mesh(np.asarray(devices, dtype=object), (axis,))


def _check_mesh(mesh) -> Mesh:
    if not isinstance(mesh, Mesh):
        raise ValueError(f"mesh must be a jax.sharding.Mesh, got {type(mesh).__name__}")
    return mesh


def num_shards(mesh: Mesh) -> int:
    """How many blocks the leading axis is split into: every device of the mesh holds one."""
    return int(_check_mesh(mesh).size)


def padded_size(n: int, mesh: Mesh) -> int:
    """``n`` rounded up to a multiple of the mesh's device count."""
    if not isinstance(n, int | np.integer) or isinstance(n, bool) or n < 1:
        raise ValueError(f"row count must be a positive int, got {n!r}")
    d = num_shards(mesh)
    return -(-int(n) // d) * d


def row_sharding(mesh: Mesh) -> NamedSharding:
    """Leading axis split over all axes of the mesh, the other axes whole."""
    return NamedSharding(_check_mesh(mesh), PartitionSpec(tuple(mesh.axis_names)))


def replicated(mesh: Mesh) -> NamedSharding:
    """A full copy on every device of the mesh."""
    return NamedSharding(_check_mesh(mesh), PartitionSpec())


def leading_size(tree) -> int:
    """The common leading-axis length of every array leaf of ``tree``."""
    leaves = jax.tree.leaves(tree)
    if not leaves:
        raise ValueError("the pytree has no array leaves")
    sizes = {np.shape(x)[0] if np.ndim(x) else None for x in leaves}
    if None in sizes or len(sizes) != 1:
        shown = sorted(s for s in sizes if s is not None)
        scalar = " and scalar leaves" if None in sizes else ""
        raise ValueError("expected a stacked pytree (one leading axis shared by every leaf), got "
                         f"leading sizes {shown}{scalar}")
    return int(sizes.pop())


def _is_global(x) -> bool:
    return isinstance(x, jax.Array) and not x.is_fully_addressable


def pad_rows(tree, size: int):
    """Every leaf padded along its leading axis to ``size`` rows by repeating its last row (numpy
    leaves on the host, jax arrays by a jitted program: no gather across processes)."""
    n = leading_size(tree)
    if size < n:
        raise ValueError(f"cannot pad {n} rows to fewer ({size})")
    if size == n:
        return tree

    def pad(x):
        if isinstance(x, jax.Array):
            return _pad_device(x, size)
        x = np.asarray(x)
        return np.concatenate([x, np.repeat(x[-1:], size - n, axis=0)])

    return jax.tree.map(pad, tree)


def _pad_device(x: jax.Array, size: int) -> jax.Array:
    return jax.jit(lambda v: jnp.concatenate([v, jnp.repeat(v[-1:], size - v.shape[0], 0)]))(x)


def unpad_rows(tree, n: int):
    """The first ``n`` rows of every leaf (drops what :func:`pad_rows` added)."""
    size = leading_size(tree)
    if not 1 <= n <= size:
        raise ValueError(f"cannot keep {n} of {size} rows")
    if n == size:
        return tree
    return jax.tree.map(lambda x: x[:n], tree)


def put(tree, sharding: NamedSharding):
    """Place every leaf with ``sharding``: host arrays through ``make_array_from_callback`` (each
    process fills only its own devices, so all processes pass the same global array), device
    arrays through a jitted identity (a resharding that also works across processes)."""

    def one(x):
        if isinstance(x, jax.Array):
            if x.sharding == sharding:
                return x
            return jax.jit(lambda v: v, out_shardings=sharding)(x)
        x = np.asarray(x)
        return jax.make_array_from_callback(x.shape, sharding, lambda idx: x[idx])

    return jax.tree.map(one, tree)


def shard_rows(tree, mesh: Mesh):
    """Pad ``tree``'s leading axis to a multiple of the device count and split it over ``mesh``:
    ``(sharded_tree, n)``, ``n`` the original row count, for :func:`unpad_rows`."""
    n = leading_size(tree)
    return put(pad_rows(tree, padded_size(n, mesh)), row_sharding(mesh)), n


def replicate(tree, mesh: Mesh):
    """A copy of ``tree`` on every device of ``mesh`` (datasets, statistics, shared keys)."""
    return put(tree, replicated(mesh))


def to_host(tree):
    """Numpy copies of every leaf, gathered from all processes where an array spans several."""
    leaves = jax.tree.leaves(tree)
    if any(_is_global(x) for x in leaves):
        return multihost_utils.process_allgather(tree, tiled=True)
    return jax.device_get(tree)


def shard_evaluate(evaluate_fn: Callable, mesh: Mesh) -> Callable:
    """``evaluate(stacked_params, keys) -> Rollouts`` with the model axis split over ``mesh``.

    ``evaluate_fn`` is what ``atmom.bc.evaluate.make_evaluate`` returns. The stacked parameters (any
    number of models ``M``: several optimizers' seeds may be concatenated into one model axis) are
    padded to a multiple of the device count and sharded; shared run keys ``[R]``, and so every
    run's start, are replicated, per-model keys ``[M, R]`` padded and split with the models, so each
    model meets the same starts as on one device. The result keeps the first ``M`` models, sharded
    over the mesh where ``M`` divides evenly.
    """
    rows, shared = row_sharding(mesh), replicated(mesh)
    # Wrapping the jitted evaluator fixes where its inputs and outputs live; its program is
    # inlined, so per device the computation is the one-device rollout of a block of models.
    sharded = {own: jax.jit(evaluate_fn, in_shardings=(rows, rows if own else shared),
                            out_shardings=rows) for own in (False, True)}

    def evaluate(stacked_params, keys):
        params, n = shard_rows(stacked_params, mesh)
        own = np.ndim(keys) == 3  # raw keys [M, R, 2]: one row of starts per model
        keys = shard_rows(keys, mesh)[0] if own else replicate(keys, mesh)
        return unpad_rows(sharded[own](params, keys), n)

    return evaluate


def sharded_vmap(fn: Callable[..., Any], mesh: Mesh) -> Callable[..., Any]:
    """``jax.jit(jax.vmap(fn))`` over the leading axis of its single argument, split over ``mesh``
    (any row count: rows are padded, then dropped), e.g.
    ``sharded_vmap(make_train(config, data), mesh)(seed_keys(seeds))``."""
    rows = row_sharding(mesh)
    program = jax.jit(jax.vmap(fn), in_shardings=rows, out_shardings=rows)

    def run(xs):
        xs, n = shard_rows(xs, mesh)
        return unpad_rows(program(xs), n)

    return run


__all__ = ["leading_size", "num_shards", "pad_rows", "padded_size", "put", "replicate",
           "replicated", "row_sharding", "seed_mesh", "shard_evaluate", "shard_rows",
           "sharded_vmap", "to_host", "unpad_rows"]
