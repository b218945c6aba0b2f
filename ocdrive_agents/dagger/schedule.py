"""Beta schedules of DAgger: the probability ``beta_i`` that the expert acts in round ``i``.

Round 0 is pure expert data, ``beta_0 = 1``; every value is clamped to [0, 1].

* ``linear``: ``beta_i = max(0, 1 - i / N)``, ``N`` > 0 (default: the number of rounds, so the
  last round is the learner alone). E.g. 3 rounds: 1, 2/3, 1/3, 0.
* ``exponential``: ``beta_i = p ** i``, ``p`` in [0, 1] (default 0.5): 1, 0.5, 0.25, 0.125, ...

As in the ``imitation`` library, a schedule is a callable of the round index
(:class:`LinearBeta`, :class:`ExponentialBeta`); :func:`make_schedule` builds one from the
command's ``--beta`` and ``--beta-param``, :func:`beta_schedule` gives one value.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np

from ocdrive_agents.dagger.mixture import DaggerError

BETA_KINDS: tuple[str, ...] = ("linear", "exponential")
"""The schedules ``--beta`` names."""

DEFAULT_EXPONENTIAL_P = 0.5
"""``p`` of the exponential schedule when ``--beta-param`` is not given."""


def _whole(name: str, value, low: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
        raise DaggerError(f"{name}={value!r} must be a whole number >= {low}")
    return int(value)


def _finish(round_index: int, beta: float) -> float:
    """``beta_0 = 1``; later values clamped to [0, 1]."""
    if _whole("round_index", round_index, 0) == 0:
        return 1.0
    return float(min(1.0, max(0.0, beta)))


@dataclass(frozen=True)
class LinearBeta:
    """``beta_i = max(0, 1 - i / n)``: the expert hands over evenly and is gone from round ``n`` on."""

    n: float
    """the round where beta reaches 0 (> 0; need not be whole)"""

    def __post_init__(self) -> None:
        if not float(self.n) > 0:
            raise DaggerError(f"beta_param={self.n!r} is out of range for the linear schedule: it is N in "
                              "beta_i = 1 - i/N (the round where beta reaches 0), give N > 0")

    def __call__(self, round_index: int) -> float:
        return _finish(round_index, 1.0 - round_index / float(self.n))


@dataclass(frozen=True)
class ExponentialBeta:
    """``beta_i = p ** i``: the expert's share shrinks by the factor ``p`` every round."""

    p: float = DEFAULT_EXPONENTIAL_P
    """the decay per round, in [0, 1]"""

    def __post_init__(self) -> None:
        if not 0.0 <= float(self.p) <= 1.0:
            raise DaggerError(f"beta_param={self.p!r} is out of range for the exponential schedule: beta_i = p**i "
                              "must stay in [0, 1], give p in [0, 1]")

    def __call__(self, round_index: int) -> float:
        return _finish(round_index, float(self.p) ** round_index)


def make_schedule(kind: str, param: float | None, rounds: int) -> Callable[[int], float]:
    """The schedule ``kind`` (one of :data:`BETA_KINDS`) with parameter ``param`` (None: its
    default) for a run of ``rounds`` rounds after round 0. Raises :class:`DaggerError` for an
    unknown kind, a bad ``rounds`` or a parameter that gives a beta outside [0, 1]."""
    if kind not in BETA_KINDS:
        raise DaggerError(f"beta={kind!r} is not a schedule; choose one of {', '.join(BETA_KINDS)}")
    rounds = _whole("rounds", rounds, 1)
    if param is not None and (isinstance(param, bool) or not isinstance(param, (int, float, np.floating, np.integer))
                              or not math.isfinite(float(param))):
        raise DaggerError(f"beta_param={param!r} must be a finite number")
    if kind == "linear":
        return LinearBeta(rounds if param is None else param)
    return ExponentialBeta(DEFAULT_EXPONENTIAL_P if param is None else param)


def beta_schedule(kind: str, param: float | None, round_index: int, rounds: int) -> float:
    """The probability that the expert acts in round ``round_index`` (see the module docstring).

    ``beta_0 = 1``; linear ``max(0, 1 - i / N)`` with ``N = param`` (default ``rounds``);
    exponential ``p ** i`` with ``p = param`` in [0, 1] (default 0.5). Raises :class:`DaggerError`
    for an unknown kind or a parameter that gives a beta outside [0, 1].
    """
    if kind in BETA_KINDS:
        _whole("rounds", rounds, 1)
        _whole("round_index", round_index, 0)
    return make_schedule(kind, param, rounds)(round_index)


__all__ = ["BETA_KINDS", "DEFAULT_EXPONENTIAL_P", "LinearBeta", "ExponentialBeta", "make_schedule", "beta_schedule"]
