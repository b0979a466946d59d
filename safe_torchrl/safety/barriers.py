"""High-order CBF rows of the safety QP (paper §3.3 eq. 13, §4.3 eq. 32–35).

For drone i with state (p_i, v_i), decision z = (u_i, ε) and linear class-K functions with
gains K = [k1, k2] (poles p1, p2 of s² + k2 s + k1: k2 = p1 + p2, k1 = p1·p2), every barrier
h ≥ 0 of relative degree 2 gives the row ḧ + k2·ḣ + k1·h ≥ −ε, written as G z ≤ h:

* obstacle k, r = p_i − o_k, h = ‖r‖² − δ_k²:
  −2rᵀu − ε ≤ 2‖v_i‖² + 2k2·rᵀv_i + k1·h
* teammate j, r = p_i − p_j, w = v_i − v_j, h = ‖r‖² − δ_t². The pair's condition must be
  shared between two drones that each only choose their own action. Two splits:

  - ``team_mode="reciprocal"`` (the paper): drone i takes half of the second-order condition,
    −2rᵀu_i − ε ≤ ½(2‖w‖² + 2k2·rᵀw + k1·h); the halves add up to ḧ + k2ḣ + k1h ≥ 0.
    It needs both drones to be able to brake their half at every instant; a drone squeezed
    between teammates and an obstacle cannot, the QP turns infeasible and crowds collide
    (docs/design/safety_layer.md: 8 drones pushed at their centre).
  - ``team_mode="velocity"`` (default, ours): drone i keeps its *own* closing speed inside the
    envelope ψ_i = 2rᵀv_i + ½p_s·h ≥ 0 (p_s the slow pole, p_f the fast one), enforced by a
    first-order CBF row in u_i alone: ψ̇_i + p_f·ψ_i ≥ −ε, i.e.
    −2rᵀu_i − ε ≤ 2wᵀv_i + p_s·rᵀw + p_f·ψ_i. Since ψ_i + ψ_j = ḣ + p_s·h, both envelopes
    holding keeps ḣ ≥ −p_s·h, hence h ≥ 0. The neighbour's velocity enters, its acceleration
    does not, and braking (u ∝ −v_i) helps every row a drone is closing in on at once, so the
    rows stay feasible in crowds. For a static obstacle both forms are the same HOCBF.
* speed (relative degree 1, h = v_max² − ‖v‖²): 2vᵀu ≤ k_v·max(v_max² − ‖v‖², 0); no slack:
  u = 0 always satisfies it, so it never makes the QP infeasible;
* box: ±u_c ≤ u_max per axis, no slack.

Rows are padded to a fixed count with inert rows (0·z ≤ 1). The slack ε is the last variable;
the QP is feasible for every state (ε absorbs the barrier rows, u = 0 meets the others).
Safety in the sense of the HOCBF holds only where the optimal ε is 0.

The gains must give real poles (k2² ≥ 4·k1): the guarantee is the cascade ψ = ḣ + p1·h ≥ 0,
then h ≥ 0, which needs p1, p2 real and positive. Options that would drop barrier rows
silently (a sensing radius ≤ 0, zero nearest neighbours/obstacles) are refused.
"""

from __future__ import annotations

import functools
import math
from typing import Optional, Tuple

import torch

from safe_torchrl.safety._validation import _check_row_options, _is_finite, _is_int, _require

__all__ = ["hocbf_rows", "row_count", "gains_from_poles", "continuous_margin_needed"]


def gains_from_poles(p1: float, p2: float) -> Tuple[float, float]:
    """(k1, k2) for the characteristic polynomial (s + p1)(s + p2); real poles p > 0 (1/s)."""
    if not (_is_finite(p1) and _is_finite(p2) and p1 > 0 and p2 > 0):
        raise ValueError(f"poles must be finite and positive, got {p1!r}, {p2!r}")
    return p1 * p2, p1 + p2


def row_count(n_obstacle_rows: int, n_team_rows: int, dim: int) -> int:
    """Rows per drone: obstacles + teammates + speed + 2·dim box rows."""
    return n_obstacle_rows + n_team_rows + 1 + 2 * dim


def _nearest(dist: torch.Tensor, k: int) -> torch.Tensor:
    """Indices of the k smallest entries of the last dim (all when k ≥ size)."""
    return dist.topk(min(k, dist.shape[-1]), dim=-1, largest=False).indices


def hocbf_rows(
    position: torch.Tensor,
    velocity: torch.Tensor,
    obstacle_position: torch.Tensor,
    obstacle_radius: torch.Tensor,
    *,
    drone_radius: float,
    margin: float,
    u_max: float,
    v_max: float,
    k1: float,
    k2: float,
    k_v: float = 1.0,
    max_neighbours: Optional[int] = None,
    max_obstacles: Optional[int] = None,
    sensing_radius: Optional[float] = None,
    team_mode: str = "reciprocal",
    team_poles: Optional[Tuple[float, float]] = None,
    n_rows: Optional[int] = None,
) -> Tuple[torch.Tensor, torch.Tensor]:
    """Build (G, h) of every drone's safety QP.

    Args:
        position, velocity: [*B, N, d]; obstacle_position: [*B, M, d]; obstacle_radius: [*B, M].
        drone_radius, margin: δ_t = 2·r_d + margin, δ_k = r_d + R_k + margin.
        u_max, v_max: box bound per axis and speed limit.
        k1, k2: HOCBF gains; k_v: gain of the speed row.
        max_neighbours / max_obstacles: keep only the nearest ones (bounds the row count as
            N and M grow); sensing_radius: neighbours and obstacles whose surface is farther
            than this get inert rows.
        team_mode, team_poles: how teammates share a pair's condition (see the module docstring).
        n_rows: pad with inert rows (0·z ≤ 1) to this many rows, e.g. to batch scenes of
            different sizes into one QP call.

    Returns:
        G [*B, N, m, d+1], h [*B, N, m] with m = :func:`row_count`; the last column is −1 on
        barrier rows (the slack) and 0 elsewhere.

    Raises:
        ValueError: an option out of its range (naming it, its rule and its value): radii, bounds
            and gains must be finite and > 0 (margin ≥ 0), k1/k2 must give real poles
            (k2² ≥ 4·k1), max_neighbours/max_obstacles None or an int ≥ 1, sensing_radius None
            or > 0, team_poles two finite poles > 0, n_rows None or an int.
    """
    _check_row_options("hocbf_rows", drone_radius=drone_radius, margin=margin, u_max=u_max, v_max=v_max, k1=k1,
                       k2=k2, k_v=k_v, max_neighbours=max_neighbours, max_obstacles=max_obstacles,
                       sensing_radius=sensing_radius, team_mode=team_mode, team_poles=team_poles)
    _require(n_rows is None or _is_int(n_rows), "hocbf_rows", "n_rows", "None or an int", n_rows)
    return _hocbf_rows(position, velocity, obstacle_position, obstacle_radius, drone_radius=drone_radius, margin=margin,
                       u_max=u_max, v_max=v_max, k1=k1, k2=k2, k_v=k_v, max_neighbours=max_neighbours,
                       max_obstacles=max_obstacles, sensing_radius=sensing_radius, team_mode=team_mode,
                       team_poles=team_poles, n_rows=n_rows)


def _hocbf_rows(position, velocity, obstacle_position, obstacle_radius, *, drone_radius, margin, u_max, v_max, k1, k2,
                k_v=1.0, max_neighbours=None, max_obstacles=None, sensing_radius=None, team_mode="reciprocal",
                team_poles=None, n_rows=None) -> Tuple[torch.Tensor, torch.Tensor]:
    """:func:`hocbf_rows` on options already checked (the layer checks its own once, at construction)."""
    if team_mode == "velocity":
        team_poles = (min(team_poles), max(team_poles))
    *batch, n, d = position.shape
    device = position.device
    rows_G, rows_h = [], []

    # obstacle rows
    if obstacle_position.shape[-2] > 0:
        r = position.unsqueeze(-2) - obstacle_position.unsqueeze(-3)  # [*B, N, M, d]
        delta = drone_radius + obstacle_radius.unsqueeze(-2) + margin  # [*B, 1, M]
        dist2 = _dot(r, r)
        if max_obstacles is not None and max_obstacles < r.shape[-2]:
            idx = _nearest(dist2, max_obstacles)
            r, dist2 = _take(r, idx), dist2.gather(-1, idx)
            delta = delta.expand(*batch, n, delta.shape[-1]).gather(-1, idx)
        v = velocity.unsqueeze(-2)
        bound = 2 * _dot(v, v) + 2 * k2 * _dot(r, v) + k1 * (dist2 - delta.square())
        G, bound = _slack_rows(r, dist2, delta, bound, sensing_radius)
        rows_G.append(G)
        rows_h.append(bound)

    # teammate rows
    if n > 1:
        if max_neighbours is None or max_neighbours >= n - 1:
            # every teammate, in index order: the N(N−1) ordered pairs picked by two fixed index
            # lists (cheaper than forming all N² differences and gathering)
            me, other = _pairs(n, device)
            r = (position.index_select(-2, me) - position.index_select(-2, other)).unflatten(-2, (n, n - 1))
            w = (velocity.index_select(-2, me) - velocity.index_select(-2, other)).unflatten(-2, (n, n - 1))
            dist2 = _dot(r, r)
        else:
            # the nearest ones (self excluded by an infinite distance)
            r = position.unsqueeze(-2) - position.unsqueeze(-3)  # [*B, N, N, d], r[i, j] = p_i − p_j
            w = velocity.unsqueeze(-2) - velocity.unsqueeze(-3)
            dist2 = _dot(r, r)
            eye = torch.eye(n, dtype=torch.bool, device=device)
            idx = _nearest(dist2.masked_fill(eye, float("inf")), max_neighbours)  # [*B, N, k]
            r, w, dist2 = _take(r, idx), _take(w, idx), dist2.gather(-1, idx)
        delta_t = 2 * drone_radius + margin
        h_team = dist2 - delta_t**2
        if team_mode == "reciprocal":
            bound = 0.5 * (2 * _dot(w, w) + 2 * k2 * _dot(r, w) + k1 * h_team)
        else:  # "velocity": drone i keeps ψ = 2rᵀv_i + ½·p_slow·h ≥ 0 with a first-order row in u_i
            p_slow, p_fast = team_poles
            v_i = velocity.unsqueeze(-2)
            psi = 2 * _dot(r, v_i) + 0.5 * p_slow * h_team
            bound = 2 * _dot(w, v_i) + p_slow * _dot(r, w) + p_fast * psi
        G, bound = _slack_rows(r, dist2, delta_t, bound, sensing_radius)
        rows_G.append(G)
        rows_h.append(bound)

    return _with_speed_and_box(rows_G, rows_h, velocity, u_max=u_max, v_max=v_max, k_v=k_v, n_rows=n_rows)


def _with_speed_and_box(rows_G, rows_h, velocity, *, u_max, v_max, k_v, n_rows) -> Tuple[torch.Tensor, torch.Tensor]:
    """The barrier rows followed by the speed row and the 2·d box rows (neither has slack; u = 0 meets
    both, and so does braking), padded with inert rows (0·z ≤ 1) to ``n_rows``."""
    *batch, n, d = velocity.shape
    dtype, device = velocity.dtype, velocity.device
    zeros = velocity.new_zeros(*batch, n, 1)
    rows_G.append(torch.cat([2 * velocity, zeros], dim=-1).unsqueeze(-2))
    rows_h.append((k_v * (v_max**2 - _dot(velocity, velocity)).clamp_min(0)).unsqueeze(-1))
    eye_d = torch.eye(d, dtype=dtype, device=device)
    box = torch.cat([torch.cat([eye_d, -eye_d]), torch.zeros(2 * d, 1, dtype=dtype, device=device)], dim=-1)
    rows_G.append(box.expand(*batch, n, 2 * d, d + 1))
    rows_h.append(velocity.new_full((*batch, n, 2 * d), u_max))
    G, h = torch.cat(rows_G, dim=-2), torch.cat(rows_h, dim=-1)
    if n_rows is not None:
        pad = n_rows - G.shape[-2]
        if pad < 0:
            raise ValueError(f"n_rows={n_rows} is fewer than the {G.shape[-2]} rows this scene needs")
        G = torch.cat([G, G.new_zeros(*G.shape[:-2], pad, d + 1)], dim=-2)
        h = torch.cat([h, h.new_ones(*h.shape[:-1], pad)], dim=-1)
    return G, h


_PAIRS: dict = {}


def _pairs(n: int, device) -> Tuple[torch.Tensor, torch.Tensor]:
    """(i, j) for every ordered pair i ≠ j, i-major (j in index order), as two index vectors."""
    key = (n, str(device))
    if key not in _PAIRS:
        me = torch.arange(n, device=device).repeat_interleave(n - 1)
        other = torch.tensor([j for i in range(n) for j in range(n) if j != i], dtype=torch.long, device=device)
        _PAIRS[key] = (me, other)
    return _PAIRS[key]


def _dot(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Σ_k a_k b_k over the last (coordinate) axis, broadcasting.

    Written out per coordinate: on CPU a reduction over a trailing axis of length 2–3 costs
    ~10× the few element-wise ops it stands for.
    """
    out = a[..., 0] * b[..., 0]
    for k in range(1, max(a.shape[-1], b.shape[-1])):
        out = out + a[..., k] * b[..., k]
    return out


def _take(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """x [..., K, d] at the entities idx [..., k] -> [..., k, d]."""
    return x.gather(-2, idx.unsqueeze(-1).expand(*idx.shape, x.shape[-1]))


def _slack_rows(r, dist2, delta, bound, sensing_radius) -> Tuple[torch.Tensor, torch.Tensor]:
    """Rows −2rᵀu − ε ≤ bound, inert (0·z ≤ 1) where the surface is beyond the sensing radius."""
    G = torch.cat([-2 * r, -torch.ones_like(dist2).unsqueeze(-1)], dim=-1)
    if sensing_radius is not None:
        far = (dist2.sqrt() - delta > sensing_radius).unsqueeze(-1)
        G, bound = G.masked_fill(far, 0.0), bound.masked_fill(far.squeeze(-1), 1.0)
    return G, bound


_PHASES = 64


def _head_on_overshoot(delta: float, *, dt: float, v_lim: float, u_lim: float, k1: float, k2: float) -> float:
    """How far past the barrier (δ − smallest centre distance, km) the sampled head-on approach goes.

    One radial coordinate ρ at full inward thrust, projected each period onto the continuous-time row
    u ≥ −(2ρ̇² + 2k2·ρρ̇ + k1(ρ² − δ²))/(2ρ) and the box |u| ≤ u_lim, held for dt (ZOH), speed clamped to
    v_lim, from full speed far out; the worst of :data:`_PHASES` starts spread over one period's travel
    (where the samples fall against the barrier matters). ``inf`` where it reaches the centre.
    """
    far = delta + 2 * v_lim**2 / u_lim + 10 * v_lim * dt
    return max(_approach(far + v_lim * dt * k / _PHASES, delta, dt=dt, v_lim=v_lim, u_lim=u_lim, k1=k1, k2=k2)
               for k in range(_PHASES))


def _approach(rho: float, delta: float, *, dt, v_lim, u_lim, k1, k2) -> float:
    rate = -v_lim
    lowest = rho
    for _ in range(20000):
        bound = -(2 * rate * rate + 2 * k2 * rho * rate + k1 * (rho * rho - delta * delta)) / (2 * rho)
        u = min(max(-u_lim, bound), u_lim)
        rho, rate = rho + rate * dt + 0.5 * dt * dt * u, max(-v_lim, min(v_lim, rate + dt * u))
        if rho <= 0:
            return math.inf
        lowest = min(lowest, rho)
        if rate >= -1e-9 * v_lim:  # turned back or come to rest
            break
    return delta - lowest


@functools.lru_cache(maxsize=256)
def continuous_margin_needed(drone_radius: float, *, dt: float, v_max: float, u_max: float, k1: float,
                             k2: float) -> float:
    """The smallest margin (km) with which the continuous-time rows, sampled every ``dt``, keep a
    head-on approach out of contact: a drone at full speed at an obstacle of any radius (the worst is
    radius 0) and two drones at each other (relative speed and thrust doubled; both team splits give
    the same radial row). Necessary, not sufficient: sliding along a barrier and crowds can go
    deeper (the discrete-time rows have the guarantee). ``inf`` where no margin helps.
    """
    cases = [(drone_radius, v_max, u_max), (2 * drone_radius, 2 * v_max, 2 * u_max)]  # (contact distance, speed, thrust)
    need = 0.0
    for contact, v_lim, u_lim in cases:
        margin = 0.0
        for _ in range(50):  # the overshoot shrinks as δ grows: iterate m ← overshoot(contact + m)
            over = _head_on_overshoot(contact + margin, dt=dt, v_lim=v_lim, u_lim=u_lim, k1=k1, k2=k2)
            if not math.isfinite(over) or over <= margin * (1 + 1e-9):
                break
            margin = over
        if not math.isfinite(over):
            return math.inf
        need = max(need, margin)
    return need
