"""SwarmCritic: one set of parameters for any swarm, equivariant to the drones' order, centralised or not."""

import pytest
import torch

from safe_torchrl.critics import SwarmCritic
from safe_torchrl.encoders import SwarmEncoder


def _state(b, n, m, d, seed=0):
    g = torch.Generator().manual_seed(seed)
    r = lambda *s: torch.rand(*s, generator=g, dtype=torch.float64) * 3  # noqa: E731
    action = (torch.rand(b, n, d, generator=g, dtype=torch.float64) - 0.5) * 0.04
    return [r(b, n, d), r(b, n, d) * 0.03, r(b, n, d), r(b, m, d), 0.1 + r(b, m) * 0.05, action]


def _critic(d, centralized=True):
    torch.manual_seed(0)
    return SwarmCritic(SwarmEncoder(dim=d, sensing_radius=None, speed_scale=0.1), u_max=0.02,
                       centralized=centralized, hidden=(32, 16)).double()


@pytest.mark.parametrize("dim", [2, 3])
def test_one_critic_values_any_swarm_and_permuting_the_drones_permutes_the_values(dim):
    critic = _critic(dim)
    count = sum(p.numel() for p in critic.parameters())
    for n, m in ((1, 0), (3, 2), (7, 5), (16, 9)):
        q = critic.values(*_state(2, n, m, dim))
        assert q.shape == (2, n, 1) and bool(torch.isfinite(q).all())
    assert sum(p.numel() for p in critic.parameters()) == count
    p, v, t, o, R, a = _state(2, 6, 4, dim, seed=1)
    q = critic.values(p, v, t, o, R, a)
    perm = torch.randperm(6)
    torch.testing.assert_close(critic.values(p[:, perm], v[:, perm], t[:, perm], o, R, a[:, perm]), q[:, perm])


def test_the_centralised_critic_reads_the_teammates_actions_and_the_decentralised_one_does_not():
    state = _state(3, 5, 3, 2, seed=2)
    moved = [s.clone() for s in state]
    moved[-1][:, 1:] = -moved[-1][:, 1:]  # every teammate of drone 0 acts otherwise
    central, local = _critic(2), _critic(2, centralized=False)
    assert not torch.allclose(central.values(*moved)[:, 0], central.values(*state)[:, 0])
    torch.testing.assert_close(local.values(*moved)[:, 0], local.values(*state)[:, 0])


def test_gradients_reach_the_action_and_every_parameter():
    critic = _critic(2)
    *state, action = _state(4, 5, 3, 2, seed=3)
    action.requires_grad_(True)
    critic.values(*state, action).sum().backward()
    assert bool(torch.isfinite(action.grad).all()) and float(action.grad[:, 1:].abs().sum()) > 0
    for name, p in critic.named_parameters():
        assert p.grad is not None and bool(torch.isfinite(p.grad).all()), name


def test_a_bad_action_scale_is_refused():
    with pytest.raises(ValueError, match="SwarmCritic: u_max"):
        SwarmCritic(SwarmEncoder(), u_max=0.0)
