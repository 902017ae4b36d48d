"""Time of checkpoint saves and restores of a real fit's tree (the paper's 5x100 policy, At-Adam).

    python benchmarks/checkpoint_io.py [--seeds 8] [--saves 10]

First a short ``fit`` gives the tree a run checkpoints (every seed's state and curves). Then, on
that tree: ``--saves`` saves and one restore through the module functions
(``checkpoint.save`` / ``checkpoint.restore``, which open a manager per call), and the same through
one :class:`atmom.bc.checkpoint.Checkpointer` kept open, as ``fit`` does. Last, the wall time of a
``fit`` that checkpoints after every chunk against the same fit without checkpoints. Medians of
the per-call times (restores: of 5), in milliseconds; the fit times include each call's
compilation.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from synthetic import synthetic_bc  # noqa: E402

from atmom.bc import checkpoint as ckpt  # noqa: E402
from atmom.bc.fit import _program, fit  # noqa: E402
from atmom.bc.train import TrainConfig, seed_keys  # noqa: E402


def _timed(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return 1e3 * (time.perf_counter() - t0)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, default=8)
    p.add_argument("--saves", type=int, default=10)
    p.add_argument("--steps", type=int, default=200, help="of the timed fit, one chunk per 20")
    args = p.parse_args(argv)

    data = synthetic_bc(2000, 200, seed=1, scale=2.0)
    config = TrainConfig(optimizer="at_adam", optimizer_kwargs={"dof_decay": 0.999},
                         num_steps=args.steps, eval_every=20, log_dof_every=20, chunk_size=20)
    seeds = list(range(1, args.seeds + 1))
    prog = _program(config, (data.obs.shape[1], data.actions.shape[1]))
    state = jax.device_get(jax.vmap(prog.init)(seed_keys(seeds)))
    history = {"val_nll": np.zeros((len(seeds), 10), np.float32)}
    tree = {"state": state, "history": history}
    like = jax.tree.map(lambda x: jax.ShapeDtypeStruct(np.shape(x), np.asarray(x).dtype), tree)
    nbytes = sum(np.asarray(x).nbytes for x in jax.tree.leaves(tree))
    print(f"tree: {len(jax.tree.leaves(tree))} arrays, {nbytes / 1e6:.2f} MB "
          f"({args.seeds} seeds); orbax {ckpt.ocp.__version__}, jax {jax.__version__}")
    meta = {"fingerprint": "bench"}

    with tempfile.TemporaryDirectory() as folder:
        d = Path(folder) / "per_call"
        saves = [_timed(lambda s=s: ckpt.save(d, s, tree, meta)) for s in range(args.saves)]
        restore = statistics.median(_timed(lambda: ckpt.restore(d, like)) for _ in range(5))
        print(f"manager per call:  save {statistics.median(saves):7.1f} ms, "
              f"restore {restore:7.1f} ms")
        opens = [_timed(lambda: ckpt._manager(d, create=False).close()) for _ in range(args.saves)]
        print(f"opening and closing a manager: {statistics.median(opens):7.1f} ms")
        if hasattr(ckpt, "Checkpointer"):
            d = Path(folder) / "one_manager"
            with ckpt.Checkpointer(d) as c:
                saves = [_timed(lambda s=s: c.save(s, tree, meta)) for s in range(args.saves)]
                restore = statistics.median(_timed(lambda: c.restore(like)) for _ in range(5))
            print(f"one Checkpointer:  save {statistics.median(saves):7.1f} ms, "
                  f"restore {restore:7.1f} ms")

        fit(config, data, seeds, progress=False)  # compiles the chunk function
        plain = _timed(lambda: fit(config, data, seeds, progress=False))
        with_ckpt = _timed(lambda: fit(config, data, seeds, progress=False,
                                       checkpoint_dir=str(Path(folder) / "fit")))
        resumed = _timed(lambda: fit(config, data, seeds, progress=False,
                                     checkpoint_dir=str(Path(folder) / "fit"), resume=True))
    n_chunks = args.steps // config.chunk_size
    print(f"fit, {args.steps} steps in {n_chunks} chunks: {plain / 1e3:.2f} s without checkpoints, "
          f"{with_ckpt / 1e3:.2f} s with one per chunk ({(with_ckpt - plain) / n_chunks:.0f} ms "
          f"per checkpoint); resuming the finished run {resumed / 1e3:.2f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
