"""The dose-response experiments (experiments.dose): exact amateur shares, the skill mapping, the
oracle's data filter, the specs, bad configs, and (slow) a tiny end-to-end run with resume."""

from __future__ import annotations

import dataclasses
import json
import os
from typing import NamedTuple

import numpy as np
import pytest

from atmom.bc import data as atdata
from atmom.bc.policy import normalization_stats
from experiments import dose, runner
from experiments import rows as rowtable
from experiments.config import Mix
from experiments.specs import SPECS

ROOT_RESULTS = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                            "docs", "results")

# --------------------------------------------------------------------------- helpers


def _episode(rng, length: int, operator: str, flag_rate: float) -> atdata.Episode:
    return atdata.Episode(obs=rng.normal(size=(length, 3)), actions=rng.normal(size=(length, 2)),
                          deviation=rng.random(length) < flag_rate, success=True,
                          operator=operator)


def _dataset(seed: int = 0, n_train: int = 4, n_valid: int = 2, n_amateur: int = 14):
    """Expert episodes of 5-9 steps (never flagged), amateur ones of 6-14 steps (30 % flagged)."""
    rng = np.random.default_rng(seed)
    episodes = [_episode(rng, int(rng.integers(5, 10)), "expert", 0.0)
                for _ in range(n_train + n_valid)]
    episodes += [_episode(rng, int(rng.integers(6, 15)), "amateur", 0.3)
                 for _ in range(n_amateur)]
    return atdata.Dataset("toy", {}, tuple(episodes), atdata.make_masks(episodes, n_valid))


# --------------------------------------------------------------------------- exact shares


@pytest.mark.parametrize("share", dose.SHARES)
def test_share_is_met_exactly(share):
    data = atdata.mix(_dataset(), 4, 14, seed=3)
    n_exp = int((~data.is_amateur).sum())
    out = dose.meet_share(data, share, seed=3)
    n_am = int(out.is_amateur.sum())
    assert n_am == dose.amateur_pair_target(n_exp, share) == round(share * n_exp / (1 - share))
    assert int((~out.is_amateur).sum()) == n_exp  # every expert pair stays
    assert abs(out.alpha - share) <= 1 / (2 * out.num_pairs)
    # Whole amateur episodes in index order, only the last one cut.
    eps = sorted(set(out.episode_index[out.is_amateur].tolist()))
    amateur_eps = sorted(set(data.episode_index[data.is_amateur].tolist()))
    assert eps == amateur_eps[: len(eps)]
    full = [int((data.episode_index == e).sum()) == int((out.episode_index == e).sum())
            for e in eps]
    assert all(full[:-1])
    assert out.n_amateur == len(eps) and out.n_expert == 4


def test_share_cut_is_deterministic_by_seed():
    data = atdata.mix(_dataset(), 4, 14, seed=0)
    target = dose.amateur_pair_target(int((~data.is_amateur).sum()), 0.5)
    a = dose.keep_mask(data.is_amateur, data.episode_index, target, seed=1)
    assert np.array_equal(a, dose.keep_mask(data.is_amateur, data.episode_index, target, seed=1))
    masks = {dose.keep_mask(data.is_amateur, data.episode_index, target, seed=s).tobytes()
             for s in range(8)}
    assert len(masks) > 1  # the seed picks the cut episode's pairs
    assert all(np.frombuffer(m, bool).sum() == a.sum() for m in masks)


def test_share_that_the_pool_cannot_meet():
    data = atdata.mix(_dataset(n_amateur=1), 4, 1, seed=0)
    with pytest.raises(ValueError, match="needs .* amateur pairs, the mix's amateur episodes"):
        dose.meet_share(data, 0.75, seed=0)


# --------------------------------------------------------------------------- the oracle


def test_oracle_drops_exactly_the_flagged_pairs():
    data = atdata.mix(_dataset(), 4, 14, seed=5)
    assert data.deviation.any() and not data.deviation[~data.is_amateur].any()
    out = dose.drop_flagged(data)
    assert out.num_pairs == int((~data.deviation).sum())
    assert not out.deviation.any()
    keep = ~data.deviation
    np.testing.assert_array_equal(out.obs, data.obs[keep])  # same pairs, same order
    np.testing.assert_array_equal(out.actions, data.actions[keep])
    np.testing.assert_array_equal(out.val_obs, data.val_obs)
    # The trainer's normalisation comes from the kept pairs only.
    mean, _ = normalization_stats(out.obs)
    np.testing.assert_allclose(mean, data.obs[keep].astype(np.float64).mean(0), rtol=1e-6)
    assert out.alpha == pytest.approx(data.is_amateur[keep].mean())


def test_oracle_row():
    row = rowtable.get("oracle")
    assert row is rowtable.ORACLE and row.data == "unflagged"
    assert (row.optimizer, dict(row.kwargs), row.method) == ("adam", {}, "bc")
    assert "oracle" in rowtable.row_names()
    with pytest.raises(ValueError, match="unknown row data 'some'"):
        rowtable.Row("x", "adam", {}, "x", data="some")


def test_select_pairs_errors():
    data = atdata.mix(_dataset(), 4, 2, seed=0)
    with pytest.raises(ValueError, match="boolean mask of shape"):
        atdata.select_pairs(data, np.ones(3, bool))
    with pytest.raises(ValueError, match="would keep no training pair"):
        atdata.select_pairs(data, np.zeros(data.num_pairs, bool))


# --------------------------------------------------------------------------- skill mapping


class _OpState(NamedTuple):
    phase: object
    miss_grasp: object


class _Still:
    """Fixture operator: always sends the zero action."""

    def init(self, rng, env_state):
        import jax.numpy as jnp

        return _OpState(jnp.int32(0), jnp.bool_(False))

    def act(self, op_state, env_state, rng):
        import jax.numpy as jnp

        return jnp.zeros(2), op_state, jnp.bool_(False)


def test_skill_mapping():
    """A dose mix's skill is its dataset's GeneratorConfig.skill (the levels increasing)."""
    assert list(dose.SKILLS) == sorted(dose.SKILLS) and dose.SKILLS[0] > 0
    cfg = SPECS["qbchain_dose"].config("quick")
    for i, m in enumerate(cfg.mixes):
        assert cfg.mix_dataset(i).skill == (cfg.dataset.skill if m.skill is None else m.skill)
        assert dataclasses.replace(cfg.mix_dataset(i), skill=0.5) == cfg.dataset  # nothing else
    assert {cfg.mix_dataset(i).skill for i in range(len(cfg.mixes))} == set(dose.SKILLS)


@pytest.mark.slow
def test_skill_levels_are_monotone_in_the_operator():
    """A higher skill gives every behaviour a higher burst rate (the same episode key) and
    larger deviations."""
    import jax

    from envs.operators.amateur import Amateur

    amateur = Amateur(_Still(), ctrl_range=np.array([[-1.0, 1.0], [-1.0, 1.0]]))
    key = jax.random.key(7)
    init_rates = jax.jit(jax.vmap(lambda s: amateur.init(key, None, skill=s).rates))
    rates = np.asarray(init_rates(np.asarray(dose.SKILLS, np.float32)))
    assert np.all(np.diff(rates, axis=0) > 0)
    # The burst magnitude's scale, (1 + skill) / 2 of the configured one (envs.operators.amateur).
    assert np.all(np.diff([(1 + s) / 2 for s in dose.SKILLS]) > 0)


# --------------------------------------------------------------------------- specs and errors


@pytest.mark.parametrize("name", ["qbchain_dose", "dclaw_dose"])
def test_dose_spec(name):
    spec = SPECS[name]
    assert spec.claims == ()  # exploratory
    for preset in ("quick", "paper", "decisive"):
        cfg = spec.config(preset)
        assert [r.key for r in cfg.rows] == ["adam", "t_adam", "at_adam_0.9", "at_adam_0.999",
                                             "adaterm", "oracle", "bcnd"]
        n = dose.N_EXPERT[cfg.task]
        assert cfg.mixes[0] == Mix(n, 0)
        assert {(m.amateur_share, m.skill) for m in cfg.mixes[1:]} == {
            (p, k) for p in dose.SHARES for k in dose.SKILLS}
        assert all(m.n_expert == n and m.n_amateur == cfg.dataset.n_amateur
                   for m in cfg.mixes[1:])
        assert cfg.training_seeds == list(range(1, cfg.seeds + 1))  # paired: the same for all
    labels = [m.label for m in spec.config().mixes]
    assert labels[:2] == [f"{n}E+0A", f"{n}E+25%A@skill0.25"]


@pytest.mark.parametrize("kwargs, match", [
    ({"amateur_share": 1.0}, "amateur_share must be a number in \\(0, 1\\)"),
    ({"amateur_share": 0.0}, "amateur_share must be a number in \\(0, 1\\)"),
    ({"amateur_share": "half"}, "amateur_share must be a number"),
    ({"skill": 1.5}, "skill must be a number in \\[0, 1\\]"),
    ({"n_amateur": 0, "amateur_share": 0.5}, "needs expert episodes and an amateur pool"),
])
def test_bad_dose_mix(kwargs, match):
    with pytest.raises(ValueError, match=match):
        Mix(**{"n_expert": 15, "n_amateur": 50, **kwargs})


def test_bad_dose_config():
    spec = SPECS["qbchain_dose"]
    mixes = spec.config().mixes
    with pytest.raises(ValueError, match="a mix is listed twice"):
        spec.config(mixes=(*mixes, mixes[1]))
    with pytest.raises(ValueError, match="mix 15E\\+25%A@skill0.25 needs more episodes"):
        spec.config(mixes=(Mix(15, 51, amateur_share=0.25, skill=0.25),))


def test_dose_cli_bad_flag(capsys, tmp_path):
    from experiments import qbchain_dose

    with pytest.raises(SystemExit) as exc:
        qbchain_dose.main(["--seeds", "0", "--out", str(tmp_path)])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].endswith("--seeds must be positive, got 0")


def test_skills_flag(tmp_path):
    from experiments import cli

    parser = cli.build_parser("p", "d")
    args = cli.parse_args(parser, ["--skills", "1", "0.3", "--out", str(tmp_path / "o")])
    cfg = cli.configs_from_args(parser, args, [("qbchain_dose", SPECS["qbchain_dose"].config)])[0]
    assert [m.label for m in cfg.mixes] == [
        "15E+0A", "15E+25%A@skill1", "15E+50%A@skill1", "15E+75%A@skill1",
        "15E+25%A@skill0.3", "15E+50%A@skill0.3", "15E+75%A@skill0.3"]
    assert not (tmp_path / "o").exists() or os.path.isdir(tmp_path / "o")


@pytest.mark.parametrize("module, argv, message", [
    ("qbchain_mix", ["--skills", "1"],
     "--skills only applies to the dose-response experiments (qbchain_dose, dclaw_dose)"),
    ("qbchain_dose", ["--skills", "0"], "--skills: a skill must be in (0, 1], got 0"),
    ("qbchain_dose", ["--skills", "1", "1"], "--skills: a skill is listed twice"),
])
def test_skills_flag_errors(module, argv, message, capsys, tmp_path):
    import importlib

    with pytest.raises(SystemExit) as exc:
        importlib.import_module(f"experiments.{module}").main([*argv, "--out", str(tmp_path)])
    assert exc.value.code == 2
    assert capsys.readouterr().err.strip().splitlines()[-1].endswith(message)


def test_dose_only_when_named():
    from experiments import ALL_NAMES, DOSE_NAMES, EXTRA_NAMES, NAMES

    assert set(DOSE_NAMES) <= set(ALL_NAMES)
    assert not set(DOSE_NAMES) & set(NAMES + EXTRA_NAMES)


def test_dose_figure_panels():
    from experiments import figures
    from experiments.config import condition_key

    mixes = (Mix(2, 0), Mix(2, 4, amateur_share=0.5, skill=0.25),
             Mix(2, 4, amateur_share=0.5, skill=1.0))
    conds = {condition_key(m.label, r): {
        "success": {"rate": 0.5, "bootstrap_95": [0.2, 0.8]},
        "val_nll": {"best": [1.0, 2.0, None]}} for m in mixes for r in ("adam", "oracle")}
    p = dose.panels(mixes, ["adam", "oracle"], conds)
    assert list(p) == [0.25, 1.0]
    assert [pt[0] for pt in p[1.0]["adam"]["success"]] == [0.0, 0.5]  # expert-only is share 0
    mean, lo, hi = p[0.25]["oracle"]["val_nll"][1][1:]
    assert mean == 1.5 and lo < 1.5 < hi
    png = figures.dose_figure("t", p, {"adam": "Adam", "oracle": "Oracle"})
    assert png.startswith(b"\x89PNG")


# --------------------------------------------------------------------------- end to end


@pytest.mark.slow
def test_dose_end_to_end_tiny(tmp_path, monkeypatch, experiment_cache):
    from envs.demos import GeneratorConfig

    out = str(tmp_path)
    # The expert-only and one share mix from the base dataset (skill 0.5), one from skill 1's.
    mixes = (Mix(2, 0), Mix(2, 3, amateur_share=0.5, skill=0.5),
             Mix(2, 3, amateur_share=0.25, skill=1.0))
    cfg = SPECS["qbchain_dose"].config(
        "quick", mixes=mixes, optimizers=("adam",), extra_optimizers=("oracle",), methods=("bc",),
        # Eight episodes per rollout, as experiments.tiny.DATASETS: the process's shared cache
        # (conftest.py) then holds the compiled rollout and evaluator already.
        dataset=GeneratorConfig("qbchain", n_expert=3, n_valid=1, n_amateur=3, seed=0,
                                batch_size=8, keep_failed=True),
        seeds=2, runs=2, steps=20, batch_size=8, fixed_pairs=1024, out=out)
    payload = runner.run(cfg, (), title="tiny dose", progress=False, cache=experiment_cache)
    conds = {c["key"]: c for c in payload["conditions"]}
    assert len(conds) == 6 and payload["claims"] == []
    for m in mixes[1:]:
        adam, oracle = conds[f"{m.label}/adam"], conds[f"{m.label}/oracle"]
        assert adam["amateur_share"] == m.amateur_share and adam["skill"] == m.skill
        assert abs(adam["alpha"] - m.amateur_share) <= 1 / (2 * adam["n_pairs"])
        assert oracle["n_pairs"] == adam["n_pairs"] - oracle["n_pairs_dropped"]
        assert oracle["seeds"] == adam["seeds"] == [1, 2]
    assert set(payload["dataset"]["mix_datasets"]) == {mixes[2].label}
    with open(os.path.join(out, "qbchain_dose.json")) as f:
        assert json.load(f)["name"] == "qbchain_dose"
    assert os.path.getsize(os.path.join(out, "figures", "qbchain_dose.png")) > 0

    # The oracle trained exactly the unflagged pairs of the mix the Adam row trained.
    ctx = runner.prepare(dataclasses.replace(cfg, fixed_pairs=None), progress=False)
    plain, _, _ = ctx.mix(1)
    filtered, n_filtered, _ = ctx.mix(1, "unflagged")
    assert n_filtered == filtered.num_pairs == int((~plain.deviation).sum())
    assert not filtered.deviation.any()
    assert conds[f"{mixes[1].label}/adam"]["n_pairs"] == plain.num_pairs
    assert conds[f"{mixes[1].label}/oracle"]["n_pairs"] == n_filtered

    # A rerun resumes: every row is loaded, none computed.
    def no_compute(*_a, **_k):
        raise AssertionError("a stored row was recomputed")

    monkeypatch.setattr(runner, "compute_row", no_compute)
    again = runner.run(cfg, (), title="tiny dose", progress=False)
    assert [c["key"] for c in again["conditions"]] == list(conds)


def test_nll_axis_ignores_a_diverged_row():
    from experiments.figures import _robust_limits

    bulk = [-13.4, -12.6, -11.8, -11.5, -10.0, -9.7, -7.9, -7.5]
    assert _robust_limits(bulk) is None  # nothing far off: matplotlib's own limits
    lo, hi = _robust_limits([*bulk, 327.7])
    assert lo < -13.4 and -7.5 < hi < 327.7


def _dose_payload():
    """A dose result's shape: the expert-only mix and one share, rows adam and oracle, 4 seeds."""
    mixes = [{"label": "2E+0A", "n_expert": 2, "n_amateur": 0},
             {"label": "2E+50%A@skill1", "n_expert": 2, "n_amateur": 4, "amateur_share": 0.5,
              "skill": 1.0}]
    values = {("2E+0A", "adam"): ([1.0, 0.5, 0.5, 1.0], [-3.0, -2.0, -2.5, -3.5]),
              ("2E+0A", "oracle"): ([1.0, 0.5, 0.5, 1.0], [-3.0, -2.0, -2.5, -3.5]),
              ("2E+50%A@skill1", "adam"): ([0.5, 0.5, 0.0, 0.5], [-1.0, -1.5, -0.5, -1.0]),
              ("2E+50%A@skill1", "oracle"): ([1.0, 0.5, 0.5, 1.0], [-2.0, -2.0, -1.0, -2.5])}
    conds = [{"key": f"{m}/{r}", "optimizer_label": r.title(),
              "success": {"per_model": s}, "val_nll": {"best": n}}
             for (m, r), (s, n) in values.items()]
    return {"name": "toy_dose", "config": {"mixes": mixes}, "conditions": conds}


def test_rows_against_the_reference_are_paired_by_seed():
    out = dose.against(_dose_payload())
    assert [(r["mix"], r["row"]) for r in out] == [("2E+0A", "oracle"),
                                                   ("2E+50%A@skill1", "oracle")]
    same, cut = out
    assert same["success"]["point"] == 0.0 and same["val_nll"]["point"] == 0.0
    assert cut["share"] == 0.5 and cut["skill"] == 1.0 and cut["success"]["n"] == 4
    assert cut["success"]["point"] == pytest.approx(100 * 0.375)  # points, oracle - adam
    assert cut["val_nll"]["point"] == pytest.approx(-0.875)  # oracle's NLL is lower: negative
    lo, hi = cut["val_nll"]["ci"]
    assert lo <= -0.875 <= hi < 0
    table = dose.format_against(out, "Adam")
    assert "| 1 | 50 % | Oracle | +37.5" in table


def test_against_cli_and_its_errors(tmp_path, capsys):
    path = tmp_path / "toy_dose.json"
    path.write_text(json.dumps(_dose_payload()))
    assert dose.main([str(path)]) == 0
    assert "each row against Adam" in capsys.readouterr().out
    bad = [([str(path), "--reference", "bcnd"], "no row 'bcnd' in toy_dose"),
           ([str(tmp_path / "none.json")], "cannot read"),
           ([os.path.join(ROOT_RESULTS, "decisive", "qbchain_mix.json")],
            "is not a dose-response result")]
    for argv, message in bad:
        with pytest.raises(SystemExit):
            dose.main(argv)
        assert message in capsys.readouterr().err
