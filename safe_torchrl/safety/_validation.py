"""Argument checks of the safety package: one rule per kind of argument, one message format.

Every public constructor and function of ``safe_torchrl.safety`` (and of the modules built on it)
checks its arguments here, so that a bad value is refused at the call, naming the owner, the
argument, the rule and the value: ``"HOCBFSafetyLayer: margin must be a finite number >= 0, got -1"``.
"""

from __future__ import annotations

import math
import numbers
from typing import Tuple

def _is_finite(value) -> bool:
    """A real number (not a bool), finite."""
    return isinstance(value, numbers.Real) and not isinstance(value, bool) and math.isfinite(value)


def _is_int(value) -> bool:
    """An integer (not a bool)."""
    return isinstance(value, numbers.Integral) and not isinstance(value, bool)


def _require(ok: bool, owner: str, name: str, rule: str, value) -> None:
    if not ok:
        raise ValueError(f"{owner}: {name} must be {rule}, got {value!r}")


def _check_positive(owner: str, name: str, value, *, optional: bool = False, strict: bool = True) -> None:
    """``value`` is a finite number > 0 (≥ 0 unless ``strict``), or None where ``optional``."""
    if optional and value is None:
        return
    rule = ("None or " if optional else "") + ("a finite number > 0" if strict else "a finite number >= 0")
    _require(_is_finite(value) and (value > 0 if strict else value >= 0), owner, name, rule, value)


def _check_count(owner: str, name: str, value) -> None:
    """``value`` is None (no bound) or an int ≥ 1."""
    _require(value is None or (_is_int(value) and value >= 1), owner, name, "None or an int >= 1", value)


def _check_choice(owner: str, name: str, value, choices: tuple) -> None:
    _require(isinstance(value, str) and value in choices, owner, name, f"one of {choices}", value)


def _check_poles(owner: str, poles) -> Tuple[float, float]:
    """Two finite real poles > 0 (1/s), as a tuple of floats."""
    try:
        pair = tuple(poles)
    except TypeError:
        pair = ()
    _require(len(pair) == 2 and all(_is_finite(p) and p > 0 for p in pair), owner, "poles",
             "two finite numbers > 0 (real poles, 1/s)", poles)
    return float(pair[0]), float(pair[1])


def _check_gains(owner: str, k1, k2) -> None:
    """k1, k2 finite > 0 with real poles: k2² ≥ 4·k1 (a relative 1e-12 spares equal poles' round-off)."""
    _check_positive(owner, "k1", k1)
    _check_positive(owner, "k2", k2)
    if k2 * k2 < 4 * k1 * (1 - 1e-12):
        raise ValueError(f"{owner}: k1, k2 must give real poles (k2² >= 4·k1, the HOCBF cascade needs them), "
                         f"got k1={k1!r}, k2={k2!r} (k2² = {k2 * k2:.6g} < 4·k1 = {4 * k1:.6g}: complex poles)")


_TEAM_MODES = ("reciprocal", "velocity")


def _check_row_options(owner: str, *, drone_radius, margin, u_max, v_max, k1, k2, k_v, max_neighbours,
                       max_obstacles, sensing_radius, team_mode, team_poles) -> None:
    """The rules of :func:`hocbf_rows`' options (shared with the layer, which names itself as ``owner``)."""
    _check_positive(owner, "drone_radius", drone_radius)
    _check_positive(owner, "margin", margin, strict=False)
    _check_positive(owner, "u_max", u_max)
    _check_positive(owner, "v_max", v_max)
    _check_gains(owner, k1, k2)
    _check_positive(owner, "k_v", k_v)
    _check_count(owner, "max_neighbours", max_neighbours)
    _check_count(owner, "max_obstacles", max_obstacles)
    _check_positive(owner, "sensing_radius", sensing_radius, optional=True)
    _check_choice(owner, "team_mode", team_mode, _TEAM_MODES)
    if team_mode == "velocity":
        if team_poles is None:
            raise ValueError(f"{owner}: team_mode='velocity' needs team_poles=(p_slow, p_fast)")
        _check_poles(owner, team_poles)
