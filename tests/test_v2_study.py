"""The v2 study's machinery: data pinned by content (row digests, the dataset manifest, the claim
check), dataset replicates trained in one program, fresh starts, claims across replicates with
their power, the v2 preset and its dry run. Fast tests on stand-ins and synthetic outcomes; the
slow ones train (replicates in one program, a tiny study end to end)."""

from __future__ import annotations

import dataclasses
import json
import os
import time
import types

import numpy as np
import pytest

from atmom.bc import data as atdata
from atmom.bc import stats
from experiments import claims as claimlib
from experiments import config as cfglib
from experiments import digests, pool, reproduce, results, runner, tiny
from experiments.claims import Claim
from experiments.config import Mix
from experiments.specs import SPECS, V2_SPECS

# --------------------------------------------------------------------------- configs


def _tiny(out, **kw):
    return tiny.config("qbchain_clean", str(out), budget=10, optimizers=("adam", "t_adam"), **kw)


def test_replicates_starts_and_row_models_in_the_config(tmp_path):
    one = _tiny(tmp_path)
    assert one.dataset_seeds == (0,) and not one.hierarchical and one.models("adam") == 2
    cfg = _tiny(tmp_path, dataset_seeds=(3, 5), starts="fresh", row_seeds=(("t_adam", 1),))
    assert cfg.dataset.seed == 3 and cfg.hierarchical
    assert cfg.mix_dataset(0, 1) == dataclasses.replace(cfg.dataset, seed=5)
    assert (cfg.models("adam"), cfg.models("t_adam")) == (2, 1)
    # One arm's own count wins over its row's (an exploratory arm).
    label = cfg.mixes[0].label
    arm = _tiny(tmp_path, row_seeds=(("t_adam", 1), (f"{label}/t_adam", 3)))
    assert (arm.models("t_adam"), arm.models("t_adam", 0), arm.models("adam", 0)) == (1, 3, 2)
    assert cfg.to_dict()["dataset_seeds"] == [3, 5]
    assert _tiny(tmp_path, starts="fresh").hierarchical
    for bad, message in [
        (dict(dataset_seeds=(1, 1)), "dataset_seeds must be distinct"),
        (dict(dataset_seeds=()), "dataset_seeds must be distinct"),
        (dict(starts="own"), "starts must be one of shared, fresh"),
        (dict(row_seeds=(("adaterm", 2),)), "row_seeds names arms this experiment does not"),
        (dict(row_seeds=(("9E+9A/adam", 2),)), "row_seeds names arms this experiment does not"),
        (dict(row_seeds=(("adam", 0),)), "row_seeds must give each row once"),
        (dict(dataset_seeds=(0, 1), methods=("bc", "bcnd")), "not with a BCND row"),
        (dict(starts="fresh", grad_kernel="cpu"), "not with grad_kernel='cpu'"),
    ]:
        with pytest.raises(ValueError, match=message):
            _tiny(tmp_path, **bad)
    # Replicate files carry their dataset seed; seed 0's keep the names of the earlier studies.
    assert results.row_path("o", "e", "2E+0A", "adam", 1, 2).endswith(
        "rows/2E+0A__adam__seeds1-2.json")
    assert results.row_path("o", "e", "2E+0A", "adam", 1, 2, dataset_seed=7).endswith(
        "rows/data7__2E+0A__adam__seeds1-2.json")


def test_v2_preset_refuses_to_run_without_its_calibration(tmp_path, monkeypatch, capsys):
    missing = tmp_path / "nowhere" / "calibration.json"
    monkeypatch.setattr(cfglib, "V2_CALIBRATION", str(missing))
    with pytest.raises(ValueError, match=f"from {missing}, which does not exist"):
        V2_SPECS["v2_dclaw"].config("v2")
    with pytest.raises(SystemExit):
        reproduce.main(["--preset", "v2", "--dry-run", "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err.strip().splitlines()
    assert "calibration.json, which does not exist" in err[-1]
    assert not (tmp_path / "out").exists()
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"qbchain": {"steps": 0, "env_config": {}}}))
    monkeypatch.setattr(cfglib, "V2_CALIBRATION", str(bad))
    with pytest.raises(ValueError, match="needs a positive int steps"):
        V2_SPECS["v2_qbchain"].config("v2")
    with pytest.raises(ValueError, match="no steps and env_config for 'dclaw'"):
        V2_SPECS["v2_dclaw"].config("v2")


def test_v2_preset_and_its_dry_run(v2_calibration, tmp_path, capsys):
    sizes = cfglib.V2
    configs = [V2_SPECS[n].config("v2", out=str(tmp_path)) for n in V2_SPECS]
    for cfg in configs:
        assert cfg.dataset_seeds == sizes.dataset_seeds and cfg.starts == "fresh"
        assert (cfg.seeds, cfg.runs, cfg.steps) == (sizes.models, sizes.runs, 200)
        assert cfg.models("t_adam", 0) == sizes.exploratory_models and cfg.compact_datasets
        assert json.dumps(cfg.dataset.env_config) == json.dumps(cfglib.calibrated_env(cfg.task))
        # Every claim names its paper lines and applies to its experiment.
        spec = SPECS[cfg.name]
        assert len(spec.claims_for(cfg)) == len(spec.claims)
        assert all(c.paper_lines for c in spec.claims)
    plan = reproduce.plan(configs)
    d = len(sizes.dataset_seeds)
    p, e8 = sizes.models, sizes.exploratory_models
    # The plan's arms, per replicate (docs/results/v2/PLAN.md): primary at 24 models, exploratory
    # at 8: qbchain 36E+34A Adam and both At-Adams, 15E mixes both At-Adams (t-Adam and, on the
    # 15E mixes, Adam exploratory); D'Claw At-Adam 0.999 on the 10E mixes.
    models = {"v2_qbchain": [3 * p + e8, 2 * p + 2 * e8, 2 * p + 2 * e8],
              "v2_qbchain_clean": [3 * p + e8],
              "v2_dclaw": [p + 3 * e8] * 3 + [4 * e8] * 2}
    by_name = {e["name"]: e for e in plan["experiments"]}
    for name, per_mix in models.items():
        e = by_name[name]
        assert e["training_calls"] == len(per_mix) * 4  # every replicate in the one call
        assert e["model_steps"] == e["kept_model_steps"] == d * sum(per_mix) * 200
        budget = 40 if name.startswith("v2_qbchain") else 200
        assert e["env_steps"] == d * sum(per_mix) * sizes.runs * budget
    # One training program per row config and model count (qbchain at two etas, D'Claw), one
    # evaluation program per task and model count, one demo rollout per task; 16 dataset files
    # per task.
    assert plan["programs"] == {"training": 14, "evaluation": 4, "demo rollouts": 2}
    assert plan["datasets"] == 2 * d
    # Pooled: per experiment one training program of a loop per row config, one call at 200
    # steps; one evaluation program per task (chunks of 327 models x 50 starts).
    assert plan["pooled_programs"] == {"training": 3, "training loops": 12, "evaluation": 2}
    for name, per_mix in models.items():
        q = by_name[name]["pool"]
        assert (q["rows_done"], q["rows_left"]) == (0, d * len(per_mix) * 4)
        assert q["training_calls"] == 1 and q["kept_model_steps"] == d * sum(per_mix) * 200
        assert q["env_steps"] == -(-d * sum(per_mix) // 327) * 327 * sizes.runs * (
            40 if name.startswith("v2_qbchain") else 200)
        assert q["train_s"] > 0 and q["eval_s"] > 0
    assert reproduce.main(["--preset", "v2", "--dry-run", "--out", str(tmp_path / "o")]) == 0
    out = capsys.readouterr().out
    assert "compiled programs: 20 (14 training, 4 evaluation, 2 demo rollouts)" in out
    assert "pooled programs: 3 training (12 loops), 2 evaluation; 2 demo rollouts" in out
    assert not (tmp_path / "o").exists()
    # A row stored under its identity counts as done, whatever data digest it records.
    cfg = configs[0]
    row = cfg.rows[0]
    seeds = (1, cfg.models(row.key, 0))
    identity = runner.row_identity(cfg, 0, row, seeds, 3, digest="d" * 16, budget=40,
                                   success_rule="ever")
    results.write_row(runner.row_file(cfg, 0, row, seeds, 3), identity, {"stand-in": 1})
    q = reproduce.plan(configs[:1])["experiments"][0]["pool"]
    assert (q["rows_done"], q["rows_left"]) == (1, d * 12 - 1)
    other = runner.row_identity(cfg, 0, row, seeds, 4, digest="d" * 16, budget=40,
                                success_rule="ever")
    results.write_row(runner.row_file(cfg, 0, row, seeds, 4), {**other, "runs": 9}, {})
    assert reproduce.plan(configs[:1])["experiments"][0]["pool"]["rows_done"] == 1


def test_replicate_and_starts_flags(tmp_path, capsys):
    from experiments import cli

    parser = cli.build_parser("x", "x")
    cfg, _ = cli.parse_config(parser, ["--dataset-seeds", "4", "9", "--starts", "fresh", "--out",
                                       str(tmp_path)], SPECS["qbchain_clean"].config)
    assert cfg.dataset_seeds == (4, 9) and cfg.starts == "fresh" and cfg.dataset.seed == 4
    for argv, message in [(["--dataset-seeds", "1", "1"], "must be distinct non-negative"),
                          (["--preset", "decisive", "--starts", "fresh"], "do not apply to "
                                                                           "--preset decisive")]:
        with pytest.raises(SystemExit):
            cli.parse_config(cli.build_parser("x", "x"), [*argv, "--out", str(tmp_path)],
                             SPECS["qbchain_clean"].config)
        assert message in capsys.readouterr().err


# --------------------------------------------------------------------------- claims


def _condition(key, runs_by_dataset, *, fresh=True):
    """A replicated condition as experiments.runner.conditions makes it, from per-dataset
    ``[models, runs]`` 0/1 outcomes."""
    runs = np.concatenate(list(runs_by_dataset.values())).astype(int)
    rate = runs.mean(1)
    return {
        "key": key, "success_per_run": runs.tolist(), "success_last_step_per_run": runs.tolist(),
        "success": {"per_model": rate.tolist()}, "success_last_step": {"per_model": rate.tolist()},
        "val_nll": {"best": (-rate).tolist()}, "action_mse": {"per_seed": rate.tolist()},
        **({"starts": "fresh"} if fresh else {}),
        "replicates": [{"dataset_seed": d, "models": len(x)} for d, x in runs_by_dataset.items()],
    }


def test_claims_across_replicates_pair_models_per_dataset():
    rng = np.random.default_rng(0)
    # Arm a succeeds more often; arm b trained fewer models (the first ones pair up).
    a = {d: rng.random((12, 20)) < p for d, p in ((1, 0.7), (2, 0.6), (3, 0.8), (4, 0.7))}
    b = {d: rng.random((8, 20)) < p for d, p in ((1, 0.4), (2, 0.5), (3, 0.5), (4, 0.3))}
    mixes = (Mix(2, 0),)
    conds = {"2E+0A/at_adam_0.999": _condition("2E+0A/at_adam_0.999", a),
             "2E+0A/adam": _condition("2E+0A/adam", b)}
    claim = Claim("a > b", (0, "at_adam_0.999"), (0, "adam"))
    j = claimlib.compare(claim, mixes, conds)
    want = stats.hierarchical_comparison([a[d][:8] * 1.0 for d in a], [b[d] * 1.0 for d in b],
                                         starts="nested", margin=claimlib.MARGIN)
    assert j["difference"] == pytest.approx(want.point) and j["ci_95"] == pytest.approx(
        [want.low, want.high])
    assert j["design"] == {"datasets": 4, "models": 8, "runs": 20, "starts": "nested"}
    assert [p["dataset_seed"] for p in j["per_dataset"]] == [1, 2, 3, 4]
    for p, d in zip(j["per_dataset"], a, strict=True):
        assert p["difference"] == pytest.approx(a[d][:8].mean() - b[d].mean())
    assert j["n_models"] == 32 and j["p"] < 0.05
    # Shared starts: crossed with the models; a per-model metric: one value per model, nested.
    crossed = claimlib.compare(claim, mixes, {k: _condition(k, x, fresh=False) for k, x in
                                              (("2E+0A/at_adam_0.999", a), ("2E+0A/adam", b))})
    assert crossed["design"]["starts"] == "crossed"
    nll = claimlib.compare(dataclasses.replace(claim, metric="val_nll"), mixes, conds)
    assert nll["design"]["runs"] == 1 and nll["variance_components"] is None
    # The verdicts add the power at Holm's first step of the family, from the claim's components.
    judged = claimlib.verdicts([j, dict(j, text="another claim of the family")])
    power = judged[0]["power"]
    comps = stats.Components(*(np.nan if v is None else v
                               for v in j["variance_components"].values()))
    want = stats.power(comps, datasets=4, models=8, runs=20, starts="nested", effect=0.05,
                       margin=0.05, family=2)
    assert power == {"effect": 0.05, "level": 0.025, "difference": pytest.approx(want.difference),
                     "equivalence": pytest.approx(want.equivalence)}
    # A claim against a constant.
    ref = claimlib.compare(Claim("a > 0.5", (0, "at_adam_0.999"), None, reference=0.5), mixes,
                           conds)
    assert ref["difference"] == pytest.approx(np.mean([a[d].mean() for d in a]) - 0.5)


# --------------------------------------------------------------------------- digests


META = {"task": "toy_task", "demo_version": 2}


def _toy_file(path, seed):
    rng = np.random.default_rng(seed)
    eps = [atdata.Episode(obs=rng.normal(size=(5, 3)), actions=rng.normal(size=(5, 2)),
                          deviation=np.zeros(5, bool), success=True,
                          operator="expert" if i < 3 else "amateur") for i in range(5)]
    atdata.write(path, eps, META, n_valid_expert=1)


class _Generator:
    task = "toy_task"

    def __init__(self, seed):
        self.seed = seed

    def to_dict(self):
        return {"task": self.task, "seed": self.seed}


def test_manifest_pins_a_dataset_file_by_its_bytes(tmp_path):
    path = str(tmp_path / "toy.hdf5")
    made = []

    def make(seed):
        def go():
            made.append(seed)
            _toy_file(path, seed)
            return atdata.read(path)
        return go

    first = digests.load_dataset(path, _Generator(0), make(0))
    entry = digests.read_manifest(str(tmp_path))["toy.hdf5"]
    assert entry["sha256"] == digests.file_sha256(path) and entry["generator"]["seed"] == 0
    # Later runs read the pinned file as it is, without making it again.
    again = digests.load_dataset(path, _Generator(0), make(9))
    assert made == [0] and len(again.episodes) == len(first.episodes)
    # A file of other bytes (another machine's regeneration) is refused, pinned or remade.
    _toy_file(path, 1)
    with pytest.raises(ValueError, match="toy.hdf5 differs from the study's manifest"):
        digests.load_dataset(path, _Generator(0), make(0))
    os.remove(path)
    with pytest.raises(ValueError, match="was regenerated here and differs from the study's"):
        digests.load_dataset(path, _Generator(0), make(1))
    with pytest.raises(ValueError, match="manifest records it for another generator"):
        digests.load_dataset(path, _Generator(5), make(0))
    # A mix's digest: recorded at first use, checked after.
    digests.pin_mix(path, "2E+0A", "abc")
    digests.pin_mix(path, "2E+0A", "abc")
    with pytest.raises(ValueError, match="mix 2E\\+0A gives digest xyz today, the manifest "
                                         "records abc"):
        digests.pin_mix(path, "2E+0A", "xyz")


@pytest.fixture
def fake_rows(monkeypatch):
    """Rows "computed" by a stand-in (the logic under test is around compute_row); the data's
    digest per replicate and mix from ``digest_of``, changeable by the test."""
    calls, digest_of = [], {}
    monkeypatch.setattr(runner.Cache, "dataset",
                        lambda self, out, gen, progress, compact=False: (
                            types.SimpleNamespace(episodes=[]), os.path.join(out, "d.hdf5")))
    monkeypatch.setattr(runner.Context, "digest", lambda self, i, data_filter="all": digest_of.get(
        (self.dataset_seed, i), f"digest-{self.dataset_seed}-{i}"))

    def compute(ctxs, i, row, seeds):
        calls.append(([c.dataset_seed for c in ctxs], row.key, seeds))
        return [{"key": f"{c.cfg.mixes[i].label}/{row.key}", "digest": c.digest(i)}
                for c in ctxs]

    def pooled(ctx, todo):  # experiments.pool.compute: every unit's missing replicates
        for u, (i, row, seeds, missing) in enumerate(todo):
            yield u, compute(missing, i, row, seeds)

    monkeypatch.setattr(pool, "compute", pooled)
    monkeypatch.setattr(runner, "compute_row", lambda ctx, i, row, seeds: compute(
        [ctx], i, row, seeds)[0])
    return calls, digest_of


def test_replicates_of_a_unit_train_together_and_resume(tmp_path, fake_rows):
    calls, _ = fake_rows
    cfg = _tiny(tmp_path, dataset_seeds=(0, 4, 5))
    units = [(0, r, (1, 2)) for r in cfg.rows]
    ctx = runner.prepare(cfg, progress=False)
    assert [r.dataset_seed for r in ctx.replicas] == [0, 4, 5]
    runner.run_units(ctx, units)
    assert calls == [([0, 4, 5], "adam", (1, 2)), ([0, 4, 5], "t_adam", (1, 2))]
    files = sorted(os.listdir(tmp_path / "qbchain_clean" / "rows"))
    assert len(files) == 6 and "data4__2E+0A__adam__seeds1-2.json" in files
    # One replicate's file lost: only that replicate trains again.
    os.remove(tmp_path / "qbchain_clean" / "rows" / "data5__2E+0A__t_adam__seeds1-2.json")
    runner.run_units(runner.prepare(cfg, progress=False), units)
    assert calls[2:] == [([5], "t_adam", (1, 2))]


def test_a_stored_row_on_other_data_is_refused(tmp_path, fake_rows):
    calls, digest_of = fake_rows
    cfg = _tiny(tmp_path, dataset_seeds=(0, 4))
    units = [(0, cfg.rows[0], (1, 2))]
    runner.run_units(runner.prepare(cfg, progress=False), units)
    with open(tmp_path / "qbchain_clean" / "rows" / "data4__2E+0A__adam__seeds1-2.json") as f:
        assert json.load(f)["identity"]["digest"] == "digest-4-0"
    digest_of[(4, 0)] = "changed"  # the data of replicate 4 are not what the row trained on
    with pytest.raises(ValueError, match=r"data4__2E\+0A__adam__seeds1-2.json was trained on data "
                                         "of digest digest-4-0, today's data give changed: "
                                         "refusing it \\(--force recomputes it\\)"):
        runner.run_units(runner.prepare(cfg, progress=False), units)
    n = len(calls)
    runner.run_units(runner.prepare(cfg, progress=False, force=True), units)
    assert calls[n:] == [([0, 4], "adam", (1, 2))]
    # A row stored before digests (none in its identity) is taken by the rest of its identity.
    path = tmp_path / "qbchain_clean" / "rows" / "2E+0A__adam__seeds1-2.json"
    stored = json.loads(path.read_text())
    identity = {k: v for k, v in stored["identity"].items() if k != "digest"}
    results.write_row(str(path), identity, {"key": "2E+0A/adam", "legacy": True})
    ctx = runner.prepare(cfg, progress=False)
    assert ctx.load_stored(0, cfg.rows[0], (1, 2))
    assert ctx.done[(0, "adam")][(1, 2)]["legacy"]


def test_a_claim_over_arms_on_other_data_is_refused(tmp_path, fake_rows):
    calls, digest_of = fake_rows
    cfg = _tiny(tmp_path, dataset_seeds=(0, 4))
    ctx = runner.prepare(cfg, progress=False)
    runner.run_units(ctx, [(0, r, (1, 2)) for r in cfg.rows])
    claim = Claim("adam > t_adam", (0, "adam"), (0, "t_adam"))
    runner.check_claim_data(ctx, [claim])  # every arm on its mix's data: nothing to say
    ctx.replicas[1].done[(0, "t_adam")][(1, 2)]["digest"] = "other"
    with pytest.raises(ValueError, match="claim 'adam > t_adam': arm 2E\\+0A/t_adam seeds 1-2 on "
                                         "dataset seed 4 was trained on digest other, the mix's "
                                         "data today are digest-4-0"):
        runner.check_claim_data(ctx, [claim])


# --------------------------------------------------------------------------- training (slow)


def _mix(seed, n_val):
    from synthetic import synthetic_bc  # tests/synthetic.py, a helper beside the tests

    d = synthetic_bc(200, n_val, seed=seed)
    return types.SimpleNamespace(**vars(d), is_amateur=np.arange(200) % 3 == 0)


@pytest.mark.slow
def test_replicates_train_in_one_program_and_match_each_alone():
    import jax
    from test_row_training import _Compiles

    from atmom.bc.arrays import train_arrays
    from atmom.bc.train import make_train_fn
    from experiments import rows, training

    cfg = dataclasses.replace(SPECS["qbchain_mix"].config("quick"), steps=20)
    row = rows.get("at_adam_0.999")
    tc = training.train_config(cfg, row)
    first = training.train_replicates(cfg, row, [_mix(0, 40), _mix(1, 30)], [1, 2], [3, 4],
                                      val_pairs=40)
    # Other replicates of other validation counts, another mix: the same program, nothing new.
    with _Compiles() as compiles:
        second = training.train_replicates(cfg, row, [_mix(2, 35), _mix(3, 40)], [1, 2], [3, 4],
                                           val_pairs=40)
    assert compiles.events == []
    assert first[0].val_nll["best"] != second[0].val_nll["best"]
    # Each replicate's models are those of its data alone, unpadded, with its keys.
    keys = training.replicate_keys([1, 2], [3, 4])
    alone = jax.jit(jax.vmap(make_train_fn(tc, (12, 4)), in_axes=(0, None)))(
        keys[1], train_arrays(_mix(3, 40)))
    np.testing.assert_allclose(second[1].val_nll["best"], alone.best_val_nll, rtol=1e-5)
    for got, want in zip(jax.tree.leaves(second[1].best_params),
                         jax.tree.leaves(alone.best_params), strict=True):
        np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-6)
    # Seed i's models on two replicates start apart; an arm's models of one (replicate, seed)
    # share their key with the other arm's.
    assert not np.array_equal(keys[0], keys[1])
    np.testing.assert_array_equal(keys, training.replicate_keys([1, 2], [3, 4]))


@pytest.mark.slow
def test_tiny_replicated_study_end_to_end(tmp_path, experiment_cache, tiny_datasets, capsys):
    """2 replicates x 2 models x 5 fresh starts x 200 steps, both rows: rows, claims across the
    replicates, the summary, a resume, the digest check, and a row tampered with."""
    import jax
    from test_row_training import _COMPILE_EVENTS

    tiny_datasets("qbchain", tmp_path)
    events = []

    def listen(name, *a, **k):
        if name == _COMPILE_EVENTS[1]:
            events.append(name)

    jax.monitoring.register_event_duration_secs_listener(listen)
    try:
        cfg = tiny.config("qbchain_mix", str(tmp_path), dataset_seeds=(0, 1), starts="fresh",
                          seeds=2, runs=5, steps=200)
        t0 = time.perf_counter()
        payload = SPECS["qbchain_mix"].run(cfg, progress=False, cache=experiment_cache)
        wall, compiled = time.perf_counter() - t0, len(events)
        print(f"tiny v2: {wall:.1f} s, {compiled} compiles")  # the measurement docs quote
        rows = sorted(os.listdir(tmp_path / "qbchain_mix" / "rows"))
        assert rows == ["2E+2A__adam__seeds1-2.json", "2E+2A__at_adam_0.999__seeds1-2.json",
                        "data1__2E+2A__adam__seeds1-2.json",
                        "data1__2E+2A__at_adam_0.999__seeds1-2.json"]
        cond = payload["conditions"][0]
        assert [r["dataset_seed"] for r in cond["replicates"]] == [0, 1]
        assert np.shape(cond["success_per_run"]) == (4, 5)
        central = payload["claims"][0]
        assert central["design"] == {"datasets": 2, "models": 2, "runs": 5, "starts": "nested"}
        assert len(central["per_dataset"]) == 2 and "power" in central
        assert payload["evaluation"]["ci_claims"] == runner.CI_CLAIMS_HIERARCHICAL
        manifest = digests.read_manifest(str(tmp_path / "datasets"))
        assert len(manifest) == 2 and all(e["mixes"] for e in manifest.values())
        md = reproduce.summary_markdown({"qbchain_mix": payload})
        assert "## Claims across dataset replicates" in md and "2 x 2 x 5 (nested)" in md
        # Resumed: every row loads, nothing trains.
        n = len(events)
        again = SPECS["qbchain_mix"].run(cfg, progress=False, cache=experiment_cache)
        assert again["claims"] == payload["claims"]
        assert all(c["timings"] == p["timings"] for c, p in zip(
            again["conditions"], payload["conditions"], strict=True))
        assert len(events) - n <= 3  # figure and summaries, no training or rollout
    finally:
        jax.monitoring.unregister_event_duration_listener(listen)
    problems, verdict = digests.check_folder(str(tmp_path))
    assert problems == [] and "0 of 4 row files differ" in verdict
    # A row whose recorded digest is not its data's: the check finds it, a rerun refuses it.
    path = tmp_path / "qbchain_mix" / "rows" / "data1__2E+2A__adam__seeds1-2.json"
    stored = json.loads(path.read_text())
    results.write_row(str(path), {**stored["identity"], "digest": "0" * 16}, stored["entry"])
    problems, verdict = digests.check_folder(str(tmp_path))
    assert "1 of 4 row files differ" in verdict  # every claim compares an arm with Adam's
    assert "4 of 4 claims compare arms trained on different data" in verdict
    with pytest.raises(ValueError, match="trained on data of digest 0000000000000000"):
        SPECS["qbchain_mix"].run(cfg, progress=False, cache=experiment_cache)


# --------------------------------------------------------------------------- the pool


def test_pool_layout_deals_every_configs_blocks_to_calls_of_one_shape():
    # Two configs: 24 and 8 models a job (blocks of 8), 8 a job; 16 replicates.
    jobs = [(0, 24)] * 16 + [(0, 8)] * 32 + [(1, 8)] * 48
    lay = pool.layout(jobs, steps=60_000, cap=21_000_000)  # 6.1e7 model-steps: 3 calls
    assert lay.block == (8, 8) and lay.calls == 3 and lay.per_call == (27, 16)
    assert [b for b in lay.blocks[0] if b[0] == 1] == [(1, 0), (1, 8), (1, 16)]
    assert lay.models() == 3 * (27 + 16) * 8  # 1 padding block of config 0
    # Model counts without a common block of 8: blocks of their gcd; one call when it fits.
    lay = pool.layout([(0, 6), (0, 4), (1, 24)], steps=10, cap=1000)
    assert lay.block == (2, 24) and lay.calls == 1 and lay.per_call == (5, 1)
    # Never more calls than a config has blocks.
    assert pool.layout([(0, 2)], steps=10**6, cap=10).calls == 1


@pytest.mark.slow
def test_pooled_rows_equal_unpooled_ones_and_later_calls_compile_nothing(
        tmp_path, experiment_cache, tiny_datasets, monkeypatch):
    """Two replicates, two rows of 4 and 2 models, trained in two calls and evaluated in chunks
    of 3 models: each row's numbers are compute_rows' (one arm at a time) to float rounding,
    and the run compiles its one training program and one chunk program only."""
    from test_row_training import _Compiles

    tiny_datasets("qbchain", tmp_path)
    monkeypatch.setitem(pool.CALL_MODEL_STEPS, "cpu", 6 * 20)  # 12 models x 20 steps: 2 calls
    monkeypatch.setitem(pool.EVAL_ENVS, "cpu", 3 * 3)  # 3 models x 3 runs a chunk
    cfg = _tiny(tmp_path, dataset_seeds=(0, 1), starts="fresh", seeds=4, runs=3,
                row_seeds=(("t_adam", 2),))
    ctx = runner.prepare(cfg, experiment_cache, progress=False)
    units = [(0, row, (1, cfg.models(row.key, 0))) for row in cfg.rows]
    runner.run_units(ctx, units)  # the tiny programs that the datasets' mixes compile, once
    with _Compiles() as compiles:
        runner.run_units(runner.prepare(dataclasses.replace(cfg, name="again"),
                                        experiment_cache, progress=False), units)
    assert compiles.events == []  # every later call and chunk of the same shapes: nothing new
    for i, row, seeds in units:
        want = runner.compute_rows(ctx.replicas, i, row, seeds)
        for r, w in zip(ctx.replicas, want, strict=True):
            got = r.done[(i, row.key)][seeds]
            assert got["seeds"] == w["seeds"] and got["digest"] == w["digest"]
            for k in ("success_per_run", "ever_success_per_run", "success_last_step_per_run",
                      "nonfinite_per_run"):
                assert got[k] == w[k], k
            assert got["val_nll"]["best_step"] == w["val_nll"]["best_step"]
            np.testing.assert_allclose(got["val_nll"]["per_seed"], w["val_nll"]["per_seed"],
                                       rtol=1e-5)
            np.testing.assert_allclose(got["action_mse"]["per_seed"],
                                       w["action_mse"]["per_seed"], rtol=1e-5)
