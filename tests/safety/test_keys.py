"""ShieldKeys, ``tensor_keys`` and ``set_keys`` of the layer, the transform and VmasShield (TorchRL's losses' way)."""

import dataclasses

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.envs import RenameTransform
from torchrl.envs.utils import check_env_specs

from safe_torchrl.envs import DroneScenario, MultiDroneEnv
from safe_torchrl.safety import HOCBFSafetyLayer, HOCBFSafetyTransform, ShieldKeys

SC = DroneScenario()
pytestmark = pytest.mark.usefixtures("one_thread")

#: today's keys, written out: the defaults must not move
TODAY = dict(nominal_action=("agents", "nominal_action"), action=("agents", "action"),
             safe_action=("agents", "safe_action"), position=("agents", "position"), velocity=("agents", "velocity"),
             obstacle_position=("obstacles", "position"), obstacle_radius=("obstacles", "radius"),
             diagnostics=("agents", "shield"), reward=("agents", "reward"))
DIAG = ["slack", "intervention", "active_rows", "qp_ok"]
#: every key the transform uses, renamed (the env below exposes the state under these names)
RENAMED = dict(action=("robots", "u"), position=("robots", "pos"), velocity=("robots", "vel"),
               obstacle_position=("walls", "centre"), obstacle_radius=("walls", "radius"),
               safe_action=("robots", "u_safe"), diagnostics=("robots", "shield"))


def _state(batch=64, seed=0):
    td = MultiDroneEnv(SC, num_envs=batch, seed=seed).reset().to_tensordict()
    g = torch.Generator().manual_seed(seed)
    td["agents", "velocity"] = (torch.rand(td["agents", "velocity"].shape, generator=g) * 2 - 1) * SC.v_max * 0.7
    td["agents", "nominal_action"] = (torch.rand(td["agents", "position"].shape, generator=g) * 2 - 1) * SC.u_max * 3
    return td


# ---------------------------------------------------------------------------------------------- defaults
def test_defaults_are_today_s_keys_everywhere():
    assert dataclasses.asdict(ShieldKeys()) == TODAY
    layer = HOCBFSafetyLayer.from_scenario(SC)
    assert layer.tensor_keys == ShieldKeys()
    assert layer.in_keys == [TODAY[k] for k in ("nominal_action", "position", "velocity", "obstacle_position",
                                                "obstacle_radius")]
    assert layer.out_keys == [TODAY["action"], *[("agents", "shield", n) for n in DIAG]]
    assert (layer.action_key, layer.out_action_key, layer.diagnostics_key) == (
        TODAY["nominal_action"], TODAY["action"], TODAY["diagnostics"])
    t = HOCBFSafetyTransform(layer)
    assert (t.action_key, t.safe_action_key, t.reward_key) == (TODAY["action"], TODAY["safe_action"], TODAY["reward"])
    assert t.in_keys_inv == [TODAY["action"], *layer.state_keys] and t.out_keys_inv == [TODAY["action"]]
    assert HOCBFSafetyTransform.from_scenario(SC).tensor_keys == ShieldKeys()


def test_the_key_arguments_are_shorthand_for_the_dataclass():
    layer = HOCBFSafetyLayer.from_scenario(SC, action_key="u", out_action_key="a", position_key="p",
                                           velocity_key="v", obstacle_position_key="o", obstacle_radius_key="r",
                                           diagnostics_key="d")
    assert layer.tensor_keys == ShieldKeys(nominal_action="u", action="a", position="p", velocity="v",
                                           obstacle_position="o", obstacle_radius="r", diagnostics="d")
    assert layer.in_keys == ["u", "p", "v", "o", "r"] and layer.out_keys[1] == ("d", "slack")
    # a shorthand argument replaces its field of keys=, the others stay
    both = HOCBFSafetyLayer.from_scenario(SC, keys=ShieldKeys(position="p", velocity="v"), velocity_key="w")
    assert (both.tensor_keys.position, both.tensor_keys.velocity) == ("p", "w")
    t = HOCBFSafetyTransform.from_scenario(SC, safe_action_key="s", keys=ShieldKeys(reward="r", position="p"),
                                           velocity_key="w")
    assert (t.safe_action_key, t.reward_key, t.tensor_keys.position, t.tensor_keys.velocity) == ("s", "r", "p", "w")
    assert t.layer.state_keys == t.tensor_keys.state and t.layer.action_key == TODAY["action"]


# ---------------------------------------------------------------------------------------------- set_keys
def test_set_keys_renames_and_the_layer_projects_the_same_numbers():
    td = _state()
    plain = HOCBFSafetyLayer.from_scenario(SC)
    expected = plain(td.clone())
    renamed = HOCBFSafetyLayer.from_scenario(SC)
    assert renamed.set_keys(nominal_action=("robots", "u_nom"), action="u", position=("robots", "pos"),
                            velocity=("robots", "vel"), obstacle_position=("walls", "centre"),
                            obstacle_radius=("walls", "radius"), diagnostics="diag") is renamed
    assert renamed.in_keys == [("robots", "u_nom"), ("robots", "pos"), ("robots", "vel"), ("walls", "centre"),
                               ("walls", "radius")]
    assert renamed.out_keys == ["u", *[("diag", n) for n in DIAG]]
    other = TensorDict({"robots": {"u_nom": td["agents", "nominal_action"], "pos": td["agents", "position"],
                                   "vel": td["agents", "velocity"]},
                        "walls": {"centre": td["obstacles", "position"], "radius": td["obstacles", "radius"]}},
                       batch_size=td.batch_size)
    out = renamed(other)
    assert torch.equal(out["u"], expected["agents", "action"])
    assert expected["agents", "shield", "intervention"].max() > 0  # the shield acted: the numbers say something
    for name in DIAG:
        assert torch.equal(out["diag", name], expected["agents", "shield", name])
    assert "agents" not in out.keys()  # nothing under the old names
    # None restores a default
    renamed.set_keys(position=None, diagnostics=None)
    assert renamed.tensor_keys.position == TODAY["position"] and renamed.out_keys[1] == ("agents", "shield", "slack")


@pytest.mark.parametrize("make, bad, accepted", [
    (lambda: HOCBFSafetyLayer.from_scenario(SC), "safe_action",
     "nominal_action, action, position, velocity, obstacle_position, obstacle_radius, diagnostics"),
    (lambda: HOCBFSafetyLayer.from_scenario(SC), "position_key", "nominal_action, action"),
    (lambda: HOCBFSafetyTransform.from_scenario(SC), "nominal_action",
     "action, safe_action, position, velocity, obstacle_position, obstacle_radius, diagnostics, reward"),
])
def test_an_unknown_key_name_is_refused_listing_the_accepted_ones(make, bad, accepted):
    component = make()
    before = component.tensor_keys
    with pytest.raises(ValueError) as excinfo:
        component.set_keys(position="p", **{bad: "x"})
    message = str(excinfo.value)
    assert message.startswith(f"{type(component).__name__}.set_keys: {bad!r} is not an accepted key")
    assert accepted in message
    assert component.tensor_keys is before  # nothing applied, not even the valid rename


def test_bad_values_and_collisions_are_refused_in_one_place():
    with pytest.raises(ValueError, match=r"^ShieldKeys: position must be a key .*got 3$"):
        ShieldKeys(position=3)
    layer = HOCBFSafetyLayer.from_scenario(SC)
    with pytest.raises(ValueError, match=r"^HOCBFSafetyLayer: velocity must be a key .*got \['a', 'b'\]$"):
        layer.set_keys(velocity=["a", "b"])
    t = HOCBFSafetyTransform.from_scenario(SC)
    before = t.tensor_keys
    for clash in (TODAY["action"], TODAY["position"], ("agents", "shield", "qp_ok")):
        with pytest.raises(ValueError, match=r"^HOCBFSafetyTransform: safe_action must differ from"):
            t.set_keys(safe_action=clash)
    with pytest.raises(ValueError, match=r"^HOCBFSafetyTransform: safe_action must differ from position"):
        t.set_keys(position="s", safe_action="s")
    assert t.tensor_keys is before and t.layer.state_keys == before.state
    # the reward only matters with the penalty on
    t.set_keys(reward=TODAY["safe_action"])
    penalised = HOCBFSafetyTransform.from_scenario(SC, intervention_penalty=1.0)
    with pytest.raises(ValueError, match=r"^HOCBFSafetyTransform: safe_action must differ from reward"):
        penalised.set_keys(reward=TODAY["safe_action"])
    # keys= is checked by the same rules, spelled as the arguments where they were given so
    with pytest.raises(ValueError, match=r"^HOCBFSafetyTransform: safe_action_key must differ from action_key"):
        HOCBFSafetyTransform(layer, keys=ShieldKeys(safe_action=TODAY["action"]))
    with pytest.raises(TypeError, match=r"HOCBFSafetyLayer: keys must be a ShieldKeys, got dict"):
        HOCBFSafetyLayer.from_scenario(SC, keys={"position": "p"})


def test_the_transform_keeps_its_layer_s_state_keys_in_step():
    layer = HOCBFSafetyLayer.from_scenario(SC, position_key="p")
    t = HOCBFSafetyTransform(layer)
    assert t.tensor_keys.position == "p"  # taken from the layer
    t.set_keys(position=("robots", "pos"), diagnostics="diag", safe_action="s")
    assert layer.tensor_keys.position == ("robots", "pos") and layer.diagnostics_key == ("diag",)
    assert t.in_keys_inv[1] == ("robots", "pos") and t._diag_keys[0] == ("diag", "slack")
    # keys= given to the transform are set on its layer too
    HOCBFSafetyTransform(layer, keys=ShieldKeys(velocity="v"))
    assert layer.tensor_keys.velocity == "v" and layer.tensor_keys.position == TODAY["position"]


# ---------------------------------------------------------------------------------------------- in an env
def _pushy(keys):
    """Pushes every drone at the first obstacle, three times the box: the shield must act."""
    return TensorDictModule(lambda p, o: (o[..., :1, :] - p).sign() * 3 * SC.u_max,
                            in_keys=[keys["position"], keys["obstacle_position"]], out_keys=[keys["action"]])


def _env(keys=None):
    env = MultiDroneEnv(SC, num_envs=4, seed=0)
    if keys is not None:  # an env of other names: the state copied there, the action read from there
        state = ["position", "velocity", "obstacle_position", "obstacle_radius"]
        env = env.append_transform(RenameTransform(in_keys=[TODAY[k] for k in state], out_keys=[keys[k] for k in state],
                                                   create_copy=True, in_keys_inv=[TODAY["action"]],
                                                   out_keys_inv=[keys["action"]]))
    t = HOCBFSafetyTransform.from_scenario(SC)
    if keys is not None:
        t.set_keys(**keys)
    return env.append_transform(t), t


def test_renamed_transform_passes_check_env_specs_and_shields_the_same():
    env, _ = _env(RENAMED)
    check_env_specs(env)
    obs = env.observation_spec.keys(True, True)
    assert ("robots", "u_safe") in obs and ("robots", "shield", "qp_ok") in obs
    assert ("agents", "safe_action") not in obs and ("agents", "shield", "slack") not in obs
    with torch.no_grad():  # fresh envs (check_env_specs moved the one above on): the same scenes
        got = _env(RENAMED)[0].rollout(15, _pushy(RENAMED))
        want = _env()[0].rollout(15, _pushy(TODAY))
    assert want["next", "agents", "shield", "intervention"].max() > 0
    assert torch.equal(got["next", "robots", "u_safe"], want["next", "agents", "safe_action"])
    for name in DIAG:
        assert torch.equal(got["next", "robots", "shield", name], want["next", "agents", "shield", name])
    assert torch.equal(got["robots", "u"], want["agents", "action"])  # the policy's own action stays


def test_set_keys_on_a_transform_in_an_env_is_refused():
    env, shield = _env()
    with pytest.raises(RuntimeError, match=r"HOCBFSafetyTransform.set_keys: the transform is already part of an env"):
        shield.set_keys(safe_action=("agents", "executed"))
    assert shield.safe_action_key == TODAY["safe_action"]
    check_env_specs(env)


# ---------------------------------------------------------------------------------------------- VMAS
def test_vmas_shield_keys_via_set_keys():
    pytest.importorskip("vmas", reason="vmas is an optional extra")
    from torchrl.envs import TransformedEnv
    from torchrl.envs.libs.vmas import VmasEnv

    from safe_torchrl.integrations.vmas import ObstacleNavigationScenario, VmasKeys, VmasShield, VmasState

    assert dataclasses.asdict(VmasKeys()) == {**TODAY, "contact": ("agents", "contact"),
                                              "clearance": ("agents", "clearance")}
    assert VmasShield().tensor_keys == VmasKeys() and VmasShield(position_key="p").tensor_keys.position == "p"
    shield = VmasShield().set_keys(position=("robots", "pos"), obstacle_radius=("walls", "radius"),
                                   safe_action=("robots", "executed"), diagnostics=("robots", "shield"),
                                   contact=("robots", "touch"))
    assert shield.state_keys[0] == ("robots", "pos") and shield.safe_action_key == ("robots", "executed")
    with pytest.raises(ValueError, match=r"VmasShield: safe_action must differ from contact"):
        shield.set_keys(safe_action=("robots", "touch"))
    with pytest.raises(ValueError, match=r"VmasState.set_keys: 'action' is not an accepted key.*position, velocity"):
        VmasState().set_keys(action="u")
    env = TransformedEnv(VmasEnv(ObstacleNavigationScenario(), num_envs=2, seed=0, n_agents=2, n_obstacles=2), shield)
    check_env_specs(env)
    td = env.rollout(3)
    assert td["next", "robots", "executed"].shape == td["agents", "action"].shape
    assert td["next", "robots", "shield", "slack"].shape == (2, 3, 2, 1)
    assert ("next", "robots", "touch") in td.keys(True)
    assert shield.layer.state_keys[0] == ("robots", "pos") and shield.layer.action_key == ("agents", "action")
    with pytest.raises(RuntimeError, match="VmasShield.set_keys: the transform is already part of an env"):
        shield.set_keys(position=("agents", "position"))
