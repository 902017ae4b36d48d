"""Batched evaluation of trained policies and success rates with confidence intervals.

Every trained model is rolled out in every evaluation run inside one ``jit``: the models are vmapped
over the leading axis of the stacked parameters, the runs over their reset keys, and time is a
``lax.scan`` over the task's budget. The evaluator knows nothing about particular robots: it takes
any object with the Brax ``Env`` interface whose states carry ``metrics["success"]``.

Protocol
--------
* **Starts: shared or per model.** Reset keys are an argument of the compiled evaluator, so one
  program serves every row and dataset of a shape. Keys ``[R]`` (:func:`eval_keys`:
  ``fold_in(PRNGKey(EVAL_ROOT), seed)``) give starts shared by all models: two optimizers
  evaluated with the same seeds face the very same randomized starts (models x starts crossed).
  Keys ``[M, R]`` (:func:`fresh_keys`) give model ``m`` its own ``R`` starts, drawn from its
  dataset replicate and training seed, so they are disjoint across seeds and datasets and shared
  by the arms' models of one seed (starts nested in pairs; :mod:`atmom.bc.stats`).
* **Deterministic policy.** ``act_fn(params, obs)`` is called without a sampling key and must return
  the policy's mean action; as is standard in BC evaluation, the Gaussian's noise only serves the
  training likelihood.
* **Success as the task judges it.** Each task declares its primary rule (``env.success_rule``,
  from the task registry ``envs.tasks``; or ``success_rule=`` given to :func:`make_evaluate`), one
  of :data:`SUCCESS_RULES`:

  - ``"ever"``: the run succeeds when ``metrics["success"]`` holds after some step within the
    budget (the paper's rule for both of its tasks).
  - ``"last_step"``: it succeeds when ``metrics["success"]`` holds after the budget's last step
    (the task must still be solved then). The default for an env that declares no rule.

  :class:`Rollouts` carries all three views, each bool ``[M, R]``: ``success`` (the primary
  rule), ``success_last_step`` and ``ever_success``. If the env signals ``done`` earlier, its
  state is frozen from then on, so the terminal step's success counts as the last step's. A run
  whose physics went non-finite fails under every rule from that step on, and its primary
  ``success`` is False whatever happened before (a NaN action is no solution).

Confidence intervals
--------------------
* :func:`wilson_interval`: Wilson score interval for the pooled runs (all models' runs treated as
  Bernoulli trials; E. B. Wilson, "Probable inference, the law of succession, and statistical
  inference", JASA 22(158), 1927; ``scipy.stats.binomtest``).
* :func:`bootstrap_interval`: BCa bootstrap over models (resample the per-model success rates with
  replacement, take the mean; ``scipy.stats.bootstrap``). It keeps the between-model (training
  seed) variability that the pooled Wilson interval ignores, so it is the one the experiment
  figures show.
* :func:`bootstrap_difference`: the same for a difference of two conditions' mean rates, paired over
  training seeds where both conditions trained the same seeds.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from atmom.bc.sharding import leading_size

# Root of the evaluation PRNG stream; distinct from the training roots so that evaluation starts
# never coincide with demonstration starts drawn from the same integer seeds.
EVAL_ROOT = 20_211_004
# Root of the per-model starts (fresh_keys), apart from the shared ones of EVAL_ROOT.
FRESH_ROOT = EVAL_ROOT + 1

ActFn = Callable[[Any, jax.Array], jax.Array]

# How a run is scored from its per-step success (the names of envs.tasks.SUCCESS_RULES).
SUCCESS_RULES = ("ever", "last_step")
# The rule of an env that declares none.
DEFAULT_SUCCESS_RULE = "last_step"


class Rollouts(NamedTuple):
    """Outcome of evaluating ``M`` models in ``R`` runs.

    Attributes:
      success: bool ``[M, R]``, the task's primary rule (``success_rule``; see the module
        docstring), False for a non-finite run.
      ever_success: bool ``[M, R]``, success held after some step of the budget.
      success_steps: bool ``[M, R, T]``, success after each step.
      qpos: float ``[M, R, T + 1, nq]`` joint positions from the reset state on, or ``None`` when
        not recorded; feed one ``qpos[m, r]`` to the renderer to watch a rollout.
      nonfinite: bool ``[M, R]``, the run's physics (``metrics["nonfinite"]``, else the
        observation) went NaN or infinite at some step. Such a run counts as a failure, whatever
        its success flag says (a NaN state can pass a comparison).
      success_last_step: bool ``[M, R]``, success held after the budget's last step.

    Which rule ``success`` follows: :func:`success_rule_of` of the env (and override) evaluated.
    """

    success: jax.Array
    ever_success: jax.Array
    success_steps: jax.Array
    qpos: jax.Array | None
    nonfinite: jax.Array | None = None
    success_last_step: jax.Array | None = None


def success_rule_of(env, success_rule: str | None = None) -> str:
    """The rule to score ``env``'s runs by: ``success_rule`` if given, else the env's own
    ``success_rule`` attribute, else :data:`DEFAULT_SUCCESS_RULE`; one-line error for others."""
    rule = success_rule if success_rule is not None else getattr(
        env, "success_rule", DEFAULT_SUCCESS_RULE)
    if rule not in SUCCESS_RULES:
        raise ValueError(f"success_rule must be one of {SUCCESS_RULES}, got {rule!r}")
    return rule


def score(success_steps: jax.Array, nonfinite: jax.Array, rule: str):
    """``(success, ever_success, success_last_step)`` from per-step success ``[..., T]``
    (already False from a non-finite step on) and the per-run ``nonfinite`` flag ``[...]``."""
    if rule not in SUCCESS_RULES:
        raise ValueError(f"success_rule must be one of {SUCCESS_RULES}, got {rule!r}")
    ever, last = success_steps.any(-1), success_steps[..., -1]
    primary = ever if rule == "ever" else last
    return primary & ~nonfinite, ever, last


def _seed_array(eval_seeds: Sequence[int]) -> jax.Array:
    seeds = [int(s) for s in eval_seeds]
    if not seeds:
        raise ValueError("eval_seeds is empty; need at least one evaluation run")
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"eval_seeds has duplicates: {seeds}")
    return jnp.asarray(seeds, dtype=jnp.uint32)


def _fold_each(key: jax.Array, data: jax.Array) -> jax.Array:
    return jax.vmap(lambda d: jax.random.fold_in(key, d))(data)


def eval_keys(eval_seeds: Sequence[int]) -> jax.Array:
    """Reset keys for the evaluation runs, one per integer seed (seeds, not positions, matter)."""
    return _fold_each(jax.random.PRNGKey(EVAL_ROOT), _seed_array(eval_seeds))


def fresh_keys(seeds: Sequence[int], runs: int, *, dataset: int = 0) -> jax.Array:
    """Reset keys ``[M, R]``: run ``r`` of the model of training seed ``seeds[m]`` on dataset
    replicate ``dataset`` starts from ``fold_in(fold_in(fold_in(PRNGKey(FRESH_ROOT), dataset),
    seeds[m]), r)``. Distinct (dataset, seed) pairs get disjoint streams; the models of one seed
    in different arms get the same starts, so a paired difference cancels the starts' main
    effect."""
    for name, v, low in (("runs", runs, 1), ("dataset", dataset, 0)):
        if not isinstance(v, int) or isinstance(v, bool) or v < low:
            raise ValueError(f"{name} must be an int >= {low}, got {v!r}")
    seeds = _seed_array(seeds)
    return fresh_key_rows(jnp.full(seeds.shape, dataset, jnp.uint32), seeds, runs)


def fresh_key_rows(datasets: jax.Array, seeds: jax.Array, runs: int) -> jax.Array:
    """:func:`fresh_keys` of models from several datasets: row ``m`` is that of training seed
    ``seeds[m]`` on dataset ``datasets[m]`` (uint32 arrays ``[M]``, traceable, so a jitted
    caller computes the keys of any models without compiling again)."""
    root = jax.random.PRNGKey(FRESH_ROOT)
    per_model = jax.vmap(lambda d, s: jax.random.fold_in(jax.random.fold_in(root, d), s))(
        jnp.asarray(datasets, jnp.uint32), jnp.asarray(seeds, jnp.uint32))
    return jax.vmap(lambda k: _fold_each(k, jnp.arange(runs, dtype=jnp.uint32)))(per_model)


def _qpos(state) -> jax.Array:
    ps = state.pipeline_state
    # mjx.Data calls it qpos, Brax's generalized State calls it q.
    q = getattr(ps, "qpos", None)
    return q if q is not None else ps.q


def _nonfinite(state) -> jax.Array:
    metrics = getattr(state, "metrics", None) or {}
    if "nonfinite" in metrics:
        return metrics["nonfinite"] > 0.5
    return ~jnp.all(jnp.isfinite(state.obs))


def map_in_groups(fn: Callable, xs, group: int):
    """``fn`` on every row of ``xs`` (a tree with one leading axis), ``group`` rows at a time:
    ``jax.lax.map(fn, xs, batch_size=group)``, i.e. a ``lax.scan`` over groups, each group one
    ``vmap`` of ``fn``, inside the same program. At most ``group`` rows are in one vmapped step,
    which is what keeps the CPU stall of :func:`make_evaluate` away.

    The rows are first padded to a multiple of ``group`` with copies of the last row, whose
    results are dropped: on a ragged axis ``lax.map`` traces and compiles ``fn`` a second time,
    for the remainder's own ``vmap``, and for an MJX rollout that doubles the compile time."""
    m = leading_size(xs)
    if group >= m:  # one group: a plain vmap, no scan around it
        return jax.vmap(fn)(xs)
    pad = -m % group
    if pad:
        xs = jax.tree.map(lambda x: jnp.concatenate([x, jnp.repeat(x[-1:], pad, axis=0)]), xs)
    out = jax.lax.map(fn, xs, batch_size=group)
    return jax.tree.map(lambda x: x[:m], out) if pad else out


def _keep_where(done: jax.Array, old, new):
    """``old`` where ``done`` else ``new``, leaf by leaf, for one env's Brax state.

    An ``mjx.Data`` physics state goes through ``mjx.Data.where``: under MuJoCo Warp some of its
    fields (the contact pool) are shared by all envs of the vmap, not batched, and those are taken
    from ``new``; under MJX's JAX physics it is the same leafwise ``jnp.where``."""
    from mujoco import mjx

    def keep(o, n):
        return jnp.where(done, o, n)

    ps = new.pipeline_state
    if not isinstance(ps, mjx.Data):
        return jax.tree.map(keep, old, new)
    rest = jax.tree.map(keep, old.replace(pipeline_state=None), new.replace(pipeline_state=None))
    return rest.replace(pipeline_state=ps.where(done, old.pipeline_state))


def make_evaluate(env, act_fn: ActFn, *, budget: int, record_qpos: bool = False,
                  max_envs: int | None = None, success_rule: str | None = None):
    """Build ``evaluate(stacked_params, keys) -> Rollouts``, jitted, for one env and policy form.

    ``keys``: :func:`eval_keys` ``[R]``, starts shared by all models, or :func:`fresh_keys`
    ``[M, R]``, each model its own (module docstring); each shape compiles once.

    ``success_rule`` (one of :data:`SUCCESS_RULES`) overrides the env's own ``success_rule``,
    which the tasks of ``envs`` declare; see the module docstring.

    Build it once per (env, budget) and call it for every optimizer and dataset mix: parameter trees
    of the same shapes reuse the compiled rollout.

    ``max_envs`` bounds how many envs one vmapped env step holds: the ``M`` models are taken in
    groups of ``max(1, max_envs // R)`` (``R`` runs each), one group after another inside the same
    jit (``jax.lax.map`` with ``batch_size``, see :func:`map_in_groups`), the last group padded
    with copies of the last model. ``None`` (the default)
    steps all ``M x R`` envs at once, which is fastest on a GPU. On a multi-core CPU, XLA can stall
    for good on a vmapped MJX step of 1 024 or more envs of a model with box-box contacts
    (``docs/benchmarks.md``, "Env step"): use ``max_envs=512`` there.

    Envs of either MJX implementation work. Under MuJoCo Warp (``impl="warp"``) the env's
    ``naconmax`` is the contact pool of one vmapped env step, i.e. of ``M x R`` envs (of one
    group with ``max_envs``): size it for that (``docs/envs.md``).
    """
    if not isinstance(budget, int) or isinstance(budget, bool) or budget <= 0:
        raise ValueError(f"budget must be a positive int (steps per run), got {budget!r}")
    if max_envs is not None and (
        not isinstance(max_envs, int) or isinstance(max_envs, bool) or max_envs <= 0
    ):
        raise ValueError(f"max_envs must be a positive int or None, got {max_envs!r}")
    rule = success_rule_of(env, success_rule)

    def rollout(params, state0):
        def step(state, _):
            action = act_fn(params, state.obs)
            nxt = env.step(state, action)
            # A terminated run keeps its terminal state, so its last real step decides success.
            nxt = _keep_where(state.done > 0, state, nxt)
            out = (nxt.metrics["success"] > 0.5, _nonfinite(nxt),
                   _qpos(nxt) if record_qpos else None)
            return nxt, out

        _, (succ, bad, qpos) = jax.lax.scan(step, state0, None, length=budget)
        # Non-finite physics persists, so once bad, a run has failed from that step on.
        succ = succ & ~(jnp.cumsum(bad) > 0)
        if record_qpos:
            qpos = jnp.concatenate([_qpos(state0)[None], qpos], axis=0)
        return succ, bad.any(), qpos

    # One model in all runs (vmapped over the runs' starts); map_in_groups vmaps it over models,
    # all sharing the runs' starts, or each with its own row of them.
    per_model = jax.vmap(rollout, in_axes=(None, 0))

    def grouped(stacked_params, starts, own: bool):
        m, r = leading_size(stacked_params), starts.obs.shape[int(own)]
        if own and starts.obs.shape[0] != m:
            raise ValueError(f"per-model keys [M, R] must have one row per model: got "
                             f"{starts.obs.shape[0]} rows for {m} models")
        group = m if max_envs is None else max(1, min(m, max_envs // r))
        if own:
            return map_in_groups(lambda ps: per_model(*ps), (stacked_params, starts), group)
        return map_in_groups(lambda p: per_model(p, starts), stacked_params, group)

    @jax.jit
    def evaluate(stacked_params, keys):
        # Raw keys carry a trailing key axis: [R, 2] shared, [M, R, 2] per model.
        batch = keys.ndim - (0 if jax.dtypes.issubdtype(keys.dtype, jax.dtypes.prng_key) else 1)
        if batch not in (1, 2):
            raise ValueError(f"keys must be [R] (shared starts) or [M, R] (per model), got "
                             f"shape {keys.shape}")
        reset = jax.vmap(env.reset) if batch == 1 else jax.vmap(jax.vmap(env.reset))
        succ, bad, qpos = grouped(stacked_params, reset(keys), batch == 2)
        primary, ever, last = score(succ, bad, rule)
        return Rollouts(
            success=primary, ever_success=ever, success_steps=succ, qpos=qpos, nonfinite=bad,
            success_last_step=last,
        )

    return evaluate


def evaluate(
    env,
    policy_params,
    act_fn: ActFn,
    eval_seeds: Sequence[int],
    *,
    budget: int,
    record_qpos: bool = False,
    max_envs: int | None = None,
    success_rule: str | None = None,
) -> Rollouts:
    """Roll out every model (leading axis of ``policy_params``) in every evaluation run.

    Args:
      env: a Brax ``Env`` whose states carry ``metrics["success"]``.
      policy_params: parameter pytree with a leading model axis ``M`` on every leaf.
      act_fn: ``act_fn(params, obs) -> action`` for one model and one observation, deterministic.
      eval_seeds: ``R`` distinct integer seeds; run ``r`` starts from ``eval_keys(eval_seeds)[r]``.
      budget: steps per run (the task's episode budget).
      record_qpos: also return the joint positions of every step, for rendering.
      max_envs: at most this many envs per vmapped env step (see :func:`make_evaluate`).
      success_rule: overrides the env's ``success_rule`` (see the module docstring).

    Returns:
      :class:`Rollouts` with ``success`` (the task's primary rule) of shape ``[M, R]``.
    """
    leading_size(policy_params)  # stacked, or a one-line error before any compile
    keys = eval_keys(eval_seeds)
    fn = make_evaluate(env, act_fn, budget=budget, record_qpos=record_qpos, max_envs=max_envs,
                       success_rule=success_rule)
    return fn(policy_params, keys)


# ---------------------------------------------------------------------------------------------
# Statistics


BOOTSTRAP_METHODS = ("BCa", "percentile", "basic")


def _check_confidence(confidence: float) -> None:
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")


def wilson_interval(successes: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    r"""Wilson score interval for a binomial proportion
    (``scipy.stats.binomtest(k, n).proportion_ci(method="wilson")``).

    .. math::
      \frac{\hat p + z^2/2n \pm z\sqrt{\hat p(1-\hat p)/n + z^2/4n^2}}{1 + z^2/n},
      \qquad \hat p = k/n,\; z = \Phi^{-1}(1 - \alpha/2).

    Unlike the normal (Wald) interval it stays inside [0, 1] and is not degenerate at 0/n or n/n.
    """
    from scipy import stats

    if n <= 0:
        raise ValueError(f"n must be positive, got {n}")
    if not 0 <= successes <= n:
        raise ValueError(f"successes must be in [0, n={n}], got {successes}")
    _check_confidence(confidence)
    ci = stats.binomtest(int(successes), int(n)).proportion_ci(
        confidence_level=confidence, method="wilson")
    return float(ci.low), float(ci.high)


def _rates(x, what: str) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64)
    if a.ndim != 1 or a.size == 0:
        raise ValueError(f"{what} must be a non-empty 1-D array, got shape {a.shape}")
    return a


def _bootstrap(samples: tuple[np.ndarray, ...], statistic: Callable, point: float,
               confidence: float, n_boot: int, seed: int, method: str) -> tuple[float, float]:
    """``scipy.stats.bootstrap`` of ``statistic`` with the fallbacks of
    :func:`bootstrap_interval`: the point interval when every sample is constant, the percentile
    interval of the same resamples when BCa is not finite."""
    from scipy import stats

    _check_confidence(confidence)
    if not isinstance(n_boot, int) or isinstance(n_boot, bool) or n_boot <= 0:
        raise ValueError(f"n_boot must be a positive int, got {n_boot!r}")
    if method not in BOOTSTRAP_METHODS:
        raise ValueError(f"method must be one of {BOOTSTRAP_METHODS}, got {method!r}")
    if all(np.ptp(s) == 0 for s in samples):
        return point, point

    def run(m: str):
        with warnings.catch_warnings():
            # A NaN interval is replaced below, so the warnings scipy and numpy give on the way to
            # it (degenerate data, invalid values) would only alarm.
            warnings.simplefilter("ignore", stats.DegenerateDataWarning)
            warnings.simplefilter("ignore", RuntimeWarning)
            ci = stats.bootstrap(samples, statistic, n_resamples=n_boot,
                                 confidence_level=confidence, method=m, vectorized=True,
                                 rng=np.random.default_rng(seed)).confidence_interval
        return float(ci.low), float(ci.high)

    lo, hi = run(method)
    if not (math.isfinite(lo) and math.isfinite(hi)):
        lo, hi = run("percentile")
    return lo, hi


def _mean(x, axis=-1):
    return np.mean(x, axis=axis)


def _mean_difference(a, b, axis=-1):
    return np.mean(a, axis=axis) - np.mean(b, axis=axis)


def bootstrap_interval(
    per_model: Sequence[float] | np.ndarray,
    confidence: float = 0.95,
    *,
    n_boot: int = 10_000,
    seed: int = 0,
    method: str = "BCa",
) -> tuple[float, float]:
    """Bootstrap interval of the mean over models (``scipy.stats.bootstrap``).

    Resamples the ``M`` per-model success rates with replacement ``n_boot`` times. ``method``
    ``"BCa"`` (bias-corrected and accelerated, the default) corrects the percentile interval for
    the skew of rates near 0 or 1; ``"percentile"`` takes the ``(1 - c)/2`` and ``(1 + c)/2``
    quantiles of the resampled means (B. Efron and R. Tibshirani, "An Introduction to the
    Bootstrap", 1993, ch. 13 and 14). Deterministic given ``seed``.

    Fallbacks, so that no input gives NaN: a constant sample (e.g. every model at 100 %) gives the
    point interval ``(mean, mean)``, since every resample has that mean and BCa is undefined there
    (its acceleration divides by the jackknife's zero spread); a BCa interval that still comes out
    NaN (its bias correction is infinite when no or every resampled mean falls below the sample
    mean, which only a tiny ``n_boot`` makes likely) is replaced by the percentile interval of the
    same resamples.
    """
    x = _rates(per_model, "per_model")
    return _bootstrap((x,), _mean, float(x.mean()), confidence, n_boot, seed, method)


def bootstrap_difference(
    per_model_a: Sequence[float] | np.ndarray,
    per_model_b: Sequence[float] | np.ndarray,
    confidence: float = 0.95,
    *,
    n_boot: int = 10_000,
    seed: int = 0,
    paired: bool = False,
    method: str = "BCa",
) -> tuple[float, float, float]:
    """Mean difference ``a - b`` of per-model rates and its bootstrap interval.

    ``paired=True``: ``a[i]`` and ``b[i]`` come from the same training seed (the same
    initialisation and evaluation starts), so seeds are resampled, each taking
    its pair along (the bootstrap of the per-seed differences); both need the same length.
    ``paired=False``: the two groups are resampled independently (models trained apart).
    ``method``, the fallbacks and determinism as in :func:`bootstrap_interval`.
    """
    a = _rates(per_model_a, "per_model_a")
    b = _rates(per_model_b, "per_model_b")
    diff = float(a.mean() - b.mean())
    if paired:
        if a.size != b.size:
            raise ValueError(f"paired rates need the same number of models, got {a.size} and "
                             f"{b.size}")
        d = a - b
        lo, hi = _bootstrap((d,), _mean, float(d.mean()), confidence, n_boot, seed, method)
    else:
        lo, hi = _bootstrap((a, b), _mean_difference, diff, confidence, n_boot, seed, method)
    return diff, lo, hi


class SuccessSummary(NamedTuple):
    """Success rate of one condition (M models x R runs) with both 95 % intervals."""

    rate: float
    per_model: list[float]
    successes: int
    trials: int
    wilson: tuple[float, float]
    bootstrap: tuple[float, float]

    def to_dict(self) -> dict:
        return {
            "rate": self.rate,
            "per_model": self.per_model,
            "successes": self.successes,
            "trials": self.trials,
            "wilson_95": list(self.wilson),
            "bootstrap_95": list(self.bootstrap),
        }


def summarize(success, confidence: float = 0.95, *, seed: int = 0) -> SuccessSummary:
    """Pooled and per-model success rates of a bool ``[M, R]`` array, with both CIs."""
    s = np.asarray(success)
    if s.ndim != 2 or s.size == 0:
        raise ValueError(f"success must be a non-empty [models, runs] array, got shape {s.shape}")
    s = s.astype(bool)
    k, n = int(s.sum()), int(s.size)
    per_model = s.mean(axis=1)
    return SuccessSummary(
        rate=k / n,
        per_model=[float(v) for v in per_model],
        successes=k,
        trials=n,
        wilson=wilson_interval(k, n, confidence),
        bootstrap=bootstrap_interval(per_model, confidence, seed=seed),
    )


__all__ = [
    "DEFAULT_SUCCESS_RULE",
    "EVAL_ROOT",
    "FRESH_ROOT",
    "Rollouts",
    "SUCCESS_RULES",
    "SuccessSummary",
    "bootstrap_difference",
    "bootstrap_interval",
    "eval_keys",
    "evaluate",
    "fresh_key_rows",
    "fresh_keys",
    "make_evaluate",
    "score",
    "success_rule_of",
    "summarize",
    "wilson_interval",
]
