"""The VMAS shield's discrete-time rows: exact for VMAS's semi-implicit step, world bounds as walls,
agents that do not collide left out, scripted agents and unmodelled forces refused by name."""

import pytest

pytest.importorskip("vmas", reason="vmas is an optional extra (pip install 'safe_torchrl[vmas]')")

import torch
from tensordict.nn import TensorDictModule
from torchrl.envs import TransformedEnv
from torchrl.envs.libs.vmas import VmasEnv

from safe_torchrl.integrations.vmas import (
    BesideLineScenario,
    ObstacleNavigationScenario,
    VmasShield,
    VmasState,
    passage_waypoint_policy,
    toward_centre_policy,
    toward_nearest_policy,
    toward_scripted_policy,
    zero_policy,
)
from safe_torchrl.safety.discrete import StepModel

pytestmark = pytest.mark.usefixtures("one_thread")


def _env(transform, num_envs=16, seed=0, **kwargs):
    kwargs.setdefault("n_agents", 4)
    kwargs.setdefault("n_obstacles", 4)
    return TransformedEnv(VmasEnv(ObstacleNavigationScenario(), num_envs=num_envs, seed=seed, **kwargs), transform)


def toward_corner_policy(env):
    """Every agent at full force towards the (+x, +y) corner."""
    high = env.full_action_spec["agents", "action"].space.high

    def act(p):
        return high.expand_as(p).clone()

    return TensorDictModule(act, in_keys=[("agents", "position")], out_keys=[("agents", "action")])


def _run(env, policy, steps=100):
    with torch.no_grad():
        return env.rollout(steps, policy, break_when_any_done=False)


def test_semi_implicit_step_model_is_vmas_s_step():
    """A free agent under a constant force: p⁺, v⁺ from StepModel.semi_implicit match VMAS to float32."""
    for substeps, drag in ((1, 0.25), (4, 0.1), (2, 0.0)):
        env = _env(VmasState(), num_envs=2, n_agents=1, n_obstacles=0, substeps=substeps, drag=drag, dt=0.2)
        td = env.reset()
        world = env.transform.world
        step = StepModel.semi_implicit(0.2, substeps, drag)
        p, v = td["agents", "position"], td["agents", "velocity"]
        for _ in range(5):
            td["agents", "action"] = torch.tensor([[[0.6, -0.3]]]).expand(2, 1, 2).clone()
            td = env.step(td)["next"]
            u = torch.tensor([0.6, -0.3])  # mass 1, u_multiplier 1
            p, v = p + step.alpha_v * v + step.alpha_u * u, step.beta_v * v + step.beta_u * u
            torch.testing.assert_close(td["agents", "position"], p, atol=1e-5, rtol=1e-5)
            torch.testing.assert_close(td["agents", "velocity"], v, atol=1e-5, rtol=1e-5)
        assert world._substeps == substeps


@pytest.mark.parametrize("dt, substeps", [(0.1, 1), (0.5, 1), (0.5, 3)])
@pytest.mark.parametrize("policy", ["nearest", "centre", "corner"])
def test_margin_zero_bounded_world_no_contact_and_no_clamp(dt, substeps, policy):
    """Margin 0, a bounded world with obstacles: no contact, and no agent ever reaches VMAS's position clamp."""
    semidim = 1.1
    make = {"nearest": toward_nearest_policy, "centre": toward_centre_policy, "corner": toward_corner_policy}[policy]
    env = _env(VmasShield(margin=0.0), num_envs=8, dt=dt, substeps=substeps, world_semidim=semidim,
               spawn_clearance=0.02)
    td = _run(env, make(env))
    assert int(td["next", "agents", "contact"].sum()) == 0
    assert bool((td["next", "agents", "position"].abs() < semidim).all())
    assert bool((td["next", "agents", "shield", "slack"] == 0).all())
    if policy == "corner":  # without the shield the same push lands agents on the clamp
        bare = _run(_env(VmasState(), num_envs=8, dt=dt, substeps=substeps, world_semidim=semidim,
                         spawn_clearance=0.02), make(env))
        assert int((bare["next", "agents", "position"].abs() >= semidim - 1e-6).sum()) > 0


def test_agents_that_do_not_collide_are_left_out():
    env = _env(VmasShield(margin=0.0), num_envs=8)
    env.transform.world.agents[0]._collide = False  # (VMAS has no setter) before the shield reads the world
    td = _run(env, toward_centre_policy(env), steps=80)
    nominal, safe = td["agents", "action"], td["next", "agents", "safe_action"]
    torch.testing.assert_close(safe[..., 0, :], nominal[..., 0, :].clamp(-1, 1))  # its action as given
    assert not bool(td["next", "agents", "contact"][..., 0, :].any())  # and it is never counted in contact
    assert int(td["next", "agents", "contact"].sum()) == 0
    assert not torch.equal(safe[..., 1:, :], nominal[..., 1:, :])  # the others are still shielded


def test_scripted_agents_are_refused_with_what_to_do():
    env = TransformedEnv(VmasEnv("flocking", num_envs=2, seed=0), VmasShield())
    with pytest.raises(ValueError, match=r"agents \['target'\] move by an action_script.*static landmarks"):
        _ = env.transform.layer


def test_unmodelled_forces_are_refused_and_continuous_rows_remain():
    env = _env(VmasShield(), num_envs=2)
    env.transform.world._linear_friction = 0.1
    with pytest.raises(ValueError, match="without linear friction.*rows='continuous'"):
        _ = env.transform.layer
    env = _env(VmasShield(rows="continuous"), num_envs=2)
    env.transform.world._linear_friction = 0.1
    assert env.transform.layer.rows_mode == "continuous"
    # the continuous rows leave a bounded world's clamp out, and say so when they are built
    bounded = _env(VmasShield(rows="continuous"), num_envs=2, world_semidim=1.3)
    with pytest.warns(RuntimeWarning, match=r"no rows for this world's bounds \(x_semidim=1.3.*rows='discrete'"):
        _ = bounded.transform.layer
    with pytest.raises(ValueError, match="VmasShield: dt is read from the VMAS world"):
        VmasShield(dt=0.1)


@pytest.mark.parametrize("name", ["navigation", "dispersion", "discovery"])
def test_vmas_own_scenarios_stay_out_of_contact_and_off_the_walls(name):
    """Scenarios this project did not write (two of them bounded): adversarial pushes, no contact, no clamp."""
    for make in (toward_nearest_policy, toward_centre_policy):
        env = TransformedEnv(VmasEnv(name, num_envs=4, seed=0), VmasShield())
        world = env.transform.world
        td = _run(env, make(env), steps=80)
        assert int(td["next", "agents", "contact"].sum()) == 0
        p = td["next", "agents", "position"]
        for axis, semidim in enumerate((world._x_semidim, world._y_semidim)):
            if semidim is not None:
                assert bool((p[..., axis].abs() < semidim).all())


def _line_scene_env(exact_shapes: bool, num_envs: int = 4):
    return TransformedEnv(VmasEnv(BesideLineScenario(), num_envs=num_envs, seed=0, max_steps=30),
                          VmasShield(exact_shapes=exact_shapes))


def test_the_shield_leaves_a_safe_start_beside_a_line_alone():
    """Two agents at rest beside a Line, inside its circumscribed circle but clear of the segment, zero actions:
    with the exact shapes the shield changes nothing and nobody moves; the circle model pushes them."""
    for exact in (True, False):
        env = _line_scene_env(exact)
        td = env.rollout(30, policy=zero_policy(env), break_when_any_done=False)
        moved = float((td["next", "agents", "position"] - td["agents", "position"][:, :1]).norm(dim=-1).max())
        if exact:
            assert int(td["next", "agents", "contact"].sum()) == 0
            assert moved == 0.0 and float(td["next", "agents", "shield", "intervention"].max()) == 0.0
        else:
            assert moved > 0.01  # the circle reads the start as unsafe and pushes


def test_passage_is_crossable_behind_the_exact_shield_with_no_contact():
    """VMAS's passage (a wall of Boxes with one gap): a waypoint policy gets agents through behind the shield."""
    env = TransformedEnv(VmasEnv("passage", num_envs=4, seed=0, max_steps=200), VmasShield())
    td = env.rollout(200, policy=passage_waypoint_policy(env), break_when_any_done=False)
    assert int(td["next", "agents", "contact"].sum()) == 0
    assert float((td["next", "agents", "shield", "slack"] > 0).float().mean()) == 0.0
    y = td["next", "agents", "position"][:, -1, :, 1]
    across = y > 0.1 + 0.034  # above the wall (half width 0.1) at the end, by more than an agent's radius
    assert bool(across.any(-1).all())  # through the gap in every scene (the circles closed it: none did)


def test_agents_of_different_radii_keep_their_own():
    """Two small agents (r = 0.05) pushed at each other beside a large one (r = 0.25): the layer gets each agent's
    radius, and the small pair closes to its own 0.1 + margin (the largest radius would hold it at 0.5), no contact."""
    from vmas.simulator.core import Agent, Sphere, World
    from vmas.simulator.scenario import BaseScenario

    class Mixed(BaseScenario):
        def make_world(self, batch_dim, device, **kwargs):
            world = World(batch_dim, device, dt=0.1)
            for i, r in enumerate((0.05, 0.05, 0.25)):
                world.add_agent(Agent(name=f"agent_{i}", shape=Sphere(r), u_range=1.0))
            return world

        def reset_world_at(self, env_index=None):
            for agent, x in zip(self.world.agents, ((-0.6, 0.0), (0.6, 0.0), (0.0, 1.0))):
                agent.set_pos(torch.tensor(x, device=self.world.device), batch_index=env_index)

        def observation(self, agent):
            return agent.state.pos

        def reward(self, agent):
            return torch.zeros(self.world.batch_dim, device=self.world.device)

    env = TransformedEnv(VmasEnv(Mixed(), num_envs=2, seed=0, max_steps=80), VmasShield())
    assert env.transform.layer.drone_radii.tolist() == [0.05, 0.05, 0.25]

    def inward(p):  # the two small agents at full force towards each other, the large one still
        return torch.stack([torch.ones_like(p[..., 0, 0]), -torch.ones_like(p[..., 0, 0]),
                            torch.zeros_like(p[..., 0, 0])], -1).unsqueeze(-1) * torch.tensor([1.0, 0.0])

    td = env.rollout(80, policy=TensorDictModule(inward, in_keys=[("agents", "position")], out_keys=[("agents", "action")]),
                     break_when_any_done=False)
    assert int(td["next", "agents", "contact"].sum()) == 0
    gap = (td["next", "agents", "position"][..., 0, :] - td["next", "agents", "position"][..., 1, :]).norm(dim=-1)
    assert float(gap.min()) < 0.2  # their own 0.1 + margin, not the largest radius's 0.5


def test_flocking_s_scripted_target_is_a_mover_the_agents_never_touch():
    """flocking's target moves by its script; declared bounds make it a mover: agents pushing at it at full force
    never touch it (unshielded they do), and without the bounds the shield refuses the world, saying what to pass."""
    unshielded = TransformedEnv(VmasEnv("flocking", num_envs=4, seed=0, max_steps=60), VmasState())
    td = unshielded.rollout(60, policy=toward_scripted_policy(unshielded), break_when_any_done=False)
    assert int(td["next", "agents", "contact"].sum()) > 0
    env = TransformedEnv(VmasEnv("flocking", num_envs=4, seed=0, max_steps=60), VmasShield(mover_bounds=(0.45, 2.0)))
    td = env.rollout(60, policy=toward_scripted_policy(env), break_when_any_done=False)
    assert int(td["next", "agents", "contact"].sum()) == 0
    with pytest.raises(ValueError, match="mover_bounds"):
        TransformedEnv(VmasEnv("flocking", num_envs=2, seed=0), VmasShield()).reset()
    with pytest.raises(ValueError, match="mover_bounds"):
        VmasShield(mover_bounds=(0.0, 1.0))
