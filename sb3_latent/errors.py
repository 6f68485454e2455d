"""Errors every layer may raise and every command reports in one line (exit code 2)."""

from __future__ import annotations


class ConfigError(ValueError):
    """A hyperparameter file, entry, key or value cannot be used; the message names it."""
