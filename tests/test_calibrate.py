"""experiments.calibrate: the length rule and the knob rule by hand, stage files reused and
refused, flag errors, the trainer's pieces it relies on, and one tiny run on the CPU."""

import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from synthetic import synthetic_bc  # tests/synthetic.py, a helper beside the tests

from atmom.bc.arrays import train_arrays
from atmom.bc.train import TrainConfig, make_train_chunks, make_train_fn, seed_keys
from envs.dclaw import DClawConfig
from experiments import calibrate as cal
from experiments import results

STEPS = [1000, 2000, 3000, 4000]
BAND, TARGET, GRID = (0.60, 0.85), 0.725, (1.0, 2.0, 3.0, 4.0, 6.0)
# Tiny settings: 2 models x 2 starts, 200 steps validated every 50, lengths 100 and 200, one
# training-expert, one validation-expert and one amateur episode, a 2-value knob grid.
TINY = cal.Rules(models=2, runs=2, max_steps=200, length_step=100, eval_every=50,
                 fixed_pairs=1024, sizes={"dclaw": (1, 1, 1), "qbchain": (1, 1, 1)},
                 demo_batch_size=4, knob_grid=(1.0, 2.0))


# ------------------------------------------------------------------------------- the length rule


def test_nll_star_is_the_mean_best_so_far_and_skips_nan():
    curves = np.array([[5.0, 3.0, 4.0, 1.0],
                       [6.0, np.nan, 2.0, 3.0]])
    # best so far: [5, 3, 3, 1] and [6, 6, 2, 2]
    np.testing.assert_allclose(cal.nll_star(curves), [5.5, 4.5, 2.5, 1.5])


def test_length_rule_by_hand():
    # A: NLL* 10, 2, 1.1, 1.0: improvement 9, 5 % of it 0.45; gaps 1.0 (2k), 0.1 (3k) -> 3k.
    # B: NLL* 4, 3.9, 3.8, 2.0: improvement 2, allowed 0.1; gap at 3k 1.8 -> only 4k meets it.
    a = np.array([10.0, 2.0, 1.1, 1.0])
    b = np.array([4.0, 3.9, 3.8, 2.0])
    alone = cal.length_rule(STEPS, {"A": a}, STEPS, 0.05)
    assert alone.steps == 3000 and alone.met
    np.testing.assert_allclose(alone.gaps["A"], [9.0, 1.0, 0.1, 0.0])
    assert alone.allowed["A"] == pytest.approx(0.45)
    both = cal.length_rule(STEPS, {"A": a, "B": b}, STEPS, 0.05)
    assert both.steps == 4000 and both.met  # both mixes must have got there
    # Only the candidate lengths count: with candidates 2k and 4k, A alone gives 4k.
    assert cal.length_rule(STEPS, {"A": a}, [2000, 4000], 0.05).steps == 4000


def test_length_rule_lower_is_better_and_the_bound_is_inclusive():
    # A rising (over-fitting) curve has its best at the first record: nothing left to gain.
    rising = cal.nll_star(np.array([[1.0, 2.0, 3.0, 4.0]]))
    assert cal.length_rule(STEPS, {"A": rising}, STEPS, 0.05).steps == 1000
    # Improvement 20, 5 % of it exactly 1.0; the gap at 2k is exactly 1.0: met there.
    edge = np.array([21.0, 2.0, 1.5, 1.0])
    assert cal.length_rule(STEPS, {"A": edge}, STEPS, 0.05).steps == 2000
    # A curve that falls the other way (worse later) would be a sign error: 12 -> 1 meets at 3k.
    assert cal.length_rule(STEPS, {"A": np.array([12.0, 6.0, 1.5, 1.0])}, STEPS,
                           0.05).steps == 3000


def test_length_rule_none_meets_it():
    # A model without a finite validation NLL at the first record: NLL*(first) is infinite, the
    # rule's reference undefined, so no length meets it and L is L_max.
    curves = np.array([[np.nan, 3.0, 2.0, 1.0], [4.0, 3.0, 2.0, 1.0]])
    out = cal.length_rule(STEPS, {"A": cal.nll_star(curves)}, [1000, 2000, 3000], 0.05)
    assert out.steps == 4000 and not out.met and out.allowed["A"] is None
    diverged = cal.nll_star(np.full((2, 4), np.nan))
    out = cal.length_rule(STEPS, {"A": diverged}, STEPS, 0.05)
    assert out.steps == 4000 and not out.met
    with pytest.raises(ValueError, match="not validation steps"):
        cal.length_rule(STEPS, {"A": np.ones(4)}, [2500], 0.05)


# ------------------------------------------------------------------------------- the knob rule


def test_knob_first_in_band_and_increasing_order():
    assert cal.choose_knob({}, GRID, BAND, TARGET).next == 1.0
    d = cal.choose_knob({1.0: 0.70}, GRID, BAND, TARGET)
    assert (d.next, d.chosen, d.in_band) == (None, 1.0, True)
    assert cal.choose_knob({1.0: 0.95}, GRID, BAND, TARGET).next == 2.0
    d = cal.choose_knob({1.0: 0.95, 2.0: 0.85}, GRID, BAND, TARGET)  # the band's edge is in it
    assert (d.chosen, d.in_band) == (2.0, True)


def test_knob_bracket_tries_the_midpoint_once():
    rates = {1.0: 0.95, 2.0: 0.90, 3.0: 0.40}
    d = cal.choose_knob(rates, GRID, BAND, TARGET)
    assert d.next == 2.5 and d.chosen is None
    d = cal.choose_knob({**rates, 2.5: 0.61}, GRID, BAND, TARGET)
    assert (d.next, d.chosen, d.in_band) == (None, 2.5, True)
    # Midpoint still above: nearest 72.5 % of 0.95, 0.90, 0.40 and 0.88 is 0.88 (s=2.5).
    d = cal.choose_knob({**rates, 2.5: 0.88}, GRID, BAND, TARGET)
    assert (d.next, d.chosen, d.in_band) == (None, 2.5, False)
    # Midpoint below: 0.90 (s=2) is 0.175 from 72.5 %, 0.50 (s=2.5) 0.225. The grid stops at
    # its first value below the band: 4 and 6 are never tried.
    d = cal.choose_knob({**rates, 2.5: 0.50}, GRID, BAND, TARGET)
    assert (d.next, d.chosen, d.in_band) == (None, 2.0, False)


def test_knob_nearest_when_no_bracket():
    d = cal.choose_knob({1.0: 0.30}, GRID, BAND, TARGET)  # below at the first value: stop
    assert (d.next, d.chosen, d.in_band) == (None, 1.0, False)
    above = {1.0: 0.99, 2.0: 0.98, 3.0: 0.97, 4.0: 0.92, 6.0: 0.88}
    d = cal.choose_knob(above, GRID, BAND, TARGET)
    assert (d.next, d.chosen, d.in_band) == (None, 6.0, False)


def test_knob_expert_failure_stops_the_grid():
    d = cal.choose_knob({1.0: 0.95, 2.0: 0.90, 3.0: None}, GRID, BAND, TARGET)
    assert (d.next, d.chosen, d.in_band) == (None, 2.0, False) and "grid stops" in d.why
    d = cal.choose_knob({1.0: None}, GRID, BAND, TARGET)
    assert (d.next, d.chosen) == (None, None)


def test_budget_rule_takes_the_largest_budget_in_the_band():
    rates = {200: 0.99, 150: 0.95, 100: 0.84, 80: 0.70, 60: 0.30}
    d = cal.choose_budget(rates, BAND, TARGET)
    assert (d.next, d.chosen, d.in_band) == (None, 100, True)
    # None in the band (a jump from above to below it): the nearest to 72.5 %.
    d = cal.choose_budget({200: 0.99, 100: 0.90, 90: 0.55, 50: 0.1}, BAND, TARGET)
    assert (d.chosen, d.in_band) == (90, False) and "outside the band" in d.why
    assert cal.choose_budget({200: 0.99}, BAND, TARGET).chosen == 200


def test_budget_rules_are_checked():
    assert cal.Rules(knob="budget").budget_grid[:3] == (200, 190, 180)
    assert cal.Rules().budget_grid[-1] == 50
    with pytest.raises(ValueError, match="knob must be one of reset, target, budget"):
        cal.Rules(knob="tolerance")
    with pytest.raises(ValueError, match="strictly decreasing"):
        cal.Rules(budget_grid=(50, 100))
    # The knob mode is part of a D'Claw stage's identity (not of qbchain's).
    budget = cal.Rules(knob="budget")
    assert cal.stage_identity("dclaw", 1.0, 900, budget) != cal.stage_identity(
        "dclaw", 1.0, 900, cal.Rules())
    assert cal.stage_identity("qbchain", None, 900, budget) == cal.stage_identity(
        "qbchain", None, 900, cal.Rules())


def test_target_knob_values_and_stage_names():
    rules = cal.Rules(knob="target")
    assert rules.knob_grid == (0.5, 1.0, 1.5, 2.0, 3.0) and cal.Rules().knob_grid[0] == 1.0
    assert cal.knob_env_config(1.5, "target") == {**cal.knob_env_config(1.0),
                                                 "target_range": 1.5}
    assert cal.env_config("dclaw", 1.5, "target")["target_range"] == 1.5
    assert [cal.knob_seed(s, rules) for s in rules.knob_grid] == [900, 901, 902, 903, 904]
    # Each knob's stages have their own files.
    assert cal.stage_path("o", "dclaw", 1.0) != cal.stage_path("o", "dclaw", 1.0, "target")


def test_knob_values_and_seeds():
    assert cal.knob_env_config(1.0) == {"finger_noise": 0.05, "valve_noise": 0.15,
                                        "damping_noise": 0.2}
    base = DClawConfig()  # the base values are the env's defaults
    assert cal.knob_env_config(1.0) == {f: getattr(base, f) for f in cal.KNOB_FIELDS}
    assert cal.knob_env_config(3.0) == {"finger_noise": 0.15, "valve_noise": 0.45,
                                        "damping_noise": 0.6}
    assert cal.knob_env_config(6.0)["damping_noise"] == 0.9  # capped
    rules = cal.Rules()
    assert [cal.knob_seed(s, rules) for s in GRID] == [900, 901, 902, 903, 904]
    assert cal.knob_seed(1.5, rules) == 910 and cal.knob_seed(5.0, rules) == 913


# ------------------------------------------------------------------------- stage files, reused


def _fake_stage(s, rate, steps):
    """A stored stage as compute_stage writes it, with made-up numbers (no dataset behind it)."""
    at = {"steps": steps, "rate": rate, "bootstrap_95": [rate, rate], "wilson_95": [rate, rate]}
    return {"task": "dclaw", "s": s, "seed": cal.knob_seed(s, TINY), "status": "done",
            "env_config": cal.env_config("dclaw", s), "length": {"steps": steps, "met": True},
            "success": [at], "success_at_length": at}


def _store(out, s, entry, identity=None):
    identity = identity or cal.stage_identity("dclaw", s, cal.knob_seed(s, TINY), TINY)
    path = cal.stage_path(str(out), "dclaw", s)
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path, "wb") as f:
        f.write(results.to_json({"stage_schema_version": 1, "identity": identity,
                                 "fingerprint": results.fingerprint(identity), "entry": entry}))


def test_stored_stages_are_reused_and_drive_the_knob(tmp_path):
    # s=1 above the band, s=2 below: the midpoint 1.5 (also stored) is in it.
    for s, rate, steps in ((1.0, 0.95, 100), (2.0, 0.40, 200), (1.5, 0.70, 200)):
        _store(tmp_path, s, _fake_stage(s, rate, steps))
    programs = cal.Programs()
    pay = cal.run(["dclaw"], TINY, str(tmp_path), progress=False, programs=programs)
    assert pay["dclaw"] == {"steps": 200, "env_config": cal.knob_env_config(1.5)}
    d = pay["tasks"]["dclaw"]
    assert d["in_band"] and [st["s"] for st in d["stages"]] == [1.0, 1.5, 2.0]
    # Nothing was generated, trained, compiled or evaluated.
    assert not (tmp_path / "datasets").exists() and set(programs.counts().values()) == {0}
    assert "| dclaw | 1.5 |" in (tmp_path / "calibration.md").read_text()
    assert json.loads((tmp_path / "calibration.json").read_text())["dclaw"]["steps"] == 200


def test_a_stage_of_other_settings_is_refused(tmp_path):
    other = cal.stage_identity("dclaw", 1.0, 900, cal.Rules(**{**TINY.__dict__, "models": 3}))
    _store(tmp_path, 1.0, _fake_stage(1.0, 0.7, 100), identity=other)
    with pytest.raises(cal.StageMismatch, match="differ: models"):
        cal.run(["dclaw"], TINY, str(tmp_path), progress=False)
    assert not (tmp_path / "calibration.json").exists()


# ------------------------------------------------------------------------------------ the CLI


@pytest.mark.parametrize("argv, message", [
    (["--task", "nope"], "--task"),
    (["--task", "dclaw", "--models", "0"], "--models"),
    (["--task", "dclaw", "--max-steps", "15000"], "multiple of the length step"),
    (["--task", "dclaw", "--length-step", "1500"], "multiple of eval_every"),
    (["--task", "dclaw", "--grid", "2", "1"], "strictly increasing"),
    (["--task", "dclaw", "--grid", "1", "20"], "--grid 20: finger_noise"),
    (["--task", "qbchain", "--grid", "1", "2"], "--grid only applies to dclaw"),
])
def test_bad_flags_are_one_error_line(argv, message, capsys, tmp_path):
    with pytest.raises(SystemExit) as err:
        cal.main([*argv, "--out", str(tmp_path / "out")])
    assert err.value.code == 2
    lines = [ln for ln in capsys.readouterr().err.splitlines() if "error:" in ln]
    assert len(lines) == 1 and message in lines[0]
    assert not (tmp_path / "out").exists()


def test_stage_mismatch_is_one_error_line(capsys, tmp_path):
    bogus = {"stage_schema_version": 1, "identity": {"models": 7}, "fingerprint": "x",
             "entry": {}}
    path = tmp_path / "stages" / "qbchain.json"
    path.parent.mkdir()
    path.write_text(json.dumps(bogus))
    assert cal.main(["--task", "qbchain", "--out", str(tmp_path), "--quiet"]) == 2
    lines = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert len(lines) == 1 and "--force" in lines[0] and "qbchain.json" in lines[0]


def test_dry_run_counts_the_work_and_writes_nothing(capsys, tmp_path):
    assert cal.main(["--task", "all", "--out", str(tmp_path / "out"), "--dry-run"]) == 0
    text = capsys.readouterr().out
    # qbchain: 2 mixes x 32 models x 80 000 steps; 8 lengths x 32 x 50 x 40 env steps.
    assert "| qbchain | 1 | 5.12e+06 | 5.12e+05 " in text
    # D'Claw: 2 x 32 x 120 000; 12 x 32 x 50 x 200; up to 5 grid values and a midpoint.
    assert "| dclaw | 1-6 | 7.68e+06 | 3.84e+06 " in text
    assert "2-7 evaluators" in text and "projected on one H100" in text
    assert not (tmp_path / "out").exists()


# ---------------------------------------------------------------- the trainer's pieces it uses


@pytest.mark.slow
def test_chunks_with_padded_validation_are_the_plain_run():
    """make_train_chunks chained over two pieces, validation pairs padded with zero weights, give
    make_train_fn's parameters, validation curve and best steps (to float rounding)."""
    data = synthetic_bc(200, 50, seed=0)
    tc = TrainConfig(num_steps=40, eval_every=10, log_dof_every=10, chunk_size=20, batch_size=8,
                     hidden_sizes=(16, 16))
    dims = (data.obs.shape[1], data.actions.shape[1])
    keys = seed_keys([1, 2])
    plain = jax.vmap(make_train_fn(tc, dims), in_axes=(0, None))(keys, train_arrays(data))
    init, run = make_train_chunks(tc, dims)
    padded = cal.padded_arrays(data, data.val_obs.shape[0] + 37)
    assert padded.val_weights.sum() == data.val_obs.shape[0]
    piece = jax.vmap(lambda s, a: run(s, a, 2), in_axes=(0, None))
    state = jax.vmap(init)(keys)
    state, first = piece(state, padded)
    state, second = piece(state, padded)
    # Another program (two pieces of two blocks, not one of four): float rounding apart.
    for a, b in zip(jax.tree.leaves(plain.params["net"]), jax.tree.leaves(state.net),
                    strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-7)
    curve = jnp.concatenate([first.val_nll, second.val_nll], axis=1)
    np.testing.assert_allclose(curve, plain.metrics.val_nll, rtol=1e-5)
    np.testing.assert_array_equal(state.best_step, plain.best_step)


# ----------------------------------------------------------------------------- a tiny real run


@pytest.mark.slow
def test_tiny_dclaw_calibration_end_to_end(tmp_path, experiment_cache):
    out = str(tmp_path)
    programs = cal.Programs(experiment_cache)
    pay = cal.run(["dclaw"], TINY, out, progress=False, programs=programs)
    d = pay["tasks"]["dclaw"]
    stages = {st["s"]: st for st in d["stages"]}
    for st in stages.values():
        assert st["status"] == "done" and st["dataset"]["attempts"]["expert"] >= 2
        # The stored curves give the stored L by the rule.
        stars = {k: np.array(v, float) for k, v in st["nll_star"].items() if k != "step"}
        assert list(stars) == ["1E+0A", "1E+1A"]
        again = cal.length_rule(st["nll_star"]["step"], stars, [100, 200], TINY.tolerance)
        assert again.steps == st["length"]["steps"]
        assert [p["steps"] for p in st["success"]] == [100, 200]
        assert st["success_at_length"]["trials"] == TINY.models * TINY.runs
        assert st["val_pairs"] <= 200  # padded to 1 validation episode x the 200-step budget
    # The decision is the knob rule's on the stored rates.
    rates = {s: st["success_at_length"]["rate"] for s, st in stages.items()}
    decision = cal.choose_knob(rates, TINY.knob_grid, TINY.band, TINY.target)
    assert decision.next is None and decision.chosen == d["chosen"]["s"]
    assert pay["dclaw"]["steps"] == stages[decision.chosen]["length"]["steps"]
    assert pay["environment"]["code"]["commit"] is not None
    # A rerun reuses every stage: nothing more is compiled.
    before = programs.counts()
    again = cal.run(["dclaw"], TINY, out, progress=False, programs=programs)
    assert programs.counts() == before and again["dclaw"] == pay["dclaw"]


@pytest.mark.slow
def test_tiny_dclaw_budget_calibration_end_to_end(tmp_path, experiment_cache):
    rules = cal.Rules(**{**TINY.__dict__, "knob": "budget", "budget_grid": (200, 100, 50, 20)})
    pay = cal.run(["dclaw"], rules, str(tmp_path), progress=False,
                  programs=cal.Programs(experiment_cache))
    (stage,) = pay["tasks"]["dclaw"]["stages"]
    within = stage["success_at_length"]["within_budget"]
    assert [w["budget"] for w in within] == [200, 100, 50, 20]
    # Within the task's own budget it is the primary success; it never rises as the budget falls.
    assert within[0]["rate"] == stage["success_at_length"]["rate"]
    assert all(a["rate"] >= b["rate"] for a, b in zip(within[:-1], within[1:], strict=True))
    decision = cal.choose_budget({w["budget"]: w["rate"] for w in within}, rules.band,
                                 rules.target)
    assert pay["dclaw"]["budget"] == decision.chosen == pay["tasks"]["dclaw"]["chosen"]["budget"]
    assert pay["dclaw"]["env_config"] == cal.knob_env_config(1.0)
