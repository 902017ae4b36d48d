"""End-to-end tests of the experiment modules on tiny datasets, the CLI's errors, and atomicity.

All six modules run once, on ``experiments.tiny``'s configs (two seeds, two runs, a few training
steps and a handful of demo episodes), sharing one cache of envs, datasets and compiled evaluators
with the other end-to-end tests of the process (conftest.py: ``experiment_cache``,
``tiny_datasets``, ``tiny_results``; notebook 03's test loads these runs' rows).
Resume, claims and the decisive preset: tests/test_experiments_study.py; the CLIs' errors and the
presets: tests/test_experiments_cli.py.
"""

from __future__ import annotations

import dataclasses
import importlib
import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest

from atmom.bc.stats import VERDICTS
from experiments import NAMES, cli, reproduce, results, runner, tiny
from experiments.specs import SPECS

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"

@pytest.fixture(scope="module")
def out_dir(tiny_results):
    return tiny_results.out


@pytest.fixture(scope="module")
def cache(experiment_cache):
    return experiment_cache


def run_tiny(cfg, cache, **kw):
    spec = SPECS[cfg.name] if cfg.name in SPECS else SPECS["qbchain_clean"]
    return spec.run(cfg, progress=False, cache=cache, **kw)


@pytest.fixture(scope="module")
def results_fx(tiny_results):
    return {name: tiny_results(name) for name in NAMES}


# --------------------------------------------------------------------------- end to end


@pytest.mark.slow
@pytest.mark.parametrize("name", NAMES)
def test_result_files_and_schema(results_fx, out_dir, name):
    path = os.path.join(out_dir, f"{name}.json")
    with open(path) as f:
        r = json.load(f)
    # The file is the payload, sealed with the SHA-256 of its content.
    assert r.pop("sha256") == results.checksum(r)
    assert r == json.loads(json.dumps(results_fx[name]))
    assert r["schema_version"] == results.SCHEMA_VERSION and r["name"] == name
    for key in ("config", "environment", "dataset", "evaluation", "conditions", "claims",
                "figure", "timings"):
        assert key in r, key
    env = r["environment"]
    assert env["versions"]["jax"] and env["devices"] and env["jax_backend"]
    assert set(env["cpu"]) == {"model", "vector_isa"}
    cfg = r["config"]
    assert len(r["conditions"]) == len(cfg["mixes"]) * len(cfg["optimizers"])
    for c in r["conditions"]:
        runs = np.asarray(c["success_per_run"])
        assert runs.shape == (cfg["seeds"], cfg["runs"])
        s = c["success"]
        assert s["trials"] == runs.size and s["successes"] == runs.sum()
        assert s["rate"] == pytest.approx(runs.mean())
        assert s["per_model"] == pytest.approx(runs.mean(axis=1).tolist())
        for lo, hi in (s["wilson_95"], s["bootstrap_95"]):
            assert 0.0 <= lo <= s["rate"] + 1e-12 and s["rate"] - 1e-12 <= hi <= 1.0
        assert 0.0 <= c["ever_success_rate"] <= 1.0 and 0.0 <= c["alpha"] <= 1.0
        assert len(c["val_nll"]["per_seed"]) == cfg["seeds"] == len(c["seeds"])
        mse = c["action_mse"]["per_seed"]
        assert len(mse) == cfg["seeds"] and all(v is not None and v >= 0 for v in mse)
        assert c["success_last_step"]["per_model"] == s["per_model"]
        assert c["timings"]["train_s"] > 0 and c["timings"]["eval_s"] > 0
        rows = os.path.join(out_dir, r["rows"], f"{c['mix']}__{c['optimizer']}__seeds1-2.json")
        with open(rows) as f:
            row_env = json.load(f)["entry"]["environment"]  # where this chunk was computed
        assert row_env["versions"]["jax"] == env["versions"]["jax"] and row_env["devices"]
        assert c["environments"] == [row_env]
    assert r["claims"] and r["claims"] == runner.judge(
        tiny.config(name, out_dir), SPECS[name].claims_for(tiny.config(name, out_dir)),
        {c["key"]: c for c in r["conditions"]})
    for j in r["claims"]:
        assert j["verdict"] in VERDICTS and j["n_models"] == cfg["seeds"]
        lo, hi = j["ci_95"]
        assert lo <= j["difference"] <= hi and j["half_width"] == pytest.approx((hi - lo) / 2)
    png = os.path.join(out_dir, r["figure"])
    with open(png, "rb") as f:
        head = f.read(8)
    assert head == PNG_SIGNATURE and os.path.getsize(png) > 2000
    assert not [f for f in os.listdir(out_dir) if f.startswith(".tmp")]


@pytest.mark.slow
def test_claims_present(results_fx):
    def kinds(name):
        return [(j["metric"], j["kind"], j["family"]) for j in results_fx[name]["claims"]]

    # Tiny runs train fewer rows where noted in experiments.tiny.ROWS, so fewer claims apply.
    offline = [("success_last_step", "greater", "secondary"), ("val_nll", "greater", "secondary"),
               ("action_mse", "greater", "secondary")]
    assert kinds("qbchain_mix") == [("success", "greater", "primary"), *offline]
    assert kinds("qbchain_clean") == [("success", "greater", "primary")] * 3 + offline
    assert len(kinds("qbchain_amateur_advantage")) == 1
    assert kinds("qbchain_dof") == [("median_k", "greater", "primary"),
                                    ("median_k", "greater", "secondary")]
    assert kinds("dclaw_mix") == [("success", "equivalent", "primary"),
                                  ("success", "greater", "primary"),
                                  ("success", "greater", "primary")]
    assert len(kinds("dclaw_amateur_only")) == 6
    for r in results_fx.values():
        assert all(j["paper_lines"] for j in r["claims"])


@pytest.mark.slow
def test_dof_traces(results_fx):
    c, clean = results_fx["qbchain_dof"]["conditions"]
    assert (c["mix"], clean["mix"]) == ("2E+2A", "2E+0A")
    assert len(c["dof"]["median_k_last_per_seed"]) == 2
    dof = c["dof"]
    assert len(dof["step"]) == 10
    assert len(dof["leaves"]) > 5  # a 5x100 MLP with LayerNorms has many leaves
    for v in dof["leaves"].values():
        med = np.asarray(v["median_over_seeds"])
        assert med.shape == (10,) and np.all(np.isfinite(med)) and np.all(med > 0)
        np.testing.assert_allclose(med, np.median(np.asarray(v["per_seed"]), axis=0))


@pytest.mark.slow
def test_datasets_cached_once_per_task(results_fx, out_dir):
    files = sorted(os.listdir(os.path.join(out_dir, "datasets")))
    assert len([f for f in files if f.endswith(".hdf5")]) == 2, files


@pytest.mark.slow
def test_same_eval_seeds_same_result(results_fx, out_dir, cache):
    # Re-running one condition reproduces its numbers (training and evaluation are seeded).
    cfg = tiny.config("qbchain_clean", out_dir, name="rerun", optimizers=("adam",))
    again = runner.run(cfg, [], progress=False, cache=cache)
    first = {c["key"]: c for c in results_fx["qbchain_clean"]["conditions"]}
    (c,) = again["conditions"]
    assert c["success_per_run"] == first[c["key"]]["success_per_run"]
    assert c["val_nll"]["per_seed"] == first[c["key"]]["val_nll"]["per_seed"]


@pytest.mark.slow
def test_summary(results_fx, out_dir):
    md = reproduce.summary_markdown(results_fx, wall_s=12.0)
    assert "| qbchain_mix |" in md and "| dclaw_amateur_only |" in md
    # Every judged claim is a row of the claims table, ending in its study-wide verdict (the
    # intro names all the verdicts, so looking for any of them in the text would prove nothing).
    rows = [ln for ln in md.splitlines() if ln.startswith("| ") and ln.endswith("** |")]
    judged = reproduce.study_claims(results_fx)
    assert len(judged) == sum(len(r["claims"]) for r in results_fx.values()) and judged
    assert len(rows) == len(judged)
    for (name, j), row in zip(judged, rows, strict=True):
        assert row.startswith(f"| {name} | {j['text']} |")
        assert row.endswith(f"| **{j['verdict']}** |") and j["verdict"] in VERDICTS
        assert "study, " in j["holm_scope"]
    assert "At-Adam's degrees of freedom" in md
    assert reproduce.main(["--out", out_dir, "--summary-only", "--quiet"]) == 0
    with open(os.path.join(out_dir, "summary.md")) as f:
        assert f.read().startswith("# Reproduction summary")


# --------------------------------------------------------------------------- atomicity


@pytest.mark.slow
def test_interrupted_run_leaves_no_result(results_fx, out_dir, cache, monkeypatch):
    from atmom.bc import fit as atfit

    out = out_dir  # reuses the cached tiny dataset
    cfg = tiny.config("qbchain_clean", out, name="interrupted", optimizers=("adam", "t_adam"))
    calls = {"n": 0}
    real_fit = atfit.fit

    def failing_fit(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 2:
            raise RuntimeError("injected failure in the second training run")
        return real_fit(*args, **kwargs)

    monkeypatch.setattr(atfit, "fit", failing_fit)
    with pytest.raises(RuntimeError, match="injected"):
        runner.run(cfg, [], progress=False, cache=cache)
    assert calls["n"] == 2
    assert not os.path.exists(os.path.join(out, "interrupted.json"))
    assert not os.path.exists(os.path.join(out, "figures", "interrupted.png"))
    # The first row was complete and stays, for a rerun to resume from; the second is not there.
    assert os.listdir(os.path.join(out, "interrupted", "rows")) == ["2E+0A__adam__seeds1-2.json"]
    leftovers = [f for _, _, fs in os.walk(out) for f in fs if f.startswith(".tmp")]
    assert not leftovers


def test_failed_write_keeps_previous_result(tmp_path, monkeypatch):
    out = str(tmp_path)
    results.write_result(out, "x", {"a": 1}, PNG_SIGNATURE + b"old")

    def boom(*_a, **_k):
        raise KeyboardInterrupt

    real_replace = os.replace
    monkeypatch.setattr(os, "replace", boom)
    with pytest.raises(KeyboardInterrupt):
        results.write_result(out, "x", {"a": 2}, PNG_SIGNATURE + b"new")
    monkeypatch.setattr(os, "replace", real_replace)
    with open(os.path.join(out, "x.json")) as f:
        assert json.load(f) == {"a": 1, "sha256": results.checksum({"a": 1})}
    assert not [f for _, _, fs in os.walk(out) for f in fs if f.startswith(".tmp")]
    with pytest.raises(ValueError):
        results.write_result(out, "y", {"a": float("nan")}, b"")
    assert not os.path.exists(os.path.join(out, "y.json"))


# --------------------------------------------------------------------------- extra rows, devices

# The extra rows on qbchain_clean (one mix): its own Adam and At-Adam, then AdaTerm and BCND.
EXTRA_ARGV = ["--optimizers", "adaterm", "--methods", "bc", "bcnd", "--bcnd-rounds", "2",
              "--quiet"]
EXTRA_OWN = ("adam", "at_adam_0.999")


def _parse_tiny(module: str, out: str, argv: list[str], **overrides):
    """A module's CLI flags parsed onto its tiny config (the CLI's own parser and checks)."""
    mod = importlib.import_module(f"experiments.{module}")
    parser = cli.build_parser(module, mod.__doc__)
    cfg, _ = cli.parse_config(parser, [*argv, "--out", out],
                              lambda preset: tiny.config(module, out, **overrides))
    return mod, cfg


@pytest.fixture(scope="module")
def extra_rows(cache, tiny_datasets, tmp_path_factory):
    out = str(tmp_path_factory.mktemp("extra_rows"))
    tiny_datasets("qbchain", out)
    mod, cfg = _parse_tiny("qbchain_clean", out, EXTRA_ARGV, optimizers=EXTRA_OWN)
    payload = run_tiny(cfg, cache)
    return out, mod, cfg, payload


@pytest.mark.slow
def test_extra_rows_in_json(extra_rows):
    out, mod, cfg, payload = extra_rows
    assert cfg.optimizers == EXTRA_OWN and cfg.extra_optimizers == ("adaterm",)
    assert cfg.methods == ("bc", "bcnd") and cfg.bcnd_rounds == 2
    with open(os.path.join(out, "qbchain_clean.json")) as f:
        r = json.load(f)
    assert r.pop("sha256") == results.checksum(r)
    assert r == json.loads(json.dumps(payload))
    rows = {c["key"]: c for c in r["conditions"]}
    assert list(rows) == ["2E+0A/adam", "2E+0A/at_adam_0.999", "2E+0A/adaterm", "2E+0A/bcnd"]
    assert [c["optimizer_label"] for c in rows.values()] == [
        "Adam", "At-Adam λ=0.999", "AdaTerm", "BCND (Adam)"]
    assert [c["method"] for c in rows.values()] == ["bc", "bc", "bc", "bcnd"]
    assert [c["extra_row"] for c in rows.values()] == [False, False, True, True]
    assert rows["2E+0A/adaterm"]["train_config"]["optimizer"] == "adaterm"
    bc = rows["2E+0A/bcnd"]
    assert bc["train_config"]["method"] == "bcnd" and bc["train_config"]["rounds"] == 2
    assert bc["train_config"]["train"]["optimizer"] == "adam"
    for c in rows.values():
        runs = np.asarray(c["success_per_run"])
        assert runs.shape == (cfg.seeds, cfg.runs)
        assert c["success"]["rate"] == pytest.approx(runs.mean())
        assert len(c["val_nll"]["per_seed"]) == cfg.seeds
        assert len(c["val_nll"]["step"]) == len(c["val_nll"]["per_seed"][0]) == 10
        assert all(np.isfinite(c["val_nll"]["best"]))
    # BCND's best-step rule is atmom.bc.train's: the first lowest validation NLL of the last round.
    for curve, best, step in zip(bc["val_nll"]["per_seed"], bc["val_nll"]["best"],
                                 bc["val_nll"]["best_step"], strict=True):
        assert best == pytest.approx(min(curve), rel=1e-6)
        assert step == bc["val_nll"]["step"][int(np.argmin(curve))]
    diag = bc["bcnd"]
    ess = np.asarray(diag["ess_per_round"])
    assert ess.shape == (cfg.seeds, 2) and np.allclose(ess[:, 0], 1.0)
    assert np.all((ess[:, 1] > 0) & (ess[:, 1] <= 1 + 1e-6))
    # Round 0 trains unweighted; the weights average 1 over all (tiled) rows in every round.
    assert np.allclose(np.asarray(diag["mean_weight_expert"])[:, 0], 1.0)
    assert diag["mean_weight_amateur"] is None  # the clean mix has no amateur pairs
    assert np.asarray(diag["best_val_nll_per_round"]).shape == (cfg.seeds, 2)
    # The claims are the paper's: the extra rows add none.
    plain = dataclasses.replace(cfg, extra_optimizers=(), methods=("bc",))
    assert [j["text"] for j in r["claims"]] == [c.text for c in mod.claims(plain)]
    assert len(r["claims"]) == 4  # At-Adam vs Adam on success, and on the secondary metrics
    assert r["config"]["extra_optimizers"] == ["adaterm"]
    assert r["config"]["methods"] == ["bc", "bcnd"]
    png = os.path.join(out, r["figure"])
    with open(png, "rb") as f:
        assert f.read(8) == PNG_SIGNATURE


@pytest.mark.slow
def test_extra_rows_in_summary(extra_rows):
    out, _, _, payload = extra_rows
    assert reproduce.main(["--out", out, "--summary-only", "--quiet"]) == 0
    with open(os.path.join(out, "summary.md")) as f:
        md = f.read()
    table = [ln for ln in md.splitlines() if ln.startswith("| qbchain_clean | 2E+0A")]
    labels = [ln.split(" | ")[2] for ln in table]
    assert labels == ["Adam", "At-Adam λ=0.999", "AdaTerm", "BCND (Adam)"]
    assert "Rows beyond the experiments' own optimizers (AdaTerm, BCND (Adam))" in md
    assert f"| qbchain_clean | {payload['claims'][0]['text']} |" in md


@pytest.mark.slow
def test_extra_rows_on_the_dof_experiment(extra_rows, cache):
    out = extra_rows[0]  # its tiny dataset is already there
    mod, cfg = _parse_tiny("qbchain_dof", out, ["--optimizers", "adaterm", "--quiet"])
    r = run_tiny(cfg, cache)
    at, ada = r["conditions"][:2]
    assert len(r["conditions"]) == 4
    assert (at["optimizer"], ada["optimizer"]) == ("at_adam_0.999", "adaterm")
    # The figure shows the experiment's own At-Adam; AdaTerm's dof (its nu) is recorded too.
    assert set(at["dof"]["leaves"]) == set(ada["dof"]["leaves"])
    for c in (at, ada):
        assert len(c["dof"]["step"]) == 10
        for v in c["dof"]["leaves"].values():
            assert np.all(np.isfinite(v["median_over_seeds"]))


def test_row_flags_add_only_new_rows():
    from experiments import qbchain_dof, qbchain_mix

    parser = cli.build_parser("x", "x")
    args = parser.parse_args(["--optimizers", "t_adam", "adaterm", "t_adam", "--methods",
                              "bcnd", "bc", "--devices", "1"])
    cli.check_flags(parser, args)
    mix = cli.overrides(args, qbchain_mix.config("quick"))
    dof = cli.overrides(args, qbchain_dof.config("quick"))
    assert mix == {"out": "results", "extra_optimizers": ("adaterm",),
                   "methods": ("bc", "bcnd"), "devices": 1}
    assert dof["extra_optimizers"] == ("t_adam", "adaterm")
    cfg = dataclasses.replace(qbchain_mix.config("quick"), **mix)
    assert [r.key for r in cfg.rows] == ["adam", "t_adam", "at_adam_0.9", "at_adam_0.999",
                                         "adaterm", "bcnd"]
    assert cli.overrides(parser.parse_args([]), cfg) == {"out": "results"}


@pytest.mark.parametrize(
    "argv,message",
    [
        (["--optimizers", "lion"], "--optimizers: unknown optimizer 'lion'; known: adam"),
        (["--optimizers"], "expected at least one argument"),
        (["--methods", "dagger"], "invalid choice: 'dagger'"),
        (["--methods", "bcnd"], "--methods must include bc"),
        (["--bcnd-rounds", "0"], "--bcnd-rounds must be positive"),
        (["--devices", "0"], "--devices must be positive"),
        (["--devices", "64"], "--devices 64: JAX sees only"),
    ],
)
@pytest.mark.parametrize("cli", ["qbchain_mix", "reproduce"])
def test_row_flags_bad_values(cli, argv, message, capsys, tmp_path):
    main = reproduce.main if cli == "reproduce" else importlib.import_module(
        f"experiments.{cli}").main
    with pytest.raises(SystemExit) as exc:
        main([*argv, "--out", str(tmp_path)])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert message in err[-1] and len(err[-1]) < 1000
    assert not os.listdir(tmp_path)  # nothing ran


# A row's results depend on its own config, data and seeds only, so these two rows of extra_rows
# can be compared one for one.
MESH_ARGV = ["--methods", "bc", "bcnd", "--bcnd-rounds", "2", "--quiet"]
MESH_OWN = ("adam",)


def run_mesh_script(out: str) -> None:
    """The subprocess side (2 CPU devices): two of extra_rows' tiny qbchain_clean rows, Adam and
    BCND, with ``--devices 2``, written to ``out`` (its dataset there)."""
    import jax

    assert jax.device_count() == 2, jax.devices()
    _, cfg = _parse_tiny("qbchain_clean", out, [*MESH_ARGV, "--devices", "2"],
                         optimizers=MESH_OWN)
    assert cfg.devices == 2
    run_tiny(cfg, runner.Cache())


@pytest.mark.slow
def test_devices_flag_matches_one_device(extra_rows, tmp_path):
    """``--devices 2`` in a process with two CPU devices gives extra_rows' one-device rows.
    Only the two-device run is a subprocess (a CPU process's device count is fixed when jax
    starts); its one-device twin is the fixture this process ran already. Seed padding (an odd
    seed count over the devices) is tests/test_sharding.py's."""
    one = json.loads(json.dumps(extra_rows[3]))
    sub = str(tmp_path)
    shutil.copytree(os.path.join(extra_rows[0], "datasets"), os.path.join(sub, "datasets"))
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env = {
        **os.environ,
        "JAX_PLATFORMS": "cpu",
        "XLA_FLAGS": f"{os.environ.get('XLA_FLAGS', '')} "
                     "--xla_force_host_platform_device_count=2".strip(),
        # This checkout's packages first, whatever is installed.
        "PYTHONPATH": os.pathsep.join([root, os.environ.get("PYTHONPATH", "")]).strip(os.pathsep),
    }
    proc = subprocess.run([sys.executable, os.path.abspath(__file__), "mesh", sub], env=env,
                          cwd=root, capture_output=True, text=True, timeout=1200)
    if proc.returncode != 0:
        pytest.fail(f"2-device script failed ({proc.returncode}):\n{proc.stderr[-4000:]}")
    with open(os.path.join(sub, "qbchain_clean.json")) as f:
        two = json.load(f)
    assert one["config"]["devices"] == 1 and two["config"]["devices"] == 2
    assert len(two["environment"]["devices"]) == 2
    assert [c["key"] for c in two["conditions"]] == ["2E+0A/adam", "2E+0A/bcnd"]
    ones = {c["key"]: c for c in one["conditions"]}
    for b in two["conditions"]:
        a = ones[b["key"]]
        assert np.asarray(b["success_per_run"]).shape == (2, 2)
        assert a["success_per_run"] == b["success_per_run"], a["key"]
        np.testing.assert_allclose(a["val_nll"]["per_seed"], b["val_nll"]["per_seed"],
                                   rtol=1e-4, atol=1e-5, err_msg=a["key"])
        assert a["val_nll"]["best_step"] == b["val_nll"]["best_step"], a["key"]
    np.testing.assert_allclose(ones["2E+0A/bcnd"]["bcnd"]["ess_per_round"],
                               two["conditions"][1]["bcnd"]["ess_per_round"], rtol=1e-4)


@pytest.mark.slow
def test_padded_models_match_unpadded(extra_rows, cache, tmp_path, monkeypatch):
    """``--pad-models pow2`` trains and rolls out each chunk at the padded count (here 2 models as
    4, the minimum lowered for the test) and keeps the chunk's own seeds: the same rows as
    extra_rows' unpadded run, to float rounding, with the padding recorded."""
    from experiments import training

    monkeypatch.setattr(training, "PAD_MIN_MODELS", 4)
    assert training.padded_models(2, "pow2") == 4 and training.padded_models(2, "off") == 2
    assert training.padded_models(5, "pow2") == 8 and training.padding_seeds([3, 4], 4) == [
        3, 4, 5, 6]
    out = str(tmp_path)
    shutil.copytree(os.path.join(extra_rows[0], "datasets"), os.path.join(out, "datasets"))
    _, cfg = _parse_tiny("qbchain_clean", out, [*MESH_ARGV, "--pad-models", "pow2"],
                         optimizers=MESH_OWN)
    assert cfg.pad_models == "pow2"
    padded = json.loads(json.dumps(run_tiny(cfg, cache)))
    ones = {c["key"]: c for c in json.loads(json.dumps(extra_rows[3]))["conditions"]}
    assert [c["key"] for c in padded["conditions"]] == ["2E+0A/adam", "2E+0A/bcnd"]
    for b in padded["conditions"]:
        a = ones[b["key"]]
        assert b["seeds"] == a["seeds"] == [1, 2]
        assert np.asarray(b["success_per_run"]).shape == (2, 2)
        assert a["success_per_run"] == b["success_per_run"], a["key"]
        np.testing.assert_allclose(a["val_nll"]["per_seed"], b["val_nll"]["per_seed"],
                                   rtol=1e-4, atol=1e-5, err_msg=a["key"])
        np.testing.assert_allclose(a["action_mse"]["per_seed"], b["action_mse"]["per_seed"],
                                   rtol=1e-4, atol=1e-7, err_msg=a["key"])
        assert "padded_to" not in a
    rows = sorted(os.listdir(os.path.join(out, "qbchain_clean", "rows")))
    for name in rows:
        with open(os.path.join(out, "qbchain_clean", "rows", name)) as f:
            assert json.load(f)["entry"]["padded_to"] == 4, name
    np.testing.assert_allclose(ones["2E+0A/bcnd"]["bcnd"]["ess_per_round"],
                               padded["conditions"][1]["bcnd"]["ess_per_round"], rtol=1e-4)


def test_pad_models_flag_rejects_unknown(capsys, tmp_path):
    with pytest.raises(SystemExit) as e:
        cli.parse_config(cli.build_parser("qbchain_clean", ""), ["--pad-models", "always",
                                                                 "--out", str(tmp_path)],
                         lambda preset: tiny.config("qbchain_clean", str(tmp_path)))
    assert e.value.code == 2
    assert "--pad-models: invalid choice: 'always'" in capsys.readouterr().err
    with pytest.raises(ValueError, match="pad_models must be one of auto, pow2, off"):
        tiny.config("qbchain_clean", str(tmp_path), pad_models="always")


if __name__ == "__main__":
    if len(sys.argv) != 3 or sys.argv[1] != "mesh":
        raise SystemExit("usage: test_experiments.py mesh OUT_DIR")
    run_mesh_script(sys.argv[2])
