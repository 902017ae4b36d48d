"""The regime map (experiments.regime): glitch mixes and the oracle's view of them, the
per-example rows, the experiments as data and their scaling rules, the oracle-gap share and its
interval (against the defining inequality and simulations of known share), the analysis, table
and figure from synthetic outcomes, the dry run; (slow) the per-example rows trained through the
experiment path, and a tiny map end to end."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import types

import numpy as np
import pytest

from atmom.bc import data as atdata
from atmom.bc import stats
from experiments import config as cfglib
from experiments import digests, regime, results, training
from experiments import rows as rowtable
from experiments.config import Mix

# --------------------------------------------------------------------------- glitch mixes

BOX = ([-1.0, -2.0], [1.0, 2.0])


def _dataset(seed: int = 0, *, metadata: bool = True):
    """4 + 2 expert episodes of 20 steps (never flagged) and 6 amateur ones (30 % flagged), with
    the action box in the metadata as dataset files carry it."""
    rng = np.random.default_rng(seed)

    def episode(operator, rate):
        return atdata.Episode(obs=rng.normal(size=(20, 3)), actions=rng.uniform(-0.5, 0.5,
                                                                                 (20, 2)),
                              deviation=rng.random(20) < rate, success=True, operator=operator)

    episodes = [episode("expert", 0.0) for _ in range(6)] + [episode("amateur", 0.3)
                                                             for _ in range(6)]
    meta = {"action_low": BOX[0], "action_high": BOX[1]} if metadata else {}
    return atdata.Dataset("toy", meta, tuple(episodes), atdata.make_masks(episodes, 2))


def test_glitch_mix_label_and_validation():
    assert Mix(15, 0, glitch=0.02).label == "15E+0A+2%G"
    assert Mix(15, 0, glitch=0.005).label == "15E+0A+0.5%G"
    assert Mix(15, 34, amateur_share=0.25, glitch=0.08).label == "15E+25%A+8%G"
    assert Mix(15, 0).glitch is None and Mix(15, 0).label == "15E+0A"
    for bad in (0, 0.0, 1, 1.5, -0.1, True, "2%"):
        with pytest.raises(ValueError, match="Mix.glitch must be a number in \\(0, 1\\)"):
            Mix(15, 0, glitch=bad)
    cfg = regime.config("qbchain", 32)
    assert [m.get("glitch") for m in cfg.to_dict()["mixes"]] == [None, 0.005, 0.02, 0.08, None,
                                                                  None]


def test_glitches_in_a_row_mix_nest_flag_and_change_the_digest():
    ds = _dataset()
    clean = training.row_mix(ds, Mix(4, 0), 7)
    n = clean.num_pairs
    mixes = {f: training.row_mix(ds, Mix(4, 0, glitch=f), 7) for f in (0.05, 0.2)}
    digests_seen = {clean.digest, *(m.digest for m in mixes.values())}
    assert len(digests_seen) == 3  # the digest covers the glitched pairs
    flagged = {}
    for f, m in mixes.items():
        flagged[f] = m.deviation
        assert m.deviation.sum() == round(f * n) and not clean.deviation.any()
        np.testing.assert_array_equal(m.obs, clean.obs)  # only actions change
        changed = np.any(m.actions != clean.actions, axis=1)
        np.testing.assert_array_equal(changed, m.deviation)
        assert np.all((m.actions >= BOX[0]) & (m.actions <= BOX[1]))
        np.testing.assert_array_equal(m.val_actions, clean.val_actions)  # validation stays clean
    assert np.all(flagged[0.2][flagged[0.05]])  # a lower rate's pairs among a higher one's
    # The oracle sees exactly the clean pairs of the glitched mix.
    oracle = training.row_mix(ds, Mix(4, 0, glitch=0.2), 7, "unflagged")
    keep = ~mixes[0.2].deviation
    assert oracle.num_pairs == n - round(0.2 * n)
    np.testing.assert_array_equal(oracle.obs, clean.obs[keep])
    np.testing.assert_array_equal(oracle.actions, clean.actions[keep])
    # Another replicate's seed draws other pairs; the same seed the same ones.
    other = training.row_mix(ds, Mix(4, 0, glitch=0.2), 8)
    assert not np.array_equal(other.deviation, mixes[0.2].deviation)
    again = training.row_mix(ds, Mix(4, 0, glitch=0.2), 7)
    assert again.digest == mixes[0.2].digest


def test_glitches_come_after_the_amateur_share_cut():
    ds = _dataset()
    dense = training.row_mix(ds, Mix(4, 6, amateur_share=0.5), 3)
    both = training.row_mix(ds, Mix(4, 6, amateur_share=0.5, glitch=0.1), 3)
    assert both.num_pairs == dense.num_pairs
    assert both.deviation.sum() >= round(0.1 * dense.num_pairs)
    assert np.all(both.deviation[dense.deviation])  # the amateur flags stay
    oracle = training.row_mix(ds, Mix(4, 6, amateur_share=0.5, glitch=0.1), 3, "unflagged")
    assert oracle.num_pairs == int((~both.deviation).sum()) and not oracle.deviation.any()
    with pytest.raises(ValueError, match="needs the dataset's action bounds"):
        training.row_mix(_dataset(metadata=False), Mix(4, 0, glitch=0.1), 3)


# --------------------------------------------------------------------------- rows and configs


def test_per_example_rows():
    pe, pe_at = rowtable.get("pe_t_adam"), rowtable.get("pe_at_adam_0.999")
    assert (pe.optimizer, dict(pe.kwargs), pe.label) == (
        "per_example_t_adam", {"k_dof": 1.0}, "per-example t-Adam (k=1)")
    assert (pe_at.optimizer, dict(pe_at.kwargs), pe_at.label) == (
        "per_example_at_adam", {"dof_decay": 0.999}, "per-example At-Adam λ=0.999")
    cfg = regime.config("qbchain", 4)
    for row in cfg.rows:
        tc = training.train_config(cfg, row)
        assert tc.per_example_grads == (row.key in regime.PER_EXAMPLE_BASE)
        # Each per-example row is its batch row's optimizer at B = 1, with the same settings.
        base = regime.PER_EXAMPLE_BASE.get(row.key)
        if base is not None:
            batch_row = rowtable.get(base)
            assert dict(batch_row.kwargs) == dict(row.kwargs)
            assert batch_row.optimizer == row.optimizer.removeprefix("per_example_")


@pytest.mark.parametrize("batch", regime.BATCH_SIZES)
def test_regime_experiments_as_data(batch):
    cfg = regime.config("qbchain", batch)
    assert cfg.name == f"regime_qbchain_b{batch}"
    assert cfg.steps * batch == regime.EXAMPLES == 640_000
    assert cfg.learning_rate == pytest.approx(1e-3 * math.sqrt(batch / 32))
    assert (cfg.seeds, cfg.runs, cfg.dataset_seeds) == (8, 50, (1, 2, 3, 4))
    assert cfg.starts == "fresh" and cfg.hierarchical and cfg.obs_noise == 0.03
    assert [m.label for m in cfg.mixes] == ["15E+0A", "15E+0A+0.5%G", "15E+0A+2%G", "15E+0A+8%G",
                                            "15E+25%A", "15E+50%A"]
    keys = [r.key for r in cfg.rows]
    assert keys[:6] == ["adam", "t_adam", "at_adam_0.9", "at_adam_0.999", "adaterm", "oracle"]
    assert keys[6:] == ([] if batch == 1 else ["pe_t_adam", "pe_at_adam_0.999"])
    # Every row of a batch size alike: its steps, batch, rate and validation every tenth.
    tcs = [training.train_config(cfg, r) for r in cfg.rows]
    assert {(t.num_steps, t.batch_size, t.learning_rate, t.eval_every) for t in tcs} == {
        (cfg.steps, batch, cfg.learning_rate, cfg.steps // 10)}
    # The v2 study's replicate files, pinned by its manifest.
    manifest = digests.read_manifest(regime.DATASETS)
    for r in range(len(cfg.dataset_seeds)):
        assert training.dataset_filename(cfg.replicate_dataset(r)) in manifest


def test_regime_parameters_refused():
    with pytest.raises(ValueError, match="must give a whole number of steps that is a multiple"):
        regime.config("qbchain", 3)
    with pytest.raises(ValueError, match="multiple of 10"):
        regime.steps(4, 4 * 25)
    with pytest.raises(ValueError, match="replicates must be an int in \\[1, 16\\]"):
        regime.config("qbchain", 32, replicates=17)
    with pytest.raises(ValueError, match="unknown regime task"):
        regime.spec("cartpole", 32)
    # D'Claw waits for its calibration: a one-line refusal, not a guess.
    if "dclaw" not in json.load(open(cfglib.V2_CALIBRATION)):
        with pytest.raises(ValueError, match="no steps and env_config for 'dclaw'"):
            regime.config("dclaw", 32)


def test_stage_datasets_copies_checked_files(tmp_path):
    cfg = regime.config("qbchain", 32, replicates=2, out=str(tmp_path / "out"))
    assert regime.stage_datasets(cfg, regime.DATASETS) == [
        training.dataset_filename(cfg.replicate_dataset(r)) for r in range(2)]
    assert regime.stage_datasets(cfg, regime.DATASETS) == []  # there already: left as it is
    src = tmp_path / "src"
    src.mkdir()
    name = training.dataset_filename(cfg.replicate_dataset(0))
    (src / name).write_bytes(b"not the file")
    (src / digests.MANIFEST).write_text(json.dumps(
        {"manifest_version": 1, "files": {name: {"sha256": "0" * 64}}}))
    other = dataclasses.replace(cfg, out=str(tmp_path / "other"))
    with pytest.raises(ValueError, match="differs from its folder's manifest"):
        regime.stage_datasets(other, str(src))
    assert not (tmp_path / "other" / "datasets" / name).exists()


# --------------------------------------------------------------------------- the share


def _fieller_set(x, y, grid, confidence=0.95):
    """The defining inequality of Fieller's set on a grid of ratios, from its definition."""
    from scipy import stats as st

    k = len(x)
    t = st.t.ppf((1 + confidence) / 2, k - 1)
    v = np.cov(x, y, ddof=1) / k
    mx, my = np.mean(x), np.mean(y)
    return (mx - grid * my) ** 2 <= t * t * (v[0, 0] - 2 * grid * v[0, 1] + grid**2 * v[1, 1])


def test_fieller_interval_is_its_definition():
    rng = np.random.default_rng(1)
    grid = np.linspace(-5, 5, 200_001)
    far = np.array([-1e6, 1e6])
    bounded = 0
    for _ in range(40):
        y = rng.normal(rng.uniform(-0.3, 0.3), 0.2, 6)
        x = 0.5 * y + rng.normal(0, 0.1, 6)
        f = regime.fieller(x, y)
        # Bounded exactly when the t interval of mean(y) excludes 0.
        ci = stats.hierarchical_comparison(y[None, :, None], np.zeros((1, 6, 1)))
        assert f["gap"] == (ci.low > 0 or ci.high < 0)
        assert f["denominator_ci"] == pytest.approx([ci.low, ci.high])
        if not f["gap"]:
            assert f["low"] is None and f["high"] is None
            assert _fieller_set(x, y, far).any()  # unbounded
            continue
        bounded += 1
        assert f["low"] <= f["point"] <= f["high"] and not _fieller_set(x, y, far).any()
        if -4.9 < f["low"] and f["high"] < 4.9:
            inside = _fieller_set(x, y, grid)
            lo, hi = grid[inside][[0, -1]]
            assert f["low"] == pytest.approx(lo, abs=1e-4)
            assert f["high"] == pytest.approx(hi, abs=1e-4)
            assert inside[(grid > f["low"] + 1e-4) & (grid < f["high"] - 1e-4)].all()
    assert 5 < bounded < 40
    with pytest.raises(ValueError, match="two paired 1-d arrays of >= 2 finite units"):
        regime.fieller([1.0], [2.0])


def _simulate(rng, shares, *, datasets=4, models=8, runs=50, adam=0.5, gap=0.3):
    """Outcomes ``{seed: [models, runs]}`` of Adam, the oracle and each row of ``shares`` (row ->
    the share of the gap it closes), with dataset and model effects on the success probability
    shared by a seed's arms, and the gap varying between datasets."""
    out = {k: {} for k in ("adam", "oracle", *shares)}
    for d in range(1, datasets + 1):
        base = adam + rng.normal(0, 0.05) + rng.normal(0, 0.08, (models, 1))
        g = gap + rng.normal(0, 0.04)
        for arm, s in (("adam", 0.0), ("oracle", 1.0), *shares.items()):
            p = np.clip(base + s * g + rng.normal(0, 0.03, (models, 1)), 0.01, 0.99)
            out[arm][d] = (rng.random((models, runs)) < p).astype(float)
    return out


def test_gap_share_covers_a_known_share():
    rng = np.random.default_rng(0)
    sims, covered, bounded, points = 300, 0, 0, []
    for _ in range(sims):
        o = _simulate(rng, {"row": 0.4})
        s = regime.gap_share(o["row"], o["adam"], o["oracle"])
        assert s["unit"] == "dataset" and s["units"] == 4 and len(s["per_dataset"]) == 4
        if not s["no_gap"]:
            bounded += 1
            covered += s["ci_95"][0] <= 0.4 <= s["ci_95"][1]
            points.append(s["point"])
    assert bounded >= 0.95 * sims
    assert 0.91 <= covered / bounded <= 0.99
    assert np.median(points) == pytest.approx(0.4, abs=0.05)
    # No gap (the oracle is Adam in distribution): "no gap" in about 95 % of the simulations.
    none = [regime.gap_share(o["row"], o["adam"], o["oracle"])["no_gap"]
            for o in (_simulate(rng, {"row": 0.4}, gap=0.0) for _ in range(200))]
    assert 0.9 <= np.mean(none) <= 0.99
    # One dataset: over its pair means (the share of that dataset's gap).
    ones = [regime.gap_share(o["row"], o["adam"], o["oracle"])
            for o in (_simulate(rng, {"row": 0.5}, datasets=1, models=24) for _ in range(100))]
    assert {(s["unit"], s["units"], s["no_gap"]) for s in ones} == {("model", 24, False)}
    assert 0.88 <= np.mean([s["ci_95"][0] <= 0.5 <= s["ci_95"][1] for s in ones]) <= 1.0


def test_gap_share_pairs_the_models_each_arm_has():
    rng = np.random.default_rng(3)
    o = _simulate(rng, {"row": 0.5}, models=6)
    row = {d: x[:4] for d, x in o["row"].items()}  # fewer models: the first 4 pair up
    s = regime.gap_share(row, o["adam"], o["oracle"])
    want = np.mean([(row[d] - o["adam"][d][:4]).mean() for d in row])
    assert s["numerator"] == pytest.approx(want)
    assert s["unit_values"]["numerator"] == pytest.approx(
        [(row[d] - o["adam"][d][:4]).mean() for d in row])
    with pytest.raises(ValueError, match="no dataset has two models"):
        regime.gap_share({1: row[1][:1]}, o["adam"], o["oracle"])


# --------------------------------------------------------------------------- analysis, figure


def _payload(batch: int, shares: dict[str, float], gaps: dict[str, float], rng) -> dict:
    """An experiment payload as experiments.runner writes it (the sections the analysis reads),
    from simulated outcomes: per mix the oracle gap, per row its share."""
    mixes = [{"label": m, "n_expert": 15, "n_amateur": 0} for m in gaps]
    rows = ["adam", "at_adam_0.999", "oracle", *(["pe_at_adam_0.999"] if batch > 1 else [])]
    conds = []
    for m, gap in gaps.items():
        sims = _simulate(rng, {r: shares[r] for r in rows if r in shares}, gap=gap)
        for r in rows:
            runs = np.concatenate(list(sims[r].values()))
            rate = runs.mean(1)
            conds.append({
                "key": f"{m}/{r}", "optimizer": r, "optimizer_label": rowtable.label(r),
                "n_pairs": 285, "success_per_run": runs.astype(int).tolist(),
                "success": {"per_model": rate.tolist()},
                "val_nll": {"best": (-10 - rate).tolist()},
                "action_mse": {"per_seed": (0.02 - 0.01 * rate).tolist()}, "starts": "fresh",
                "replicates": [{"dataset_seed": d, "models": len(x)} for d, x in sims[r].items()]})
    return {"name": regime.name("qbchain", batch), "conditions": conds, "config": {
        "mixes": mixes, "optimizers": ["adam", "at_adam_0.999"],
        "extra_optimizers": rows[2:], "batch_size": batch, "steps": 640 // batch,
        "learning_rate": regime.learning_rate(batch), "seeds": 8, "runs": 50,
        "dataset_seeds": [1, 2, 3, 4]}}


@pytest.fixture(scope="module")
def analysis():
    rng = np.random.default_rng(5)
    gaps = {"15E+0A": 0.0, "15E+0A+8%G": 0.3}
    shares = {"at_adam_0.999": 0.2, "pe_at_adam_0.999": 0.8}
    return regime.analyze("qbchain", {b: _payload(b, shares, gaps, rng) for b in (4, 1)})


def test_analysis_of_synthetic_experiments(analysis):
    cells = analysis["cells"]
    assert [(c["batch_size"], c["mix"]) for c in cells] == [
        (4, "15E+0A"), (4, "15E+0A+8%G"), (1, "15E+0A"), (1, "15E+0A+8%G")]
    no_gap, gap = cells[0], cells[1]
    assert no_gap["rows"]["at_adam_0.999"]["share"]["success"]["no_gap"]
    share = gap["rows"]["pe_at_adam_0.999"]["share"]["success"]
    assert not share["no_gap"] and share["ci_95"][0] < 0.8 < share["ci_95"][1]
    assert gap["gap"]["success"]["point"] == pytest.approx(share["gap"])
    assert "pe_at_adam_0.999" not in cells[2]["rows"]  # not trained at B = 1
    assert set(gap["rows"]["oracle"]["share"]) == set()  # the references get no share
    # NLL in its own units: the level of Adam's best NLL is about -10 - its success.
    nll = gap["rows"]["adam"]["level"]["val_nll"]
    assert nll["point"] == pytest.approx(-10 - gap["rows"]["adam"]["level"]["success"]["point"])
    assert nll["ci_95"][0] < nll["point"] < nll["ci_95"][1]
    d = gap["rows"]["at_adam_0.999"]["vs_adam"]["success"]
    assert d["point"] == pytest.approx(
        gap["rows"]["at_adam_0.999"]["share"]["success"]["numerator"])
    assert analysis["design"]["per_batch_size"]["4"]["examples"] == 640


@pytest.mark.slow  # over 1 s warm on a 2-core CPU: kept out of the fast tier
def test_written_map_redraws_from_its_file(analysis, tmp_path, capsys):
    paths = regime.write_analysis(str(tmp_path), analysis)
    assert [os.path.basename(p) for p in paths] == ["regime_qbchain.json", "regime_qbchain.md",
                                                    "regime_qbchain.png"]
    stored = regime.read_analysis(paths[0])
    assert stored["cells"] == json.loads(json.dumps(analysis["cells"]))
    md = open(paths[1]).read()
    assert "| 4 | 15E+0A+8%G |" in md and "no gap" in md
    first = open(paths[2], "rb").read()
    os.remove(paths[2])
    assert regime.main(["--figure-only", "--out", str(tmp_path)]) == 0
    assert open(paths[2], "rb").read() == first  # the figure is its file's numbers
    panels = regime.figure_panels(stored)
    assert [p["batch_size"] for p in panels] == [4, 1]
    assert panels[1]["shares"]["pe_at_adam_0.999"]["15E+0A+8%G"] is None
    assert panels[1]["same"]["pe_at_adam_0.999"] == "at_adam_0.999" and panels[0]["same"] == {}
    # An edited file is refused in one line.
    stored["cells"][0]["mix"] = "edited"
    open(paths[0], "w").write(json.dumps(stored))
    with pytest.raises(SystemExit):
        regime.main(["--figure-only", "--out", str(tmp_path)])
    assert "does not match its sha256" in capsys.readouterr().err


# --------------------------------------------------------------------------- cost


def test_dry_run_and_projection(tmp_path, capsys):
    out = tmp_path / "never"
    assert regime.main(["--dry-run", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert not out.exists()
    assert "| regime_qbchain_b1 | 1 | 640000 |" in text
    assert "datasets: 4 files, 4 of them in" in text and "0 to generate" in text
    configs = [regime.config("qbchain", b) for b in regime.BATCH_SIZES]
    p = regime.projection(configs)
    by_b = {e["batch_size"]: e for e in p["experiments"]}
    assert by_b[1]["sequential_steps"] == 6 * 6 * 640_000
    assert by_b[4]["training_calls"] == 6 * 8 and by_b[4]["models_per_call"] == 32
    assert by_b[32]["model_steps"] == 6 * 8 * 32 * 20_000
    # Training one Adam row on one mix at B = 1: 640 000 steps of floor + 32 r(1) c.
    adam = rowtable.get("adam")
    assert regime.step_seconds(adam, 1, 32) == pytest.approx(
        regime.GPU_STEP_FLOOR_S + 32 * regime.GPU_MODEL_STEP_S * 0.30)
    pe = rowtable.get("pe_at_adam_0.999")
    assert regime.step_seconds(pe, 32, 32) == pytest.approx(
        regime.GPU_STEP_FLOOR_S + 32 * regime.GPU_MODEL_STEP_S * regime.PER_EXAMPLE_COST)
    assert by_b[1]["train_per_example_s"] == 0 and by_b[4]["train_per_example_s"] > 0
    # One per row config and batch size (the oracle trains Adam's config on other pairs).
    assert p["programs"]["training"] == 5 + 7 + 7


# --------------------------------------------------------------------------- training (slow)


def _mix(seed):
    from synthetic import synthetic_bc  # tests/synthetic.py, a helper beside the tests

    d = synthetic_bc(300, 40, seed=seed)
    n = len(d.obs)
    return types.SimpleNamespace(**vars(d), is_amateur=np.zeros(n, bool),
                                 deviation=np.zeros(n, bool))


@pytest.mark.slow
def test_per_example_rows_train_through_the_experiment_path_and_are_their_rows_at_b1():
    import jax

    base = regime.config("qbchain", 4, examples=4 * 40, models=2)
    data = _mix(0)
    four = {k: training.train_row(base, rowtable.get(k), data, [1, 2], None)
            for k in ("pe_t_adam", "pe_at_adam_0.999", "at_adam_0.999")}
    for k, r in four.items():
        assert r.train_config.get("per_example_grads", False) is k.startswith("pe_")
        assert np.isfinite(r.val_nll["best"]).all()
    # At B = 4 the per-example transform is not the batch optimizer.
    assert not np.allclose(four["pe_at_adam_0.999"].val_nll["best"],
                           four["at_adam_0.999"].val_nll["best"])
    one = regime.config("qbchain", 1, examples=40, models=2)
    for pe_key, key in regime.PER_EXAMPLE_BASE.items():
        got, want = (training.train_row(one, rowtable.get(k), data, [1, 2], None)
                     for k in (pe_key, key))
        for a, b in zip(jax.tree.leaves(got.params), jax.tree.leaves(want.params), strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6)


@pytest.mark.slow
def test_tiny_regime_map_end_to_end(tmp_path, experiment_cache, tiny_datasets, capsys):
    """2 replicates x 2 models x 3 fresh starts at B = 4 and 1 (equal examples), the clean tiny
    mix, its 10 % glitches and a dense share: rows, digests, the oracle's pairs, the map's files,
    and --analyze-only / --figure-only from them."""
    from experiments import tiny

    tiny_datasets("qbchain", tmp_path)
    mixes = (Mix(2, 0), Mix(2, 0, glitch=0.1), Mix(2, 2, amateur_share=0.25))
    cfgs = [regime.config("qbchain", b, examples=80, replicates=2, models=2, runs=3,
                          out=str(tmp_path), dataset=tiny.DATASETS["qbchain"],
                          dataset_seeds=(0, 1), mixes=mixes, budget=10, fixed_pairs=1024,
                          compact_datasets=False, optimizers=("adam", "at_adam_0.999"),
                          extra_optimizers=("oracle", *(("pe_at_adam_0.999",) if b > 1 else ())))
            for b in (4, 1)]
    payloads = regime.run_experiments(cfgs, source=None, progress=False, cache=experiment_cache)
    analysis = regime.analyze("qbchain", payloads)
    regime.write_analysis(str(tmp_path), analysis)
    conds = {c["key"]: c for c in payloads[4]["conditions"]}
    clean, glitch = conds["2E+0A/adam"], conds["2E+0A+10%G/adam"]
    assert [r["digest"] for r in clean["replicates"]] != [r["digest"] for r in
                                                            glitch["replicates"]]
    assert glitch["glitch"] == 0.1
    oracle = conds["2E+0A+10%G/oracle"]
    assert oracle["n_pairs_dropped"] == round(0.1 * glitch["replicates"][0]["n_pairs"])
    # On the clean mix the oracle is Adam (no flagged pairs): the same models, no gap.
    assert conds["2E+0A/oracle"]["success_per_run"] == clean["success_per_run"]
    cell = next(c for c in analysis["cells"] if (c["batch_size"], c["mix"]) == (4, "2E+0A"))
    assert cell["gap"]["success"]["point"] == 0
    assert cell["rows"]["at_adam_0.999"]["share"]["success"]["no_gap"]
    assert {c["batch_size"] for c in analysis["cells"]} == {4, 1}
    assert "pe_at_adam_0.999" in payloads[4]["config"]["extra_optimizers"]
    manifest = digests.read_manifest(str(tmp_path / "datasets"))
    assert any("2E+0A+10%G|unflagged" in e["mixes"] for e in manifest.values())
    problems, verdict = digests.check_folder(str(tmp_path))
    assert problems == [], problems
    # The stored experiments analyse again to the same map; the figure redraws from its file.
    before = regime.read_analysis(regime.result_path(str(tmp_path), "qbchain"))
    argv = ["--out", str(tmp_path), "--batch-sizes", "4", "1", "--examples", "80",
            "--replicates", "2", "--models", "2", "--runs", "3", "--quiet"]
    assert regime.main([*argv, "--analyze-only"]) == 0
    after = regime.read_analysis(regime.result_path(str(tmp_path), "qbchain"))
    assert after["cells"] == before["cells"]
    assert regime.main(["--figure-only", "--out", str(tmp_path)]) == 0
    assert results.load_results(str(tmp_path), [c.name for c in cfgs]).keys() == {
        c.name for c in cfgs}
