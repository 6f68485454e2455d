"""The ``--algo`` registry is the one place an algorithm is added: the CLI, the validation rules, the
zoo config check and the contract tests all read its entries.

``Dummy`` is an algorithm added the way CONTRIBUTING.md says, with one registry entry and nothing
else (no config file, no contract row, no rule in ``RULES``); it then appears everywhere an
algorithm appears, and each check names what it still lacks.
"""

from __future__ import annotations

from typing import Any, ClassVar

import pytest
import torch as th

import sb3_latent.data as sd
from sb3_latent import train_offline
from sb3_latent.bc import BC
from sb3_latent.cli import main
from sb3_latent.dqs import DQS
from sb3_latent.iql import IQL
from sb3_latent.offline import OFFLINE_DEFAULTS, OfflineAlgorithm
from sb3_latent.plas import PLAS
from sb3_latent.td3bc import TD3BC
from sb3_latent.zoo import config as zoo_config
from sb3_latent.zoo.algos import PackageAlgo
from sb3_latent.zoo.config import ConfigError
from sb3_latent.zoo.registry import ALGOS, algo_help, entry_problems, get_algo
from sb3_latent.zoo.rules import POSITIVE
from tests.conftest import StepCounter, build_row, contract_rows, learners


class Dummy(BC):
    """Behaviour cloning towards ``scale`` times the dataset's actions (or zeros): a new algorithm with a
    choice (``target``, from :attr:`choices`) and a number no other algorithm has (``scale``)."""

    choices: ClassVar[dict[str, tuple[Any, ...]]] = {"target": ("actions", "zeros")}

    def __init__(self, *args: Any, target: str = "actions", scale: float = 1.0, **kwargs: Any):
        self.check_arguments(target=target)
        self.target, self.scale = target, scale
        super().__init__(*args, **kwargs)


DUMMY = PackageAlgo(
    "dummy",
    __name__,
    "Dummy",
    "a dummy algorithm of the registry test",
    own_rules={"scale": POSITIVE},
    small={"batch_size": 16, "policy_kwargs": {"net_arch": [16]}},
)


@pytest.fixture
def dummy(monkeypatch):
    monkeypatch.setitem(ALGOS, "dummy", DUMMY)
    return DUMMY


def test_every_registered_algorithm_is_complete():
    """A zoo config whose entries pass validation and a rule for every key, for every entry; a contract row each."""
    problems = [p for name in ALGOS for p in entry_problems(name)]
    assert not problems, "\n".join(problems)
    rows = contract_rows()
    assert {algo for algo, _ in rows.values()} >= set(ALGOS)


def test_a_dummy_added_to_the_registry_alone_is_accepted_by_train(dummy, pendulum_id, tmp_path, capsys):
    assert "dummy (a dummy algorithm of the registry test)" in algo_help()
    argv = ["train", "--algo", "dummy", "--dataset", pendulum_id, "-f", str(tmp_path), "--no-progress",
            "--n-timesteps", "4", "--eval-freq", "0", "--eval-episodes", "1", "--device", "cpu"]  # fmt: skip
    assert main([*argv, "--hyperparams", "scale:0.5", "target:zeros", "batch_size:16"]) == 0
    assert (tmp_path / "dummy").is_dir()


def test_a_dummy_added_to_the_registry_alone_has_its_values_checked(dummy, pendulum_id, tmp_path, capsys):
    """Its class's choices and its entry's own rules reach the command line, one line each, before any run folder."""
    argv = ["train", "--algo", "dummy", "--dataset", pendulum_id, "-f", str(tmp_path / "logs"), "--no-progress"]
    assert main([*argv, "--hyperparams", "target:nope"]) == 2
    err = capsys.readouterr().err
    assert "dummy: target must be one of actions, zeros, got 'nope' (from --hyperparams" in err, err
    assert main([*argv, "--hyperparams", "scale:-1"]) == 2
    assert "dummy: scale must be a positive number, got -1 (from --hyperparams" in capsys.readouterr().err
    assert not (tmp_path / "logs").exists()
    with pytest.raises(ValueError, match="target must be one of actions, zeros, got 'nope'"):
        Dummy("MlpPolicy", sd.load(pendulum_id).make_env(), target="nope")


def test_a_dummy_added_to_the_registry_alone_gets_a_contract_row(dummy, pendulum_id, tmp_path):
    rows = contract_rows()
    assert rows["dummy"] == ("dummy", DUMMY.small)
    data = sd.load(pendulum_id)
    counter = StepCounter(data.make_env())
    built = build_row("dummy", data, counter, 0, tmp_path)
    assert isinstance(built.model, Dummy) and built.model.scale == 1.0
    train_offline(built.model, built.buffer, 4, progress_bar=False)
    assert built.model.num_timesteps == 4 and counter.steps == 0
    assert learners(built.model) == ["actor"]


def test_the_config_check_names_what_a_dummy_lacks(dummy, monkeypatch, tmp_path):
    assert entry_problems("dummy") == ["dummy: no bundled zoo_configs/dummy.yml"]
    (tmp_path / "dummy.yml").write_text("default:\n  n_timesteps: 1000\n  scale: 0.5\nbad/entry-v0:\n  scale: 0\n")
    monkeypatch.setattr(zoo_config, "config_dirs", lambda: [tmp_path])
    problems = entry_problems("dummy")
    assert len(problems) == 1 and "scale must be a positive number, got 0 (from dummy.yml [bad/entry-v0]" in problems[0]

    class Unruled(Dummy):
        def __init__(self, *args: Any, unruled: int = 1, **kwargs: Any):
            super().__init__(*args, **kwargs)

    monkeypatch.setitem(globals(), "Unruled", Unruled)
    monkeypatch.setitem(ALGOS, "dummy", PackageAlgo("dummy", __name__, "Unruled", "no rule for unruled"))
    assert any("key unruled has no rule" in p for p in entry_problems("dummy"))


# -- the offline defaults and the checks, once for every algorithm ------------------------------------------
def test_every_algorithm_of_ours_is_an_offline_algorithm():
    classes = {get_algo(name).model_class({}) for name, algo in ALGOS.items() if isinstance(algo, PackageAlgo)}
    assert classes >= {BC, TD3BC, IQL, DQS}
    for cls in [*classes, PLAS]:
        assert issubclass(cls, OfflineAlgorithm), cls


@pytest.mark.parametrize("name", ["bc", "td3bc", "iql", "dqs", "plas"])
def test_built_models_hold_one_transition_and_learn_from_the_first_step(name, pendulum_id, tmp_path):
    data = sd.load(pendulum_id)
    row = next(row for row, (algo, _) in contract_rows([name]).items() if algo == name)
    model = build_row(row, data, data.make_env(), 0, tmp_path).model
    assert model.learning_starts == OFFLINE_DEFAULTS["learning_starts"] == 0
    assert model.replay_buffer is None or model.replay_buffer.buffer_size == OFFLINE_DEFAULTS["buffer_size"] == 1


@pytest.mark.parametrize(
    "values, message",
    [
        # level min(int(1.0 * 1), 0) = 0: the constructor and the CLI agree that T = 1 has no late level
        ({"q_guidance": "late_as_published", "late_fraction": 1.0, "n_diffusion_steps": 1}, "late_as_published"),
        ({"q_guidance": "late_as_published", "late_fraction": 0.1}, "late_as_published"),
        ({"schedule": "linear"}, "schedule must be one of cosine, vp, got 'linear'"),
        ({"candidate_selection": "max"}, "candidate_selection must be one of softmax, argmax, got 'max'"),
        ({"lr_decay": "step"}, "lr_decay must be one of cosine, None, got 'step'"),
    ],
)
def test_dqs_constructor_and_cli_give_the_same_message(values, message, pendulum_id):
    data = sd.load(pendulum_id)
    with pytest.raises(ValueError, match=message) as from_constructor:
        DQS("DiffusionPolicy", data.make_env(), **values)
    with pytest.raises(ConfigError, match=message) as from_cli:
        get_algo("dqs").check(values)
    assert str(from_constructor.value).split(" (from")[0] in str(from_cli.value)


def test_iql_lr_decay_is_checked_by_the_class_it_belongs_to(pendulum_id):
    with pytest.raises(ConfigError, match="iql: lr_decay must be one of cosine, None, got 'linear'"):
        get_algo("iql").check({"lr_decay": "linear"})
    with pytest.raises(ValueError, match="lr_decay must be one of cosine, None, got 'linear'"):
        IQL("MlpPolicy", sd.load(pendulum_id).make_env(), lr_decay="linear")


def test_plas_learns_from_its_dataset_through_the_latent_buffer(pendulum_id, tmp_path):
    data = sd.load(pendulum_id)
    row = "plas_reference"
    model = build_row(row, data, data.make_env(), 0, tmp_path).model
    assert isinstance(model, PLAS)
    before = {k: v.clone() for k, v in model.critic.state_dict().items()}
    model.learn(3, dataset=data)
    assert model.num_timesteps == 3
    assert model.replay_buffer.env_actions is not None  # the latent buffer, with the dataset's own actions
    changed = [k for k, v in model.critic.state_dict().items() if not th.equal(v, before[k])]
    assert changed
