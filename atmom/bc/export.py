"""Export a demonstration dataset as a Minari dataset (Farama's offline-RL datasets, ``minari``
0.5): ``python -m atmom.bc.export demos/TASK.hdf5 --minari atmom/TASK/demos-v0`` or
:func:`to_minari`, under Minari's datasets folder (``MINARI_DATASETS_PATH``, else
``~/.minari/datasets``; ``--root`` picks another).

One Minari episode per episode, in file order: ``observations`` (T + 1, ds) with the one after
the last step from ``next_obs``, ``actions``, ``rewards``, ``terminations`` / ``truncations`` at
the last step of a successful / unsuccessful demo, and ``infos`` with ``deviation`` and
``amateur`` (T + 1,) flags (entry 0 belongs to the reset). The spaces are ``Box`` es with the
dataset's task facts, else the recorded actions' range and unbounded observations
(``docs/demos.md``, "Minari").
"""

from __future__ import annotations

import argparse
import contextlib
import os
import shutil
import sys
import warnings
from collections.abc import Iterator
from typing import Any

import numpy as np

from atmom._extras import needs_extra
from atmom.bc import data as atdata
from atmom.cli import check_terminated, guarded


@contextlib.contextmanager
def _datasets_root(root: str | os.PathLike | None) -> Iterator[None]:
    """Minari finds its folder in the environment only; point it at ``root`` for the call."""
    if root is None:
        yield
        return
    previous = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = os.fspath(os.path.abspath(root))
    try:
        yield
    finally:
        if previous is None:
            del os.environ["MINARI_DATASETS_PATH"]
        else:
            os.environ["MINARI_DATASETS_PATH"] = previous


def _episode_arrays(e: atdata.Episode, drop_last_step: bool,
                    fill_rewards: float | None) -> dict[str, Any] | None:
    """One episode as Minari's buffers, or None when dropping its last step leaves nothing."""
    obs, actions, deviation, rewards = e.obs, e.actions, e.deviation, e.rewards
    if e.next_obs is not None:
        observations = np.concatenate([obs, e.next_obs[-1:]])
    else:
        # obs[t + 1] is the observation after step t; the one after the last step is unknown.
        observations, actions, deviation = obs, actions[:-1], deviation[:-1]
        rewards = None if rewards is None else rewards[:-1]
    t = actions.shape[0]
    if t == 0:
        return None
    if rewards is None:
        rewards = np.full(t, fill_rewards, np.float32)
    last = np.zeros(t, bool)
    last[-1] = True
    # An episode cut short by drop_last_step did not reach its end: truncated, not terminated.
    ended = e.next_obs is not None
    return {"observations": observations.astype(np.float32), "actions": actions.astype(np.float32),
            "rewards": rewards.astype(np.float64), "terminations": last & (e.success and ended),
            "truncations": last & (not (e.success and ended)),
            "infos": {"deviation": np.concatenate([[False], deviation]),
                      "amateur": np.full(t + 1, e.operator == "amateur")}}


def _spaces(gym, facts, episodes):
    """Minari's observation and action ``Box`` es, and a sentence on their bounds."""
    obs = gym.spaces.Box(*(np.array([s * np.inf if v is None else v for v in facts.get(
        k, [None] * facts["obs_dim"])], np.float32) for s, k in ((-1, "obs_low"), (1, "obs_high"))))
    actions = np.concatenate([e.actions for e in episodes])
    act = gym.spaces.Box(*(np.asarray(facts.get(k, f(actions, 0)), np.float32)
                           for k, f in (("action_low", np.min), ("action_high", np.max))))
    known = int(np.sum(np.isfinite(obs.low) | np.isfinite(obs.high)))
    source = "the task's" if "action_low" in facts else "the recorded actions' range"
    return obs, act, (f"Action bounds: {source}. Observation bounds: the task's for {known} of "
                      f"{obs.shape[0]} components, the others unbounded.")


def _description(ds: atdata.Dataset, facts, split: str | None, dropped: bool, fill,
                 bounds: str) -> str:
    layout = ", ".join(f"{k} ({w})" for k, w in facts["obs_keys"])
    lines = [
        f"Demonstrations of {ds.task} (atmom): scripted expert and amateur operators"
        f"{'' if split is None else f', split {split!r}'}.",
        f"Observation layout: {layout}.",
        bounds,
        "infos: 'deviation' (the step was an amateur deviation), 'amateur' (amateur episode).",
    ]
    if dropped:
        lines.append("The last step of each episode was dropped (no next observation in the file).")
    if fill is not None:
        lines.append(f"Rewards were not recorded; every reward is {fill}.")
    return " ".join(lines)


def to_minari(source: str | os.PathLike | atdata.Dataset, dataset_id: str, *,
              root: str | os.PathLike | None = None, split: str | None = None,
              drop_last_step: bool = False, fill_rewards: float | None = None,
              author: str | None = None, author_email: str | None = None,
              code_permalink: str | None = None):
    """Write ``source`` (a dataset file or a :class:`~atmom.bc.data.Dataset`) as the Minari
    dataset ``dataset_id`` and return it (a ``minari.MinariDataset``).

    Args:
      source: a file that :func:`atmom.bc.data.read` reads, or a dataset in memory.
      dataset_id: Minari's ``(namespace/)(env_name/)dataset_name-v(version)``; must not exist yet.
      root: Minari's datasets folder for this call (default: ``MINARI_DATASETS_PATH`` or
        ``~/.minari/datasets``).
      split: export only this split's episodes (a key of ``masks``, e.g. ``"train_expert"``).
      drop_last_step: for episodes without ``next_obs``, drop the last step instead of refusing.
      fill_rewards: for episodes without ``rewards``, this constant reward instead of refusing.
      author, author_email, code_permalink: Minari's dataset metadata.

    Raises:
      DatasetError: the source is invalid or lacks what Minari needs (and no fallback is given).
      ValueError: Minari refuses the id (bad syntax, or the dataset exists).
    """
    with needs_extra("minari", "atmom.bc.export (Minari datasets)"):  # the optional extra
        import gymnasium as gym
        import minari
        from minari.data_collector import EpisodeBuffer
        from minari.storage.datasets_root_dir import get_dataset_path
    ds = source if isinstance(source, atdata.Dataset) else atdata.read(source)
    episodes = ds.episodes if split is None else ds.split(split)
    if not episodes:
        raise atdata.DatasetError(f"split {split!r} has no episodes to export")
    missing_obs = any(e.next_obs is None for e in episodes)
    missing_rewards = any(e.rewards is None for e in episodes)
    if missing_obs and not drop_last_step:
        raise atdata.DatasetError("episodes have no next_obs, and Minari needs the observation "
                                  "after the last step: export a file written with next_obs, or "
                                  "pass drop_last_step=True (--drop-last-step)")
    if missing_rewards and fill_rewards is None:
        raise atdata.DatasetError("episodes have no rewards, which Minari needs: export a file "
                                  "written with rewards, or pass fill_rewards=<constant> "
                                  "(--fill-rewards)")
    buffers = []
    for e in episodes:
        arrays = _episode_arrays(e, drop_last_step, fill_rewards)
        if arrays is not None:
            buffers.append(EpisodeBuffer(id=len(buffers), **arrays))
    if not buffers:
        raise atdata.DatasetError("no episode has more than one step: nothing left to export")
    facts = atdata.task_facts(ds.episodes, ds.task, ds.metadata)
    obs_space, act_space, bounds = _spaces(gym, facts, episodes)
    with warnings.catch_warnings(), _datasets_root(root):
        folder = get_dataset_path(dataset_id)
        existed = os.path.exists(folder)
        try:
            check_terminated()
            # No Gymnasium env made these demos: Minari's two warnings about a missing env spec
            # and evaluation env (not those about the author's fields) would say nothing new.
            warnings.filterwarnings("ignore", "`eval_env` is set to None", UserWarning)
            warnings.filterwarnings("ignore", "env_spec is None", UserWarning)
            return minari.create_dataset_from_buffers(
                dataset_id, buffers, observation_space=obs_space, action_space=act_space,
                algorithm_name="atmom envs.demos: scripted expert and amateur operators",
                author=author, author_email=author_email, code_permalink=code_permalink,
                description=_description(ds, facts, split, missing_obs,
                                         fill_rewards if missing_rewards else None, bounds),
                data_format="hdf5")
        except BaseException:
            # Leave no half-made dataset behind (but never touch one that was there before).
            if not existed and os.path.exists(folder):
                shutil.rmtree(folder)
            raise


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m atmom.bc.export", description="Export an atmom "
                                "demonstration file to another tool's dataset format.")
    p.add_argument("file", help="the .hdf5 dataset file (atmom.bc.data format)")
    p.add_argument("--minari", metavar="DATASET_ID", required=True,
                   help="write a Minari dataset with this id, e.g. atmom/TASK/demos-v0")
    p.add_argument("--root", help="Minari's datasets folder (default: MINARI_DATASETS_PATH or "
                   "~/.minari/datasets)")
    p.add_argument("--split", help="export only this split (expert, amateur, train_expert, ...)")
    p.add_argument("--drop-last-step", action="store_true",
                   help="for a file without next_obs, drop each episode's last step")
    p.add_argument("--fill-rewards", type=float, metavar="R",
                   help="for a file without rewards, use this constant reward")
    p.add_argument("--author")
    p.add_argument("--author-email")
    p.add_argument("--code-permalink")
    p.add_argument("--quiet", action="store_true", help="print nothing but errors")
    return p


def _main(argv) -> int:
    args = _parser().parse_args(argv)
    try:
        with warnings.catch_warnings():
            # Minari warns about every optional metadata field left out; the CLI has flags.
            warnings.simplefilter("ignore", UserWarning)
            dataset = to_minari(args.file, args.minari, root=args.root, split=args.split,
                                drop_last_step=args.drop_last_step, fill_rewards=args.fill_rewards,
                                author=args.author, author_email=args.author_email,
                                code_permalink=args.code_permalink)
    except (ValueError, OSError, ModuleNotFoundError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    if not args.quiet:
        print(f"{args.minari}: {dataset.total_episodes} episodes, {dataset.total_steps} steps")
    return 0


def main(argv=None) -> int:
    return guarded("atmom.bc.export", lambda: _main(argv))


__all__ = ["main", "to_minari"]

if __name__ == "__main__":
    sys.exit(main())
