"""HOCBFSafetyTransform's intervention penalty: r ← r − λ‖u_safe − u‖²/u_max², opt-in.

Properties on short rollouts of the same scenes (env seed) and the same policy actions: λ = 0 changes
nothing, bit for bit, and the reward is the env's own for the executed action; λ > 0 changes only the
reward, by exactly λ·intervention²/u_max² (the layer's ‖u_safe − u‖), 0 where the shield left the action
alone and < 0 where it changed it; the specs hold; bad values are refused.
"""

import math
import re

import pytest
import torch
from torchrl.envs.utils import check_env_specs

from safe_torchrl.envs import DroneScenario, MultiDroneEnv
from safe_torchrl.safety import HOCBFSafetyLayer, HOCBFSafetyTransform

pytestmark = pytest.mark.usefixtures("one_thread")

SC = DroneScenario()
B, T = 8, 30  # T < max_steps: no episode ends inside a rollout
ACTION, SAFE = ("agents", "action"), ("next", "agents", "safe_action")
REWARD, INTERVENTION = ("next", "agents", "reward"), ("next", "agents", "shield", "intervention")


@pytest.fixture(scope="module")
def actions():
    """[T, B, N, d] policy actions uniform in the box ±u_max (the env's action spec)."""
    g = torch.Generator().manual_seed(0)
    return (torch.rand(T, B, SC.n_drones, SC.dim, generator=g) * 2 - 1) * SC.u_max


def shielded(**kwargs):
    return MultiDroneEnv(SC, num_envs=B, seed=0).append_transform(HOCBFSafetyTransform.from_scenario(SC, **kwargs))


def replay(env, actions):
    """The env's rollout under a policy that plays ``actions`` [T, ...] in order."""
    steps = iter(actions)

    def policy(td):
        return td.set(ACTION, next(steps).clone())

    return env.rollout(len(actions), policy=policy, break_when_any_done=False)


@pytest.fixture(scope="module")
def plain(actions):
    """The shielded rollout with the default transform (no penalty)."""
    return replay(shielded(), actions)


def test_zero_penalty_changes_nothing_and_the_reward_is_the_envs(actions, plain):
    zero = replay(shielded(intervention_penalty=0.0), actions)
    assert set(zero.keys(True, True)) == set(plain.keys(True, True))
    for key in plain.keys(True, True):
        assert torch.equal(zero[key], plain[key]), key
    # the unshielded env given the executed actions: the same scenes, states and rewards, bit for bit
    bare = replay(MultiDroneEnv(SC, num_envs=B, seed=0), plain[SAFE].transpose(0, 1))
    assert torch.equal(bare[REWARD], plain[REWARD])
    assert torch.equal(bare["next", "agents", "observation"], plain["next", "agents", "observation"])


@pytest.mark.parametrize("lam", [0.5, 3.0])
def test_the_penalty_is_lambda_times_the_squared_intervention(actions, plain, lam):
    taught = replay(shielded(intervention_penalty=lam), actions)
    for key in plain.keys(True, True):  # the same run in everything but the reward
        if key != REWARD:
            assert torch.equal(taught[key], plain[key]), key
    intervention = plain[INTERVENTION]  # [B, T, N, 1]
    term = (lam / SC.u_max**2) * intervention.square()
    assert torch.equal(taught[REWARD], plain[REWARD] - term)  # exactly what the transform subtracts
    # ... which is λ‖u_safe − u‖²/u_max² of the rollout's own keys: the policy's action and the executed one
    u, u_safe = plain[ACTION], plain[SAFE]
    by_hand = lam * (u_safe - u).square().sum(-1, keepdim=True) / SC.u_max**2
    torch.testing.assert_close(term, by_hand, rtol=1e-5, atol=0)
    diff = taught[REWARD] - plain[REWARD]
    torch.testing.assert_close(diff, -by_hand, rtol=1e-4, atol=1e-6)  # up to the reward's rounding
    untouched = (u_safe == u).all(-1, keepdim=True)
    assert 0 < int(untouched.sum()) < untouched.numel()  # both kinds of step are tested
    assert bool((diff[untouched] == 0).all()) and bool((term[untouched] == 0).all())
    assert bool((diff[~untouched] < 0).all())
    assert float(term.max()) <= 4 * SC.dim * lam  # the box's bound: every action here lies in it


def test_the_specs_hold_and_the_reward_spec_is_unchanged():
    env = shielded(intervention_penalty=1.0)
    check_env_specs(env)
    assert env.full_reward_spec == MultiDroneEnv(SC, num_envs=B, seed=0).full_reward_spec


BAD = [-0.1, -1, math.nan, math.inf, -math.inf, True, "0.1", None]


@pytest.mark.parametrize("value", BAD, ids=[repr(v) for v in BAD])
def test_a_bad_penalty_is_refused_naming_it(value):
    rule = f"HOCBFSafetyTransform: intervention_penalty must be a finite number >= 0, got {value!r}"
    with pytest.raises(ValueError, match=re.escape(rule)):
        HOCBFSafetyTransform.from_scenario(SC, intervention_penalty=value)
    with pytest.raises(ValueError, match=re.escape(rule)):
        HOCBFSafetyTransform(HOCBFSafetyLayer.from_scenario(SC), intervention_penalty=value)


def test_from_scenario_gives_the_penalty_to_the_transform_not_the_layer():
    t = HOCBFSafetyTransform.from_scenario(SC, intervention_penalty=0.3, reward_key=("agents", "bonus"),
                                           poles=(0.3, 0.3))
    assert t.intervention_penalty == 0.3 and t.reward_key == ("agents", "bonus")
    assert not hasattr(t.layer, "intervention_penalty") and t.layer.row_kwargs["k1"] == pytest.approx(0.09)
    assert "intervention_penalty=0.3" in repr(t)
    assert "intervention_penalty" not in repr(HOCBFSafetyTransform.from_scenario(SC))
    with pytest.raises(ValueError, match="HOCBFSafetyTransform: reward_key must be "):
        HOCBFSafetyTransform.from_scenario(SC, reward_key=["agents", "reward"])
    with pytest.raises(ValueError, match="HOCBFSafetyTransform: safe_action_key must differ from reward_key"):
        HOCBFSafetyTransform.from_scenario(SC, intervention_penalty=1.0, safe_action_key=("agents", "reward"))


def test_a_reward_key_the_env_lacks_fails_at_the_first_step_naming_it():
    env = shielded(intervention_penalty=1.0, reward_key=("agents", "bonus"))
    td = env.reset()
    with pytest.raises(KeyError, match=re.escape("at ('next', 'agents', 'bonus'), which the env's step did not write")):
        env.rand_step(td)
    shielded(reward_key=("agents", "bonus")).rollout(2)  # λ = 0 never reads it
