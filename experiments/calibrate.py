"""Calibration with plain Adam: each task's training length by a rule declared before the study's
rows run, and D'Claw's reset randomization, so that Adam on the experts-only mix succeeds in
60-85 % (neither floor nor ceiling). Nothing is tuned per optimizer: the outcome applies to every
row of the study.

    python -m experiments.calibrate --task all --out DIR [--models 32 --runs 50 --dry-run]

The rules (:class:`Rules`, recorded in the output):

* **Datasets**: generator seeds 900 + j (the study's replicates are 1..16), the task's paper sizes,
  skill 0.5, the task's calibrated env config (D'Claw's with the knob below).
* **Length**: Adam (lr 1e-3, batch 32, the task's eta), ``models`` seeds, on the dataset's
  experts-only and largest mixes (pairs tiled to :attr:`Rules.fixed_pairs`) for ``L_max`` steps,
  validation every ``eval_every``. ``NLL*(t)``: the mean over models of the best-so-far validation
  NLL. ``L`` is the smallest multiple ``t`` of ``length_step`` with, for both mixes,
  ``NLL*(t) - NLL*(L_max) <= tolerance * (NLL*(eval_every) - NLL*(L_max))`` (lower is better:
  95 % of the run's improvement made), else ``L_max`` (:func:`length_rule`).
* **Success at L**: the experts-only models' best-validation parameters *as of step L* (each
  model's best is snapshotted at every multiple of ``length_step`` of the one run, so no retraining
  and every grid length is reported too), ``runs`` fresh starts each
  (``fresh_keys(seeds, runs, dataset=seed)``); the rate with a BCa bootstrap over models and the
  pooled Wilson interval.
* **D'Claw's knob** (:func:`knob_env_config`, :func:`choose_knob`): ``s`` scales the reset
  randomization (finger, valve, damping noise; damping capped at 0.9); grid values are tried in
  increasing order, each with its own dataset and ``L_s``; the smallest ``s`` in the band is
  chosen; a bracket (above, then below the band) gets its midpoint once (seed 910 + index of the
  lower value); else the ``s`` nearest 72.5 %, marked outside the band. The grid stops at the first
  value below the band, and where the scripted expert succeeds in fewer than
  ``min_expert_success`` of its attempts (or the generator gives up).
* **Or D'Claw's random target** (``--knob target``): ``s`` is the half-width (rad) of each
  episode's target, ``pi + U(-s, s)`` (ROBEL's DClawTurnRandom draws its target too), over the
  grid 0.5, 1, 1.5, 2, 3, with the rule above (datasets 900 + index, midpoint, stops).
* **Or D'Claw's evaluation budget** (``--knob budget``, :func:`choose_budget`): the default
  reset (s = 1), one stage; success within each budget of ``budget_grid`` (200, 190, ..., 50
  steps) from the rollout of the task's own 200 (the first success counts, as the ``"ever"``
  rule does); the largest budget in the band is chosen, else the one nearest 72.5 %. The demos
  keep the task's budget: only the evaluation is shortened.

Each (task, s) stage lands in ``<out>/stages/`` atomically; a rerun reuses a stage of the same
settings and refuses one of other settings (``--force`` recomputes). ``<out>/calibration.json``
starts with ``{"qbchain": {"steps": L, "env_config": {...}}, "dclaw": {...}}``; the details follow
under ``"tasks"``; ``<out>/calibration.md`` is the short table.

Compiled programs: one training program per task (both mixes of every dataset: the pairs tiled to
one count, the validation pairs padded to ``n_valid x budget`` with zero weights), one evaluator
and one demo generator per env config (the knob values are constants of the env).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys
from collections.abc import Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from atmom._io import atomic_write_bytes, atomic_write_text, file_sha256
from atmom.bc import evaluate as ev
from atmom.cli import check_terminated, guarded, positive_int
from experiments import cli, results, rows, training
from experiments.config import calibrated_env
from experiments.runner import Cache, log, success_flags, timer

# JAX, MuJoCo and the envs are imported inside the functions that use them: with them at the top
# a bad flag took 19 s to report on the 2-core CPU under load, without them 5 s.

SCHEMA_VERSION = 1
STAGE_SCHEMA_VERSION = 1
TASKS = ("qbchain", "dclaw")
MAX_STEPS = {"qbchain": 80_000, "dclaw": 120_000}
# The task whose reset randomization the knob scales, the env fields it scales (their defaults
# are the base values: envs.dclaw.DClawConfig) and the damping noise's cap (it must stay < 1).
KNOB_TASK = "dclaw"
KNOB_FIELDS = ("finger_noise", "valve_noise", "damping_noise")
DAMPING_CAP = 0.9
# Each knob's grid, in increasing difficulty: the reset randomization's scale; the random
# target's half-width (rad, at most pi); the budget's grid is Rules.budget_grid.
KNOB_GRIDS = {"reset": (1.0, 2.0, 3.0, 4.0, 6.0), "target": (0.5, 1.0, 1.5, 2.0, 3.0),
              "budget": (1.0,)}
# The dry run's projection for one H100: training and MJX evaluation throughput, and seconds per
# compiled program or dataset (docs/benchmarks.md: a training loop 5-12 s, a rollout 18-37 s, the
# demo datasets 21-33 s for D'Claw and 39-53 s for qbchain, mostly compilation).
PROJECTED_MODEL_STEPS_S = 0.75e6
PROJECTED_ENV_STEPS_S = 1e5
PROJECTED_COMPILE_S = {"training": 10.0, "evaluator": 25.0}
PROJECTED_DATASET_S = {"qbchain": 45.0, "dclaw": 25.0}


@dataclasses.dataclass(frozen=True)
class Rules:
    """The declared calibration rules (module docstring); the defaults are the study's.

    ``sizes`` maps a task to ``(train experts, validation experts, amateurs)`` in place of its
    paper sizes (tiny test runs only); ``success_at`` ``"all"`` evaluates every grid length,
    ``"length"`` only ``L``."""

    models: int = 32
    runs: int = 50
    max_steps: int | None = None  # None: MAX_STEPS of the task
    length_step: int = 10_000
    eval_every: int = 1_000
    tolerance: float = 0.05
    learning_rate: float = 1e-3
    batch_size: int = 32
    fixed_pairs: int = 2**17
    data_seed: int = 900
    midpoint_seed: int = 910
    skill: float = 0.5
    band: tuple[float, float] = (0.60, 0.85)
    knob_grid: tuple[float, ...] | None = None  # None: the knob's own (KNOB_GRIDS)
    # D'Claw's knob: "reset" scales its reset randomization, "target" is the half-width of its
    # random target (rad), both over knob_grid; "budget" is the evaluation budget, the largest of
    # budget_grid in the band (the demos keep the task's own).
    knob: str = "reset"
    budget_grid: tuple[int, ...] = tuple(range(200, 40, -10))
    min_expert_success: float = 0.95
    demo_batch_size: int = 32
    success_at: str = "all"
    sizes: Mapping[str, tuple[int, int, int]] | None = None

    def __post_init__(self):
        for name in ("models", "runs", "length_step", "eval_every", "batch_size", "fixed_pairs",
                     "demo_batch_size"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"{name} must be a positive int, got {v!r}")
        if self.max_steps is not None and (not isinstance(self.max_steps, int)
                                           or self.max_steps < 1):
            raise ValueError(f"max_steps must be a positive int or None, got {self.max_steps!r}")
        if self.length_step % self.eval_every:
            raise ValueError(f"the length step {self.length_step} must be a multiple of "
                             f"eval_every {self.eval_every}")
        for task in TASKS:
            if self.max_steps_of(task) % self.length_step:
                raise ValueError(f"max steps {self.max_steps_of(task)} of {task} must be a "
                                 f"multiple of the length step {self.length_step}")
        lo, hi = self.band
        if not 0 <= lo <= hi <= 1:
            raise ValueError(f"band must be 0 <= low <= high <= 1, got {self.band}")
        if not 0 < self.tolerance < 1 or not 0 <= self.min_expert_success <= 1:
            raise ValueError("tolerance must be in (0, 1) and min_expert_success in [0, 1]")
        if self.knob not in KNOB_GRIDS:
            raise ValueError(f"knob must be one of {', '.join(KNOB_GRIDS)}, got {self.knob!r}")
        grid = tuple(float(s) for s in (self.knob_grid or KNOB_GRIDS[self.knob]))
        rising = all(a < b for a, b in zip(grid[:-1], grid[1:], strict=True))
        if not grid or not rising or grid[0] <= 0:
            raise ValueError(f"the knob grid must be positive and strictly increasing, got "
                             f"{list(grid)}")
        object.__setattr__(self, "knob_grid", grid)
        object.__setattr__(self, "band", (float(lo), float(hi)))
        if self.success_at not in ("all", "length"):
            raise ValueError(f"success_at must be 'all' or 'length', got {self.success_at!r}")
        budgets = tuple(int(b) for b in self.budget_grid)
        if not budgets or any(a <= b for a, b in zip(budgets[:-1], budgets[1:], strict=True)) \
                or budgets[-1] < 1:
            raise ValueError(f"the budget grid must be positive and strictly decreasing, got "
                             f"{list(self.budget_grid)}")
        object.__setattr__(self, "budget_grid", budgets)

    def max_steps_of(self, task: str) -> int:
        return MAX_STEPS[task] if self.max_steps is None else self.max_steps

    @property
    def target(self) -> float:
        return sum(self.band) / 2

    def to_dict(self) -> dict[str, Any]:
        out = dataclasses.asdict(self)
        out["max_steps"] = {t: self.max_steps_of(t) for t in TASKS}
        out["target"] = self.target
        return out


# ------------------------------------------------------------------------------- the pure rules


def nll_star(val_nll: np.ndarray) -> np.ndarray:
    """``NLL*``: the mean over models of the best-so-far validation NLL, ``[models, records] ->
    [records]``; a NaN record never becomes the best (the trainer's own selection)."""
    x = np.asarray(val_nll, dtype=np.float64)
    return np.minimum.accumulate(np.where(np.isnan(x), np.inf, x), axis=1).mean(axis=0)


class Length(NamedTuple):
    """The length rule's outcome: ``steps`` (L), whether a candidate met the rule (else L_max),
    and per mix the gap ``NLL*(t) - NLL*(L_max)`` at each candidate and the gap allowed."""

    steps: int
    met: bool
    candidates: list[int]
    gaps: dict[str, list[float | None]]
    allowed: dict[str, float | None]


def _finite(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def length_rule(val_steps: Sequence[int], stars: Mapping[str, np.ndarray],
                candidates: Sequence[int], tolerance: float) -> Length:
    """The smallest candidate ``t`` at which every mix's ``NLL*`` (curves over ``val_steps``, the
    last one ``L_max``) has made ``1 - tolerance`` of its improvement from the first record:
    ``NLL*(t) - NLL*(L_max) <= tolerance * (NLL*(first) - NLL*(L_max))``. Non-finite values (a
    model without a finite validation NLL yet) meet nothing; with no candidate met, ``L_max``."""
    where = {int(s): i for i, s in enumerate(val_steps)}
    missing = [t for t in candidates if t not in where]
    if missing:
        raise ValueError(f"candidate lengths {missing} are not validation steps")
    gaps, allowed, ok = {}, {}, np.ones(len(candidates), bool)
    for name, star in stars.items():
        star = np.asarray(star, dtype=np.float64)
        end, first = star[-1], star[0]
        with np.errstate(invalid="ignore"):  # inf - inf: a NaN that meets nothing
            room = tolerance * (first - end)
            gap = np.array([star[where[t]] - end for t in candidates])
        ok &= np.isfinite(gap) & np.isfinite(room) & (gap <= room)
        gaps[name] = [_finite(g) for g in gap]
        allowed[name] = _finite(room)
    met = bool(ok.any())
    steps = int(candidates[int(np.argmax(ok))]) if met else int(val_steps[-1])
    return Length(steps, met, [int(t) for t in candidates], gaps, allowed)


def knob_env_config(s: float, knob: str = "reset") -> dict[str, float]:
    """D'Claw's env at knob value ``s``: with ``"reset"`` (and ``"budget"``, at s = 1) each of
    :data:`KNOB_FIELDS` is its ``DClawConfig`` default times ``s``, the damping noise at most
    :data:`DAMPING_CAP`; with ``"target"`` the defaults and a random target of half-width ``s``."""
    # envs (MuJoCo, Brax): 5.3 s beyond JAX on a 2-core CPU, not at import
    from envs.dclaw import DClawConfig

    if knob == "target":
        return {**knob_env_config(1.0), "target_range": float(s)}

    base = DClawConfig()
    out = {f: round(getattr(base, f) * s, 10) for f in KNOB_FIELDS}
    out["damping_noise"] = min(out["damping_noise"], DAMPING_CAP)
    return out


class Decision(NamedTuple):
    """What :func:`choose_knob` says: the value to try next (``None`` once decided), or the
    chosen value, whether its success lies in the band, and why."""

    next: float | None
    chosen: float | None
    in_band: bool
    why: str


def _nearest(rates: Mapping[float, float | None], target: float, why: str) -> Decision:
    known = [(abs(r - target), s) for s, r in rates.items() if r is not None]
    if not known:
        return Decision(None, None, False, f"{why}; no value has a success rate")
    s = min(known)[1]
    return Decision(None, s, False, f"{why}; s={s:g} is nearest {target:.1%} (outside the band)")


def midpoint(a: float, b: float) -> float:
    return round((a + b) / 2, 10)


def choose_knob(rates: Mapping[float, float | None], grid: Sequence[float],
                band: tuple[float, float], target: float) -> Decision:
    """The knob rule on the success rates at ``L_s`` measured so far (``None``: the expert failed
    at that ``s``, which stops the grid): grid values in increasing order, the first in the band
    chosen; a value below the band stops the grid, and if the one before was above it, their
    midpoint is tried once; otherwise the value nearest ``target``."""
    lo, hi = band
    prev = None
    for s in grid:
        if s not in rates:
            return Decision(s, None, False, f"try s={s:g}")
        r = rates[s]
        if r is None:
            return _nearest(rates, target, f"no calibration data at s={s:g} (the expert below "
                                           "its success share, or the generator gave up): the "
                                           "grid stops there")
        if lo <= r <= hi:
            return Decision(None, s, True, f"s={s:g} is the smallest value in the band")
        if r < lo:
            if prev is None:
                return _nearest(rates, target, f"s={s:g}, the grid's first value, is below the "
                                               "band")
            m = midpoint(prev, s)
            if m not in rates:
                return Decision(m, None, False, f"s={prev:g} and s={s:g} bracket the band: try "
                                                f"their midpoint s={m:g}")
            if rates[m] is not None and lo <= rates[m] <= hi:
                return Decision(None, m, True, f"the midpoint s={m:g} of the bracket is in the "
                                               "band")
            return _nearest(rates, target, f"neither s={prev:g}, s={s:g} nor their midpoint is "
                                           "in the band")
        prev = s
    return _nearest(rates, target, "every grid value is above the band")


def choose_budget(rates: Mapping[int, float], band: tuple[float, float],
                  target: float) -> Decision:
    """The budget rule on the success within each budget (one rollout of the task's own budget
    gives them all): the largest budget whose success lies in the band, else the one nearest
    ``target``. Success can only fall as the budget shrinks, so the first in the band is the
    largest."""
    lo, hi = band
    for b in sorted(rates, reverse=True):
        if lo <= rates[b] <= hi:
            return Decision(None, b, True, f"budget {b} is the largest in the band")
    b = min(rates, key=lambda k: (abs(rates[k] - target), -k))
    return Decision(None, b, False, f"no budget in the band; {b} is nearest {target:.1%} "
                                    "(outside the band)")


# ------------------------------------------------------------------------------- stage settings


def _task(task: str):
    """The task's ``envs.tasks`` entry. envs (MuJoCo, Brax) is imported here: 5.3 s beyond JAX on
    a 2-core CPU, which this module's import does without."""
    from envs.tasks import get

    return get(task)


def short_name(task: str) -> str:
    return _task(task).short_name


def env_config(task: str, s: float | None, knob: str = "reset") -> dict:
    """The env config of a stage: the task's calibrated config, with D'Claw's knob at ``s``."""
    if (s is None) != (short_name(task) != KNOB_TASK):
        raise ValueError(f"the knob applies to {KNOB_TASK} only (task {task}, s={s})")
    return {**calibrated_env(task), **({} if s is None else knob_env_config(s, knob))}


def generator_config(task: str, s: float | None, seed: int, rules: Rules):
    # envs (MuJoCo, Brax): 5.3 s beyond JAX on a 2-core CPU, not at import
    from envs.demos import GeneratorConfig

    sizes = (rules.sizes or {}).get(short_name(task))
    counts = {} if sizes is None else {"n_expert": sizes[0] + sizes[1], "n_valid": sizes[1],
                                       "n_amateur": sizes[2]}
    return GeneratorConfig(task, seed=seed, skill=rules.skill,
                           env_config=env_config(task, s, rules.knob),
                           batch_size=rules.demo_batch_size, **counts)


def mixes(task: str, rules: Rules) -> tuple[tuple[int, int], tuple[int, int]]:
    """``(n_expert, n_amateur)`` of the experts-only and the largest mix."""
    spec = _task(task)
    n_e, _, n_a = (rules.sizes or {}).get(short_name(task)) or (
        spec.n_train_expert, spec.n_valid_expert, spec.n_amateur)
    return (n_e, 0), (n_e, n_a)


def mix_label(m: tuple[int, int]) -> str:
    return f"{m[0]}E+{m[1]}A"


def train_config(task: str, rules: Rules):
    """Plain Adam as the study's Adam row, at the task's eta; chunks of one length step."""
    return rows.train_config(rows.get("adam"), learning_rate=rules.learning_rate,
                             num_steps=rules.max_steps_of(short_name(task)),
                             batch_size=rules.batch_size, obs_noise=float(_task(task).obs_noise),
                             eval_every=rules.eval_every, log_dof_every=rules.eval_every,
                             chunk_size=rules.length_step)


def stage_identity(task: str, s: float | None, seed: int, rules: Rules) -> dict:
    """Everything that determines a stage's numbers (its file's fingerprint)."""
    spec = _task(task)
    return {
        "task": spec.name, "s": s, "seed": seed,
        "generator": json.loads(json.dumps(generator_config(task, s, seed, rules).to_dict())),
        "mixes": [list(m) for m in mixes(task, rules)],
        "train": train_config(task, rules).to_dict(),
        "fixed_pairs": rules.fixed_pairs, "models": rules.models, "runs": rules.runs,
        "length_step": rules.length_step, "tolerance": rules.tolerance,
        "success_at": rules.success_at, "budget": spec.episode_budget,
        "success_rule": spec.success_rule,
        "min_expert_success": rules.min_expert_success if s is not None else None,
        **({"knob": "budget", "budget_grid": list(rules.budget_grid)}
           if rules.knob == "budget" and s is not None else {}),
    }


def stage_path(out: str, task: str, s: float | None, knob: str = "reset") -> str:
    mode = "" if knob == "reset" else f"_{knob}"
    name = short_name(task) if s is None else f"{short_name(task)}{mode}_s{s:g}"
    return os.path.join(out, "stages", f"{name}.json")


class StageMismatch(ValueError):
    """A stage file of other settings is in the way."""


def load_stage(path: str, identity: dict) -> dict | None:
    """The stage stored at ``path`` if computed under ``identity``; None if there is none (or an
    unreadable one); :class:`StageMismatch` if it was computed under other settings."""
    try:
        with open(path) as f:
            stored = json.load(f)
    except FileNotFoundError:
        return None
    except (OSError, ValueError):
        print(f"experiments.calibrate: recomputing an unreadable {path}", file=sys.stderr)
        return None
    if stored.get("fingerprint") == results.fingerprint(identity):
        return stored["entry"]
    old = stored.get("identity") or {}
    differ = sorted(k for k in set(old) | set(identity) if old.get(k) != identity.get(k))
    raise StageMismatch(f"{path} was computed under other settings (differ: "
                        f"{', '.join(differ) or 'unknown'}); pass --force to recompute it, or "
                        "use another --out")


# ------------------------------------------------------------------------------ computing a stage


def _compile(fn, args) -> tuple[Any, float]:
    t = timer()
    return fn.lower(*args).compile(), t()


class Programs:
    """What one process compiles once and reuses: per task its training init and chunk (data as
    arguments), per env config its evaluator and demo generator (``runner.Cache``).

    Compilation runs on a background thread (XLA compiles without Python's lock): a stage starts
    its training and evaluation programs from their shapes before it makes its dataset, so on a
    GPU their compiling overlaps the demo rollouts and the training."""

    def __init__(self, cache=None):
        self.cache = Cache() if cache is None else cache
        self._train: dict = {}
        self._compiled: dict = {}
        self._pool = ThreadPoolExecutor(max_workers=2, thread_name_prefix="calibrate-compile")

    def training(self, tc, dims: tuple[int, int]):
        """Jitted ``init(keys [mixes, models])`` and ``chunk(state, arrays [mixes])`` (one length
        step of every mix's models)."""
        # the [bc] extra (flax): 0.3 s beyond JAX on a 2-core CPU, not at import
        from atmom.bc.train import make_train_chunks

        key = (tc, dims)
        if key not in self._train:
            init, run = make_train_chunks(tc, dims)
            n = tc.chunk_size // tc.eval_every
            per_mix = jax.vmap(lambda st, a: run(st, a, n), in_axes=(0, None))
            self._train[key] = (jax.jit(jax.vmap(jax.vmap(init))), jax.jit(jax.vmap(per_mix)))
        return self._train[key]

    def _key(self, kind: str, fn, args) -> tuple:
        shapes = tuple((tuple(x.shape), str(x.dtype)) for x in jax.tree.leaves(args))
        return kind, id(fn), str(jax.tree.structure(args)), shapes

    def prefetch(self, kind: str, fn, *args) -> None:
        """Start compiling ``fn`` for ``args`` (arrays or ``jax.ShapeDtypeStruct``) unless done."""
        key = self._key(kind, fn, args)
        if key not in self._compiled:  # fn is kept too: its id stays unique
            self._compiled[key] = (self._pool.submit(_compile, fn, args), fn)

    def compiled(self, kind: str, fn, *args) -> tuple[Any, float]:
        """``(fn compiled for args' shapes, seconds waited for it now)``."""
        self.prefetch(kind, fn, *args)
        t = timer()
        return self._compiled[self._key(kind, fn, args)][0].result()[0], t()

    def counts(self) -> dict[str, int]:
        kinds = [k[0] for k in self._compiled]
        return {"training_init": kinds.count("init"), "training_chunk": kinds.count("chunk"),
                "evaluator": kinds.count("evaluate"),
                "demo_generator": len(self.cache.generators)}

    def compile_seconds(self) -> dict[str, float]:
        """Seconds spent compiling each kind (finished compilations), on either thread."""
        out: dict[str, float] = {}
        for key, (future, _) in self._compiled.items():
            if future.done() and future.exception() is None:
                out[key[0]] = out.get(key[0], 0.0) + future.result()[1]
        return out


def stage_shapes(task: str, rules: Rules, gen, tc):
    """``(keys, abstract arrays, abstract evaluation params, evaluation keys)`` of a stage, known
    before its dataset: the pairs tiled to ``fixed_pairs``, the validation pairs padded to
    ``n_valid x budget``, the dims from the task's facts."""
    # the [bc] extra (flax): 0.3 s beyond JAX on a 2-core CPU, not at import
    from atmom.bc.arrays import TrainArrays
    from atmom.bc.train import seed_keys

    spec = _task(task)
    facts = spec.facts()
    ds, da, n_val = facts["obs_dim"], facts["action_dim"], gen.n_valid * spec.episode_budget

    def f32(*shape):
        return jax.ShapeDtypeStruct((len(mixes(task, rules)), *shape), jnp.float32)

    arrays = TrainArrays(f32(rules.fixed_pairs, ds), f32(rules.fixed_pairs, da), f32(n_val, ds),
                         f32(n_val, da), f32(ds), f32(ds), val_weights=f32(n_val))
    keys = seed_keys(range(1, rules.models + 1))
    keys = jnp.stack([keys] * len(mixes(task, rules)))  # the same seeds on every mix (paired)
    g = rules.max_steps_of(short_name(task)) // rules.length_step \
        if rules.success_at == "all" else 1
    n = g * rules.models
    net = jax.eval_shape(tc.policy(ds, da).init_net, jax.random.PRNGKey(0))
    params = {"net": jax.tree.map(lambda x: jax.ShapeDtypeStruct((n, *x.shape), x.dtype), net),
              "obs_mean": jax.ShapeDtypeStruct((n, ds), jnp.float32),
              "obs_std": jax.ShapeDtypeStruct((n, ds), jnp.float32)}
    eval_keys = ev.fresh_keys(range(1, rules.models + 1), rules.runs, dataset=gen.seed)
    eval_keys = jnp.tile(eval_keys, (g,) + (1,) * (eval_keys.ndim - 1))  # each length, same starts
    return keys, arrays, params, eval_keys


def stage_programs(task: str, s, rules: Rules, programs: Programs, gen, tc):
    """The stage's training init and chunk and its evaluator, their compilation started."""
    # envs (MuJoCo, Brax): 5.3 s beyond JAX on a 2-core CPU, not at import
    from envs.demos import episode_budget

    keys, arrays, params, eval_keys = stage_shapes(task, rules, gen, tc)
    init, chunk = programs.training(tc, (arrays.obs.shape[-1], arrays.actions.shape[-1]))
    programs.prefetch("init", init, keys)
    programs.prefetch("chunk", chunk, jax.eval_shape(init, keys), arrays)
    env = programs.cache.env(task, env_config(task, s, rules.knob))
    policy = tc.policy(env.observation_size, env.action_size)
    evaluate = programs.cache.evaluator(env, policy, episode_budget(env))
    programs.prefetch("evaluate", evaluate, params, eval_keys)
    return init, chunk, keys, evaluate, eval_keys


def dataset_info(dataset, path: str, out: str) -> dict:
    attempts, discarded = dict(dataset.metadata["attempts"]), dict(dataset.metadata["discarded"])
    rate = {k: (attempts[k] - discarded[k]) / attempts[k] if attempts[k] else None
            for k in attempts}
    return {"path": os.path.relpath(path, out), "sha256": file_sha256(path),
            "episodes": len(dataset.episodes), "attempts": attempts, "discarded": discarded,
            "success_rate": rate}


def padded_arrays(data, n_val: int):
    """``data``'s :class:`TrainArrays` with the validation pairs padded to ``n_val`` rows of
    weight 0, so datasets with other validation counts run the same compiled program."""
    # the [bc] extra (flax): 0.3 s beyond JAX on a 2-core CPU, not at import
    from atmom.bc.arrays import train_arrays

    arr = train_arrays(data)
    n = arr.val_obs.shape[0]
    if n > n_val:
        raise ValueError(f"{n} validation pairs exceed the padded count {n_val}")

    def pad(x):
        return jnp.concatenate([x, jnp.zeros((n_val - n, x.shape[1]), x.dtype)])

    return arr._replace(val_obs=pad(arr.val_obs), val_actions=pad(arr.val_actions),
                        val_weights=(jnp.arange(n_val) < n).astype(jnp.float32))


def train_stage(init, chunk, keys, arrays, programs: Programs, grid: list[int]):
    """Every mix's models (seeds ``1..models``) for ``L_max`` steps in chunks of one length step.
    Returns the validation curves ``[mixes, models, records]``, the experts-only mix's best
    parameters (net) as of each grid length ``[G, models, ...]``, their best steps ``[G,
    models]`` and timings."""
    init_c, c0 = programs.compiled("init", init, keys)
    state = init_c(keys)
    chunk_c, c1 = programs.compiled("chunk", chunk, state, arrays)
    t = timer()
    curves, nets, best_steps = [], [], []
    for _ in grid:
        check_terminated()
        state, out = chunk_c(state, arrays)
        curves.append(out.val_nll)
        nets.append(jax.tree.map(lambda x: x[0], state.best_net))
        best_steps.append(state.best_step[0])
    val_nll = np.concatenate([np.asarray(c) for c in curves], axis=-1)
    nets = jax.tree.map(lambda *x: jnp.stack(x), *nets)
    jax.block_until_ready(nets)
    return val_nll, nets, np.asarray(jnp.stack(best_steps)), {"train_compile_wait_s": c0 + c1,
                                                              "train_s": t()}


def evaluate_stage(rules: Rules, programs: Programs, evaluate, eval_keys, nets, arrays,
                   picks: list[int], budget: int) -> tuple[np.ndarray, np.ndarray, dict]:
    """Success ``[len(picks), models, runs]`` (and non-finite runs) of the experts-only models'
    snapshots ``picks`` (grid indices), each model on its fresh starts; one evaluator call."""
    g, m = len(picks), rules.models
    net = jax.tree.map(lambda x: x[jnp.asarray(picks)].reshape(g * m, *x.shape[2:]), nets)
    params = {"net": net, "obs_mean": jnp.tile(arrays.obs_mean[0], (g * m, 1)),
              "obs_std": jnp.tile(arrays.obs_std[0], (g * m, 1))}
    compiled, c = programs.compiled("evaluate", evaluate, params, eval_keys)
    t = timer()
    rollouts = jax.device_get(compiled(params, eval_keys))
    shape = (g, m, rules.runs)
    success = success_flags(rollouts)["success"].reshape(shape)
    bad = np.asarray(rollouts.nonfinite, bool).reshape(shape)
    steps = np.asarray(rollouts.success_steps, bool).reshape(*shape, -1) & ~bad[..., None]
    return success, bad, steps, {"eval_compile_wait_s": c, "eval_s": t(),
                                 "eval_env_steps": g * m * rules.runs * budget}


def compute_stage(task: str, s: float | None, seed: int, rules: Rules, out: str,
                  programs: Programs, progress: bool) -> dict:
    """One stage: the calibration dataset, both mixes trained, the length rule, success at
    every grid length (or at L only). Over 60 lines: it is the stage's recipe, step by step."""
    # h5py (the [bc] extra) and envs (MuJoCo, Brax: 5.3 s beyond JAX on a 2-core CPU): not at
    # import
    from atmom.bc import data as atdata
    from envs import demos

    label = short_name(task) + ("" if s is None else f" s={s:g}")
    total, t = timer(), timer()
    entry: dict[str, Any] = {"task": short_name(task), "s": s, "seed": seed,
                             "env_config": env_config(task, s, rules.knob)}
    gen, spec, tc = generator_config(task, s, seed, rules), _task(task), train_config(task, rules)
    # Compiling starts now, from the shapes, and goes on while the dataset is made.
    init, chunk, keys, evaluate, eval_keys = stage_programs(task, s, rules, programs, gen, tc)
    try:
        dataset, path = programs.cache.dataset(out, gen, progress)
    except demos.GenerationError as err:
        log(progress, f"[calibrate] {label}: the generator gave up: {err}")
        return {**entry, "status": "generation_failed", "error": str(err),
                "timings": {"dataset_s": t(), "total_s": total()}}
    info = dataset_info(dataset, path, out)
    timings = {"dataset_s": t()}
    entry["dataset"] = {**info, "generator": json.loads(json.dumps(gen.to_dict()))}
    expert = info["success_rate"]["expert"]
    log(progress, f"[calibrate] {label}: dataset {info['path']} ({timings['dataset_s']:.1f} s); "
                  f"expert succeeded in {expert:.0%} of {info['attempts']['expert']} attempts, "
                  f"amateur in {info['success_rate']['amateur'] or 0:.0%}")
    if s is not None and expert < rules.min_expert_success:
        log(progress, f"[calibrate] {label}: expert below {rules.min_expert_success:.0%}: "
                      "the grid stops here")
        return {**entry, "status": "expert_failed", "timings": {**timings, "total_s": total()}}
    made, arrays, entry["mixes"] = [], [], {}
    for m in mixes(task, rules):
        mix = atdata.mix(dataset, m[0], m[1], seed=seed)
        tiled = training.tile_pairs(mix, rules.fixed_pairs, seed)
        entry["mixes"][mix_label(m)] = {"digest": mix.digest, "tiled_digest": tiled.digest,
                                        "n_pairs": mix.num_pairs, "alpha": mix.alpha}
        made.append(mix)
        arrays.append(padded_arrays(tiled, gen.n_valid * spec.episode_budget))
    entry["val_pairs"] = int(made[0].val_obs.shape[0])
    arrays = _stack(arrays)
    grid = list(range(rules.length_step, tc.num_steps + 1, rules.length_step))
    val_nll, nets, best_steps, tt = train_stage(init, chunk, keys, arrays, programs, grid)
    timings.update(tt)
    steps = [rules.eval_every * (i + 1) for i in range(val_nll.shape[-1])]
    labels = [mix_label(m) for m in mixes(task, rules)]
    stars = {lab: nll_star(val_nll[i]) for i, lab in enumerate(labels)}
    length = length_rule(steps, stars, grid, rules.tolerance)
    log(progress, f"[calibrate] {label}: trained {len(labels)} mixes x {rules.models} models x "
                  f"{tc.num_steps} steps in {tt['train_s']:.1f} s (+"
                  f"{tt['train_compile_wait_s']:.1f} s waiting for its compilation); L = "
                  f"{length.steps}" + ("" if length.met else " (rule not met)"))
    picks = list(range(len(grid))) if rules.success_at == "all" else [grid.index(length.steps)]
    success, bad, per_step, te = evaluate_stage(rules, programs, evaluate, eval_keys, nets,
                                                arrays, picks, spec.episode_budget)
    timings.update(te)
    per_length = []
    for j, g in enumerate(picks):
        summary = ev.summarize(success[j]).to_dict()
        per_length.append({"steps": grid[g], **summary, "nonfinite_runs": int(bad[j].sum()),
                           "best_step_per_model": best_steps[g].tolist()})
    at_length = next(p for p in per_length if p["steps"] == length.steps)
    if rules.knob == "budget" and s is not None:
        # Success within each budget, from the rollout of the task's own (ever reached by then).
        j = picks.index(grid.index(length.steps))
        at_length["within_budget"] = [
            {"budget": b, **ev.summarize(per_step[j][..., :b].any(-1)).to_dict()}
            for b in rules.budget_grid if b <= per_step.shape[-1]]
    log(progress, f"[calibrate] {label}: Adam {labels[0]} success at L={length.steps}: "
                  f"{_fmt_rate(at_length)}; evaluated in {te['eval_s']:.1f} s "
                  f"(+{te['eval_compile_wait_s']:.1f} s waiting for its compilation)")
    return {**entry, "status": "done",
            "nll_star": {"step": steps, **{k: [_finite(v) for v in x] for k, x in stars.items()}},
            "val_nll_per_model": {lab: [[_finite(v) for v in row] for row in val_nll[i]]
                                  for i, lab in enumerate(labels)},
            "length": length._asdict(), "success": per_length, "success_at_length": at_length,
            "timings": {**timings, "total_s": total()}}


def _stack(arrays):
    return jax.tree.map(lambda *x: jnp.stack(x), *arrays)


def _fmt_rate(s: dict) -> str:
    lo, hi = s["bootstrap_95"]
    wl, wh = s["wilson_95"]
    return (f"{100 * s['rate']:.1f} % (BCa over models {100 * lo:.1f}-{100 * hi:.1f}, Wilson "
            f"{100 * wl:.1f}-{100 * wh:.1f})")


def stage_rate(stage: dict) -> float | None:
    """Success at L of a finished stage; None where the expert or the generator failed."""
    return stage["success_at_length"]["rate"] if stage["status"] == "done" else None


# ------------------------------------------------------------------------------- driving a task


def run_stage(task, s, seed, rules, out, programs, progress, force) -> dict:
    """The stage from its file (same settings), else computed and written atomically."""
    identity = stage_identity(task, s, seed, rules)
    path = stage_path(out, task, s, rules.knob)
    if not force:
        stored = load_stage(path, identity)
        if stored is not None:
            log(progress, f"[calibrate] {os.path.relpath(path, out)}: done already, reused")
            return stored
    entry = compute_stage(task, s, seed, rules, out, programs, progress)
    atomic_write_bytes(path, results.to_json({"stage_schema_version": STAGE_SCHEMA_VERSION,
                                              "fingerprint": results.fingerprint(identity),
                                              "identity": identity, "entry": entry}))
    return entry


def knob_seed(s: float, rules: Rules) -> int:
    """A grid value's dataset seed (data_seed + its index), a midpoint's (midpoint_seed + the
    index of the grid value below it)."""
    grid = rules.knob_grid
    if s in grid:
        return rules.data_seed + grid.index(s)
    below = max(i for i, g in enumerate(grid) if g < s)
    return rules.midpoint_seed + below


def calibrate_task(task: str, rules: Rules, out: str, programs: Programs, progress: bool = True,
                   force: bool = False) -> dict:
    """The task's stages and its outcome: ``{"chosen": {...} or None, "stages": [...]}``."""
    t = timer()
    if short_name(task) != KNOB_TASK:
        stage = run_stage(task, None, rules.data_seed, rules, out, programs, progress, force)
        rate = stage_rate(stage)
        lo, hi = rules.band
        in_band = rate is not None and lo <= rate <= hi
        why = ("in the band" if in_band else "outside the band: reported, not tuned (no knob)"
               if rate is not None else "no success rate")
        decision = Decision(None, None, in_band, why)
        stages, chosen = [stage], (stage if rate is not None else None)
    elif rules.knob == "budget":
        stage = run_stage(task, 1.0, rules.data_seed, rules, out, programs, progress, force)
        rates = {w["budget"]: w["rate"] for w in stage.get("success_at_length", {}).get(
            "within_budget", [])}
        decision = (choose_budget(rates, rules.band, rules.target) if rates else
                    Decision(None, None, False, "no success rate"))
        stages, chosen = [stage], (stage if rates else None)
    else:
        rates: dict[float, float | None] = {}
        found: dict[float, dict] = {}
        while (decision := choose_knob(rates, rules.knob_grid, rules.band, rules.target)).next \
                is not None:
            s = decision.next
            found[s] = run_stage(task, s, knob_seed(s, rules), rules, out, programs, progress,
                                 force)
            rates[s] = stage_rate(found[s])
        stages = [found[s] for s in sorted(found)]
        chosen = found.get(decision.chosen)
    log(progress, f"[calibrate] {short_name(task)}: {decision.why}")
    result = {"in_band": decision.in_band, "outcome": decision.why, "chosen": None,
              "stages": stages, "seconds": t()}
    if chosen is not None:
        at = chosen["success_at_length"]
        if rules.knob == "budget" and short_name(task) == KNOB_TASK:
            at = next(w for w in at["within_budget"] if w["budget"] == decision.chosen)
        result["chosen"] = {"s": chosen["s"], "steps": chosen["length"]["steps"],
                            "env_config": chosen["env_config"], "seed": chosen["seed"],
                            "success_at_length": {k: at[k] for k in
                                                  ("rate", "bootstrap_95", "wilson_95")}}
        if rules.knob == "budget" and short_name(task) == KNOB_TASK:
            result["chosen"]["budget"] = decision.chosen
    return result


# ------------------------------------------------------------------------------------ the output


def payload(tasks: Mapping[str, dict], rules: Rules, programs: Programs, total_s: float,
            previous: dict | None = None) -> dict:
    """calibration.json: the preset's keys first, then the rules, environment and details; tasks
    of ``previous`` (an earlier calibration.json of the folder) not run now are kept."""
    kept = {} if previous is None or previous.get("schema_version") != SCHEMA_VERSION else {
        t: previous["tasks"][t] for t in previous.get("tasks", {}) if t not in tasks}
    details = {**kept, **tasks}
    top = {t: {k: d["chosen"][k] for k in ("steps", "env_config", "budget") if k in d["chosen"]}
           for t, d in details.items() if d["chosen"] is not None}
    return {**top, "schema_version": SCHEMA_VERSION, "rules": rules.to_dict(),
            "environment": results.environment_info(), "compiled_programs": programs.counts(),
            "compile_s": programs.compile_seconds(),
            "timings": {"total_s": total_s, **{t: d["seconds"] for t, d in tasks.items()}},
            "tasks": details}


def markdown(pay: dict) -> str:
    lo, hi = pay["rules"]["band"]
    lines = [f"# Calibration (plain Adam; band {lo:.0%}-{hi:.0%})", "",
             "| task | s | dataset seed | expert success (attempts) | L | NLL rule met | "
             "Adam experts-only success at L (BCa over models; Wilson) |",
             "|---|---|---|---|---|---|---|"]
    for task, d in pay["tasks"].items():
        for st in d["stages"]:
            s = "-" if st["s"] is None else f"{st['s']:g}"
            ds = st.get("dataset")
            exp = "-" if ds is None else (f"{ds['success_rate']['expert']:.0%} "
                                          f"({ds['attempts']['expert']})")
            if st["status"] != "done":
                lines.append(f"| {task} | {s} | {st['seed']} | {exp} | - | - | {st['status']} |")
                continue
            a = st["success_at_length"]
            lines.append(f"| {task} | {s} | {st['seed']} | {exp} | {st['length']['steps']} | "
                         f"{'yes' if st['length']['met'] else 'no'} | {_fmt_rate(a)} |")
    lines.append("")
    for task, d in pay["tasks"].items():
        c = d["chosen"]
        got = "none" if c is None else (f"steps {c['steps']}, env_config "
                                        f"{json.dumps(c['env_config'])}")
        lines.append(f"- **{task}**: {got}; {'in' if d['in_band'] else 'OUTSIDE'} the band "
                     f"({d['outcome']})")
    return "\n".join(lines) + "\n"


def run(tasks: Sequence[str], rules: Rules, out: str, *, progress: bool = True,
        force: bool = False, programs: Programs | None = None) -> dict:
    """Calibrate ``tasks`` into ``out``; returns calibration.json's payload."""
    results.code_revision()  # now, before the checkout can move on
    total = timer()
    programs = Programs() if programs is None else programs
    done = {short_name(t): calibrate_task(t, rules, out, programs, progress, force)
            for t in tasks}
    path = os.path.join(out, "calibration.json")
    previous = None
    if os.path.exists(path):
        try:
            with open(path) as f:
                previous = json.load(f)
        except (OSError, ValueError):
            previous = None
    pay = payload(done, rules, programs, total(), previous)
    atomic_write_text(path, results.to_json(pay).decode())
    atomic_write_text(os.path.join(out, "calibration.md"), markdown(pay))
    log(progress, f"[calibrate] wrote {path} ({total():.0f} s)")
    return pay


# ------------------------------------------------------------------------------------ dry run


def projection(tasks: Sequence[str], rules: Rules) -> list[str]:
    """What a run costs per stage and in all, projected for one H100 at
    :data:`PROJECTED_MODEL_STEPS_S` and :data:`PROJECTED_ENV_STEPS_S` with
    :data:`PROJECTED_COMPILE_S` per program and :data:`PROJECTED_DATASET_S` per dataset: serial
    (an upper bound) and with the training and evaluation programs compiling behind the dataset
    and the training (:class:`Programs`). D'Claw takes one stage (its first knob value in the band)
    up to every grid value and the midpoint."""
    lines = ["| task | stages | model-steps a stage | evaluation env-steps a stage | "
             "demo env-steps a stage (at least) | projected s a stage: serial, overlapped |",
             "|---|---|---|---|---|---|"]
    low = mid = high = 0.0
    n_min = n_max = 0
    for task in tasks:
        spec, name = _task(task), short_name(task)
        n_stages = len(rules.knob_grid) + 1 if name == KNOB_TASK else 1
        l_max = rules.max_steps_of(name)
        g = l_max // rules.length_step if rules.success_at == "all" else 1
        model_steps = len(mixes(task, rules)) * rules.models * l_max
        eval_steps = g * rules.models * rules.runs * spec.episode_budget
        gen = generator_config(task, 1.0 if name == KNOB_TASK else None, 0, rules)
        gen_steps = -(-(gen.n_expert + gen.n_amateur) // gen.batch_size) * gen.batch_size \
            * spec.episode_budget
        data_s = PROJECTED_DATASET_S[name] + gen_steps / PROJECTED_ENV_STEPS_S
        train_s, eval_s = model_steps / PROJECTED_MODEL_STEPS_S, eval_steps / PROJECTED_ENV_STEPS_S
        serial = data_s + train_s + eval_s + sum(PROJECTED_COMPILE_S.values())
        overlapped = data_s + max(train_s, PROJECTED_COMPILE_S["training"] - data_s + train_s) \
            + eval_s + max(0.0, PROJECTED_COMPILE_S["evaluator"] - data_s - train_s)
        lines.append(f"| {name} | {'1' if n_stages == 1 else f'1-{n_stages}'} | "
                     f"{model_steps:.3g} | {eval_steps:.3g} ({g} lengths x {rules.models} models "
                     f"x {rules.runs} runs x {spec.episode_budget}) | {gen_steps:.3g} | "
                     f"{serial:.0f}, {overlapped:.0f} |")
        low, mid = low + overlapped, mid + n_stages * overlapped
        high += n_stages * serial - (n_stages - 1) * PROJECTED_COMPILE_S["training"]
        n_min, n_max = n_min + 1, n_max + n_stages
    lines += [f"compiled programs: {len(tasks)} training chunk programs (one per task, each with "
              f"its init), {n_min}-{n_max} evaluators and {n_min}-{n_max} demo generators (one "
              "per stage: the knob values are constants of the env)",
              f"projected on one H100: {low:.0f} s ({low / 60:.1f} min) for one stage a task, "
              f"{mid:.0f} s ({mid / 60:.1f} min) for every stage, overlapped ({high:.0f} s "
              f"serial) at "
              f"{PROJECTED_MODEL_STEPS_S:.2g} model-steps/s and {PROJECTED_ENV_STEPS_S:.2g} "
              "env-steps/s, compiling " +
              ", ".join(f"{k} {v:.0f} s" for k, v in PROJECTED_COMPILE_S.items()) +
              ", datasets " + ", ".join(f"{k} {v:.0f} s" for k, v in PROJECTED_DATASET_S.items())]
    return lines


# ------------------------------------------------------------------------------------ the CLI


def _parser() -> argparse.ArgumentParser:
    defaults = Rules()
    p = argparse.ArgumentParser(prog="python -m experiments.calibrate",
                                description=__doc__.splitlines()[0])
    p.add_argument("--task", required=True, choices=(*TASKS, "all"))
    p.add_argument("--out", required=True, help="result folder (datasets, stages, calibration)")
    p.add_argument("--models", type=positive_int, default=defaults.models,
                   help="Adam models per mix (seeds 1..N)")
    p.add_argument("--runs", type=positive_int, default=defaults.runs,
                   help="fresh evaluation starts per model")
    p.add_argument("--max-steps", type=positive_int, default=None,
                   help="L_max of every task run (default " +
                        ", ".join(f"{t} {n}" for t, n in MAX_STEPS.items()) + ")")
    p.add_argument("--length-step", type=positive_int, default=defaults.length_step,
                   help="the candidate lengths' spacing, and the chunk of training")
    p.add_argument("--eval-every", type=positive_int, default=defaults.eval_every,
                   help="steps between validations")
    p.add_argument("--grid", type=float, nargs="+", default=None, metavar="S",
                   help="D'Claw's knob values, increasing (default: reset " +
                        " ".join(f"{s:g}" for s in KNOB_GRIDS["reset"]) + ", target " +
                        " ".join(f"{s:g}" for s in KNOB_GRIDS["target"]) + ")")
    p.add_argument("--knob", choices=tuple(KNOB_GRIDS), default=defaults.knob,
                   help="D'Claw's knob: its reset randomization's scale or its random target's "
                        "half-width (over --grid), or its evaluation budget (the largest of "
                        "200, 190, ..., 50 steps in the band)")
    p.add_argument("--success-at", choices=("all", "length"), default=defaults.success_at,
                   help="evaluate every grid length (default) or only L")
    p.add_argument("--force", action="store_true", help="recompute stages already stored")
    p.add_argument("--dry-run", action="store_true",
                   help="print the work and its projected time on one H100; run nothing")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    return p


def main(argv=None) -> int:
    prog = "experiments.calibrate"
    parser = _parser()
    args = parser.parse_args(argv)
    tasks = list(TASKS) if args.task == "all" else [args.task]
    if args.grid is not None and KNOB_TASK not in tasks:
        parser.error(f"--grid only applies to {KNOB_TASK}")
    fields = {k: getattr(args, k) for k in ("models", "runs", "max_steps", "length_step",
                                            "eval_every", "success_at", "knob")}
    try:
        rules = Rules(**fields, **({} if args.grid is None else {"knob_grid": tuple(args.grid)}))
    except ValueError as err:
        parser.error(str(err))
    if KNOB_TASK in tasks:
        # envs (MuJoCo, Brax): 5.3 s beyond JAX on a 2-core CPU, not at import
        from envs.dclaw import make_config

        for s in rules.knob_grid:
            try:
                make_config(**knob_env_config(s, rules.knob))
            except ValueError as err:
                parser.error(f"--grid {s:g}: {err}")
    if args.dry_run:
        print("\n".join(projection(tasks, rules)))
        return 0
    try:
        results.check_out_dir(args.out)
    except ValueError as err:
        parser.error(str(err))
    cli.require_extra(parser, prog)

    def go() -> int:
        cli.enable_compilation_cache(os.path.join(args.out, ".cache", "jax"))
        try:
            pay = run(tasks, rules, args.out, progress=not args.quiet, force=args.force)
        except StageMismatch as err:
            print(f"error: {err}", file=sys.stderr)
            return 2
        missing = [t for t in tasks if t not in pay]
        if missing:
            print(f"error: no calibration for {', '.join(missing)} (see calibration.md)",
                  file=sys.stderr)
            return 1
        return 0

    return guarded(prog, go)


if __name__ == "__main__":
    sys.exit(main())
