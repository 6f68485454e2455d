"""LatentActionWrapper: spaces, decoding, env checkers, spec rebuild, Dict observations, vector envs, latent buffer."""

from __future__ import annotations

import functools

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from gymnasium.utils.env_checker import check_env as gym_check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env
from stable_baselines3.common.env_util import make_vec_env

from sb3_latent.data import OfflineData
from sb3_latent.models.cvae import ConditionalVAE
from sb3_latent.plas import LatentActionWrapper, latent_env
from sb3_latent.plas.buffers import LatentReplayBuffer
from sb3_latent.plas.decoding import latent_action_dim

RECORDING_ID = "sb3_latent_test/Recording-v0"
LOW = np.array([0.0, -2.0], np.float32)
HIGH = np.array([4.0, 2.0], np.float32)


class RecordingEnv(gym.Env):
    """3-D observations, a non-symmetric 2-D action Box; stores every action it receives."""

    observation_space = spaces.Box(-1.0, 1.0, (3,), np.float32)
    action_space = spaces.Box(LOW, HIGH)

    def __init__(self):
        self.received: list[np.ndarray] = []

    def _obs(self):
        return self.np_random.uniform(-1, 1, 3).astype(np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return self._obs(), {}

    def step(self, action):
        self.received.append(np.array(action))
        self.t += 1
        return self._obs(), float(np.sum(action)), False, self.t >= 5, {}


if RECORDING_ID not in gym.registry:
    gym.register(RECORDING_ID, entry_point=f"{__name__}:RecordingEnv")




@pytest.fixture(scope="module")
def cvae_path(tmp_path_factory):
    th.manual_seed(0)
    path = tmp_path_factory.mktemp("cvae") / "cvae.safetensors"
    ConditionalVAE(3, 2, hidden_sizes=(16, 16)).save(path)
    return str(path)


def _expected_env_action(cvae: ConditionalVAE, obs, z, phi=0.0, residual=None) -> np.ndarray:
    with th.no_grad():
        a = cvae.decode(th.as_tensor(obs, dtype=th.float32)[None], th.as_tensor(z, dtype=th.float32)[None])[0]
    if phi > 0:
        a = (a + phi * th.as_tensor(residual, dtype=th.float32)).clamp(-1, 1)
    return LOW + 0.5 * (a.numpy() + 1.0) * (HIGH - LOW)


def test_action_space(cvae_path):
    env = LatentActionWrapper(RecordingEnv(), cvae_path, max_latent_action=2.0)
    assert env.action_space == spaces.Box(-2.0, 2.0, (4,), np.float32)
    assert env.observation_space == RecordingEnv.observation_space
    plus = LatentActionWrapper(RecordingEnv(), cvae_path, max_latent_action=1.5, phi=0.1)
    assert plus.action_space.shape == (6,) and plus.action_space.dtype == np.float32
    np.testing.assert_array_equal(plus.action_space.high, [1.5] * 4 + [1.0] * 2)
    np.testing.assert_array_equal(plus.action_space.low, [-1.5] * 4 + [-1.0] * 2)


def test_step_decodes_with_the_current_observation(cvae_path):
    assert LatentActionWrapper(RecordingEnv(), cvae_path).action_space.high.tolist() == [1.0] * 4  # the default box
    env = LatentActionWrapper(RecordingEnv(), cvae_path, max_latent_action=2.0)
    cvae = ConditionalVAE.load(cvae_path)
    obs, _ = env.reset(seed=1)
    rng = np.random.default_rng(0)
    for _ in range(3):
        z = rng.uniform(-2, 2, 4).astype(np.float32)
        next_obs, *_ = env.step(z)
        np.testing.assert_allclose(
            env.unwrapped.received[-1], _expected_env_action(cvae, obs, z), rtol=1e-5, atol=1e-6
        )
        assert env.action_space.contains(z) and RecordingEnv.action_space.contains(env.unwrapped.received[-1])
        obs = next_obs
    # Latents outside the box are clipped to it before decoding
    z = np.array([9.0, -9.0, 0.5, 3.0], np.float32)
    env.step(z)
    np.testing.assert_allclose(
        env.unwrapped.received[-1], _expected_env_action(cvae, obs, np.clip(z, -2, 2)), rtol=1e-5
    )


def test_perturbation_residual(cvae_path):
    env = LatentActionWrapper(RecordingEnv(), cvae_path, max_latent_action=2.0, phi=0.3)
    cvae = ConditionalVAE.load(cvae_path)
    obs, _ = env.reset(seed=2)
    z, r = np.array([0.5, -1.0, 2.0, 0.0], np.float32), np.array([1.0, -0.5], np.float32)
    env.step(np.concatenate([z, r]))
    np.testing.assert_allclose(
        env.unwrapped.received[-1], _expected_env_action(cvae, obs, z, 0.3, r), rtol=1e-5
    )
    # |delta|_inf <= phi in scaled units
    base = _expected_env_action(cvae, obs, z)
    assert np.all(np.abs(env.unwrapped.received[-1] - base) <= 0.3 * (HIGH - LOW) / 2 + 1e-5)


@pytest.mark.filterwarnings("ignore::UserWarning")
def test_env_checkers(cvae_path):
    gym_check_env(LatentActionWrapper(RecordingEnv(), cvae_path), skip_render_check=True)
    sb3_check_env(LatentActionWrapper(RecordingEnv(), cvae_path))
    sb3_check_env(LatentActionWrapper(RecordingEnv(), cvae_path, phi=0.1))


def test_spec_records_the_file_and_rebuilds(cvae_path):
    env = LatentActionWrapper(gym.make(RECORDING_ID), cvae_path, max_latent_action=1.5, phi=0.2)
    wrapper_spec = env.spec.additional_wrappers[-1]
    assert wrapper_spec.kwargs == {"cvae": cvae_path, "max_latent_action": 1.5, "phi": 0.2, "device": "cpu"}
    rebuilt = gym.make(env.spec)
    assert isinstance(rebuilt, LatentActionWrapper) and rebuilt.action_space == env.action_space
    env.reset(seed=4)
    rebuilt.reset(seed=4)
    action = env.action_space.sample()
    env.step(action)
    rebuilt.step(action)
    np.testing.assert_array_equal(env.unwrapped.received[-1], rebuilt.unwrapped.received[-1])


def test_module_argument(cvae_path, tmp_path):
    saved = ConditionalVAE.load(cvae_path)
    env = LatentActionWrapper(gym.make(RECORDING_ID), saved)
    assert env.spec.additional_wrappers[-1].kwargs["cvae"] == cvae_path
    unsaved = ConditionalVAE(3, 2, hidden_sizes=(8,))
    env = LatentActionWrapper(gym.make(RECORDING_ID), unsaved)
    assert env.spec.additional_wrappers[-1].kwargs["cvae"] is None  # documented: cannot rebuild
    with pytest.raises(ValueError, match="save it"):
        env.policy_kwargs()


def test_rejects_mismatched_envs(cvae_path):
    with pytest.raises(TypeError, match="Box action space"):
        LatentActionWrapper(gym.make("CartPole-v1"), cvae_path)
    with pytest.raises(ValueError, match="2-d actions"):
        LatentActionWrapper(gym.make("Pendulum-v1"), cvae_path)


def test_dict_observations(tmp_path):
    # DictPoint (tests/envs.py): Dict observations that flatten to 9 dims, 2-D actions in [-1, 1].
    # The wrapper keeps the observation space, so it takes flat ones only; latent_env flattens first.
    inner = gym.make("sb3_latent_test/DictPoint-v0")
    flat_space = spaces.flatten_space(inner.observation_space)
    path = tmp_path / "cvae.safetensors"
    ConditionalVAE(flat_space.shape[0], 2, hidden_sizes=(16,)).save(path)

    with pytest.raises(ValueError, match="FlattenObservation"):
        LatentActionWrapper(inner, path)
    env = latent_env(gym.make("sb3_latent_test/DictPoint-v0"), path)
    assert env.observation_space == flat_space
    reference = gym.wrappers.FlattenObservation(gym.make("sb3_latent_test/DictPoint-v0"))
    already_flat = LatentActionWrapper(
        gym.wrappers.FlattenObservation(gym.make("sb3_latent_test/DictPoint-v0")), path
    )
    assert already_flat.observation_space == flat_space
    obs, _ = env.reset(seed=0)
    ref_obs, _ = reference.reset(seed=0)
    flat_obs, _ = already_flat.reset(seed=0)
    np.testing.assert_array_equal(obs, ref_obs)
    np.testing.assert_array_equal(obs, flat_obs)
    for _ in range(5):
        z = env.action_space.sample()
        obs, *_ = env.step(z)
        flat_obs, *_ = already_flat.step(z)
        np.testing.assert_array_equal(obs, flat_obs)
    sb3_check_env(latent_env(gym.make("sb3_latent_test/DictPoint-v0"), path), warn=False)


@pytest.mark.filterwarnings("ignore:.*render_mode")
def test_sb3_vec_env(cvae_path):
    venv = make_vec_env(
        RECORDING_ID, n_envs=2, seed=0, wrapper_class=LatentActionWrapper,
        wrapper_kwargs={"cvae": cvae_path, "max_latent_action": 2.0},
    )
    assert venv.action_space == spaces.Box(-2.0, 2.0, (4,), np.float32)
    cvae = ConditionalVAE.load(cvae_path)
    obs = venv.reset()
    latents = np.random.default_rng(0).uniform(-2, 2, (2, 4)).astype(np.float32)
    venv.step(latents)
    for i, env in enumerate(venv.envs):
        np.testing.assert_allclose(
            env.unwrapped.received[-1], _expected_env_action(cvae, obs[i], latents[i]), rtol=1e-5
        )


def test_gymnasium_vector_env(cvae_path):
    venv = gym.make_vec(
        RECORDING_ID,
        num_envs=2,
        vectorization_mode="sync",
        wrappers=[functools.partial(LatentActionWrapper, cvae=cvae_path, max_latent_action=2.0)],
    )
    assert venv.single_action_space == spaces.Box(-2.0, 2.0, (4,), np.float32)
    venv.reset(seed=0)
    venv.step(np.zeros((2, 4), np.float32))


def _offline_data(n: int = 50) -> OfflineData:
    rng = np.random.default_rng(0)
    obs = rng.uniform(-1, 1, (n, 3)).astype(np.float32)
    actions = rng.uniform(LOW, HIGH, (n, 2)).astype(np.float32)
    return OfflineData.from_arrays(
        obs,
        actions,
        rng.normal(size=n),
        obs,
        np.zeros(n, bool),
        np.zeros(n, bool),
        RecordingEnv.observation_space,
        RecordingEnv.action_space,
    )


@pytest.mark.parametrize("phi", [0.0, 0.2])
def test_latent_buffer(cvae_path, phi):
    data = _offline_data()
    env = LatentActionWrapper(
        RecordingEnv(), cvae_path, max_latent_action=0.05, phi=phi
    )  # tiny box: clipping shows
    buffer = env.latent_buffer(data, device="cpu", chunk_size=16)
    assert isinstance(buffer, LatentReplayBuffer) and buffer.buffer_size == len(data)
    assert buffer.action_space == env.action_space
    cvae = ConditionalVAE.load(cvae_path)
    with th.no_grad():
        mean = cvae.encode_mean(th.as_tensor(data.observations), th.as_tensor(data.scaled_actions())).numpy()
    expected = np.clip(mean, -0.05, 0.05) / 0.05  # scaled to [-1, 1] as SB3 stores actions
    if phi > 0:
        expected = np.concatenate([expected, np.zeros((len(data), 2), np.float32)], axis=1)
    np.testing.assert_allclose(buffer.actions[:, 0], expected, atol=1e-5)
    np.testing.assert_allclose(buffer.env_actions[:, 0], data.scaled_actions())
    batch = buffer.sample(8)
    assert batch.actions.shape == (8, env.action_space.shape[0]) and batch.env_actions.shape == (8, 2)
    assert batch.discounts is None


@pytest.mark.parametrize("phi", [0.0, 0.2])
def test_decoder_batches_decode_as_the_wrapper_steps(cvae_path, phi):
    """One decoding for every caller: the decoder's NumPy batch form, in chunks or not, is ``step``'s
    (up to float rounding: a matrix product's rounding depends on the batch size)."""
    env = LatentActionWrapper(RecordingEnv(), cvae_path, phi=phi)
    decoder = env.decoder
    assert decoder.latent_space == env.action_space
    assert decoder.input_dim == latent_action_dim(decoder.latent_dim, decoder.action_dim, phi) == (6 if phi else 4)
    rng = np.random.default_rng(0)
    obs = rng.uniform(-1, 1, (9, 3)).astype(np.float32)
    latents = np.stack([env.action_space.sample() for _ in range(9)])
    actions = decoder.env_actions(obs, latents, RecordingEnv.action_space)
    np.testing.assert_allclose(decoder.env_actions(obs, latents, RecordingEnv.action_space, batch_size=4), actions,
                               atol=1e-6)  # fmt: skip
    for o, z, a in zip(obs, latents, actions, strict=True):
        env._observe(o)
        np.testing.assert_allclose(env.decode(z), a, atol=1e-6)
        np.testing.assert_array_equal(env.decode(z), decoder.env_actions(o[None], z[None], RecordingEnv.action_space)[0])
    scaled = latents / env.action_space.high
    np.testing.assert_allclose(decoder.decode_batch(obs, scaled, scaled=True), decoder.decode_batch(obs, latents), atol=1e-6)


def test_doctest_example():
    import doctest

    import sb3_latent.plas.wrapper as module

    assert doctest.testmod(module, raise_on_error=True).failed == 0
