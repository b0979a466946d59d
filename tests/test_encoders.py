"""SwarmEncoder: one set of parameters for any swarm, invariant to the order of teammates and obstacles."""

import pytest
import torch

from safe_torchrl.encoders import SwarmEncoder


def _state(b, n, m, d, seed=0):
    g = torch.Generator().manual_seed(seed)
    r = lambda *s: torch.rand(*s, generator=g, dtype=torch.float64) * 3  # noqa: E731
    return r(b, n, d), r(b, n, d) * 0.03, r(b, n, d), r(b, m, d), 0.1 + r(b, m) * 0.05


@pytest.mark.parametrize("dim", [2, 3])
def test_one_encoder_reads_any_swarm_and_its_parameters_do_not_depend_on_it(dim):
    enc = SwarmEncoder(dim=dim, sensing_radius=None).double()
    count = sum(p.numel() for p in enc.parameters())
    for n, m in ((1, 0), (2, 1), (6, 4), (24, 16)):
        out = enc.embed(*_state(3, n, m, dim))
        assert out.shape == (3, n, 64) and bool(torch.isfinite(out).all())
    assert sum(p.numel() for p in enc.parameters()) == count


@pytest.mark.parametrize("dim", [2, 3])
def test_teammate_and_obstacle_order_do_not_matter_and_drone_order_permutes(dim):
    enc = SwarmEncoder(dim=dim, k_teammates=3, k_obstacles=2, sensing_radius=None).double()
    p, v, t, o, R = _state(2, 7, 5, dim, seed=1)
    out = enc.embed(p, v, t, o, R)
    perm_o = torch.randperm(5)
    torch.testing.assert_close(enc.embed(p, v, t, o[:, perm_o], R[:, perm_o]), out)
    perm = torch.randperm(7)
    torch.testing.assert_close(enc.embed(p[:, perm], v[:, perm], t[:, perm], o, R), out[:, perm])


def test_bodies_beyond_the_sensing_radius_or_past_k_are_not_seen():
    enc = SwarmEncoder(dim=2, k_teammates=1, k_obstacles=1, sensing_radius=0.5).double()
    p = torch.tensor([[[0.0, 0.0], [0.3, 0.0], [5.0, 5.0]]], dtype=torch.float64)
    v, t = torch.zeros_like(p), p + torch.tensor([1.0, 0.0], dtype=torch.float64)
    o, R = torch.tensor([[[0.0, 0.4], [0.0, 3.0]]], dtype=torch.float64), torch.tensor([[0.1, 0.1]], dtype=torch.float64)
    base = enc.embed(p, v, t, o, R)
    far = p.clone()
    far[0, 2] = torch.tensor([9.0, -4.0])  # the far drone moves: drones 0 and 1 see nothing new
    moved = enc.embed(far, v, far + torch.tensor([1.0, 0.0], dtype=torch.float64), o, R)
    torch.testing.assert_close(moved[:, :2], base[:, :2])
    o2 = o.clone()
    o2[0, 1] = torch.tensor([0.0, 8.0])  # the second obstacle: beyond k = 1 and the radius for everyone
    torch.testing.assert_close(enc.embed(p, v, t, o2, R), base)
    assert not torch.allclose(enc.embed(p, v, t, o + 0.1, R)[:, 0], base[:, 0])  # the near one is seen


def test_bad_arguments_are_refused():
    for kw, name in [(dict(dim=4), "dim"), (dict(k_teammates=0), "k_teammates"), (dict(sensing_radius=0), "sensing_radius"),
                     (dict(embedding_size=True), "embedding_size")]:
        with pytest.raises(ValueError, match=f"SwarmEncoder: {name}"):
            SwarmEncoder(**kw)


def test_gradients_reach_every_parameter_and_are_finite():
    enc = SwarmEncoder(dim=2).double()
    enc.embed(*_state(4, 5, 3, 2)).square().sum().backward()
    for name, p in enc.named_parameters():
        assert p.grad is not None and bool(torch.isfinite(p.grad).all()), name
    assert any(float(p.grad.abs().sum()) > 0 for p in enc.phi_team.parameters())
    assert any(float(p.grad.abs().sum()) > 0 for p in enc.phi_obstacle.parameters())
