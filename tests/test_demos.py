"""The demo generator: batching logic, the real tasks' experts and amateurs, files, the CLI."""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
from pathlib import Path

import h5py
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from atmom.bc import data as atdata
from envs import demos

BATCH = 8


# --- batching logic, on a synthetic rollout (a fixture: no physics, just keyed random records) ---


def _synthetic_rollout(success_prob: dict[float, float], budget: int = 6):
    """Records that depend only on each episode's key, like a real rollout's."""

    def one(key, skill):
        k1, k2 = jax.random.split(key)
        p = jnp.where(skill > 0, success_prob[1.0], success_prob[0.0])
        solved = jax.random.uniform(k1) < p
        when = jax.random.randint(k2, (), 1, budget)
        success = solved & (jnp.arange(budget) >= when)
        obs = jax.random.normal(k2, (budget, 3))
        deviation = jnp.zeros(budget, bool) | (skill > 0)
        next_obs = jnp.roll(obs, -1, axis=0)
        return obs, obs[:, :2], deviation, success, obs[:, :1], next_obs, success.astype(float)

    return jax.jit(jax.vmap(one))


def _config(**kw):
    base = dict(n_expert=5, n_amateur=4, n_valid=1, seed=3, batch_size=BATCH)
    return demos.GeneratorConfig("qbchain", **{**base, **kw})


@pytest.mark.slow  # over 1 s warm on a 2-core CPU: kept out of the fast tier
def test_collect_keeps_first_successes_whatever_the_batching():
    # Bookkeeping only: the synthetic records are exact per key (real physics is only
    # reproducible for a fixed batch size, see envs/demos.py).
    rollout = _synthetic_rollout({0.0: 0.8, 1.0: 0.5})
    a, att_a = demos._collect(rollout, _config(batch_size=3), None)
    b, att_b = demos._collect(rollout, _config(batch_size=7), None)
    assert att_a == att_b
    for kind in demos.KINDS:
        assert len(a[kind]) == len(b[kind]) == {"expert": 5, "amateur": 4}[kind]
        for x, y in zip(a[kind], b[kind], strict=True):
            np.testing.assert_array_equal(x.obs, y.obs)
            assert x.success and y.success
    # Failures were rolled out and discarded, not kept.
    assert att_a["amateur"] > 4


def test_collect_keep_failed_and_cap():
    rollout = _synthetic_rollout({0.0: 1.0, 1.0: 0.0})
    kept, attempts = demos._collect(rollout, _config(keep_failed=True), None)
    assert attempts["amateur"] == 4 and not any(e.success for e in kept["amateur"])
    assert all(e.num_samples == 6 for e in kept["amateur"])  # failures keep the full budget
    with pytest.raises(demos.GenerationError, match="only 0 of 4 amateur episodes"):
        demos._collect(rollout, _config(), None)


def test_trim_keeps_up_to_first_success():
    rollout = _synthetic_rollout({0.0: 1.0, 1.0: 1.0})
    records = jax.tree.map(np.asarray, rollout(demos.episode_keys(0, "expert", 0, 4), jnp.zeros(4)))
    for i in range(4):
        e = demos._trim(records, i, "expert")
        first = int(np.argmax(records[3][i]))
        assert e.num_samples == first + 1 and e.success


def test_trim_hold_steps_extends_within_budget():
    rollout = _synthetic_rollout({0.0: 1.0, 1.0: 1.0})
    records = jax.tree.map(np.asarray, rollout(demos.episode_keys(0, "expert", 0, 4), jnp.zeros(4)))
    for i in range(4):
        first = int(np.argmax(records[3][i]))
        e = demos._trim(records, i, "expert", hold_steps=2)
        assert e.num_samples == min(first + 3, 6) and e.success
        np.testing.assert_array_equal(e.obs, records[0][i][: e.num_samples])
        np.testing.assert_array_equal(e.next_obs, records[5][i][: e.num_samples])
        np.testing.assert_array_equal(e.rewards, records[6][i][: e.num_samples])


def test_config_validation():
    cfg = demos.GeneratorConfig("dclaw")
    assert (cfg.task, cfg.n_expert, cfg.n_valid, cfg.n_amateur) == ("dclaw_turn", 20, 10, 14)
    cfg = demos.GeneratorConfig("qbchain")
    assert (cfg.n_expert, cfg.n_valid, cfg.n_amateur) == (56, 20, 34)
    assert demos.GeneratorConfig("qbchain", n_expert=14).n_valid == 5
    with pytest.raises(ValueError, match="unknown task 'cartpole'"):
        demos.GeneratorConfig("cartpole")
    with pytest.raises(ValueError, match="n_expert must be a non-negative integer"):
        demos.GeneratorConfig("qbchain", n_expert=-1)
    with pytest.raises(ValueError, match="skill must be in"):
        demos.GeneratorConfig("qbchain", skill=1.2)
    with pytest.raises(ValueError, match="n_valid must be"):
        demos.GeneratorConfig("qbchain", n_expert=3, n_valid=4)
    with pytest.raises(ValueError, match="hold_steps must be a non-negative integer"):
        demos.GeneratorConfig("qbchain", hold_steps=-1)
    with pytest.raises(ValueError, match="nothing to generate"):
        demos.GeneratorConfig("qbchain", n_expert=0, n_amateur=0)


def test_hold_is_a_task_default():
    # D'Claw's observation holds a success flag: its demos go on after the first success.
    assert demos.GeneratorConfig("dclaw").hold_steps == demos.REGISTRY["dclaw_turn"].demo_hold_steps
    assert demos.GeneratorConfig("dclaw").hold_steps == 20
    assert demos.GeneratorConfig("qbchain").hold_steps == 0
    assert demos.GeneratorConfig("dclaw", hold_steps=0).hold_steps == 0
    assert demos.GeneratorConfig("dclaw").to_dict()["hold_steps"] == 20


def _synthetic_dclaw_file(path, generator: dict, version: int | None):
    rng = np.random.default_rng(0)
    # Within D'Claw's bounds (the registered task facts, which writing checks).
    episodes = [
        atdata.Episode(obs=rng.uniform(0, 0.4, (5, 27)), actions=rng.uniform(0, 0.4, (5, 9)),
                       deviation=np.zeros(5, bool), success=True, operator=op)
        for op in ("expert", "expert", "amateur")
    ]
    meta = {"task": "dclaw_turn", "generator": generator}
    if version is not None:
        meta["demo_version"] = version
    atdata.write(path, episodes, meta, n_valid_expert=1)


def test_old_cut_at_success_files_are_refused_or_regenerated(tmp_path, monkeypatch, caplog):
    config = demos.GeneratorConfig("dclaw", n_expert=2, n_amateur=1, n_valid=1)
    path = tmp_path / "old.hdf5"
    # A version-1 file (no demo_version) of the same settings, as the old generator wrote them.
    _synthetic_dclaw_file(path, {**config.to_dict(), "hold_steps": 0}, None)
    with pytest.raises(atdata.DatasetError, match="version 1 .D'Claw demos cut at the first "
                       "success.*python -m envs.demos --task dclaw"):
        demos.check_current(atdata.read(path), path)
    written = []

    def regenerate(p, cfg, **_):  # stands in for the MJX generation: the file it would write
        written.append(cfg)
        _synthetic_dclaw_file(p, json.loads(json.dumps(cfg.to_dict())), demos.DEMO_VERSION)

    monkeypatch.setattr(demos, "write_dataset", regenerate)
    ds = demos.load_or_generate(path, config)
    assert written == [config] and ds.metadata["demo_version"] == demos.DEMO_VERSION
    err = caplog.messages  # a warning of the "envs" logger
    assert len(err) == 1 and "regenerating" in err[0] and "version 1" in err[0]
    assert demos.check_current(ds) is ds
    # A current file of the same config is served as it is.
    assert demos.load_or_generate(path, config).metadata == ds.metadata and len(written) == 1


# --- the real tasks ---------------------------------------------------------------------------


def _joint_metrics(episodes, da):
    """Per-episode time to success, joint-space path length and mean |jerk| of the actions.

    Both tasks' observations start with the actuated joint angles (qbchain q(4), D'Claw q(9)).
    """
    t = np.array([e.num_samples for e in episodes])
    path = np.array([np.abs(np.diff(e.obs[:, :da], axis=0)).sum() for e in episodes])
    jerk = np.array(
        [
            np.abs(np.diff(e.actions, n=3, axis=0)).mean() if e.num_samples > 3 else 0.0
            for e in episodes
        ]
    )
    return t, path, jerk


@pytest.fixture(scope="module")
def qbchain():
    gen = demos.Generator("qbchain")
    config = _config(n_expert=6, n_amateur=6, n_valid=2, seed=0)
    episodes, summary = gen.generate(config)
    return gen, config, episodes, summary


@pytest.mark.slow
def test_qbchain_expert_and_amateur(qbchain):
    gen, config, episodes, summary = qbchain
    expert = [e for e in episodes if e.operator == "expert"]
    amateur = [e for e in episodes if e.operator == "amateur"]
    assert len(expert) == 6 and len(amateur) == 6
    assert all(e.success for e in episodes)
    assert summary.success_rate["expert"] >= 0.8
    assert summary.success_rate["amateur"] >= 0.4
    lo, hi = gen.env.mj_model.actuator_ctrlrange.T
    for e in episodes:
        assert e.num_samples <= gen.budget
        assert (e.actions >= lo - 1e-6).all() and (e.actions <= hi + 1e-6).all()
        assert e.obs.shape[1] == 12 and e.actions.shape[1] == 4
    assert not any(e.deviation.any() for e in expert)
    assert np.mean([e.deviation.mean() for e in amateur]) > 0.05
    # Amateur demos are measurably worse, yet succeed.
    te, pe, je = _joint_metrics(expert, 4)
    ta, pa, ja = _joint_metrics(amateur, 4)
    assert ta.mean() > te.mean()
    assert ja.mean() > 1.2 * je.mean()
    assert pa.mean() > pe.mean()
    n_train = sum(e.num_samples for e in expert[:4])
    n_am = sum(e.num_samples for e in amateur)
    assert summary.alpha == pytest.approx(n_am / (n_train + n_am))


@pytest.mark.slow
def test_qbchain_same_seed_same_bytes(qbchain, tmp_path):
    gen, config, _, _ = qbchain
    paths = [tmp_path / f"{i}.hdf5" for i in range(3)]
    demos.write_dataset(paths[0], config, generator=gen)
    demos.write_dataset(paths[1], config, generator=gen)
    demos.write_dataset(
        paths[2], _config(n_expert=6, n_amateur=6, n_valid=2, seed=1), generator=gen
    )
    digest = [hashlib.sha256(p.read_bytes()).hexdigest() for p in paths]
    assert digest[0] == digest[1] != digest[2]
    ds = atdata.read(paths[0], task="qbchain_pick_drop")
    assert ds.metadata["generator"]["seed"] == 0 and ds.metadata["budget"] == gen.budget
    # The file carries the task's facts, and robomimic's env description names a Brax env.
    from envs import tasks

    assert {k: ds.metadata[k] for k in atdata.FACT_KEYS} == tasks.get("qbchain").facts()
    with h5py.File(paths[0], "r") as f:
        assert json.loads(f["data"].attrs["env_args"]) == {
            "env_name": "qbchain_pick_drop", "type": demos.ENV_TYPE, "env_kwargs": {}}
        assert sorted(f["data/demo_0/obs"]) == ["actuator_force", "joint_pos", "joint_vel"]
    m = atdata.mix(ds, 4, 6)
    assert m.obs.shape[1] == 12 and m.val_obs.shape[0] > 0 and 0 < m.alpha < 1


@pytest.mark.slow
def test_compact_file_keeps_the_pairs_and_drops_the_rest(qbchain, tmp_path):
    gen, config, _, _ = qbchain
    full, compact = tmp_path / "full.hdf5", tmp_path / "compact.hdf5"
    demos.write_dataset(full, config, generator=gen)
    demos.write_dataset(compact, config, generator=gen, compact=True)
    a, b = atdata.read(full), atdata.read(compact)
    assert all(e.states is None and e.next_obs is None and e.rewards is None for e in b.episodes)
    assert a.metadata == b.metadata and a.masks == b.masks
    assert atdata.mix(a, 4, 6).digest == atdata.mix(b, 4, 6).digest
    assert compact.stat().st_size < 0.6 * full.stat().st_size  # 12 tiny episodes: 0.50


@pytest.mark.slow
def test_load_or_generate_caches(qbchain, tmp_path):
    gen, config, _, _ = qbchain
    path = tmp_path / "cache.hdf5"
    first = demos.load_or_generate(path, config, generator=gen)
    stamp = path.stat().st_mtime_ns
    again = demos.load_or_generate(path, config, generator=gen)
    assert path.stat().st_mtime_ns == stamp and len(again.episodes) == len(first.episodes)
    other = _config(n_expert=6, n_amateur=6, n_valid=2, seed=5)
    demos.load_or_generate(path, other, generator=gen)
    assert atdata.read(path).metadata["seed"] == 5


@pytest.mark.slow
def test_cli_end_to_end(qbchain, tmp_path, monkeypatch, capsys):
    gen, *_ = qbchain
    # The CLI's own code path, with the module's already-compiled generator for this task.
    monkeypatch.setattr(demos, "Generator", lambda task, env_config=None: gen)
    out = tmp_path / "cli.hdf5"
    argv = ["--task", "qbchain", "--out", str(out), "--expert", "3", "--amateur", "2"]
    rc = demos.main([*argv, "--valid", "1", "--seed", "2", "--batch-size", str(BATCH)])
    assert rc == 0
    line = capsys.readouterr().out.strip().splitlines()[-1]
    assert line.startswith("qbchain_pick_drop: 3 expert (2 train, 1 valid) + 2 amateur episodes")
    assert "alpha=" in line and "discarded" in line
    ds = atdata.read(out, task="qbchain_pick_drop")
    assert len(ds.split("amateur")) == 2 and len(ds.split("valid_expert")) == 1


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--task", "cartpole"], "invalid choice: 'cartpole'"),
        (["--task", "qbchain", "--skill", "1.5"], "skill must be in [0, 1]"),
        (["--task", "qbchain", "--expert", "-2"], "n_expert must be a non-negative integer"),
        (["--task", "qbchain", "--seed", "x"], "invalid int value: 'x'"),
    ],
)
def test_cli_bad_flags(tmp_path, capsys, args, message):
    out = tmp_path / "never.hdf5"
    with pytest.raises(SystemExit) as exc:
        demos.main([*args, "--out", str(out)])
    assert exc.value.code == 2
    assert message in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


@pytest.mark.slow
def test_cli_bad_out_folder_subprocess(tmp_path):
    missing = tmp_path / "no" / "such" / "x.hdf5"
    cmd = [sys.executable, "-m", "envs.demos", "--task", "dclaw", "--out", str(missing)]
    root = Path(__file__).resolve().parents[1]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=root)
    assert proc.returncode == 2
    assert "does not exist" in proc.stderr.strip().splitlines()[-1]
    assert not (tmp_path / "no").exists()


@pytest.mark.slow
def test_dclaw_expert_and_amateur():
    gen = demos.Generator("dclaw")
    config = demos.GeneratorConfig(
        "dclaw", n_expert=4, n_amateur=4, n_valid=1, seed=0, batch_size=BATCH
    )
    episodes, summary = gen.generate(config)
    expert = [e for e in episodes if e.operator == "expert"]
    amateur = [e for e in episodes if e.operator == "amateur"]
    assert summary.success_rate["expert"] >= 0.75 and summary.success_rate["amateur"] >= 0.5
    assert all(e.obs.shape[1] == 27 and e.actions.shape[1] == 9 for e in episodes)
    te, pe, je = _joint_metrics(expert, 9)
    ta, pa, ja = _joint_metrics(amateur, 9)
    assert ta.mean() > te.mean() and ja.mean() > 1.2 * je.mean() and pa.mean() > pe.mean()
    assert np.mean([e.deviation.mean() for e in amateur]) > 0.05
    # The demos go on for the hold after the first success, so training pairs carry the
    # observation's success flag (index 25); the expert keeps the valve in tolerance throughout.
    hold = config.hold_steps
    for e in episodes:
        flag = e.obs[:, 25]
        first = int(np.argmax(flag))
        assert flag.any() and e.num_samples == min(first + hold, gen.budget)
    assert all(e.obs[:, 25].sum() == hold for e in expert if e.num_samples < gen.budget)


# --- the task registry ---------------------------------------------------------------------------


def test_task_registry_is_the_one_table():
    import envs
    from envs import tasks
    from envs.mjx_env import MjxTaskEnv

    assert set(tasks.REGISTRY) == {"qbchain_pick_drop", "dclaw_turn"}
    assert dict(envs.ALIASES) == {"qbchain": "qbchain_pick_drop", "dclaw": "dclaw_turn"}
    sizes = {n: (s.n_train_expert, s.n_valid_expert, s.n_amateur, s.obs_noise, s.episode_budget)
             for n, s in tasks.REGISTRY.items()}
    assert sizes == {"qbchain_pick_drop": (36, 20, 34, 0.03, 40),
                     "dclaw_turn": (10, 10, 14, 0.0, 200)}
    for name, spec in tasks.REGISTRY.items():
        assert tasks.get(spec.short_name) is spec and envs.get_task(name) is spec
        cls = envs.task_class(spec.short_name)
        assert issubclass(cls, MjxTaskEnv) and cls.task_name == name
        # The budget is the env config's default episode length, and the config the env's.
        assert spec.default_env_config().episode_length == spec.episode_budget
        assert isinstance(spec.default_env_config(), spec.config_class)
        assert spec.expert_class.__name__.endswith("Expert")
        with pytest.raises(ValueError, match="unknown .* config keys"):
            spec.make_config(no_such_key=1)
    qb = tasks.get("qbchain").calibrated_config()
    assert (qb.cube_radius_range, qb.cube_angle_range, qb.cube_yaw_range) == (
        (0.215, 0.215), (0.0, 0.0), 0.0)
    assert tasks.get("dclaw").calibrated_config() == tasks.get("dclaw").default_env_config()
    with pytest.raises(ValueError, match="unknown task 'cartpole'; known tasks"):
        tasks.get("cartpole")
    with pytest.raises(TypeError):
        tasks.get("dclaw").calibrated_env_config["x"] = 1  # read-only
    # The dataset checks know each task, by both names, from the registry (atmom names none).
    for name, spec in tasks.REGISTRY.items():
        facts = {"task": name, **spec.facts()}
        assert atdata.TASK_FACTS[name] == atdata.TASK_FACTS[spec.short_name] == facts
        assert facts["obs_dim"] == sum(w for _, w in spec.obs_keys)
    assert atdata.TASK_FACTS["qbchain"]["action_high"] == [2.876, 2.876, 2.876, 0.6]
    assert atdata.TASK_FACTS["qbchain"]["obs_high"] == [None] * 8 + [4.0, 4.0, 4.0, 1.0]
    assert atdata.TASK_FACTS["dclaw"]["obs_low"][18:] == [
        None, -1.0, -1.0, None, -1.0, -1.0, None, 0.0, -np.pi]


def test_mjx_task_env_contract():
    import mujoco

    from envs.mjx_env import MjxTaskEnv
    from envs.qbchain import XML_PATH, make_config

    class Nameless(MjxTaskEnv):
        reset = step = observation_size = action_size = None

    model = mujoco.MjModel.from_xml_path(str(XML_PATH))
    with pytest.raises(TypeError, match="must set the class attribute task_name"):
        Nameless(make_config(), model)

    class Named(Nameless):
        task_name = "qbchain_pick_drop"

    with pytest.raises(TypeError, match="config lacks 'impl'"):
        Named(object(), model)
    with pytest.raises(TypeError, match="mj_model must be a mujoco.MjModel"):
        Named(make_config(), "qbchain.xml")
    env = Named(make_config(), model)
    lo, hi = env.ctrl_range
    np.testing.assert_array_equal(np.stack([lo, hi], 1),
                                  model.actuator_ctrlrange.astype(np.float32))
    assert env.success_rule == "ever" and env.episode_length == 40


# --- the observation audit -----------------------------------------------------------------------


def test_obs_audit_flags_a_feature_constant_in_training():
    from envs import obs_audit

    rng = np.random.default_rng(0)
    train = np.stack([rng.normal(size=200), np.zeros(200), rng.uniform(0, 1, 200)], 1)
    # Feature 1 (the trap: constant in training) moves at test time; feature 2 drifts beyond
    # its training range; feature 0 stays within.
    evaluation = np.stack([np.clip(rng.normal(size=100), -1, 1), (rng.uniform(size=100) > 0.5),
                           rng.uniform(0.5, 1.5, 100)], 1)
    rows = obs_audit.compare(train, evaluation, ["a", "flag", "b"])
    assert [r.verdict for r in rows] == ["ok", "TRAP", "shift"]
    assert rows[1].train_std == 0 and rows[1].outside > 0.3
    assert 0.3 < rows[2].outside < 0.7
    # Float32 round-off of a constant feature is no spread, and a constant everywhere no trap.
    same = np.full((10, 1), np.float32(np.pi))
    assert obs_audit.compare(same, same + 1e-7, ["c"])[0].verdict == "ok"
    text = obs_audit.table(rows)
    assert text.count("\n") == 4 and "| 1 | flag |" in text and "TRAP" in text
    with pytest.raises(ValueError, match="names for 3"):
        obs_audit.compare(train, evaluation, ["a"])
    assert [len(v) for v in obs_audit.FEATURES.values()] == [12, 27]
