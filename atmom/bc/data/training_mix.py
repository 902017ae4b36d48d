"""The training mix of an experiment: the flat (s, a) pairs of chosen expert and amateur
episodes and the expert validation pairs (:func:`mix`, :class:`TrainingMix`)."""

from __future__ import annotations

import dataclasses
import hashlib
from collections.abc import Sequence

import numpy as np

from atmom.bc.data.episodes import Dataset, Episode


@dataclasses.dataclass(frozen=True)
class TrainingMix:
    """The flat (s, a) pairs of one experiment's training set, and the expert validation set;
    ``alpha`` is the amateur share of training pairs (the paper's contamination ratio)."""

    task: str
    obs: np.ndarray
    actions: np.ndarray
    val_obs: np.ndarray
    val_actions: np.ndarray
    is_amateur: np.ndarray
    deviation: np.ndarray
    episode_index: np.ndarray
    alpha: float
    n_expert: int
    n_amateur: int
    n_valid: int

    def __post_init__(self):
        n = self.obs.shape[0]
        per_pair = ("actions", "is_amateur", "deviation", "episode_index")
        bad = [k for k in per_pair if getattr(self, k).shape[0] != n]
        if self.obs.ndim != 2 or self.actions.ndim != 2 or bad:
            raise ValueError(f"TrainingMix arrays disagree with obs {self.obs.shape}: {bad}")
        if self.val_obs.shape[0] != self.val_actions.shape[0]:
            raise ValueError(f"val_obs has {self.val_obs.shape[0]} rows, val_actions "
                             f"{self.val_actions.shape[0]}")
        if not 0.0 <= self.alpha <= 1.0:
            raise ValueError(f"alpha must be in [0, 1], got {self.alpha}")

    @property
    def num_pairs(self) -> int:
        return int(self.obs.shape[0])

    @property
    def digest(self) -> str:
        """SHA-256 (16 hex digits) of exactly what a trainer reads: the training and validation
        pairs in order, with their shapes and dtypes. Two mixes train alike iff it matches."""
        h = hashlib.sha256()
        for x in (self.obs, self.actions, self.val_obs, self.val_actions):
            x = np.ascontiguousarray(x)
            h.update(f"{x.dtype.str}{x.shape}".encode())
            h.update(x.tobytes())
        return h.hexdigest()[:16]


def select_pairs(data: TrainingMix, keep) -> TrainingMix:
    """The mix restricted to the training pairs where ``keep`` (a boolean mask over them) holds,
    in their order; ``alpha``, ``n_expert`` and ``n_amateur`` (episodes with a kept pair) describe
    the kept pairs, as if they were the whole training set. The validation pairs are unchanged."""
    keep = np.asarray(keep)
    if keep.dtype != bool or keep.shape != (data.num_pairs,):
        raise ValueError(f"keep must be a boolean mask of shape ({data.num_pairs},), got "
                         f"{keep.dtype} {keep.shape}")
    if not keep.any():
        raise ValueError("select_pairs would keep no training pair")
    is_amateur, episode_index = data.is_amateur[keep], data.episode_index[keep]
    return dataclasses.replace(data, obs=data.obs[keep], actions=data.actions[keep],
                               is_amateur=is_amateur, deviation=data.deviation[keep],
                               episode_index=episode_index, alpha=float(is_amateur.mean()),
                               n_expert=int(np.unique(episode_index[~is_amateur]).size),
                               n_amateur=int(np.unique(episode_index[is_amateur]).size))


def glitch(data: TrainingMix, rate: float, low, high, *, seed: int = 0) -> TrainingMix:
    """Sparse glitches: ``round(rate * N)`` of the ``N`` training pairs, drawn without replacement
    from ``seed`` and the mix alone (those of a lower rate among a higher one's), get an action
    uniform over the box ``[low, high]`` (the dataset's ``action_low``/``action_high``: an action
    unrelated to its state) and are flagged in ``deviation``; the validation pairs stay clean."""
    low, high = (np.asarray(b, np.float32).reshape(-1) for b in (low, high))
    if isinstance(rate, bool) or not isinstance(rate, int | float) or not 0 <= rate < 1:
        raise ValueError(f"glitch rate must be a number in [0, 1), got {rate!r}")
    dim = data.actions.shape[1]
    if low.shape != (dim,) or high.shape != (dim,) or not np.all(np.isfinite(low) & (low < high)):
        raise ValueError(f"glitch bounds must be finite with low < high, {dim} each; got "
                         f"{low.tolist()} / {high.tolist()}")
    # One order and one replacement action per pair, whatever the rate: the glitched pairs of a
    # lower rate are a subset of a higher one's, with the same actions.
    rng = np.random.default_rng([seed, 0x611C])
    order = rng.permutation(data.num_pairs)
    replacement = rng.uniform(low, high, size=(data.num_pairs, dim)).astype(data.actions.dtype)
    idx = order[: int(round(rate * data.num_pairs))]
    actions, deviation = data.actions.copy(), data.deviation.copy()
    actions[idx] = replacement[idx]
    deviation[idx] = True
    return dataclasses.replace(data, actions=actions, deviation=deviation)


def _flatten(episodes: Sequence[Episode], dims: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    if not episodes:
        return np.zeros((0, dims[0]), np.float32), np.zeros((0, dims[1]), np.float32)
    return np.concatenate([e.obs for e in episodes]), np.concatenate([e.actions for e in episodes])


def mix(dataset: Dataset, n_expert: int, n_amateur: int, *, seed: int = 0,
        n_valid: int | None = None) -> TrainingMix:
    """Build the training mix: the first ``n_expert`` train-expert and first ``n_amateur`` amateur
    episodes, flattened to (s, a) pairs and permuted with ``seed`` (so any prefix is a fair
    sample), plus the first ``n_valid`` (default: all) validation episodes."""
    if not isinstance(dataset, Dataset):
        raise TypeError("mix needs a Dataset (from atmom.bc.data.read), got "
                        f"{type(dataset).__name__}")
    train_expert, amateur = dataset.split("train_expert"), dataset.split("amateur")
    valid = dataset.split("valid_expert")
    n_valid = len(valid) if n_valid is None else n_valid
    for name, want, have in (("n_expert", n_expert, len(train_expert)),
                             ("n_amateur", n_amateur, len(amateur)),
                             ("n_valid", n_valid, len(valid))):
        if not isinstance(want, int | np.integer) or not 0 <= want <= have:
            raise ValueError(f"{name}={want!r} must be an integer in [0, {have}] for this dataset")
    if n_expert + n_amateur == 0:
        raise ValueError("the mix needs at least one episode (n_expert + n_amateur > 0)")
    chosen_idx = dataset.masks["train_expert"][:n_expert] + dataset.masks["amateur"][:n_amateur]
    chosen = [dataset.episodes[i] for i in chosen_idx]
    dims = (chosen[0].obs.shape[1], chosen[0].actions.shape[1])
    obs, actions = _flatten(chosen, dims)
    is_amateur = np.concatenate([np.full(e.num_samples, e.operator == "amateur") for e in chosen])
    deviation = np.concatenate([e.deviation for e in chosen])
    episode_index = np.concatenate(
        [np.full(e.num_samples, i, np.int32) for i, e in zip(chosen_idx, chosen, strict=True)]
    )
    perm = np.random.default_rng(seed).permutation(obs.shape[0])
    val_obs, val_actions = _flatten(valid[:n_valid], dims)
    return TrainingMix(task=dataset.task, obs=obs[perm], actions=actions[perm], val_obs=val_obs,
                       val_actions=val_actions, is_amateur=is_amateur[perm],
                       deviation=deviation[perm], episode_index=episode_index[perm],
                       alpha=float(is_amateur.mean()), n_expert=n_expert, n_amateur=n_amateur,
                       n_valid=n_valid)
