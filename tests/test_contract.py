"""The contract every algorithm meets (sb3-contrib style): one parametrized test per promise.

``ALGORITHMS`` holds one builder per algorithm, ``(data, env, seed, cvae) -> (model, env, buffer)``
(the shape of :func:`sb3_latent.plas.make_plas`'s result). Each model is built on ``env``, a
:class:`StepCounter` around ``data.make_env()``, and trained with ``train_offline`` for ``STEPS``
gradient steps on a small dataset. Every algorithm then:

1. learns: every trainable parameter of its actor (and critic, where it has one) changed, the
   frozen parts (PLAS's CVAE decoder) did not, and ``num_timesteps`` counts the gradient steps;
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

A new algorithm gets all of them by adding one entry to ``ALGORITHMS``.
"""

from __future__ import annotations

import copy
import dataclasses
from collections.abc import Callable
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3 import DDPG, SAC, TD3
from stable_baselines3.common.vec_env import DummyVecEnv

import sb3_latent.data as sd
from sb3_latent import train_offline
from sb3_latent.bc import BC
from sb3_latent.data import OfflineData
from sb3_latent.dqs import DQS, DiffusionBC, DiffusionQL
from sb3_latent.iql import IQL
from sb3_latent.plas import PLASAgent, load_plas_agent, make_plas, save_plas_agent
from sb3_latent.plas.cvae_training import train_cvae
from sb3_latent.td3bc import TD3BC

SMALL = [32, 32]
BATCH = 32
STEPS = 16
SEED = 0


class StepCounter(gym.Wrapper):
    """Counts ``step`` calls: offline training makes none."""

    def __init__(self, env: gym.Env):
        super().__init__(env)
        self.steps = 0

    def step(self, action):
        self.steps += 1
        return super().step(action)


@dataclasses.dataclass
class Built:
    """A model ready to train: what ``make_plas`` returns, for every algorithm."""

    model: Any  # an SB3 OffPolicyAlgorithm
    env: gym.Env  # the env it acts in (PLAS: the latent wrapper)
    buffer: Any  # what train_offline trains it on


Builder = Callable[[OfflineData, gym.Env, int, Callable[[OfflineData], str]], Built]


def _sb3(cls: type) -> Builder:
    def build(data, env, seed, cvae):
        model = cls(
            "MlpPolicy",
            env,
            buffer_size=1,
            learning_starts=0,
            batch_size=BATCH,
            seed=seed,
            device="cpu",
            policy_kwargs=data.normalization_policy_kwargs(net_arch=SMALL),
        )
        return Built(model, env, data)

    return build


def _offline(cls: type, policy: str = "MlpPolicy", policy_kwargs: dict | None = None, **kwargs: Any) -> Builder:
    """One of our OfflineAlgorithm subclasses, given the dataset; by default observations z-scored by the policy."""

    def build(data, env, seed, cvae):
        model = cls(
            policy,
            env,
            dataset=data,
            batch_size=BATCH,
            seed=seed,
            device="cpu",
            policy_kwargs=copy.deepcopy(policy_kwargs) or data.normalization_policy_kwargs(net_arch=SMALL),
            **kwargs,
        )
        return Built(model, env, data)

    return build


#: DQS and its presets z-score observations themselves
DIFFUSION = dict(
    policy="DiffusionPolicy", policy_kwargs=dict(net_arch=SMALL, critic_net_arch=SMALL), n_action_candidates=4
)


def _plas(variant: str, phi: float = 0.0) -> Builder:
    def build(data, env, seed, cvae):
        setup = make_plas(
            data,
            variant=variant,
            phi=phi,
            cvae=cvae(data),
            env=env,
            seed=seed,
            device="cpu",
            batch_size=BATCH,
            policy_kwargs=dict(net_arch=SMALL),
        )
        return Built(setup.model, setup.env, setup.buffer)

    return build


@dataclasses.dataclass(frozen=True)
class Algo:
    build: Builder
    #: policy modules every trainable parameter of which training changes
    learners: tuple[str, ...] = ("actor", "critic")
    #: policy state_dict prefixes training leaves untouched
    frozen: tuple[str, ...] = ()


ALGORITHMS: dict[str, Algo] = {
    "bc": Algo(_offline(BC), learners=("actor",)),
    "td3bc": Algo(_offline(TD3BC)),
    "iql": Algo(_offline(IQL), learners=("actor", "critic", "value")),
    "td3": Algo(_sb3(TD3)),
    "sac": Algo(_sb3(SAC)),
    "ddpg": Algo(_sb3(DDPG)),
    "dqs": Algo(_offline(DQS, **DIFFUSION)),
    "diffusion_ql": Algo(_offline(DiffusionQL, **DIFFUSION)),
    "diffusion_bc": Algo(_offline(DiffusionBC, **DIFFUSION)),
    "plas_stock": Algo(_plas("stock"), frozen=("latent_decoder.",)),
    "plas_reference": Algo(_plas("reference"), frozen=("latent_decoder.",)),
    "plas_latent_critic": Algo(_plas("latent_critic")),
    "plas_p": Algo(_plas("stock", phi=0.05), frozen=("latent_decoder.",)),
}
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


def _train(name: str, data: OfflineData, seed: int, cvae) -> Run:
    counter = StepCounter(data.make_env())
    built = ALGORITHMS[name].build(data, counter, seed, cvae)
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
def cvae(tmp_path_factory) -> Callable[[OfflineData], str]:
    """A tiny CVAE file per dataset, trained once for the module (PLAS builders pass it as ``cvae=``)."""
    paths: dict[str, str] = {}

    def get(data: OfflineData) -> str:
        if data.dataset_id not in paths:
            model = train_cvae(
                data,
                n_steps=100,
                batch_size=BATCH,
                hidden_sizes=SMALL,
                normalize_observations=True,
                seed=0,
                device="cpu",
                progress_bar=False,
            )
            path = tmp_path_factory.mktemp("cvae") / "cvae.safetensors"
            model.save(path)
            paths[data.dataset_id] = str(path)
        return paths[data.dataset_id]

    return get


@pytest.fixture(scope="module")
def runs(cvae) -> Callable[[str, OfflineData], Run]:
    """The seed-0 run of an algorithm on a dataset, trained once for the module."""
    cache: dict[tuple[str, str], Run] = {}

    def get(name: str, data: OfflineData) -> Run:
        key = (name, data.dataset_id)
        if key not in cache:
            cache[key] = _train(name, data, SEED, cvae)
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
    run, algo = runs(name, pendulum), ALGORITHMS[name]
    assert run.model.num_timesteps == STEPS
    after = _state(run.model)
    for module in algo.learners:
        params = [k for k, p in getattr(run.model.policy, module).named_parameters() if p.requires_grad]
        assert params, f"policy.{module} has no trainable parameters"
        unchanged = [k for k in params if th.equal(after[f"{module}.{k}"], run.before[f"{module}.{k}"])]
        assert not unchanged, f"training left policy.{module} parameters unchanged: {unchanged}"
    for prefix in algo.frozen:
        frozen = [k for k in after if k.startswith(prefix)]
        assert frozen, f"no {prefix}* tensors in the policy"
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
def test_seeded_runs_reproduce(name, runs, cvae, pendulum):
    run = runs(name, pendulum)
    again = _train(name, pendulum, SEED, cvae)
    _assert_same_tensors(_state(again.model), _state(run.model))
    obs = pendulum.observations[:32]
    np.testing.assert_array_equal(
        again.model.predict(obs, deterministic=True)[0], run.model.predict(obs, deterministic=True)[0]
    )
    other = _train(name, pendulum, SEED + 1, cvae)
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
