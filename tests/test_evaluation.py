"""safe_torchrl.evaluation: Wilson intervals, episode accounting on hand-built rollouts, evaluate()."""

import json

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential

from safe_torchrl.envs import DroneScenario, MultiDroneEnv
from safe_torchrl.evaluation import (EFFICIENCY_METRICS, SHIELD_METRICS, completion_ratio, efficiency_metrics,
                                     episode_metrics, evaluate, wilson_interval)
from safe_torchrl.safety import HOCBFSafetyLayer, HOCBFSafetyTransform


# ------------------------------------------------------------------------------------ Wilson
@pytest.mark.parametrize(
    "k,n,low,high",
    [  # reference values from scipy.stats.binomtest(k, n).proportion_ci(method="wilson")
        (0, 10, 0.0, 0.277533),
        (10, 10, 0.722467, 1.0),
        (50, 100, 0.403832, 0.596168),
        (85, 100, 0.767164, 0.906940),
        (1, 1, 0.206549, 1.0),
        (3, 7, 0.158220, 0.749542),
    ],
)
def test_wilson_known_values(k, n, low, high):
    lo, hi = wilson_interval(k, n)
    assert lo == pytest.approx(low, abs=1e-6) and hi == pytest.approx(high, abs=1e-6)
    assert isinstance(lo, float) and isinstance(hi, float)


def test_wilson_edges_confidence_and_scipy():
    assert wilson_interval(0, 5)[0] == 0.0 and wilson_interval(5, 5)[1] == 1.0
    narrow, wide = wilson_interval(30, 100, 0.8), wilson_interval(30, 100, 0.99)
    assert wide[0] < narrow[0] < 0.3 < narrow[1] < wide[1]
    stats = pytest.importorskip("scipy.stats")
    for k, n, c in [(0, 3, 0.9), (7, 20, 0.9), (13, 40, 0.95), (999, 1000, 0.99)]:
        ref = stats.binomtest(k, n).proportion_ci(confidence_level=c, method="wilson")
        assert wilson_interval(k, n, c) == pytest.approx((ref.low, ref.high), abs=1e-9)


@pytest.mark.parametrize(
    "args", [(0, 0), (1, 0), (-1, 5), (6, 5), (1.5, 3), (True, 3), (1, 3, 1.0), (1, 3, 0.0)]
)
def test_wilson_bad_inputs(args):
    with pytest.raises(ValueError):
        wilson_interval(*args)


# ------------------------------------------------------------------------------------ accounting
def _rollout(e, t, n, *, reward=None):
    """A hand-built [E, T] rollout with every flag False (fill in what a test needs)."""
    flag = lambda: torch.zeros(e, t, n, 1, dtype=torch.bool)  # noqa: E731
    nxt = {
        "agents": {
            "info": {"reached": flag(), "collision_team": flag(), "collision_obstacle": flag()},
            "reward": torch.zeros(e, t, n, 1) if reward is None else reward,
        },
        "done": torch.zeros(e, t, 1, dtype=torch.bool),
    }
    nxt["done"][:, -1] = True
    return TensorDict({"next": nxt}, batch_size=[e, t])


def _info(td, name):
    return td["next", "agents", "info", name]


def test_success_needs_reach_at_end_and_no_collision_ever():
    sc = DroneScenario(n_drones=2, n_obstacles=1, max_steps=6)
    td = _rollout(4, 6, 2)
    reached = _info(td, "reached")
    reached[0, -1] = True  # ep 0: clean success
    reached[1, -1] = True  # ep 1: reaches, but drone 1 touched an obstacle once, mid-episode
    _info(td, "collision_obstacle")[1, 2, 1] = True
    reached[2, 3, :] = True  # ep 2: both drones home at step T-3, then leave
    reached[3, 1, 0] = True  # ep 3: drone 0 at step 1, drone 1 only at the end -> ever, and end? no:
    reached[3, -1, 1] = True  #      drone 0 is not home at the end
    m = episode_metrics(td, sc)
    pe = m["per_episode"]
    assert pe["success"] == [1, 0, 0, 0]
    assert pe["reached_end"] == [1, 1, 0, 0]
    assert pe["reached_ever"] == [1, 1, 1, 1]
    assert m["success_rate"] == 0.25 and m["reached_end_rate"] == 0.5 and m["reached_ever_rate"] == 1.0
    assert m["collision_free_rate"] == 0.75
    assert (m["success_ci_low"], m["success_ci_high"]) == pytest.approx(wilson_interval(1, 4))
    assert m["reached_ever_ci_high"] == 1.0 and m["episodes"] == 4 and m["steps"] == 6


def test_reached_ever_needs_every_drone():
    td = _rollout(1, 5, 3)
    _info(td, "reached")[0, 1, :2] = True  # drone 2 never gets there
    m = episode_metrics(td, DroneScenario(n_drones=3, n_obstacles=0, max_steps=5))
    assert m["reached_ever_rate"] == 0.0 and m["success_rate"] == 0.0


def test_collisions_are_contact_steps_per_drone():
    td = _rollout(2, 5, 2)
    _info(td, "collision_team")[0, 1:3, :] = True  # ep 0: the pair touches for 2 steps (both drones flagged)
    _info(td, "collision_obstacle")[1, 0:3, 1] = True  # ep 1: drone 1 in an obstacle for 3 steps
    _info(td, "collision_obstacle")[0, 4, 0] = True  # ep 0: drone 0 grazes one, 1 step
    m = episode_metrics(td, DroneScenario(n_drones=2, n_obstacles=1, max_steps=5))
    assert m["per_episode"]["collisions_team"] == [2.0, 0.0]
    assert m["per_episode"]["collisions_obstacle"] == [0.5, 1.5]
    assert m["collisions_team_per_drone"] == pytest.approx(4 / 4)
    assert m["collisions_obstacle_per_drone"] == pytest.approx(4 / 4)
    assert m["collisions_per_drone"] == pytest.approx(2.0)
    assert m["collision_free_rate"] == 0.0


def test_reward_per_drone_and_json():
    reward = torch.zeros(3, 4, 2, 1)
    reward[0] = 1.0  # returns per drone: 4, 4 -> 4
    reward[1, :, 0] = -2.0  # -8, 0 -> -4
    reward[2, 0, 1] = 6.0  # 0, 6 -> 3
    m = episode_metrics(_rollout(3, 4, 2, reward=reward), DroneScenario(n_drones=2, n_obstacles=0, max_steps=4))
    assert m["per_episode"]["reward_per_drone"] == [4.0, -4.0, 3.0]
    assert m["reward_per_drone_mean"] == pytest.approx(1.0)
    assert m["reward_per_drone_std"] == pytest.approx(np.std([4.0, -4.0, 3.0]))
    assert m["shield"] is False and all(m[k] is None for k in SHIELD_METRICS)
    json.dumps(m)
    scalars = {k: v for k, v in m.items() if k != "per_episode"}
    assert all(v is None or isinstance(v, (bool, int, float)) for v in scalars.values())


def _diagnostics(e, t, n, slack, intervention, active, ok):
    return TensorDict(
        {
            "slack": torch.as_tensor(slack, dtype=torch.float32).reshape(e, t, n, 1),
            "intervention": torch.as_tensor(intervention, dtype=torch.float32).reshape(e, t, n, 1),
            "active_rows": torch.as_tensor(active, dtype=torch.long).reshape(e, t, n, 1),
            "qp_ok": torch.as_tensor(ok, dtype=torch.bool).reshape(e, t, n, 1),
        },
        batch_size=[e, t, n],
    )


def test_shield_metrics_from_root_and_next_is_preferred():
    sc = DroneScenario(n_drones=2, n_obstacles=1, max_steps=2)
    td = _rollout(1, 2, 2)
    # 4 agent-steps: slack on one, intervention on two, one failed certificate
    td["agents"] = TensorDict({"shield": _diagnostics(1, 2, 2, [0, 0.5, 0, 0], [0, 0.1, 0.3, 1e-8],
                                                      [0, 2, 1, 1], [1, 0, 1, 1])}, [1, 2, 2])
    m = episode_metrics(td, sc)
    assert m["shield"] is True
    assert m["slack_share"] == 0.25 and m["slack_max"] == 0.5 and m["slack_mean"] == pytest.approx(0.125)
    assert m["intervention_share"] == 0.5 and m["intervention_mean"] == pytest.approx(0.1, rel=1e-6)
    assert m["active_rows_mean"] == 1.0 and m["qp_fail_share"] == 0.25
    # a transform reports in next; its root copy lags one step and must be ignored
    td["next", "agents", "shield"] = _diagnostics(1, 2, 2, [0, 0, 0, 0], [0, 0, 0, 0], [0, 0, 0, 0], [1, 1, 1, 1])
    m = episode_metrics(td, sc)
    assert m["slack_share"] == 0.0 and m["qp_fail_share"] == 0.0 and m["intervention_mean"] == 0.0


def test_episode_metrics_bad_inputs():
    sc = DroneScenario(n_drones=2, n_obstacles=0, max_steps=3)
    with pytest.raises(ValueError, match="one episode per env"):
        td = _rollout(2, 3, 2)
        td["next", "done"][0, 1] = True
        episode_metrics(td, sc)
    with pytest.raises(ValueError, match="shape"):
        episode_metrics(_rollout(2, 3, 3), sc)  # 3 drones in the data, 2 in the scenario
    with pytest.raises(ValueError, match="batch dims"):
        episode_metrics(_rollout(2, 3, 2)[0], sc)
    with pytest.raises(KeyError, match="reached"):
        td = _rollout(2, 3, 2)
        del td["next", "agents", "info", "reached"]
        episode_metrics(td, sc)
    with pytest.raises(TypeError):
        episode_metrics({"next": {}}, sc)
    with pytest.raises(TypeError):
        episode_metrics(_rollout(2, 3, 2), None)


# ------------------------------------------------------------------------------------ evaluate
ONE = DroneScenario(n_drones=1, n_obstacles=0)


def _pd_policy(sc, kp=0.05, kd=0.45):
    def pd(p, v, t):
        return (kp * (t - p) - kd * v).clamp(-sc.u_max, sc.u_max)

    keys = [("agents", "position"), ("agents", "velocity"), ("agents", "target")]
    return TensorDictModule(pd, in_keys=keys, out_keys=[("agents", "action")])


def _zero_policy(dim=2):
    return TensorDictModule(lambda obs: torch.zeros(*obs.shape[:-1], dim),
                            in_keys=[("agents", "observation")], out_keys=[("agents", "action")])


def test_evaluate_pd_policy_succeeds_deterministically_and_records():
    a = evaluate(_pd_policy(ONE), ONE, episodes=16, seed=3, record=True)
    b = evaluate(_pd_policy(ONE), ONE, episodes=16, seed=3)
    traj = a.pop("trajectories")
    assert a == b
    json.dumps(a)
    assert a["success_rate"] >= 0.9 and a["episodes"] == 16 and a["steps"] == ONE.max_steps
    assert a["collisions_per_drone"] == 0.0 and a["slack_share"] is None
    e, t, n, m, d = 16, ONE.max_steps, 1, 0, 2
    expected = {
        "positions": (e, t + 1, n, d), "velocities": (e, t + 1, n, d), "targets": (e, n, d),
        "obstacles": (e, m, d), "radii": (e, m), "actions": (e, t, n, d),
        "h_team": (e, t + 1, n, n), "h_obstacle": (e, t + 1, n, m), "h_team_min": (e, t + 1, n),
        "h_obstacle_min": (e, t + 1, n), "target_distance": (e, t + 1, n), "reached": (e, t, n), "success": (e,),
    }
    for key, shape in expected.items():
        assert traj[key].shape == shape, key
    assert "nominal_actions" not in traj and "slack" not in traj
    # the recorded arrays agree with the accounting
    assert np.array_equal(traj["success"], np.asarray(a["per_episode"]["success"], dtype=bool))
    home = traj["target_distance"][:, -1, 0] <= ONE.target_tolerance
    assert np.array_equal(home, traj["reached"][:, -1, 0])
    assert np.isinf(traj["h_team_min"]).all()
    c = evaluate(_pd_policy(ONE), ONE, episodes=16, seed=4)
    assert c["per_episode"]["reward_per_drone"] != a["per_episode"]["reward_per_drone"]  # new scenes


def test_zero_policy_never_succeeds():
    m = evaluate(_zero_policy(), ONE.replace(max_steps=10), episodes=8, seed=0)
    assert m["success_rate"] == 0.0 and m["reached_ever_rate"] == 0.0 and m["success_ci_low"] == 0.0


def test_evaluate_with_shield_as_policy_layer_and_as_transform():
    sc = DroneScenario(n_drones=3, n_obstacles=2, max_steps=8)
    push = TensorDictModule(lambda obs: torch.full((*obs.shape[:-1], 2), 0.02),
                            in_keys=[("agents", "observation")], out_keys=[("agents", "nominal_action")])
    shielded = TensorDictSequential(push, HOCBFSafetyLayer.from_scenario(sc, differentiable=False))
    m = evaluate(shielded, sc, episodes=4, seed=0, record=True)
    traj = m.pop("trajectories")
    assert m["shield"] is True and m["qp_fail_share"] is not None
    assert traj["nominal_actions"].shape == (4, 8, 3, 2) and traj["slack"].shape == (4, 8, 3)
    assert traj["h_team"].shape == (4, 9, 3, 3) and traj["h_obstacle"].shape == (4, 9, 3, 2)
    # barrier values use the safety distances
    p, o = traj["positions"][0, 0, 0], traj["obstacles"][0, 0]
    assert traj["h_obstacle"][0, 0, 0, 0] == pytest.approx(
        float(((p - o) ** 2).sum()) - sc.obstacle_safety_distance**2, abs=1e-5)

    raw = TensorDictModule(lambda obs: torch.full((*obs.shape[:-1], 2), 0.02),
                           in_keys=[("agents", "observation")], out_keys=[("agents", "action")])
    t = evaluate(raw, sc, episodes=4, seed=0, record=True,
                 env_transform=lambda env: env.append_transform(HOCBFSafetyTransform.from_scenario(sc)))
    traj_t = t.pop("trajectories")
    assert t["shield"] is True
    # same scenes, same nominal push, same shield: the transform and the layer execute the same actions
    np.testing.assert_allclose(traj_t["actions"], traj["actions"], atol=1e-6)
    np.testing.assert_allclose(traj_t["nominal_actions"], traj["nominal_actions"], atol=0)
    for key in ("slack_share", "intervention_mean", "active_rows_mean", "qp_fail_share"):
        assert t[key] == pytest.approx(m[key], abs=1e-6), key


def test_evaluate_with_a_given_env_reseeds_it_and_restores_train_mode():
    sc = ONE.replace(max_steps=20)
    env = MultiDroneEnv(sc, num_envs=5, seed=123)
    policy = _pd_policy(sc)
    policy.train()
    a = evaluate(policy, sc, episodes=5, seed=7, env=env)
    assert policy.training
    b = evaluate(policy, sc, episodes=5, seed=7, env=env)
    assert a == b == evaluate(policy, sc, episodes=5, seed=7)


def test_evaluate_bad_inputs():
    pol = _zero_policy()
    sc = ONE.replace(max_steps=5)
    with pytest.raises(ValueError, match="episodes"):
        evaluate(pol, sc, episodes=0)
    with pytest.raises(ValueError, match="episodes"):
        evaluate(pol, sc, episodes=2.5)
    with pytest.raises(TypeError, match="callable"):
        evaluate("policy", sc, episodes=2)
    with pytest.raises(TypeError, match="DroneScenario"):
        evaluate(pol, {"n_drones": 1}, episodes=2)
    with pytest.raises(ValueError, match="batch size"):
        evaluate(pol, sc, episodes=3, env=MultiDroneEnv(sc, num_envs=2, seed=0))
    with pytest.raises(ValueError, match="different scenario"):
        evaluate(pol, sc, episodes=2, env=MultiDroneEnv(sc.replace(max_steps=6), num_envs=2, seed=0))
    with pytest.raises(ValueError, match="not both"):
        evaluate(pol, sc, episodes=2, env=MultiDroneEnv(sc, num_envs=2, seed=0), env_transform=lambda e: e)
    with pytest.raises(TypeError, match="env must"):
        evaluate(pol, sc, episodes=2, env=object())
    with pytest.raises(TypeError, match="env_transform must return"):
        evaluate(pol, sc, episodes=2, env_transform=lambda e: None)


def test_failure_modes_account_for_every_drone_and_agree_with_reached():
    from safe_torchrl.evaluation import failure_modes

    sc = DroneScenario()
    towards = TensorDictModule(lambda p, v, t: (0.05 * (t - p) - 0.5 * v).clamp(-sc.u_max, sc.u_max),
                               in_keys=[("agents", "position"), ("agents", "velocity"), ("agents", "target")],
                               out_keys=[("agents", "action")])
    m = evaluate(towards, sc, episodes=16, seed=3, record=True)
    traj = m.pop("trajectories")
    modes = failure_modes(traj, sc)
    assert sum(modes.values()) == 16 * sc.n_drones
    assert 0 < modes["home"] == int(traj["reached"][:, -1].sum())
    strict = failure_modes(traj, sc, near=-np.inf, short=0.0)  # nothing counts as near: all failures are "other"
    assert strict["home"] == modes["home"] and strict["other"] == 16 * sc.n_drones - modes["home"]


# ------------------------------------------------------------------------------------ efficiency in evaluate
def test_evaluate_reports_efficiency_of_the_recorded_trajectory():
    sc = DroneScenario(n_drones=2, n_obstacles=0)
    m = evaluate(_pd_policy(sc), sc, episodes=8, seed=5, record=True)
    traj = m.pop("trajectories")
    eff = efficiency_metrics(traj, sc)
    assert {k: m[k] for k in EFFICIENCY_METRICS} == eff["summary"]
    json.dumps(m)
    # a drone arrives exactly when it is home at the end, an episode completes exactly when it is reached-at-end
    assert m["arrival_share"] == m["reach_rate"] > 0
    completion = m["per_episode"]["completion_step"]
    assert [c is not None for c in completion] == [bool(r) for r in m["per_episode"]["reached_end"]]
    done = [c for c in completion if c is not None]
    assert m["completion_step_mean"] == pytest.approx(np.mean(done))
    assert m["completion_time_mean_s"] == pytest.approx(np.mean(done) * sc.dt)
    assert all(c == eff["arrival_step"][i].max() for i, c in enumerate(completion) if c is not None)
    # from a completion step on, every drone is within ζ to the end; one step earlier, one is not
    dist = traj["target_distance"]
    for i, c in enumerate(completion):
        if c is not None:
            assert c >= 1 and (dist[i, c:] <= sc.target_tolerance).all()
            assert (dist[i, c - 1] > sc.target_tolerance).any()
    ratio = eff["path_ratio"][eff["arrived"]]  # L >= D - ζ along any path
    assert (ratio >= 1.0 - sc.target_tolerance / eff["straight_distance"][eff["arrived"]] - 1e-9).all()
    assert m["path_ratio_mean"] == pytest.approx(ratio.mean()) and m["control_effort_mean"] > 0
    assert completion_ratio(m, m) == 1.0


def test_evaluate_efficiency_uses_the_executed_safe_action():
    sc = DroneScenario(n_drones=3, n_obstacles=2, max_steps=8)
    raw = TensorDictModule(lambda obs: torch.full((*obs.shape[:-1], 2), 0.05),  # beyond u_max: saturated
                           in_keys=[("agents", "observation")], out_keys=[("agents", "action")])
    t = evaluate(raw, sc, episodes=4, seed=0, record=True,
                 env_transform=lambda env: env.append_transform(HOCBFSafetyTransform.from_scenario(sc)))
    traj = t.pop("trajectories")
    executed = (traj["actions"].astype(np.float64) ** 2).sum(-1).sum(1) * sc.dt  # [E, N]
    nominal = (np.clip(traj["nominal_actions"], -sc.u_max, sc.u_max).astype(np.float64) ** 2).sum(-1).sum(1) * sc.dt
    assert t["control_effort_mean"] == pytest.approx(executed.mean(), rel=1e-9)
    assert abs(executed.mean() - nominal.mean()) > 1e-4  # the shield changed the actions
    rate = np.linalg.norm(np.diff(traj["actions"].astype(np.float64), axis=1), axis=-1).mean()
    assert t["action_rate_mean"] == pytest.approx(rate, rel=1e-9)
    assert t["arrival_share"] == 0.0 and t["completion_step_mean"] is None and t["path_ratio_mean"] is None


def test_evaluate_keeps_no_observation_past_its_step(monkeypatch):
    """The observation grows as N per drone, so evaluate's rollout keeps none past the step that used it
    (memory stays bounded at swarm sizes), while the policy still reads it at every step; the metrics
    are those of the plain rollout, bit for bit."""
    import safe_torchrl.evaluation as ev

    sc = DroneScenario(n_drones=3, max_steps=12)
    seen = []

    def act(obs):
        seen.append(obs.shape)
        return torch.zeros(*obs.shape[:-1], 2)

    policy = TensorDictModule(act, in_keys=[("agents", "observation")], out_keys=[("agents", "action")])
    kept = {}
    rollout_of = MultiDroneEnv.rollout

    def spy(self, *args, **kwargs):
        out = rollout_of(self, *args, **kwargs)
        kept["steps"] = [("observation" in td["agents"].keys(), "observation" in td["next", "agents"].keys())
                         for td in out.unbind(1)]
        return out

    monkeypatch.setattr(MultiDroneEnv, "rollout", spy)
    bounded = ev.evaluate(policy, sc, episodes=4, seed=0)
    assert len(seen) == 12  # the policy read its observation at every step
    assert kept["steps"][:-1] == [(False, False)] * 11  # only the last step still holds one
    monkeypatch.setattr(ev, "_forget_observations", lambda env, td: None)
    monkeypatch.setattr(ev, "_OBSERVATIONS", ())
    plain = ev.evaluate(policy, sc, episodes=4, seed=0)
    assert {k: v for k, v in bounded.items() if k != "per_episode"} == {k: v for k, v in plain.items() if k != "per_episode"}


def test_evaluate_progress_bar_counts_every_step_and_changes_nothing(monkeypatch):
    import safe_torchrl.evaluation as ev

    bars = []

    class Recording(ev.tqdm):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs, disable=True)
            self.steps = 0
            bars.append(self)

        def update(self, n=1):
            self.steps += n

    monkeypatch.setattr(ev, "tqdm", Recording)
    sc = DroneScenario(n_drones=2, n_obstacles=0, max_steps=6)
    still = TensorDictModule(lambda obs: torch.zeros(*obs.shape[:-1], 2),
                             in_keys=[("agents", "observation")], out_keys=[("agents", "action")])
    quiet = evaluate(still, sc, episodes=3, seed=1)
    assert bars == []
    loud = evaluate(still, sc, episodes=3, seed=1, progress=True)
    assert [(b.total, b.steps) for b in bars] == [(6, 6)]  # every step, the last included
    assert {k: v for k, v in quiet.items() if k != "per_episode"} == {k: v for k, v in loud.items() if k != "per_episode"}
