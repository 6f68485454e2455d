"""Packages whose public names load on first use (PEP 562), so importing the package stays quick."""

from __future__ import annotations

import importlib
import sys
import types
from collections.abc import Callable, Mapping
from typing import Any


def lazy_getattr(package: str, modules: Mapping[str, str]) -> Callable[[str], Any]:
    """A module ``__getattr__`` for ``package``: ``modules`` maps each public name to the submodule holding it.

    A name maps to a submodule of ``package`` (``"grid"``) or to an absolute module (``"sb3_latent.zoo.runs"``);
    a name mapped to itself is that submodule (``"data": "data"``).
    """

    def __getattr__(name: str) -> Any:
        if name not in modules:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        module = modules[name]
        loaded = importlib.import_module(module if "." in module else f"{package}.{module}")
        return loaded if module == name else getattr(loaded, name)

    return __getattr__


def callable_package(package: str, function: str) -> None:
    """Make ``package`` callable as its ``function`` (``sb3_latent.export(...)``): a package and a
    public function of the same name cannot both be attributes of the parent, so the package is it."""

    class CallablePackage(types.ModuleType):
        def __call__(self, *args: Any, **kwargs: Any) -> Any:
            return getattr(self, function)(*args, **kwargs)

    CallablePackage.__doc__ = f"``{package}`` is both a package and, called, its :func:`{function}`."
    sys.modules[package].__class__ = CallablePackage
