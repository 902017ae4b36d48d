"""The experiment CLIs' errors, the presets and configs, and the runner's small pieces (no
experiment runs here; the end-to-end runs are tests/test_experiments.py)."""

from __future__ import annotations

import importlib

import numpy as np
import pytest

from experiments import config as cfglib
from experiments import reproduce, rows, runner, training
from experiments.config import Mix
from experiments.specs import SPECS


@pytest.mark.parametrize(
    "argv,message",
    [
        (["--preset", "huge"], "unknown preset 'huge'"),
        (["--seeds", "0"], "--seeds must be positive"),
        (["--runs", "-3"], "--runs must be positive"),
        (["--steps", "0"], "--steps must be positive"),
        (["--seeds", "two"], "invalid int value"),
        (["--video", "7"], "--video model index 7"),
    ],
)
def test_cli_bad_flags(argv, message, capsys, tmp_path):
    from experiments import qbchain_mix

    with pytest.raises(SystemExit) as exc:
        qbchain_mix.main([*argv, "--out", str(tmp_path)])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert message in err[-1]


def test_experiment_clis_need_no_mp4_writer(monkeypatch, capsys, tmp_path):
    # The experiments write GIFs (Pillow): without imageio-ffmpeg (a GPU image, say) they run.
    import argparse

    from atmom import _extras
    from experiments import cli, qbchain_mix

    parser = argparse.ArgumentParser(prog="p")
    monkeypatch.setattr(_extras, "missing", lambda extra: ["imageio", "imageio-ffmpeg"])
    cli.require_extra(parser, "p")  # no error
    monkeypatch.setattr(_extras, "missing", lambda extra: ["matplotlib", "imageio-ffmpeg"])
    with pytest.raises(SystemExit) as exc:
        cli.require_extra(parser, "p")
    assert exc.value.code == 2
    assert "p needs matplotlib, which is not installed" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:  # stops before any work: no folder made
        qbchain_mix.main(["--video", "0", "--out", str(tmp_path / "out")])
    assert exc.value.code == 2
    assert "experiments.qbchain_mix needs matplotlib" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_cli_unwritable_out(capsys, tmp_path):
    from experiments import dclaw_mix

    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    with pytest.raises(SystemExit) as exc:
        dclaw_mix.main(["--out", str(blocker / "sub")])
    assert exc.value.code == 2
    assert "cannot create output folder" in capsys.readouterr().err.strip().splitlines()[-1]


def test_reproduce_bad_flags(capsys, tmp_path):
    for argv, message in ((["--preset", "x"], "unknown preset"),
                          (["--only", "nope"], "unknown experiment"),
                          (["--runs", "0"], "--runs must be positive"),
                          (["--max-models", "9"], "--max-models only applies to --preset decisive"),
                          (["--learning-rate", "-1"], "--learning-rate must be a positive")):
        with pytest.raises(SystemExit) as exc:
            reproduce.main([*argv, "--out", str(tmp_path)])
        assert exc.value.code == 2
        assert message in capsys.readouterr().err


def test_presets_valid_and_deterministic(v2_calibration):
    from experiments import ALL_NAMES, DOSE_NAMES

    for name in ALL_NAMES:
        mod = importlib.import_module(f"experiments.{name}")
        assert mod.SPEC is SPECS[name] and mod.NAME == name
        for preset in cfglib.PRESETS:
            if preset == "v2" and name in DOSE_NAMES:
                continue  # a BCND row: the v2 design trains plain BC only (test_v2_study)
            cfg = mod.config(preset)
            assert cfg == mod.config(preset)
            assert cfg.training_seeds == list(range(1, cfg.seeds + 1))
            assert cfg.eval_seeds == list(range(1, cfg.runs + 1))
            if preset == "decisive":
                assert cfg.runs >= 10 and cfg.seeds == cfglib.DECISIVE_PILOT
            assert cfg.hierarchical == (preset == "v2")
            # Every claim of the spec applies to its own presets.
            assert len(mod.claims(cfg)) == len(SPECS[name].claims)
            for claim in mod.claims(cfg):
                for i, opt in claim.arms():
                    assert 0 <= i < len(cfg.mixes) and opt in cfg.optimizers
    paper = importlib.import_module("experiments.qbchain_mix").config("paper")
    assert (paper.seeds, paper.runs, paper.mixes) == (10, 10, (Mix(36, 34),))
    assert importlib.import_module("experiments.dclaw_mix").config("paper").runs == 10


def test_tiny_configs_keep_each_experiments_shape():
    from experiments import NAMES, tiny

    for name in NAMES:
        own, cfg = SPECS[name].config("quick"), tiny.config(name, "out")
        # As many mixes, each with the experts and amateurs present exactly where the
        # experiment's own has them, so its claims (mix indices) compare what they compare.
        assert [(m.n_expert > 0, m.n_amateur > 0) for m in cfg.mixes] == [
            (m.n_expert > 0, m.n_amateur > 0) for m in own.mixes], name
        assert all(m.n_expert <= cfg.dataset.n_expert - cfg.dataset.n_valid
                   and m.n_amateur <= cfg.dataset.n_amateur for m in cfg.mixes), name
        assert set(cfg.optimizers) <= set(own.optimizers) and cfg.out == "out"
        assert (cfg.seeds, cfg.runs, cfg.steps, cfg.task) == (2, 2, 20, own.task)
        assert SPECS[name].claims_for(cfg), name  # at least its central comparison applies
    assert tiny.config("qbchain_mix", "o", seeds=3).seeds == 3
    with pytest.raises(ValueError, match="no tiny version of 'qbchain_dose'"):
        tiny.config("qbchain_dose", "o")


def test_config_errors():
    from experiments import qbchain_mix

    with pytest.raises(ValueError, match="more episodes than the dataset"):
        qbchain_mix.config("quick", mixes=(Mix(40, 0),))
    with pytest.raises(ValueError, match="unknown optimizer"):
        qbchain_mix.config("quick", optimizers=("sgd",))  # a registry name, not a paper row
    with pytest.raises(ValueError, match="unknown extra optimizer 'lion'"):
        qbchain_mix.config("quick", extra_optimizers=("lion",))
    with pytest.raises(ValueError, match="listed twice"):
        qbchain_mix.config("quick", extra_optimizers=("adam",))
    with pytest.raises(ValueError, match="unknown method 'dagger'"):
        qbchain_mix.config("quick", methods=("bc", "dagger"))
    with pytest.raises(ValueError, match="methods must hold 'bc'"):
        qbchain_mix.config("quick", methods=("bcnd",))
    with pytest.raises(ValueError, match="bcnd_rounds must be a positive int"):
        qbchain_mix.config("quick", bcnd_rounds=0)
    with pytest.raises(ValueError, match="devices=64 but JAX sees"):
        qbchain_mix.config("quick", devices=64)
    with pytest.raises(ValueError, match="seeds must be a positive int"):
        qbchain_mix.config("quick", seeds=0)
    with pytest.raises(ValueError, match="unknown preset"):
        qbchain_mix.config("medium")
    with pytest.raises(ValueError, match="at least one episode"):
        Mix(0, 0)


def test_learning_rate_applies_to_every_row():
    cfg = SPECS["qbchain_mix"].config("quick", learning_rate=3e-4)
    assert {training.train_config(cfg, r).learning_rate for r in cfg.rows} == {3e-4}
    lr = SPECS["qbchain_lr"].config("quick")
    rates = [training.train_config(lr, r).learning_rate for r in lr.rows]
    assert sorted(set(rates)) == [3e-4, 1e-3, 3e-3] and len(rates) == 12
    with pytest.raises(ValueError, match="learning_rate must be positive"):
        SPECS["qbchain_mix"].config("quick", learning_rate=0.0)
    with pytest.raises(ValueError, match="impl must be one of"):
        SPECS["qbchain_mix"].config("quick", impl="mjwarp")


def test_grad_kernel_flag_reaches_every_row_and_its_fingerprint(capsys, tmp_path, monkeypatch):
    import atmom_cpu
    from experiments import cli, qbchain_mix

    parser = cli.build_parser("x", "x")
    args = parser.parse_args(["--grad-kernel", "cpu"])
    base = qbchain_mix.config("quick")
    assert cli.overrides(args, base)["grad_kernel"] == "cpu"
    cfg = SPECS["qbchain_mix"].config("quick", grad_kernel="cpu")
    assert {training.row_kernel(cfg, r) for r in cfg.rows} == {"cpu"}
    assert {training.row_kernel(base, r) for r in base.rows} == {None}
    # The rows' TrainConfigs are the same; the kernel is part of a row's identity, and unset the
    # identities are those stored before the flag existed.
    assert [training.train_config(cfg, r) for r in cfg.rows] == [
        training.train_config(base, r) for r in base.rows]
    monkeypatch.setattr(runner.Context, "budget", 40)
    monkeypatch.setattr(runner.Context, "success_rule", "rule")
    monkeypatch.setattr(runner.Context, "digest", lambda self, i, data_filter="all": "d")

    def identity(c):
        ctx = object.__new__(runner.Context)  # no dataset: identity reads configs only
        ctx.cfg, ctx.train_configs = c, {r.key: training.train_config(c, r) for r in c.rows}
        ctx.replicate = 0
        return ctx.identity(0, c.rows[0], (1, 3))

    assert identity(cfg)["grad_kernel"] == "cpu" and "grad_kernel" not in identity(base)
    # cpu_step: the update kernel for Adam, t-Adam and At-Adam, the gradient kernel for the rest.
    step = SPECS["qbchain_mix"].config("quick", grad_kernel="cpu_step")
    got = {key: training.row_kernel(step, rows.get(key))
           for key in ("adam", "t_adam", "at_adam_0.9", "adaterm", "bcnd")}
    assert got == {"adam": "cpu_step", "t_adam": "cpu_step", "at_adam_0.9": "cpu_step",
                   "adaterm": "cpu", "bcnd": "cpu_step"}
    assert set(cfglib.GRAD_KERNELS) - {None} == {"cpu", "cpu_step"}
    with pytest.raises(ValueError, match="grad_kernel must be one of"):
        SPECS["qbchain_mix"].config("quick", grad_kernel="gpu")
    with pytest.raises(SystemExit):
        qbchain_mix.main(["--grad-kernel", "avx", "--out", str(tmp_path)])
    assert "invalid choice: 'avx'" in capsys.readouterr().err
    if atmom_cpu.unavailable_reason() is None:
        with pytest.raises(SystemExit):
            qbchain_mix.main(["--grad-kernel", "cpu", "--devices", "2", "--out", str(tmp_path)])
        assert "trains on one device" in capsys.readouterr().err.strip().splitlines()[-1]
    assert not list(tmp_path.iterdir())  # nothing ran


def test_cpu_evaluator_caps_envs_per_step(monkeypatch):
    # On a CPU backend the cached evaluator steps at most CPU_MAX_ENVS envs at once (XLA's CPU
    # runtime can stall on >= 1024 vmapped qbchain envs); elsewhere it steps them all.
    import atmom.bc.evaluate

    seen = []
    monkeypatch.setattr(atmom.bc.evaluate, "make_evaluate",
                        lambda env, act, **kw: seen.append(kw) or (lambda p, k: None))
    from atmom.bc.policy import Policy

    cache, cpu_env, gpu_env, policy = runner.Cache(), object(), object(), Policy(3, 2, (4,))
    cache.evaluator(cpu_env, policy, 40)
    monkeypatch.setattr("jax.default_backend", lambda: "gpu")
    cache.evaluator(gpu_env, policy, 40)
    assert [kw["max_envs"] for kw in seen] == [runner.CPU_MAX_ENVS, None]
    assert runner.CPU_MAX_ENVS <= 512


def test_tile_pairs():
    from atmom.bc import data as atdata

    n = 7
    mixed = atdata.TrainingMix(
        task="t", obs=np.arange(n, dtype=np.float32)[:, None], actions=np.zeros((n, 1)),
        val_obs=np.zeros((1, 1)), val_actions=np.zeros((1, 1)), is_amateur=np.zeros(n, bool),
        deviation=np.zeros(n, bool), episode_index=np.zeros(n, np.int32), alpha=0.0,
        n_expert=1, n_amateur=0, n_valid=1)
    tiled = training.tile_pairs(mixed, 100, seed=0)
    assert tiled.obs.shape == (100, 1) and tiled.actions.shape == (100, 1)
    counts = np.bincount(tiled.obs[:, 0].astype(int), minlength=n)
    assert set(counts) <= {14, 15} and counts.sum() == 100
    np.testing.assert_array_equal(training.tile_pairs(mixed, 100, seed=0).obs, tiled.obs)
    with pytest.raises(ValueError, match="below the mix"):
        training.tile_pairs(mixed, 5, seed=0)
