"""Gymnasium env ids from packages that register their envs on import (gymnasium-robotics, ...).

Gymnasium knows an env id only once the package defining it was imported: ``PointMaze_UMaze-v3``
exists after ``import gymnasium_robotics``. Every sb3-latent command that makes an env from an id
(``collect --env``, ``train --env``, ``enjoy``) goes through :func:`resolve_env_id` (or
:func:`make_env_id`), which

- imports the modules named with ``--gym-packages MODULE [MODULE ...]`` (rl-baselines3-zoo's flag);
- imports the module of a module-prefixed id, ``gymnasium_robotics:PointMaze_UMaze-v3``, and
  returns the id without it (what Minari records as the dataset's env spec: Minari looks ids up
  with ``gym.spec``, which rejects the prefix);
- imports the packages of :data:`DEFAULT_ENV_PACKAGES` (gymnasium-robotics), when installed and
  the id is not known yet;
- raises :class:`EnvIdError` (one line, saying what to install or change) for an unknown module
  or an id still unknown after that.

It imports gymnasium only inside its functions, so building the command line stays quick.
"""

from __future__ import annotations

import importlib
import importlib.util
from collections.abc import Iterable
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # pragma: no cover
    import argparse

    import gymnasium as gym

#: packages imported (when installed) when an env id is not registered yet: module -> pip install hint
DEFAULT_ENV_PACKAGES: dict[str, str] = {
    "gymnasium_robotics": "pip install 'sb3-latent[robotics]' (gymnasium-robotics: the mazes, FrankaKitchen)",
}


class EnvIdError(ValueError):
    """An env id or ``--gym-packages`` module that cannot be resolved; the message says what to do."""


def split_env_id(env_id: str) -> tuple[str | None, str]:
    """``"gymnasium_robotics:PointMaze_UMaze-v3"`` -> ``("gymnasium_robotics", "PointMaze_UMaze-v3")``;
    an id without a module prefix -> ``(None, env_id)`` (Gymnasium's ``module:id`` syntax)."""
    module, sep, name = env_id.partition(":")
    return (module, name) if sep else (None, env_id)


def _install_hint(module: str) -> str:
    top = module.split(".")[0]
    return DEFAULT_ENV_PACKAGES.get(top, f"install the package that provides the module {top!r}, or fix the name")


def import_env_module(module: str, what: str | None = None) -> None:
    """Import ``module`` so that its envs are registered.

    :param what: where the module was named, for the message (default ``--gym-packages MODULE``).

    :raises EnvIdError: when it cannot be imported (not installed, misspelt, or one of its own
        imports is missing), saying what to install.
    """
    what = what or f"--gym-packages {module}"
    try:
        importlib.import_module(module)
    except ImportError as exc:
        missing = getattr(exc, "name", None)
        if missing and module != missing and not module.startswith(missing + "."):
            raise EnvIdError(
                f"{what}: importing {module!r} failed, it needs the module {missing!r} ({exc}); {_install_hint(missing)}."
            ) from None
        raise EnvIdError(f"{what}: no module named {module!r}; {_install_hint(module)}.") from None


def register_env_packages(modules: Iterable[str] = ()) -> list[str]:
    """Import every module of ``modules`` (``--gym-packages``), registering the envs it defines.

    :return: the modules imported, in order.
    :raises EnvIdError: for a module that cannot be imported.
    """
    imported = []
    for module in modules:
        import_env_module(module)
        imported.append(module)
    return imported


def import_default_env_packages() -> list[str]:
    """Import the installed packages of :data:`DEFAULT_ENV_PACKAGES`; returns the ones imported."""
    found = [module for module in DEFAULT_ENV_PACKAGES if importlib.util.find_spec(module) is not None]
    return register_env_packages(found)


def _registered(env_id: str) -> bool:
    import gymnasium as gym

    try:
        gym.spec(env_id)
    except gym.error.Error:
        return False
    return True


def resolve_env_id(env_id: str, gym_packages: Iterable[str] = ()) -> str:
    """Make ``env_id`` known to Gymnasium and return it without its module prefix.

    Imports ``gym_packages``, then the prefix module of ``module:EnvId-vN``, then (only if the id
    is still unknown) the installed :data:`DEFAULT_ENV_PACKAGES`.

    :raises EnvIdError: for a module that cannot be imported, or an id no imported package registers.
    """
    import gymnasium as gym

    register_env_packages(gym_packages)
    module, name = split_env_id(env_id)
    if module is not None:
        import_env_module(module, what=f"env id {env_id!r}")
    if _registered(name):
        return name
    import_default_env_packages()
    try:
        gym.spec(name)
    except gym.error.Error as exc:
        missing = [m for m in DEFAULT_ENV_PACKAGES if importlib.util.find_spec(m) is None]
        hint = "; ".join(DEFAULT_ENV_PACKAGES[m] for m in missing)
        raise EnvIdError(
            f"env id {env_id!r} is not registered with Gymnasium ({str(exc).rstrip('.')}). If a package registers it, pass "
            f"--gym-packages MODULE or write MODULE:{name}" + (f"; for the mazes and Kitchen: {hint}" if hint else "") + "."
        ) from None
    return name


def make_env_id(env_id: str, gym_packages: Iterable[str] = (), **kwargs: Any) -> gym.Env:
    """``gym.make(env_id, **kwargs)`` after :func:`resolve_env_id` (module prefix and ``gym_packages`` imported)."""
    import gymnasium as gym

    return gym.make(resolve_env_id(env_id, gym_packages), **kwargs)


def add_gym_packages_argument(parser: argparse.ArgumentParser) -> None:
    """Add rl-baselines3-zoo's ``--gym-packages MODULE [MODULE ...]`` flag to an argparse parser."""
    parser.add_argument(
        "--gym-packages",
        nargs="+",
        default=[],
        metavar="MODULE",
        help="modules to import before making the env, registering the envs they define, as in rl-zoo "
        "(gymnasium-robotics is imported when installed; a MODULE:ENV_ID id imports MODULE too)",
    )
