"""The rule types of :mod:`sb3_latent.zoo.validation`: what a hyperparameter value may be, and how to say it.

A :class:`Rule` checks a parsed value and raises :class:`Invalid` with what was expected; the
common rules (``POSITIVE``, ``LEARNING_RATE``, ``NET_ARCH``...) are built from a few classes.
"""

from __future__ import annotations

import math
import numbers
import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any


class Invalid(Exception):
    """A value a rule does not accept: ``path`` (``"['net_arch']"`` inside a mapping), what it must be, the value."""

    def __init__(self, expected: str, value: Any, path: str = ""):
        super().__init__(expected)
        self.expected, self.value, self.path = expected, value, path


def show(value: Any) -> str:
    return value.__name__ if isinstance(value, type) else repr(value)


# ----------------------------------------------------------------------------------------------
# Rules
# ----------------------------------------------------------------------------------------------
class Rule:
    """What one value accepts: :meth:`accept` returns it (integral floats made ints) or raises :class:`Invalid`."""

    def describe(self) -> str:
        raise NotImplementedError

    def accept(self, value: Any) -> Any:
        raise NotImplementedError

    def fail(self, value: Any) -> Invalid:
        return Invalid(self.describe(), value)


@dataclass(frozen=True)
class Number(Rule):
    """A finite real number (not a bool), optionally an integer, within ``[low, high]`` (``*_open``: excluded)."""

    integer: bool = False
    low: float | None = None
    high: float | None = None
    low_open: bool = False
    high_open: bool = False

    def describe(self) -> str:
        kind = "integer" if self.integer else "number"
        if self.high is None and self.low == 0:
            return f"a positive {kind}" if self.low_open else f"a non-negative {kind}"
        if self.integer and self.high is None and self.low == 1 and not self.low_open:
            return "a positive integer"
        if self.low is not None and self.high is not None:
            left, right = "(" if self.low_open else "[", ")" if self.high_open else "]"
            return f"a {kind} in {left}{self.low:g}, {self.high:g}{right}"
        if self.low is not None:
            return f"a {kind} {'>' if self.low_open else '>='} {self.low:g}"
        if self.high is not None:
            return f"a {kind} {'<' if self.high_open else '<='} {self.high:g}"
        return f"a finite {kind}" if not self.integer else "an integer"

    def accept(self, value: Any) -> Any:
        if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value):
            raise self.fail(value)
        if self.integer:
            if not float(value).is_integer():
                raise self.fail(value)
            value = int(value)
        low_bad = self.low is not None and (value <= self.low if self.low_open else value < self.low)
        high_bad = self.high is not None and (value >= self.high if self.high_open else value > self.high)
        if low_bad or high_bad:
            raise self.fail(value)
        return value


@dataclass(frozen=True)
class Predicate(Rule):
    """A value ``test`` returns True for; ``description`` says what that is."""

    description: str
    test: Callable[[Any], bool]

    def describe(self) -> str:
        return self.description

    def accept(self, value: Any) -> Any:
        if not self.test(value):
            raise self.fail(value)
        return value


def choice(*options: Any) -> Rule:
    """One of a few values (strings, None)."""
    shown = repr(options[0]) if len(options) == 1 else f"one of {', '.join(str(o) for o in options)}"
    return Predicate(shown, lambda v: any(v is o or (isinstance(v, str) and v == o) for o in options))


def subclass(base: type, name: str = "") -> Rule:
    """A class derived from ``base`` (``name``: how the message names it; default its dotted path)."""
    return Predicate(
        f"a subclass of {name or f'{base.__module__}.{base.__qualname__}'}",
        lambda v: isinstance(v, type) and issubclass(v, base),
    )


@dataclass(frozen=True)
class AnyOf(Rule):
    """The first of ``rules`` that accepts the value."""

    rules: tuple[Rule, ...]

    def describe(self) -> str:
        return " or ".join(r.describe() for r in self.rules)

    def accept(self, value: Any) -> Any:
        for rule in self.rules:
            try:
                return rule.accept(value)
            except Invalid as exc:
                if exc.path:  # a mapping of the right kind with one bad entry: report that entry
                    raise
        raise self.fail(value)


def nullable(rule: Rule) -> Rule:
    """``rule`` or None."""
    return AnyOf((rule, choice(None)))


@dataclass(frozen=True)
class Schedule(Rule):
    """A learning-rate schedule (``lin_3e-4`` once parsed; any SB3 schedule) whose initial value ``start`` accepts."""

    start: Rule

    def describe(self) -> str:
        return f"a schedule lin_<x> with x {self.start.describe()} (e.g. lin_3e-4)"

    def accept(self, value: Any) -> Any:
        if isinstance(value, (str, type)) or not callable(value):
            raise self.fail(value)
        try:
            self.start.accept(value(1.0))
        except Invalid:
            raise self.fail(value) from None
        return value


@dataclass(frozen=True)
class Sizes(Rule):
    """Layer sizes: a list of positive integers, at least ``min_len`` of them."""

    min_len: int = 0

    def describe(self) -> str:
        return "a non-empty list of positive integers" if self.min_len else "a list of positive integers"

    def accept(self, value: Any) -> Any:
        if not isinstance(value, (list, tuple)) or len(value) < self.min_len:
            raise self.fail(value)
        try:
            return [Number(integer=True, low=1).accept(v) for v in value]
        except Invalid:
            raise self.fail(value) from None


@dataclass(frozen=True)
class Keyed(Rule):
    """A mapping; the entries named in ``rules`` are checked, others are left to the constructor (unless ``closed``)."""

    rules: Mapping[str, Rule]
    closed: bool = False
    what: str = "a mapping (dict(...))"

    def describe(self) -> str:
        return self.what

    def accept(self, value: Any) -> Any:
        if not isinstance(value, Mapping):
            raise self.fail(value)
        if self.closed and set(value) - set(self.rules):
            raise self.fail(value)
        out = dict(value)
        for key, rule in self.rules.items():
            if key in value:
                try:
                    out[key] = rule.accept(value[key])
                except Invalid as exc:
                    raise Invalid(exc.expected, exc.value, f"[{key!r}]{exc.path}") from None
        return out


@dataclass(frozen=True)
class EntCoef(Rule):
    """SAC's ``ent_coef``: a positive number, ``"auto"`` or ``"auto_<initial value>"`` (positive)."""

    def describe(self) -> str:
        return "a positive number, 'auto' or 'auto_<initial value>' (e.g. auto_0.1)"

    def accept(self, value: Any) -> Any:
        if isinstance(value, str):
            match = re.fullmatch(r"auto(?:_(?P<init>.+))?", value)
            init = match and match.group("init")
            try:
                if match and (init is None or float(init) > 0):
                    return value
            except ValueError:
                pass
            raise self.fail(value)
        try:
            return POSITIVE.accept(value)
        except Invalid:
            raise self.fail(value) from None


POSITIVE = Number(low=0, low_open=True)
NON_NEGATIVE = Number(low=0)
UNIT = Number(low=0, high=1)
POSITIVE_INT = Number(integer=True, low=1)
NON_NEGATIVE_INT = Number(integer=True, low=0)
FLAG = Predicate("true or false", lambda v: isinstance(v, bool))
LEARNING_RATE = AnyOf((POSITIVE, Schedule(POSITIVE)))
MAPPING = Keyed({})
NET_ARCH = AnyOf((Sizes(), Keyed({"pi": Sizes(), "qf": Sizes()}, closed=True, what="dict(pi=[...], qf=[...])")))
