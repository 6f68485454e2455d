"""Every bad hyperparameter value (and an unavailable --device) is a one-line error, before a run folder exists."""

from __future__ import annotations

import pytest
import torch as th

from sb3_latent.cli import main
from sb3_latent.plas.pipeline import VARIANTS as PLAS_VARIANTS
from sb3_latent.zoo.config import ConfigError, config_dirs, load_config_file
from sb3_latent.zoo.registry import algo_names, get_algo
from sb3_latent.zoo.validation import FREE_FORM, RULES, check_device

#: key -> bad values as written after ``--hyperparams key:`` (each must be rejected, naming the key)
BAD: dict[str, tuple[str, ...]] = {
    # the runner's keys
    "n_timesteps": ("-1", "2.5"),
    "env_kwargs": ("5",),
    "policy": ("NoSuchPolicy",),
    "normalize_observations": ("maybe",),
    "reward_scale": ("0", "'big'"),
    "reward_shift": ("float('nan')",),
    # SB3
    "learning_rate": ("-1", "0", "lin_-1", "lin_fast", "'fast'"),
    "batch_size": ("0", "2.5", "True"),
    "tau": ("0", "1.5"),
    "gamma": ("-0.1", "1.01"),
    "policy_delay": ("0",),
    "target_policy_noise": ("-1",),
    "target_noise_clip": ("-1",),
    "stats_window_size": ("0",),
    "policy_kwargs": ("5", "dict(net_arch=[-1])", "dict(net_arch=[64, 'x'])", "dict(activation_fn=5)"),
    "ent_coef": ("-1", "auto_-1", "'high'"),
    "target_entropy": ("'high'",),
    "target_update_interval": ("0",),
    "top_quantiles_to_drop_per_net": ("-1", "30"),
    # PLAS
    "variant": ("fast",),
    "cvae_n_timesteps": ("-5",),
    "cvae_batch_size": ("0",),
    "cvae_learning_rate": ("0",),
    "cvae_hidden_sizes": ("[]", "[0]", "64"),
    "cvae_latent_dim": ("0",),
    "cvae_kl_weight": ("-1",),
    "cvae_seed": ("-1",),
    "max_latent_action": ("0",),
    "phi": ("-0.1",),
    "lmbda": ("1.5",),
    # DQS and presets
    "critic_learning_rate": ("0",),
    "lr_decay": ("linear",),
    "n_diffusion_steps": ("-1", "0", "2.5"),
    "schedule": ("linear",),
    "n_action_candidates": ("0",),
    "candidate_selection": ("best",),
    "selection_temperature": ("0",),
    "action_noise_scale": ("-1",),
    "act_with_ema": ("'yes'",),
    "eta": ("-1",),
    "q_guidance": ("early",),
    "late_fraction": ("1.5",),
    "late_final_step": ("'maybe'",),
    "max_q_backup": ("'yes'",),
    "n_backup_samples": ("0",),
    "critic_layer_norm": ("'yes'",),
    "grad_norm": ("'big'",),
    "ema_decay": ("1.5",),
    "ema_start": ("-1",),
    "ema_interval": ("0",),
    "target_update": ("hard",),
    "weight_decay": ("-0.01",),
    "q_divergence_bound": ("0",),
    # TD3+BC, IQL
    "alpha": ("-1",),
    "expectile": ("0", "1", "1.5"),
    "temperature": ("-1",),
    "max_weight": ("0",),
    "normalize_reward": ("'yes'",),
}


def _keys_by_setting():
    """(algo, hyperparameters selecting the model class, its valid keys) for every --algo and PLAS variant."""
    for name in algo_names():
        algo = get_algo(name)
        settings = [()] + ([(("variant", v),) for v in PLAS_VARIANTS] if algo.selecting_keys else [])
        for setting in settings:
            yield name, setting, algo.valid_keys(dict(setting))


def _cases():
    seen = set()
    for name, setting, keys in _keys_by_setting():
        for key in sorted(keys):
            for bad in BAD.get(key, ()):
                if (name, key, bad) not in seen:
                    seen.add((name, key, bad))
                    yield pytest.param(name, setting, key, bad, id=f"{name}-{key}={bad}")


def test_every_key_has_a_rule_or_is_free_form():
    for name, setting, keys in _keys_by_setting():
        missing = sorted(k for k in keys if k not in RULES and k not in FREE_FORM)
        assert not missing, f"{name} {dict(setting)}: keys without a rule in sb3_latent.zoo.validation.RULES: {missing}"
        untested = sorted(k for k in keys if k in RULES and k not in BAD)
        assert not untested, f"{name}: keys without a bad value in tests/test_bad_values.py BAD: {untested}"


@pytest.mark.parametrize("algo, setting, key, bad", list(_cases()))
def test_a_bad_value_is_a_one_line_error_before_any_run_folder(algo, setting, key, bad, pendulum_id, tmp_path, capsys):
    logs = tmp_path / "logs"
    selecting = [f"{k}:{v}" for k, v in setting if k != key]
    argv = ["train", "--algo", algo, "--dataset", pendulum_id, "-f", str(logs), "--no-progress"]
    assert main([*argv, "--hyperparams", *selecting, f"{key}:{bad}"]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"sb3-latent train: error: {algo}: ") and err.count("\n") == 1, err
    assert key in err and "(from --hyperparams" in err, err
    assert not logs.exists() or not any(logs.rglob("*")), sorted(logs.rglob("*"))


def test_every_bundled_config_entry_passes_validation():
    paths = sorted(p for folder in config_dirs() for p in folder.glob("*.y*ml"))
    assert paths
    for path in paths:
        algo = get_algo(path.stem)
        for entry, values in load_config_file(path).items():
            algo.check(dict(values), {k: f"{path} [{entry}]" for k in values})


def test_good_values_pass_and_integral_floats_become_ints():
    checked = get_algo("td3").check(
        {"batch_size": 1e2, "learning_rate": "lin_3e-4", "policy_kwargs": "dict(net_arch=dict(pi=[64], qf=[64]))"}
    )
    assert checked == {
        "batch_size": 100,
        "learning_rate": "lin_3e-4",
        "policy_kwargs": "dict(net_arch=dict(pi=[64], qf=[64]))",
    }
    assert isinstance(checked["batch_size"], int)
    get_algo("sac").check({"ent_coef": "auto_0.1", "target_entropy": -2.0, "gamma": 1, "tau": 1})
    get_algo("dqs").check({"reward_scale": "auto", "lr_decay": None, "grad_norm": None, "target_update": None})
    get_algo("plas").check({"variant": "reference", "lmbda": 1.0, "cvae_latent_dim": None, "cvae_n_timesteps": 0})
    assert get_algo("plas_p").check({"phi": 0, "cvae_hidden_sizes": [16.0]})["phi"] == 0


def test_values_wrong_together_name_every_key():
    with pytest.raises(
        ConfigError, match=r"dqs: q_guidance='late_as_published' needs .* late_fraction or n_diffusion_steps"
    ):
        get_algo("dqs").check({"q_guidance": "late_as_published", "late_fraction": 0.1})
    get_algo("dqs").check({"q_guidance": "late_as_published", "late_fraction": 0.4})
    pytest.importorskip("sb3_contrib", reason="TQC needs the zoo extra (sb3-contrib): pip install 'sb3-latent[zoo]'")
    with pytest.raises(ConfigError, match=r"top_quantiles_to_drop_per_net must be < policy_kwargs n_quantiles \(5\)"):
        get_algo("tqc").check({"top_quantiles_to_drop_per_net": 5, "policy_kwargs": "dict(n_quantiles=5)"})


def test_the_constructor_backstop_names_the_key_and_leaves_no_run_folder(pendulum_id, tmp_path, capsys):
    """An entry no rule knows (policy_kwargs['foo']) reaches the constructor: its TypeError is a ConfigError."""
    logs = tmp_path / "logs"
    argv = ["train", "--algo", "td3", "--dataset", pendulum_id, "-f", str(logs), "--n-timesteps", "1"]
    assert main([*argv, "--no-progress", "--hyperparams", "policy_kwargs:dict(foo=1)"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("sb3-latent train: error: td3: building the model from the hyperparameters failed: ")
    assert "TypeError" in err and "check policy_kwargs['foo']" in err and err.count("\n") == 1, err
    assert not any(p.is_dir() for p in (logs / "td3").glob("*")), sorted(logs.rglob("*"))


@pytest.mark.parametrize("device, name", [("cuda", "CUDA"), ("mps", "MPS")])
def test_an_unavailable_device_is_an_error(device, name, pendulum_id, tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(th.cuda, "is_available", lambda: False)
    monkeypatch.setattr(th.backends.mps, "is_available", lambda: False)
    logs = tmp_path / "logs"
    argv = ["train", "--algo", "bc", "--dataset", pendulum_id, "-f", str(logs), "--device", device]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err == (
        f"sb3-latent train: error: --device {device}: {name} is not available on this machine: "
        "use --device cpu or auto.\n"
    )
    assert not logs.exists()


def test_check_device(monkeypatch):
    assert check_device("cpu") == "cpu" and check_device("auto") == "auto"
    monkeypatch.setattr(th.cuda, "is_available", lambda: True)
    monkeypatch.setattr(th.cuda, "device_count", lambda: 1)
    assert check_device("cuda") == "cuda" and check_device("cuda:0") == "cuda:0"
    with pytest.raises(ConfigError, match=r"--device cuda:3: this machine has 1 CUDA device\(s\)"):
        check_device("cuda:3")
    with pytest.raises(ConfigError, match="not a torch device"):
        check_device("gpu")


def test_rules_and_free_form_keys_do_not_overlap():
    assert not set(RULES) & set(FREE_FORM)
