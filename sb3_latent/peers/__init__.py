"""Peers: another library's offline RL algorithms on our data, budget and evaluation, beside ours in a grid.

``d3rlpy:NAME`` (``d3rlpy:td3plusbc``, ``d3rlpy:iql``, ``d3rlpy:plas``, ``d3rlpy:cql``) is d3rlpy's
algorithm trained on a ``MDPDataset`` built from our :class:`~sb3_latent.data.OfflineData` arrays
(:mod:`~sb3_latent.peers.d3rlpy_data`), at the grid's batch size and gradient-step budget, evaluated
periodically by our evaluation routine into an ordinary run folder
(:mod:`~sb3_latent.peers.d3rlpy_runner`). The benchmark grid runs such a cell as
``python -m sb3_latent.peers`` (the flags of ``sb3-latent train``) in its own process::

    sb3-latent benchmark --algos td3bc d3rlpy:td3plusbc iql d3rlpy:iql --datasets mujoco/hopper/medium-v0 \\
        --n-timesteps 100000

d3rlpy 2.8 pins ``gymnasium==1.0.0``; installed beside this package it works with our Gymnasium, so
it is installed without its dependencies, those it imports coming from the ``peers`` extra::

    pip install 'sb3-latent[peers]' && pip install --no-deps d3rlpy==2.8.1

This module itself imports nothing heavy (the grid imports it to route cells).
"""

from __future__ import annotations

import importlib.util

#: the prefix of a peer algorithm name in ``--algos``
D3RLPY_PREFIX = "d3rlpy:"

#: the d3rlpy algorithms a grid can name (``d3rlpy:NAME``)
D3RLPY_ALGOS = ("td3plusbc", "iql", "plas", "cql")

#: how to install d3rlpy beside our Gymnasium (its own requirements pin gymnasium 1.0.0)
D3RLPY_INSTALL = "pip install 'sb3-latent[peers]' && pip install --no-deps d3rlpy==2.8.1"


def is_peer(algo: str) -> bool:
    """Whether ``algo`` (an ``--algos`` algorithm name) is a peer library's algorithm, ``d3rlpy:NAME``."""
    return algo.startswith(D3RLPY_PREFIX)


def check_algo(algo: str) -> str:
    """``algo`` itself; a :class:`ValueError` when it is ``d3rlpy:NAME`` with a NAME not in :data:`D3RLPY_ALGOS`,
    or d3rlpy is not installed (looked up, not imported)."""
    if not is_peer(algo):
        return algo
    if algo[len(D3RLPY_PREFIX) :] not in D3RLPY_ALGOS:
        choices = ", ".join(D3RLPY_PREFIX + name for name in D3RLPY_ALGOS)
        raise ValueError(f"--algos {algo}: not a d3rlpy peer; use one of {choices}.")
    if importlib.util.find_spec("d3rlpy") is None:
        raise ValueError(f"--algos {algo}: d3rlpy is not installed: {D3RLPY_INSTALL}")
    return algo


def split_algo(text: str) -> tuple[str, str]:
    """``ALGO:options`` -> ``(ALGO, options)``, where a peer's ``ALGO`` keeps its ``d3rlpy:`` prefix.

    ``split_algo("d3rlpy:cql:conservative_weight=10") == ("d3rlpy:cql", "conservative_weight=10")``.
    """
    prefix = D3RLPY_PREFIX if is_peer(text) else ""
    algo, _, options = text[len(prefix) :].partition(":")
    return prefix + algo, options


def folder_name(algo: str) -> str:
    """The ``LOG_DIR/<folder>/`` of ``algo``'s runs: the name itself, a peer's with ``_`` for ``:``
    (``d3rlpy:iql`` -> ``d3rlpy_iql``: no ``:`` in paths, which Windows and ``tensorboard --logdir`` reject)."""
    return algo.replace(":", "_") if is_peer(algo) else algo


def train_command(algo: str) -> list[str]:
    """The ``python`` arguments of the command training ``algo``: ``sb3-latent train``, or a peer's runner.

    Both take the same flags (``--algo``, ``--dataset``, ``--seed``, ``--n-timesteps``, ``-f``, ...).
    """
    return ["-m", "sb3_latent.peers"] if is_peer(algo) else ["-m", "sb3_latent", "train"]


__all__ = ["D3RLPY_ALGOS", "D3RLPY_INSTALL", "D3RLPY_PREFIX", "check_algo", "folder_name", "is_peer", "split_algo", "train_command"]
