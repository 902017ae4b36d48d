"""Resuming from stored rows, the command-line flags, the claims' statistics and the decisive
preset's sizing: fast tests on tiny configs and synthetic per-model values, and one slow
end-to-end decisive study."""

from __future__ import annotations

import dataclasses
import json
import os
import types

import numpy as np
import pytest

from experiments import claims as claimlib
from experiments import cli, runner, study, tiny
from experiments.claims import Claim
from experiments.config import Mix
from experiments.specs import SPECS

# --------------------------------------------------------------------------- resume


def _tiny(out, **kw):
    return tiny.config("qbchain_clean", str(out), budget=10, optimizers=("adam", "t_adam"), **kw)


@pytest.fixture
def fake_rows(monkeypatch):
    """Rows "computed" by a stand-in that records its calls (the resume logic under test is
    everything around compute_row), and no dataset to load."""
    calls = []
    monkeypatch.setattr(runner.Cache, "dataset",
                        lambda self, out, gen, progress, compact=False: (
                            types.SimpleNamespace(episodes=[]), os.path.join(out, "d.hdf5")))
    # A row's identity holds its data's digest: one per mix, as a dataset would give.
    monkeypatch.setattr(runner.Context, "digest",
                        lambda self, i, data_filter="all": f"{self.dataset_seed}-{i}-{data_filter}")

    def compute(ctx, i, row, seeds):
        calls.append((ctx.cfg.mixes[i].label, row.key, seeds, ctx.cfg.learning_rate))
        return {"key": f"{ctx.cfg.mixes[i].label}/{row.key}", "call": len(calls)}

    monkeypatch.setattr(runner, "compute_row", compute)
    return calls


def _units(cfg):
    return [(0, r, (1, cfg.seeds)) for r in cfg.rows]


def test_rerun_skips_complete_rows(tmp_path, fake_rows, caplog):
    cfg = _tiny(tmp_path)
    ctx = runner.prepare(cfg, progress=False)
    runner.run_units(ctx, _units(cfg))
    assert [c[:3] for c in fake_rows] == [("2E+0A", "adam", (1, 2)), ("2E+0A", "t_adam", (1, 2))]
    files = sorted(os.listdir(tmp_path / "qbchain_clean" / "rows"))
    assert files == ["2E+0A__adam__seeds1-2.json", "2E+0A__t_adam__seeds1-2.json"]
    # Same config: nothing computed, the stored entries come back, one line says so.
    again = runner.prepare(cfg, progress=True)
    caplog.clear()
    with caplog.at_level("INFO", logger="experiments"):
        runner.run_units(again, _units(cfg))
    assert len(fake_rows) == 2
    assert again.done[(0, "t_adam")][(1, 2)] == {"key": "2E+0A/t_adam", "call": 2}
    err = caplog.messages
    assert len(err) == 1 and "2 of 2 rows already complete" in err[0] and "--force" in err[0]


def test_force_and_changed_config_recompute(tmp_path, fake_rows):
    cfg = _tiny(tmp_path)
    runner.run_units(runner.prepare(cfg, progress=False), _units(cfg))
    runner.run_units(runner.prepare(cfg, progress=False, force=True), _units(cfg))
    assert len(fake_rows) == 4
    # Another learning rate is another row: recomputed, and the file replaced by the new one.
    lr = dataclasses.replace(cfg, learning_rate=3e-3)
    runner.run_units(runner.prepare(lr, progress=False), _units(lr))
    assert [c[3] for c in fake_rows[4:]] == [3e-3, 3e-3]
    with open(tmp_path / "qbchain_clean" / "rows" / "2E+0A__adam__seeds1-2.json") as f:
        stored = json.load(f)
    assert stored["identity"]["train"]["learning_rate"] == 3e-3
    # So are more runs, another seed range, another MJX implementation or numerics.
    for changed in (dataclasses.replace(cfg, runs=3), dataclasses.replace(cfg, impl="warp"),
                    dataclasses.replace(cfg, deterministic=True)):
        n = len(fake_rows)
        runner.run_units(runner.prepare(changed, progress=False), _units(changed)[:1])
        assert len(fake_rows) == n + 1
    ctx = runner.prepare(cfg, progress=False)
    runner.run_units(ctx, [(0, cfg.rows[0], (1, 3))])
    assert fake_rows[-1][2] == (1, 3)


def test_unreadable_row_file_is_recomputed(tmp_path, fake_rows):
    cfg = _tiny(tmp_path)
    runner.run_units(runner.prepare(cfg, progress=False), _units(cfg))
    path = tmp_path / "qbchain_clean" / "rows" / "2E+0A__adam__seeds1-2.json"
    path.write_text("{ not json")
    runner.run_units(runner.prepare(cfg, progress=False), _units(cfg))
    assert [c[1] for c in fake_rows] == ["adam", "t_adam", "adam"]


def test_a_larger_pilot_trains_only_the_missing_seeds(tmp_path, fake_rows, caplog):
    # An earlier run's chunks (seeds 1-2) are kept when a later run asks for 4 models per arm.
    cfg = _tiny(tmp_path)
    arms = [(0, "adam"), (0, "t_adam")]
    study._extend(runner.prepare(cfg, progress=False), arms, 2, "pilot")
    ctx = runner.prepare(cfg, progress=False)
    study._extend(ctx, arms, 4, "larger pilot")
    assert [c[1:3] for c in fake_rows] == [("adam", (1, 2)), ("t_adam", (1, 2)),
                                           ("adam", (3, 4)), ("t_adam", (3, 4))]
    assert sorted(ctx.done[(0, "adam")]) == [(1, 2), (3, 4)]
    # Run again: every chunk loads, nothing trains, and one line says so.
    n = len(fake_rows)
    resumed = runner.prepare(cfg, progress=True)
    with caplog.at_level("INFO", logger="experiments"):
        study._extend(resumed, arms, 4, "resumed")
    assert fake_rows[n:] == []
    assert "[resumed] 4 of 4 rows already complete" in caplog.text
    # A stored chunk beyond the seeds asked for is not used (it cannot be cut): seed 1 trains.
    n = len(fake_rows)
    study._extend(runner.prepare(cfg, progress=False), [(0, "adam")], 1, "smaller")
    assert [c[1:3] for c in fake_rows[n:]] == [("adam", (1, 1))]
    # Another config's chunks are not chained, and --force recomputes from seed 1.
    lr = dataclasses.replace(cfg, learning_rate=3e-3)
    n = len(fake_rows)
    study._extend(runner.prepare(lr, progress=False), arms[:1], 4, "other lr")
    assert [c[1:] for c in fake_rows[n:]] == [("adam", (1, 4), 3e-3)]
    n = len(fake_rows)
    study._extend(runner.prepare(cfg, progress=False, force=True), arms[:1], 4, "force")
    assert [c[1:3] for c in fake_rows[n:]] == [("adam", (1, 4))]


# --------------------------------------------------------------------------- CLI flags


def _parse(argv, tmp_path, spec="qbchain_mix"):
    parser = cli.build_parser("x", "x")
    return cli.parse_config(parser, [*argv, "--out", str(tmp_path)], SPECS[spec].config)


def test_cli_training_and_evaluation_flags(tmp_path):
    cfg, args = _parse(["--learning-rate", "3e-4", "--impl", "warp", "--force"], tmp_path)
    assert cfg.learning_rate == 3e-4 and cfg.impl == "warp" and args.force
    assert not cfg.deterministic
    cfg, _ = _parse([], tmp_path)
    assert (cfg.learning_rate, cfg.impl) == (1e-3, "jax")
    cfg, args = _parse(["--preset", "decisive", "--max-models", "64", "--pilot-models", "8"],
                       tmp_path)
    assert cfg.preset == "decisive" and (args.max_models, args.pilot_models) == (64, 8)
    assert cfg.runs >= 10


@pytest.mark.parametrize("argv, message", [
    (["--impl", "cuda"], "invalid choice: 'cuda'"),
    (["--learning-rate", "0"], "--learning-rate must be a positive"),
    (["--learning-rate", "fast"], "invalid float value"),
    (["--pilot-models", "8"], "--pilot-models only applies to --preset decisive"),
    (["--preset", "decisive", "--max-models", "0"], "--max-models must be positive"),
])
def test_cli_flag_errors(argv, message, tmp_path, capsys):
    from experiments import qbchain_mix

    with pytest.raises(SystemExit) as exc:
        qbchain_mix.main([*argv, "--out", str(tmp_path / "o")])
    assert exc.value.code == 2
    assert message in capsys.readouterr().err.strip().splitlines()[-1]
    assert not os.path.exists(tmp_path / "o")


def test_deterministic_flag(tmp_path, monkeypatch):
    import jax

    monkeypatch.setenv("XLA_FLAGS", "--xla_dump_to=/dev/null")
    before = jax.config.jax_default_matmul_precision
    try:
        cfg, _ = _parse(["--deterministic"], tmp_path)
        assert cfg.deterministic
        assert os.environ["XLA_FLAGS"].split() == ["--xla_dump_to=/dev/null",
                                                   "--xla_gpu_deterministic_ops=true"]
        assert str(jax.config.jax_default_matmul_precision) == "highest"
        cli.make_deterministic()  # twice: the flag is not repeated
        assert os.environ["XLA_FLAGS"].count("deterministic_ops") == 1
    finally:
        jax.config.update("jax_default_matmul_precision", before)


# --------------------------------------------------------------------------- claims


def _conditions(values: dict[str, list[float]], metric="success") -> dict[str, dict]:
    out = {}
    for key, v in values.items():
        entry = {"key": key, "success": {"per_model": v}, "success_last_step": {"per_model": v},
                 "val_nll": {"best": v}, "action_mse": {"per_seed": v},
                 "dof": {"median_k_last_per_seed": v}}
        out[key] = entry
    return out


MIXES = (Mix(1, 0), Mix(1, 1))
RNG = np.random.default_rng(0)


def test_greater_claims_on_synthetic_models():
    base = RNG.uniform(0.3, 0.6, 40)
    conds = _conditions({"1E+0A/adam": base.tolist(),
                         "1E+0A/at_adam_0.999": (base + 0.2 + RNG.normal(0, 0.05, 40)).tolist(),
                         "1E+1A/adam": (base + RNG.normal(0, 0.2, 40)).tolist()})
    up = Claim("up", (0, "at_adam_0.999"), (0, "adam"))
    down = Claim("down", (0, "adam"), (0, "at_adam_0.999"))
    noise = Claim("noise", (1, "adam"), (0, "adam"))
    judged = claimlib.verdicts([claimlib.compare(c, MIXES, conds) for c in (up, down, noise)])
    assert [j["verdict"] for j in judged] == ["reproduced", "contradicted", "inconclusive"]
    assert judged[0]["difference"] == pytest.approx(0.2, abs=0.03)
    assert judged[0]["n_models"] == 40 and judged[0]["ci_95"][0] > 0.15
    assert judged[0]["value_a"] == pytest.approx(np.mean(conds["1E+0A/at_adam_0.999"]
                                                         ["success"]["per_model"]))


def test_equivalence_claim_and_margin():
    base = RNG.uniform(0.3, 0.6, 200)
    same = base + RNG.normal(0, 0.02, 200)
    conds = _conditions({"1E+0A/adam": base.tolist(), "1E+1A/adam": same.tolist(),
                         "1E+0A/t_adam": (base - 0.3).tolist()})
    holds = Claim("holds", (1, "adam"), (0, "adam"), kind="equivalent")
    falls = Claim("falls", (0, "t_adam"), (0, "adam"), kind="equivalent")
    judged = claimlib.verdicts([claimlib.compare(c, MIXES, conds) for c in (holds, falls)])
    assert [j["verdict"] for j in judged] == ["reproduced", "contradicted"]
    assert judged[0]["margin"] == claimlib.MARGIN and judged[0]["p_equiv"] < 0.05


def test_lower_is_better_metrics_are_negated():
    conds = _conditions({"1E+0A/adam": [2.0, 2.1, 1.9, 2.2], "1E+0A/at_adam_0.999":
                         [1.0, 1.1, 0.9, 1.05]})
    for metric in ("val_nll", "action_mse"):
        c = Claim("lower loss", (0, "at_adam_0.999"), (0, "adam"), metric=metric,
                  family="secondary")
        j = claimlib.compare(c, MIXES, conds)
        assert j["difference"] > 0.9 and j["value_a"] < j["value_b"]
        assert j["margin"] is None  # no equivalence margin off the success scale


def test_reference_claim_and_arm_lengths():
    conds = _conditions({"1E+0A/at_adam_0.999": [3.0, 5.0, 4.0, 6.0, 2.5] * 2,
                         "1E+0A/adam": [0.0, 1.0, 0.0]})
    k = Claim("k > 1", (0, "at_adam_0.999"), None, metric="median_k", reference=1.0)
    (j,) = claimlib.verdicts([claimlib.compare(k, MIXES, conds)])
    assert j["verdict"] == "reproduced" and j["b"] is None and j["n_models"] == 10
    # Five models are too few for any verdict (atmom.bc.stats.MIN_MODELS).
    few = _conditions({"1E+0A/at_adam_0.999": [3.0, 5.0, 4.0, 6.0, 2.5]})
    (j,) = claimlib.verdicts([claimlib.compare(k, MIXES, few)])
    assert j["verdict"] == "inconclusive" and j["n_models"] == 5
    # Arms of different lengths (a decisive study extends some) pair over the common seeds.
    c = claimlib.compare(Claim("x", (0, "at_adam_0.999"), (0, "adam")), MIXES, conds)
    assert c["n_models"] == 3


def test_holm_across_the_study_changes_verdicts():
    """A claim significant on its own can be inconclusive once the study's other claims are in
    its Holm family; the families are adjusted apart."""
    rng = np.random.default_rng(3)
    d = rng.normal(0.03, 0.1, 60)
    d += 0.03 - d.mean()  # p about 0.02 for a mean of 0.03 with SD 0.1 over 60 models
    conds = _conditions({"1E+0A/adam": [0.5] * 60, "1E+0A/t_adam": (0.5 + d).tolist(),
                         **{f"1E+1A/{r}": rng.uniform(0, 1, 60).tolist()
                            for r in ("adam", "t_adam", "at_adam_0.9", "at_adam_0.999")}})
    one = claimlib.compare(Claim("small", (0, "t_adam"), (0, "adam")), MIXES, conds)
    assert 0.01 < one["p"] < 0.05
    alone = claimlib.verdicts([one])[0]
    assert alone["verdict"] == "reproduced"
    others = [claimlib.compare(Claim(r, (1, r), (1, "adam")), MIXES, conds)
              for r in ("t_adam", "at_adam_0.9", "at_adam_0.999")]
    study_wide = claimlib.verdicts([one, *others])
    assert study_wide[0]["verdict"] == "inconclusive" and study_wide[0]["p_holm"] > one["p"]
    secondary = [dict(o, family="secondary") for o in others]
    assert claimlib.verdicts([one, *secondary])[0]["verdict"] == "reproduced"


def test_a_declared_family_size_and_exploratory_claims():
    """A family judged before all of its declared claims are in is adjusted as if the missing
    ones had p = 1 (never easier than the whole study); exploratory claims keep their p."""
    rng = np.random.default_rng(3)
    d = rng.normal(0.03, 0.1, 60)
    d += 0.03 - d.mean()
    conds = _conditions({"1E+0A/adam": [0.5] * 60, "1E+0A/t_adam": (0.5 + d).tolist()})
    one = claimlib.compare(Claim("small", (0, "t_adam"), (0, "adam")), MIXES, conds)
    (alone,) = claimlib.verdicts([one])
    (declared,) = claimlib.verdicts([one], family_sizes={"primary": 4})
    assert alone["verdict"] == "reproduced" and declared["verdict"] == "inconclusive"
    assert declared["p_holm"] == pytest.approx(min(1.0, 4 * one["p"]))
    assert "family of 4 claims (3 not yet judged, at p = 1)" in declared["holm_scope"]
    # Declaring fewer than there are changes nothing.
    assert claimlib.verdicts([one], family_sizes={"primary": 0})[0] == alone
    (explore,) = claimlib.verdicts([dict(one, family="exploratory")],
                                   family_sizes={"primary": 4})
    assert explore["verdict"] == "exploratory" and explore["p_holm"] is None
    assert explore["p"] == one["p"]
    with pytest.raises(ValueError, match="family must be one of"):
        Claim("x", (0, "adam"), (0, "t_adam"), family="tertiary")


def test_claim_validation_and_spec_claims():
    with pytest.raises(ValueError, match="kind"):
        Claim("x", (0, "adam"), (0, "t_adam"), kind="less")
    with pytest.raises(ValueError, match="metric"):
        Claim("x", (0, "adam"), (0, "t_adam"), metric="reward")
    with pytest.raises(ValueError, match="either an arm b or a reference"):
        Claim("x", (0, "adam"), None)
    with pytest.raises(ValueError, match="refers to mix 3"):
        Claim("x", (3, "adam"), (0, "adam")).resolved(2)
    # The D'Claw claims as the paper states them (lines 352-354), with mix labels filled in.
    cfg = SPECS["dclaw_mix"].config("paper")
    texts = {c.text: c for c in SPECS["dclaw_mix"].claims_for(cfg)}
    hold = texts["At-Adam λ=0.999 holds with half the amateur data: 10E+7A ≈ 10E+0A"]
    assert hold.kind == "equivalent" and hold.paper_lines == "353" and hold.central
    assert "t-Adam (k=1) rises with amateur data: 10E+14A > 10E+0A" in texts
    assert "Adam falls with amateur data: 10E+0A > 10E+14A" in texts
    assert "at_adam_0.9" in cfg.optimizers
    clean = [c.text for c in SPECS["qbchain_clean"].claims_for(SPECS["qbchain_clean"].config())]
    assert "clean data, η=0: Adam > t-Adam (k=1)" in clean
    lr = SPECS["qbchain_lr"].claims_for(SPECS["qbchain_lr"].config())
    assert lr[0].text == "36E+34A: At-Adam λ=0.999, lr 0.0003 > Adam, lr 0.0003"


# --------------------------------------------------------------------------- sizing


def test_size_claim_from_pilot_sd():
    from atmom.bc import stats

    # SD 0.3 of the per-seed difference: (1.96 * 0.3 / 0.05)^2 = 138.3 -> 139 models per arm.
    assert study.size_claim(0.3, pilot=32, max_models=256, half_width=0.05) == (139, 139)
    assert stats.models_needed(0.3, half_width=0.05) == 139
    assert study.size_claim(0.3, pilot=32, max_models=100, half_width=0.05) == (139, 100)
    assert study.size_claim(0.0, pilot=32, max_models=256, half_width=0.05) == (10, 32)
    assert study.size_claim(float("nan"), pilot=8, max_models=256, half_width=0.05) == (8, 8)
    # What the sizing buys: over synthetic pilots, the interval at the sized n is about +-0.05.
    rng = np.random.default_rng(1)
    n, _ = study.size_claim(0.3, pilot=32, max_models=1000, half_width=0.05)
    widths = [np.std(rng.normal(0.1, 0.3, n), ddof=1) * 1.96 / np.sqrt(n) for _ in range(200)]
    assert np.mean(widths) == pytest.approx(0.05, rel=0.05)


@pytest.mark.slow
def test_decisive_study_end_to_end(tmp_path, monkeypatch, experiment_cache, tiny_datasets):
    """A tiny decisive study of qbchain_clean: a pilot of 2 models per arm, a cap of 4; the
    central claim's arms get models 3 and 4 (seeds continue), and a rerun computes nothing.
    (The process's shared cache and tiny dataset: conftest.py. Chunks of 2 models and the task's
    own episode budget, as in tests/test_experiments.py: the same compiled programs serve all.)"""
    out = tmp_path
    cfg = dataclasses.replace(_tiny(out), optimizers=("adam", "t_adam", "at_adam_0.999"),
                              preset="decisive", seeds=2, budget=None)
    tiny_datasets("qbchain", out)
    payloads = study.run_study([(SPECS["qbchain_clean"], cfg)], progress=False, max_models=4,
                               cache=experiment_cache)
    r = payloads["qbchain_clean"]
    counts = {c["key"]: len(c["seeds"]) for c in r["conditions"]}
    sized = r["decisive"]["claims"]
    primary = [s for s in sized if s["family"] == "primary"]
    assert sized[0]["central"] and sized[0]["family"] == "primary"  # central claims first
    # Two pilot models can never give the 10 models_needed asks at least: capped at 4.
    assert len(primary) == 3
    assert all(s["models_needed"] >= 10 and s["models_per_arm"] == 4 and s["capped"]
               for s in primary)
    assert set(counts.values()) == {4}
    rows = sorted(os.listdir(out / "qbchain_clean" / "rows"))
    assert rows == sorted(f"2E+0A__{k}__seeds{s}.json" for k in ("adam", "t_adam", "at_adam_0.999")
                          for s in ("1-2", "3-4"))
    for j in r["claims"]:  # (a half-width is 0 where every model of both arms scored alike)
        assert j["half_width"] >= 0 and j["n_models"] == 4
    # Resumed: every row is on disk, nothing trains again, the same numbers come back.
    monkeypatch.setattr(runner, "compute_row", lambda *a: pytest.fail("recomputed a row"))
    again = study.run_study([(SPECS["qbchain_clean"], cfg)], progress=False, max_models=4)
    assert again["qbchain_clean"]["claims"] == r["claims"]
    from experiments import reproduce

    md = reproduce.summary_markdown(again, wall_s=1.0)
    assert "## Decisive preset: models per arm" in md and "| qbchain_clean |" in md
    # The interim report reads the same rows (nothing trains) and judges every claim alike.
    report = study.interim([(SPECS["qbchain_clean"], cfg)])
    assert [(j["text"], j["difference"], j["verdict"]) for j in report] == [
        (j["text"], j["difference"], j["verdict"]) for j in r["claims"]]
    # A study missing an arm lists its claims as not run.
    for f in (out / "qbchain_clean" / "rows").glob("2E+0A__adam__*.json"):
        f.unlink()
    report = study.interim([(SPECS["qbchain_clean"], cfg)])
    assert any(j["verdict"] == "not run" and "2E+0A/adam" in j["missing"] for j in report)
    assert "not run (missing 2E+0A/adam)" in study.interim_markdown(report)
