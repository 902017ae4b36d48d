"""A third task, registered from outside the project's code: a 1-DoF slider on MJX, its config and
scripted expert defined here, one ``envs.tasks.register`` call, and nothing of ``atmom`` or
``experiments`` changed but an experiment spec. It goes from demos to a dataset file, through
``atmom.bc.data`` and a Minari export, to an experiment config and (slow) a tiny experiment."""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from brax.envs.base import State
from mujoco import mjx

from atmom.bc import data as atdata
from envs import demos, tasks
from envs.mjx_env import MjxTaskEnv, nonfinite

# A cart on a rail, moved by a position servo (no contacts: a quick compile).
XML = """
<mujoco model="toy_slider">
  <option timestep="0.01"/>
  <worldbody>
    <body name="cart">
      <joint name="slide" type="slide" axis="1 0 0" range="-1 1" damping="2"/>
      <geom type="box" size="0.05 0.05 0.05" mass="0.1" contype="0" conaffinity="0"/>
    </body>
  </worldbody>
  <actuator>
    <position joint="slide" kp="20" ctrlrange="-0.8 0.8"/>
  </actuator>
</mujoco>
"""


@dataclasses.dataclass(frozen=True)
class ToyConfig:
    episode_length: int = 20
    n_substeps: int = 5
    target: float = 0.5
    impl: str = "jax"
    naconmax: int | None = None
    njmax: int | None = None


def make_config(**kwargs) -> ToyConfig:
    return ToyConfig(**kwargs)


class ToySlider(MjxTaskEnv):
    """Bring the cart to ``target``; observation: position, velocity, the success flag."""

    task_name = "toy_slider"

    def __init__(self, **config):
        super().__init__(make_config(**config), mujoco.MjModel.from_xml_string(XML))

    @classmethod
    def bounds(cls):
        ctrl = mujoco.MjModel.from_xml_string(XML).actuator_ctrlrange.copy()
        return ctrl, np.array([(-np.inf, np.inf), (-np.inf, np.inf), (0.0, 1.0)])

    @property
    def observation_size(self) -> int:
        return 3

    @property
    def action_size(self) -> int:
        return 1

    def reset(self, rng):
        x0 = jax.random.uniform(rng, (1,), minval=-0.3, maxval=0.0)
        data = mjx.forward(self._mjx_model, self._make_data().replace(qpos=x0, ctrl=x0))
        zero = jnp.zeros((), jnp.float32)
        return State(pipeline_state=data, obs=self._obs(data), reward=zero, done=zero,
                     metrics=self._metrics(data), info={"step": jnp.zeros((), jnp.int32)})

    def step(self, state, action):
        ctrl = jnp.clip(jnp.asarray(action, jnp.float32), self._ctrl_lo, self._ctrl_hi)
        data = jax.lax.fori_loop(0, self._config.n_substeps,
                                 lambda _, d: mjx.step(self._mjx_model, d),
                                 state.pipeline_state.replace(ctrl=ctrl))
        step = state.info["step"] + 1
        metrics = self._metrics(data)
        done = (step >= self._config.episode_length).astype(jnp.float32)
        return state.replace(pipeline_state=data, obs=self._obs(data), reward=metrics["success"],
                             done=jnp.maximum(done, state.done), metrics=metrics,
                             info={"step": step})

    def _success(self, data):
        near = jnp.abs(data.qpos[0] - self._config.target) < 0.05
        return (near & (jnp.abs(data.qvel[0]) < 0.5)).astype(jnp.float32)

    def _obs(self, data):
        return jnp.stack([data.qpos[0], data.qvel[0], self._success(data)]).astype(jnp.float32)

    def _metrics(self, data):
        return {"success": self._success(data), "nonfinite": nonfinite(data)}


class ToyExpertState(NamedTuple):
    phase: jax.Array
    miss_grasp: jax.Array


class ToyExpert:
    """Commands the target (the operator protocol of envs/operators)."""

    def __init__(self, env):
        self.env = env

    def init(self, rng, env_state):
        return ToyExpertState(jnp.int32(0), jnp.bool_(False))

    def act(self, op_state, env_state, rng):
        return jnp.full(1, self.env.config.target, jnp.float32), op_state, jnp.bool_(False)


SPEC = tasks.TaskSpec(
    name="toy_slider", short_name="toy", env_path=f"{__name__}:ToySlider",
    config_path=f"{__name__}:ToyConfig", expert_path=f"{__name__}:ToyExpert",
    obs_keys=(("pos", 1), ("vel", 1), ("at_target", 1)), calibrated_env_config={},
    n_train_expert=3, n_valid_expert=1, n_amateur=2, obs_noise=0.0, episode_budget=20,
    success_rule="ever", demo_hold_steps=0)


@pytest.fixture(scope="module")
def toy():
    tasks.register(SPEC)
    yield SPEC
    tasks.unregister("toy")


def _toy_spec():
    from experiments.config import Mix
    from experiments.specs import ExperimentSpec

    return ExperimentSpec("toy_mix", "toy slider, 2 expert + 2 amateur demos",
                          "The toy task's experiment.", "toy", (Mix(2, 2),), ("adam",),
                          paper_seeds=2, paper_runs=2, obs_noise=None)


def test_registering_a_task_reaches_every_layer(toy):
    import brax.envs

    import envs
    from experiments import training

    assert tasks.get("toy") is toy and envs.task_name("toy") == "toy_slider"
    assert isinstance(brax.envs.get_environment("toy_slider"), ToySlider)
    facts = atdata.TASK_FACTS["toy"]
    assert facts == {"task": "toy_slider", "obs_dim": 3, "action_dim": 1,
                     "obs_keys": [["pos", 1], ["vel", 1], ["at_target", 1]],
                     "action_low": [-0.8], "action_high": [0.8],
                     "obs_low": [None, None, 0.0], "obs_high": [None, None, 1.0]}
    # atmom.bc.data checks arrays and files of the task against its facts, in one place.
    rng = np.random.default_rng(0)
    with pytest.raises(atdata.DatasetError, match="dims 3/2, task toy_slider has 3/1"):
        atdata.from_arrays(rng.uniform(0, 1, (4, 3)), rng.uniform(0, 1, (4, 2)), [4], task="toy")
    ds = atdata.from_arrays(rng.uniform(0, 1, (4, 3)), rng.uniform(0, 0.5, (4, 1)), [4],
                            task="toy")
    assert ds.task == "toy_slider" and ds.metadata["action_high"] == [0.8]
    with pytest.raises(ValueError, match="clashes with a registered name"):
        tasks.register(dataclasses.replace(SPEC, name="toy_other"))
    # The experiments take it by its short name: sizes, eta and file names from the registry.
    cfg = _toy_spec().config("quick")
    assert (cfg.dataset.task, cfg.dataset.n_expert, cfg.dataset.n_amateur) == ("toy_slider", 4, 2)
    assert cfg.obs_noise == 0.0 and training.dataset_filename(cfg.dataset) == "toy_seed0.hdf5"
    assert training.main_mix_sizes("toy") == (3, 2, 0.0)


def test_the_experiments_name_tasks_only_by_the_registry():
    """What stays in experiments/ per task is a preset's or a study's choice, keyed by the
    registry's short names; every other table derives from the registry."""
    from experiments import config, dose, tiny
    from experiments.specs import SPECS

    for table in (config.DECISIVE_STEPS, dose.N_EXPERT, dose.N_AMATEUR_POOL, tiny.BUDGETS):
        assert set(table) <= set(tasks.ALIASES)
    assert set(tiny.DATASETS) == {"qbchain", "dclaw"}  # the tasks of the tiny experiments
    assert {s.task for s in SPECS.values()} <= set(tasks.ALIASES)
    for name in ("qbchain_dose", "dclaw_dose"):
        cfg = SPECS[name].config("quick")
        assert cfg.obs_noise == tasks.get(cfg.task).obs_noise


@pytest.mark.slow  # compiling the demo rollout: about 10 s on a 2-core CPU
def test_demos_to_file_to_bc_and_minari(toy, tmp_path, monkeypatch):
    path = tmp_path / "toy.hdf5"
    summary = demos.write_dataset(path, demos.GeneratorConfig("toy", batch_size=6))
    assert summary.success_rate["expert"] == 1.0
    ds = atdata.read(path, task="toy")
    assert {k: ds.metadata[k] for k in atdata.FACT_KEYS} == toy.facts()
    assert [e.operator for e in ds.episodes] == ["expert"] * 4 + ["amateur"] * 2
    mix = atdata.mix(ds, 3, 2)
    assert mix.obs.shape[1] == 3 and mix.actions.shape[1] == 1 and mix.val_obs.shape[0] > 0
    assert all(np.all(np.abs(e.actions) <= np.float32(0.8)) for e in ds.episodes)
    import h5py

    with h5py.File(path, "r") as f:
        assert sorted(f["data/demo_0/obs"]) == ["at_target", "pos", "vel"]
    minari = pytest.importorskip("minari")
    from atmom.bc import export

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    export.to_minari(path, "atmom/toy_slider/demos-v0", author="a", author_email="a@b",
                     code_permalink="c")
    loaded = minari.load_dataset("atmom/toy_slider/demos-v0")
    np.testing.assert_array_equal(loaded.action_space.low, np.float32([-0.8]))
    np.testing.assert_array_equal(loaded.action_space.high, np.float32([0.8]))
    np.testing.assert_array_equal(loaded.observation_space.high, [np.inf, np.inf, 1.0])
    assert loaded.total_episodes == 6


@pytest.mark.slow
def test_a_tiny_experiment_on_the_third_task(toy, tmp_path):
    spec = _toy_spec()
    cfg = spec.config("quick", seeds=2, runs=2, steps=20, batch_size=8, fixed_pairs=256,
                      out=str(tmp_path))
    payload = spec.run(cfg, progress=False)
    assert payload["config"]["task"] == "toy"
    (cond,) = payload["conditions"]
    assert cond["key"] == "2E+2A/adam"
    assert np.asarray(cond["success_per_run"]).shape == (2, 2)
    assert (tmp_path / "datasets" / "toy_seed0.hdf5").exists()
