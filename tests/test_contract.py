"""The contract every algorithm meets (sb3-contrib style): one parametrized test per promise.

The rows are read from the ``--algo`` registry (:data:`sb3_latent.zoo.registry.ALGOS`) by
``tests.conftest.contract_rows``: one per entry, one per PLAS variant (``Algo.contract_settings``),
plus SB3's SAC and DDPG trained offline as they are. Each model is built by its registry entry (``Algo.build``, as ``sb3-latent train``
builds it) with the entry's small hyperparameters (``Algo.small``), on ``env``, a
:class:`StepCounter` around ``data.make_env()``, and trained with ``train_offline`` for ``STEPS``
gradient steps on a small dataset. Every algorithm then:

1. learns: every trainable parameter of its actor (and critic and value net, where it trains
   them) changed, the frozen ones (PLAS's CVAE decoder) did not, and ``num_timesteps`` counts
   the gradient steps;
2. never steps the env while training offline (SB3 may reset it);
3. reproduces a seeded run exactly (parameters and predictions); another seed gives other
   parameters.

``PREDICTORS`` adds the loaded PLAS agent (``load_plas_agent`` of ``LatentActionWrapper.save_agent``),
which maps raw observations to raw env actions and does not learn. Every predictor:

4. predicts one action for one observation and one per row for a batch or a vectorised env;
5. predicts deterministically with ``deterministic=True``;
6. saves and loads to the same parameters (every tensor) and the same predictions;
7. acts inside its action space (the latent box for a PLAS model, the raw env's otherwise) for
   every observation of the dataset;
8. trains on a dataset of Dict observations and acts on the env's own Dict observations
   (flattened by ``data.make_env()`` for a model, as they come for the loaded agent).

And every algorithm

9. resumes from the checkpoint of a Ctrl-C to the same parameters, optimizer states and learning rate
   as an uninterrupted run (learning-rate schedules go on from the checkpoint's step).

A new algorithm gets all of them from its registry entry.
"""

from __future__ import annotations

import dataclasses
import random
from collections.abc import Callable
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.vec_env import DummyVecEnv

import sb3_latent.data as sd
from sb3_latent import latest_checkpoint, resume_offline, train_offline
from sb3_latent.data import OfflineData
from sb3_latent.plas import PLASAgent, load_plas_agent, save_plas_agent
from tests.conftest import Built, StepCounter, build_row, contract_rows, learners

STEPS = 16
SEED = 0
ALGORITHMS = contract_rows()
AGENT = "plas_agent"  # the loaded artifact of the plas_stock run
PREDICTORS = [*ALGORITHMS, AGENT]


# -- training ---------------------------------------------------------------------------------------
@dataclasses.dataclass
class Run:
    built: Built
    counter: StepCounter
    before: dict[str, th.Tensor]  # policy parameters before training

    @property
    def model(self):
        return self.built.model


def _state(model) -> dict[str, th.Tensor]:
    return {k: v.detach().clone() for k, v in model.policy.state_dict().items()}


def _train(name: str, data: OfflineData, seed: int, folder: Path) -> Run:
    counter = StepCounter(data.make_env())
    built = build_row(name, data, counter, seed, folder)
    before = _state(built.model)
    train_offline(built.model, built.buffer, STEPS, progress_bar=False)
    return Run(built, counter, before)


def _assert_same_tensors(a: dict[str, th.Tensor], b: dict[str, th.Tensor]) -> None:
    assert a.keys() == b.keys()
    differ = [k for k in a if not th.equal(a[k], b[k])]
    assert not differ, f"tensors differ: {differ}"


@pytest.fixture(scope="module")
def pendulum(pendulum_id) -> OfflineData:
    return sd.load(pendulum_id)


@pytest.fixture(scope="module")
def dict_data(dict_id) -> OfflineData:
    data = sd.load(dict_id)
    assert isinstance(data.raw_observation_space, spaces.Dict)
    return data


@pytest.fixture(scope="module")
def workdir(tmp_path_factory) -> Path:
    """Run folders of the module's builds, and the CVAE cache the PLAS rows share (one CVAE per dataset)."""
    return tmp_path_factory.mktemp("contract")


@pytest.fixture(scope="module")
def runs(workdir) -> Callable[[str, OfflineData], Run]:
    """The seed-0 run of an algorithm on a dataset, trained once for the module."""
    cache: dict[tuple[str, str], Run] = {}

    def get(name: str, data: OfflineData) -> Run:
        key = (name, data.dataset_id)
        if key not in cache:
            cache[key] = _train(name, data, SEED, workdir)
        return cache[key]

    return get


# -- predictors: the trained models and the loaded agent -------------------------------------------------
@dataclasses.dataclass
class Predictor:
    """What acts: ``predict``, the space its actions lie in, its parameters, its save/load round trip."""

    predictor: Any
    action_space: spaces.Box
    takes_raw_observations: bool  # the env's own (Dict) observations rather than the dataset's flat ones
    params: Callable[[], dict[str, th.Tensor]]
    reload: Callable[[Path], Predictor]

    def predict(self, obs):
        return self.predictor.predict(obs, deterministic=True)[0]


def _model_predictor(model, action_space: spaces.Box) -> Predictor:
    def reload(path: Path) -> Predictor:
        model.save(path / "model.zip")
        loaded = type(model).load(path / "model.zip", device="cpu")
        assert loaded.num_timesteps == model.num_timesteps
        return _model_predictor(loaded, action_space)

    return Predictor(model, action_space, False, lambda: _state(model), reload)


def _agent_predictor(agent: PLASAgent) -> Predictor:
    def params() -> dict[str, th.Tensor]:
        return {
            **{f"model.{k}": v for k, v in _state(agent.model).items()},
            **{f"decoder.{k}": v for k, v in agent.decoder.state_dict().items()},
        }

    def reload(path: Path) -> Predictor:
        save_plas_agent(path / "agent", agent.model, agent.decoder.cvae, agent.action_space, agent.observation_space)
        return _agent_predictor(load_plas_agent(path / "agent"))

    return Predictor(agent, agent.action_space, True, params, reload)


@pytest.fixture(scope="module")
def predictors(runs, tmp_path_factory) -> Callable[[str, OfflineData], Predictor]:
    def get(name: str, data: OfflineData) -> Predictor:
        if name != AGENT:
            run = runs(name, data)
            return _model_predictor(run.model, run.model.action_space)
        run = runs("plas_stock", data)
        folder = tmp_path_factory.mktemp("agent")
        run.built.env.save_agent(folder, run.model)
        return _agent_predictor(load_plas_agent(folder))

    return get


# -- 1-3: learning ----------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", ALGORITHMS)
def test_learns_and_counts_gradient_steps(name, runs, pendulum):
    run = runs(name, pendulum)
    assert run.model.num_timesteps == STEPS
    after = _state(run.model)
    for module in learners(run.model):
        params = [k for k, p in getattr(run.model.policy, module).named_parameters() if p.requires_grad]
        assert params, f"policy.{module} has no trainable parameters"
        unchanged = [k for k in params if th.equal(after[f"{module}.{k}"], run.before[f"{module}.{k}"])]
        assert not unchanged, f"training left policy.{module} parameters unchanged: {unchanged}"
    frozen = [k for k, p in run.model.policy.named_parameters() if not p.requires_grad]
    if getattr(run.model.policy, "latent_decoder", None) is not None:
        assert any(k.startswith("latent_decoder.") for k in frozen), "PLAS's decoder is not frozen"
    _assert_same_tensors({k: after[k] for k in frozen}, {k: run.before[k] for k in frozen})


@pytest.mark.parametrize("name", ALGORITHMS)
def test_offline_training_never_steps_the_env(name, runs, pendulum):
    run = runs(name, pendulum)
    env, chain = run.model.get_env().envs[0], []
    while isinstance(env, gym.Wrapper):
        chain.append(env)
        env = env.env
    assert any(e is run.counter for e in chain), "the model does not act in the counted env"
    assert run.counter.steps == 0


@pytest.mark.parametrize("name", ALGORITHMS)
def test_seeded_runs_reproduce(name, runs, workdir, pendulum):
    run = runs(name, pendulum)
    again = _train(name, pendulum, SEED, workdir)
    _assert_same_tensors(_state(again.model), _state(run.model))
    obs = pendulum.observations[:32]
    np.testing.assert_array_equal(
        again.model.predict(obs, deterministic=True)[0], run.model.predict(obs, deterministic=True)[0]
    )
    other = _train(name, pendulum, SEED + 1, workdir)
    after = _state(run.model)
    assert any(not th.equal(v, after[k]) for k, v in _state(other.model).items()), "the seed changes nothing"


# -- 4-8: acting ------------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", PREDICTORS)
def test_predict_shapes_single_and_vectorised(name, predictors, pendulum):
    p = predictors(name, pendulum)
    shape = p.action_space.shape
    assert p.predict(pendulum.observations[0]).shape == shape
    assert p.predict(pendulum.observations[:5]).shape == (5, *shape)
    venv = DummyVecEnv([pendulum.make_env, pendulum.make_env])
    assert p.predict(venv.reset()).shape == (2, *shape)


@pytest.mark.parametrize("name", PREDICTORS)
def test_deterministic_predict_is_deterministic(name, predictors, pendulum):
    p = predictors(name, pendulum)
    obs = pendulum.observations[:32]
    np.testing.assert_array_equal(p.predict(obs), p.predict(obs))


@pytest.mark.parametrize("name", PREDICTORS)
def test_save_load_gives_identical_parameters_and_predictions(name, predictors, pendulum, tmp_path):
    p = predictors(name, pendulum)
    loaded = p.reload(tmp_path)
    assert type(loaded.predictor) is type(p.predictor)
    _assert_same_tensors(loaded.params(), p.params())
    obs = pendulum.observations[:32]
    np.testing.assert_array_equal(loaded.predict(obs), p.predict(obs))


def _assert_in_space(actions: np.ndarray, space: spaces.Box) -> None:
    assert actions.shape[1:] == space.shape
    outside = [i for i, a in enumerate(actions) if not space.contains(a)]
    assert not outside, f"{len(outside)} of {len(actions)} actions outside {space}, e.g. {actions[outside[0]]}"


@pytest.mark.parametrize("name", PREDICTORS)
def test_actions_lie_in_the_action_space(name, predictors, runs, pendulum):
    p = predictors(name, pendulum)
    expected = pendulum.action_space if name == AGENT else runs(name, pendulum).built.env.action_space
    assert p.action_space == expected
    _assert_in_space(p.predict(pendulum.observations), expected)


@pytest.mark.parametrize("name", PREDICTORS)
def test_dict_observations(name, predictors, runs, dict_data):
    p = predictors(name, dict_data)
    trained = runs("plas_stock" if name == AGENT else name, dict_data).model
    assert trained.num_timesteps == STEPS
    assert trained.observation_space.shape == dict_data.observations.shape[1:]

    raw_env = gym.make(dict_data.eval_env_spec or dict_data.env_spec)
    flat_env = dict_data.make_env()
    assert isinstance(raw_env.observation_space, spaces.Dict)
    actions = []
    for seed in range(4):
        raw_obs, _ = raw_env.reset(seed=seed)
        flat_obs, _ = flat_env.reset(seed=seed)
        np.testing.assert_array_equal(flat_obs, spaces.flatten(raw_env.observation_space, raw_obs))
        actions.append(p.predict(raw_obs if p.takes_raw_observations else flat_obs))
    _assert_in_space(np.stack(actions), p.action_space)


@pytest.mark.parametrize("dataset", ["pendulum", "dict_data"])
def test_plas_agent_acts_as_the_trained_model(dataset, predictors, runs, request):
    """The loaded agent holds the trained model's parameters and sends the env what its latent wrapper would."""
    data = request.getfixturevalue(dataset)
    run, agent = runs("plas_stock", data), predictors(AGENT, data)
    _assert_same_tensors(_state(agent.predictor.model), _state(run.model))
    wrapper = run.built.env
    raw_env = gym.make(data.eval_env_spec or data.env_spec)
    for seed in range(4):
        obs, _ = wrapper.reset(seed=seed)
        raw_obs, _ = raw_env.reset(seed=seed)
        latent, _ = run.model.predict(obs, deterministic=True)
        np.testing.assert_allclose(agent.predict(raw_obs), wrapper.decode(latent), atol=1e-6)


# -- 9: resuming ------------------------------------------------------------------------------------------
class _AtStep(BaseCallback):
    """At gradient step ``step``: keeps the global RNG states (torch, numpy, random), then Ctrl-C if ``interrupt``."""

    def __init__(self, step: int, interrupt: bool = False):
        super().__init__()
        self.step, self.interrupt, self.rng = step, interrupt, None

    def _on_step(self) -> bool:
        if self.num_timesteps == self.step:
            self.rng = (th.get_rng_state(), np.random.get_state(), random.getstate())
            if self.interrupt:
                raise KeyboardInterrupt
        return True


class _SetRng(BaseCallback):
    """Sets the global RNG states at the start of training (after ``load``, which reseeds them with the model's seed)."""

    def __init__(self, rng):
        super().__init__()
        self.rng = rng

    def _on_training_start(self) -> None:
        torch_state, np_state, py_state = self.rng
        th.set_rng_state(torch_state)
        np.random.set_state(np_state)
        random.setstate(py_state)

    def _on_step(self) -> bool:
        return True


@pytest.mark.parametrize("name", ALGORITHMS)
def test_a_run_interrupted_and_resumed_ends_where_an_uninterrupted_one_does(name, pendulum, workdir):
    """Ctrl-C at step STEPS // 2 (its checkpoint), ``resume_offline`` to STEPS: every tensor of the policy and
    the optimizers' states as in one run of STEPS steps, and the learning rate where that run's schedule is.

    The rows with a constant learning rate get a linear one (``lin_``), so a schedule that restarted on
    resume (from the full rate) would show. SB3 checkpoints hold no RNG state (neither torch's, numpy's
    nor Python's; ``load`` reseeds them with the model's seed), so a resumed run draws other minibatches
    and noise than the uninterrupted one: the test hands the resumed run the RNG states the uninterrupted
    run had at the checkpoint's step, and then asks for exact equality; everything else the run needs
    must come from the checkpoint.
    """
    half = STEPS // 2
    overrides = {}
    probe = build_row(name, pendulum, pendulum.make_env(), SEED, workdir).model
    if probe.lr_schedule(1.0) == probe.lr_schedule(0.0):
        overrides["learning_rate"] = "lin_1e-3"

    def build() -> Built:
        return build_row(name, pendulum, pendulum.make_env(), SEED, workdir, overrides=overrides)

    # the uninterrupted run, with the same checkpoints (so train() gets the same chunks of gradient steps)
    straight, at_half = build(), _AtStep(half)
    train_offline(straight.model, straight.buffer, STEPS, callback=at_half, checkpoint_dir=workdir / f"{name}-straight",
                  checkpoint_freq=half, progress_bar=False)  # fmt: skip
    # the interrupted run: Ctrl-C at step `half`, after its checkpoint
    folder = workdir / f"{name}-interrupted"
    stopped = build()
    with pytest.raises(KeyboardInterrupt):
        train_offline(stopped.model, stopped.buffer, STEPS, callback=_AtStep(half, interrupt=True),
                      checkpoint_dir=folder, checkpoint_freq=half, progress_bar=False)  # fmt: skip
    assert latest_checkpoint(folder).name == f"rl_model_{half}_steps.zip"
    resumed = resume_offline(type(stopped.model), folder, stopped.env, stopped.buffer, STEPS, checkpoint_freq=half,
                             callback=_SetRng(at_half.rng), progress_bar=False, load_kwargs={"device": "cpu"})  # fmt: skip

    assert resumed.num_timesteps == straight.model.num_timesteps == STEPS
    assert resumed._n_updates == straight.model._n_updates
    _assert_same_tensors(_state(resumed), _state(straight.model))
    ours, theirs = _optimizers(resumed), _optimizers(straight.model)
    assert ours.keys() == theirs.keys() and ours
    for key, optimizer in ours.items():
        _assert_same_tensors(_optimizer_state(optimizer), _optimizer_state(theirs[key]))
    first = _optimizer_state(next(iter(_optimizers(build().model).values())))["lr0"]
    assert _optimizer_state(next(iter(ours.values())))["lr0"] < first  # the schedule went on, not from its start


def _optimizers(model) -> dict[str, th.optim.Optimizer]:
    """Every optimizer of the policy, by the name of the module holding it."""
    return {
        name: module.optimizer
        for name, module in model.policy.named_modules()
        if isinstance(getattr(module, "optimizer", None), th.optim.Optimizer)
    }


def _optimizer_state(optimizer) -> dict[str, th.Tensor]:
    state = optimizer.state_dict()
    tensors = {f"{i}.{k}": v for i, s in state["state"].items() for k, v in s.items() if isinstance(v, th.Tensor)}
    tensors.update({f"lr{g}": th.tensor(group["lr"]) for g, group in enumerate(state["param_groups"])})
    return tensors
