"""The HOCBF rows encode ḧ + k2·ḣ + k1·h ≥ −ε exactly, for the double integrator."""

import pytest
import torch

from safe_torchrl.safety.barriers import gains_from_poles, hocbf_rows, row_count



@pytest.fixture(autouse=True)
def _float64():
    previous = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    yield
    torch.set_default_dtype(previous)

KW = dict(drone_radius=0.1, margin=0.05, u_max=0.02, v_max=0.1, k1=0.04, k2=0.4, k_v=1.0, team_mode="reciprocal")


def _barrier_derivatives(r0, w0, a, delta):
    """h, ḣ, ḧ at t=0 of h(t) = ‖r0 + w0 t + ½ a t²‖² − δ² (the relative motion), by autograd."""
    t = torch.zeros((), requires_grad=True)
    r = r0 + w0 * t + 0.5 * a * t * t
    h = r.square().sum() - delta**2
    (hd,) = torch.autograd.grad(h, t, create_graph=True)
    (hdd,) = torch.autograd.grad(hd, t)
    return h.detach(), hd.detach(), hdd.detach()


@pytest.mark.parametrize("dim", [2, 3])
def test_rows_are_the_hocbf_condition(dim):
    g = torch.Generator().manual_seed(dim)
    n, m = 4, 3
    p = torch.rand(n, dim, generator=g) * 2
    v = (torch.rand(n, dim, generator=g) - 0.5) * 0.1
    u = (torch.rand(n, dim, generator=g) - 0.5) * 0.04
    o = torch.rand(m, dim, generator=g) * 2
    R = torch.rand(m, generator=g) * 0.2 + 0.1
    G, h = hocbf_rows(p, v, o, R, **KW)
    assert G.shape == (n, row_count(m, n - 1, dim), dim + 1) and h.shape == G.shape[:-1]
    k1, k2 = KW["k1"], KW["k2"]
    slack_free = h - (G[..., :dim] * u.unsqueeze(-2)).sum(-1)  # value of row with ε = 0: must be ≥ 0
    for i in range(n):
        for k in range(m):  # obstacle rows: ψ2 = ḧ + k2 ḣ + k1 h of drone i vs obstacle k
            hh, hd, hdd = _barrier_derivatives(p[i] - o[k], v[i], u[i], 0.1 + R[k] + 0.05)
            torch.testing.assert_close(slack_free[i, k], hdd + k2 * hd + k1 * hh)
            assert G[i, k, -1] == -1
    # teammate rows: the two reciprocal halves add up to the joint condition
    for i in range(n):
        teammates = [j for j in range(n) if j != i]
        for j in teammates:
            hh, hd, hdd = _barrier_derivatives(p[i] - p[j], v[i] - v[j], u[i] - u[j], 0.2 + 0.05)
            row_i = m + teammates.index(j)
            row_j = m + [x for x in range(n) if x != j].index(i)
            torch.testing.assert_close(slack_free[i, row_i] + slack_free[j, row_j], hdd + k2 * hd + k1 * hh)
    # speed row: 2vᵀu ≤ k_v (v_max² − ‖v‖²), no slack
    speed = m + n - 1
    torch.testing.assert_close(slack_free[:, speed], KW["k_v"] * (0.1**2 - v.square().sum(-1)) - 2 * (v * u).sum(-1))
    assert (G[:, speed, -1] == 0).all()
    # box rows: ±u_c ≤ u_max, no slack
    box = G[:, speed + 1 :]
    assert (box[..., -1] == 0).all() and (h[:, speed + 1 :] == 0.02).all()
    torch.testing.assert_close(box[..., :dim].abs().sum(-2), torch.full((n, dim), 2.0))


def test_velocity_team_rows_add_up_to_the_pair_envelope():
    g = torch.Generator().manual_seed(7)
    n, dim, (ps, pf) = 4, 2, (0.1, 0.5)
    p, v = torch.rand(n, dim, generator=g) * 2, (torch.rand(n, dim, generator=g) - 0.5) * 0.1
    u = (torch.rand(n, dim, generator=g) - 0.5) * 0.04
    kw = {**KW, "team_mode": "velocity", "team_poles": (pf, ps)}  # order does not matter
    G, h = hocbf_rows(p, v, torch.zeros(0, dim), torch.zeros(0), **kw)
    row_value = h - (G[..., :dim] * u.unsqueeze(-2)).sum(-1)
    delta = 0.25
    for i in range(n):
        for j in range(n):
            if i == j:
                continue
            r = p[i] - p[j]
            psi_i = 2 * r @ v[i] + 0.5 * ps * (r @ r - delta**2)
            # ψ̇_i along the double integrator, by autograd in time (u_j does not enter)
            t = torch.zeros((), requires_grad=True)
            rt = r + (v[i] - v[j]) * t + 0.5 * (u[i] - u[j]) * t * t
            vit = v[i] + u[i] * t
            (dpsi,) = torch.autograd.grad(2 * rt @ vit + 0.5 * ps * (rt @ rt - delta**2), t)
            row = [x for x in range(n) if x != i].index(j)
            torch.testing.assert_close(row_value[i, row], dpsi + pf * psi_i)
    with pytest.raises(ValueError, match="team_poles"):
        hocbf_rows(p, v, torch.zeros(0, dim), torch.zeros(0), **{**KW, "team_mode": "velocity"})


def test_nearest_neighbours_and_sensing_radius():
    p = torch.tensor([[0.0, 0.0], [0.3, 0.0], [1.0, 0.0], [1.9, 0.0]])
    v = torch.zeros_like(p)
    o = torch.tensor([[0.0, 0.5], [1.9, 1.9]])
    R = torch.full((2,), 0.2)
    G, h = hocbf_rows(p, v, o, R, max_neighbours=1, max_obstacles=1, **KW)
    assert G.shape == (4, row_count(1, 1, 2), 3)
    # drone 0: nearest obstacle is (0, 0.5) -> row −2(p − o) = (0, 1); nearest teammate is drone 1
    torch.testing.assert_close(G[0, 0, :2], torch.tensor([0.0, 1.0]))
    torch.testing.assert_close(G[0, 1, :2], torch.tensor([0.6, 0.0]))
    G, h = hocbf_rows(p, v, o, R, sensing_radius=0.5, **KW)
    # drone 3 senses nothing: its obstacle and team rows are inert (0·z ≤ 1)
    assert (G[3, :5] == 0).all() and (h[3, :5] == 1).all()
    assert (G[0, 0] != 0).any()


def test_padding_with_inert_rows_keeps_the_projection():
    from safe_torchrl.safety import solve_qp

    g = torch.Generator().manual_seed(1)
    p, v = torch.rand(5, 3, 2, generator=g) * 2, (torch.rand(5, 3, 2, generator=g) - 0.5) * 0.1
    o, R = torch.rand(5, 2, 2, generator=g) * 2, torch.full((5, 2), 0.2)
    G, h = hocbf_rows(p, v, o, R, **KW)
    Gp, hp = hocbf_rows(p, v, o, R, n_rows=G.shape[-2] + 4, **KW)
    assert (Gp[..., -4:, :] == 0).all() and (hp[..., -4:] == 1).all()
    Q = torch.diag(torch.tensor([1.0, 1.0, 1e6]))
    q = torch.cat([-(torch.rand(5, 3, 2, generator=g) - 0.5) * 0.1, torch.zeros(5, 3, 1)], -1)
    torch.testing.assert_close(solve_qp(Q, q, Gp, hp), solve_qp(Q, q, G, h))
    with pytest.raises(ValueError, match="n_rows"):
        hocbf_rows(p, v, o, R, n_rows=3, **KW)


def test_gains_from_poles():
    assert gains_from_poles(0.2, 0.5) == pytest.approx((0.1, 0.7))
    with pytest.raises(ValueError, match="positive"):
        gains_from_poles(-1.0, 1.0)
