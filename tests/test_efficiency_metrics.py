"""safe_torchrl.evaluation.efficiency_metrics and completion_ratio on hand-built trajectories with known values."""

import json
import math

import numpy as np
import pytest

from safe_torchrl.envs import DroneScenario
from safe_torchrl.evaluation import EFFICIENCY_METRICS, completion_ratio, efficiency_metrics

DT, UMAX, ZETA = 0.5, 0.02, 0.01


def _scenario(n):
    return DroneScenario(n_drones=n, n_obstacles=0, dt=DT, u_max=UMAX, target_tolerance=ZETA)


def _traj(paths, targets, actions=None):
    """paths [E][N] lists of T+1 points, targets [E][N] points, actions [E, T, N, d] (zeros by default)."""
    positions = np.asarray(paths, dtype=np.float64).transpose(0, 2, 1, 3)  # [E, N, T+1, d] -> [E, T+1, N, d]
    e, t1, n, d = positions.shape
    if actions is None:
        actions = np.zeros((e, t1 - 1, n, d))
    return {"positions": positions, "targets": np.asarray(targets, dtype=np.float64), "actions": np.asarray(actions)}


def _straight(k=5, t=10, step=0.1):
    """From (0, 0) along x at `step` km per step, on target (k·step, 0) at step k, then holding."""
    return [(min(s, k) * step, 0.0) for s in range(t + 1)]


def test_straight_line_at_constant_speed_arrives_at_k_with_ratio_one():
    t, k = 10, 5
    actions = np.zeros((1, t, 1, 2))
    actions[0, 0, 0] = (UMAX, 0.0)  # accelerate, coast, brake at the last step before arriving, hold
    actions[0, k - 1, 0] = (-UMAX, 0.0)
    eff = efficiency_metrics(_traj([[_straight(k, t)]], [[(0.5, 0.0)]], actions), _scenario(1))
    assert eff["arrived"].tolist() == [[True]]
    assert eff["arrival_step"][0, 0] == k
    assert eff["completion_step"][0] == k and eff["completion_time_s"][0] == pytest.approx(k * DT)
    assert eff["path_length"][0, 0] == pytest.approx(0.5) and eff["straight_distance"][0, 0] == pytest.approx(0.5)
    assert eff["path_ratio"][0, 0] == pytest.approx(1.0)
    assert eff["control_effort"][0, 0] == pytest.approx(2 * UMAX**2 * DT)
    # ‖Δu‖ = u_max at t = 1 (a -> 0), t = k-1 (0 -> -a) and t = k (-a -> 0): 3 u_max over T-1 pairs
    assert eff["action_rate"][0, 0] == pytest.approx(3 * UMAX / (t - 1))
    assert eff["action_rate_at_target"][0, 0] == 0.0
    s = eff["summary"]
    assert s["arrival_share"] == 1.0 and s["arrival_step_mean"] == k
    assert s["completion_step_mean"] == k and s["completion_time_mean_s"] == pytest.approx(k * DT)
    assert s["path_ratio_mean"] == pytest.approx(1.0) and s["control_effort_mean"] == pytest.approx(2 * UMAX**2 * DT)
    assert s["action_rate_at_target_mean"] == 0.0 and s["action_rate_at_target_per_umax"] == 0.0


def test_bang_bang_hover_has_action_rate_two_u_max_at_target():
    t, k = 10, 2
    target = (0.2, 0.0)
    path = [(min(s, k) * 0.1 + (0.002 * (-1) ** s if s >= k else 0.0), 0.0) for s in range(t + 1)]  # wiggles inside ζ
    actions = np.zeros((1, t, 1, 2))
    actions[0, k:, 0, 0] = [UMAX * (-1) ** j for j in range(t - k)]  # +u, -u, +u, ... from the arrival step on
    eff = efficiency_metrics(_traj([[path]], [[target]], actions), _scenario(1))
    assert eff["arrival_step"][0, 0] == k
    # pairs t >= k+1 are all ±2 u_max; the pair t = k (0 -> +u_max, the first action at target) is not counted
    assert eff["action_rate_at_target"][0, 0] == pytest.approx(2 * UMAX)
    assert eff["summary"]["action_rate_at_target_per_umax"] == pytest.approx(2.0)
    assert eff["action_rate"][0, 0] == pytest.approx((UMAX + 2 * UMAX * (t - 1 - k)) / (t - 1))
    assert eff["control_effort"][0, 0] == pytest.approx((t - k) * UMAX**2 * DT)


def test_a_drone_that_leaves_has_not_arrived_until_it_is_back_for_good():
    t = 10
    target = (0.0, 0.0)
    far, home = (0.5, 0.0), (0.003, 0.0)
    back = [far, far, home, home, home, far, far, home, home, home, home]  # home at 2-4, leaves, back from 7
    gone = [far, home, home, home, home, home, home, home, home, far, far]  # home at 1-8, gone at the end
    eff = efficiency_metrics(_traj([[back, gone]], [[target, target]]), _scenario(2))
    assert eff["arrived"].tolist() == [[True, False]]
    assert eff["arrival_step"][0, 0] == 7 and math.isnan(eff["arrival_step"][0, 1])
    assert math.isnan(eff["completion_step"][0]) and math.isnan(eff["completion_time_s"][0])
    assert math.isnan(eff["path_ratio"][0, 1]) and math.isnan(eff["action_rate_at_target"][0, 1])
    # the path up to step 7: in 0.497 (step 2), out again (step 5), back (step 7); not the stay at home
    assert eff["path_length"][0, 0] == pytest.approx(3 * 0.497)
    s = eff["summary"]
    assert s["arrival_share"] == 0.5 and s["arrival_step_mean"] == 7
    assert s["completion_step_mean"] is None and s["completion_time_mean_s"] is None
    assert len(back) == len(gone) == t + 1


def test_l_shaped_path_ratio_counts_the_path_up_to_arrival_only():
    corner = [(0.1 * s, 0.0) for s in range(4)] + [(0.3, 0.1 * s) for s in range(1, 5)]  # 0.3 along x, 0.4 along y
    after = [(0.305, 0.4), (0.3, 0.4), (0.305, 0.4)]  # moves 0.005 km per step inside ζ after arriving
    eff = efficiency_metrics(_traj([[corner + after]], [[(0.3, 0.4)]]), _scenario(1))
    assert eff["arrival_step"][0, 0] == 7
    assert eff["path_length"][0, 0] == pytest.approx(0.7) and eff["straight_distance"][0, 0] == pytest.approx(0.5)
    assert eff["path_ratio"][0, 0] == pytest.approx(1.4)
    assert eff["summary"]["path_ratio_mean"] == pytest.approx(1.4)


def test_control_effort_sums_squared_norms_times_dt():
    actions = np.array([(0.01, 0.0), (0.0, 0.02), (0.01, 0.01), (-0.012, 0.016)])[None, :, None]  # [1, 4, 1, 2]
    path = [(0.5, 0.0)] * 5  # never arrives: effort and action rate are over every drone
    eff = efficiency_metrics(_traj([[path]], [[(0.0, 0.0)]], actions), _scenario(1))
    expected = (0.01**2 + 0.02**2 + 2 * 0.01**2 + 0.02**2) * DT  # ‖(-0.012, 0.016)‖ = 0.02
    assert eff["control_effort"][0, 0] == pytest.approx(expected)
    assert eff["summary"]["control_effort_mean"] == pytest.approx(expected)
    rate = (math.hypot(0.01, 0.02) + math.hypot(0.01, 0.01) + math.hypot(0.022, 0.006)) / 3
    assert eff["summary"]["action_rate_mean"] == pytest.approx(rate)
    assert eff["summary"]["arrival_share"] == 0.0
    assert all(eff["summary"][k] is None for k in ("arrival_step_mean", "completion_step_mean", "path_ratio_mean",
                                                    "action_rate_at_target_mean", "action_rate_at_target_per_umax"))


def test_completion_is_the_last_arrival_and_means_skip_incomplete_episodes():
    t = 10
    ep0 = [_straight(5, t), [(0.1 * min(s, 7), 1.0) for s in range(t + 1)]]  # arrive at 5 and 7
    ep1 = [_straight(3, t), [(0.0, 1.0)] * (t + 1)]  # drone 1 never moves toward (0.7, 1)
    targets = [[(0.5, 0.0), (0.7, 1.0)], [(0.3, 0.0), (0.7, 1.0)]]
    eff = efficiency_metrics(_traj([ep0, ep1], targets), _scenario(2))
    assert eff["arrival_step"][0].tolist() == [5, 7] and eff["arrival_step"][1, 0] == 3
    assert eff["completion_step"][0] == 7 and math.isnan(eff["completion_step"][1])
    s = eff["summary"]
    assert s["arrival_share"] == 0.75 and s["arrival_step_mean"] == pytest.approx(5.0)  # (5 + 7 + 3) / 3
    assert s["completion_step_mean"] == 7 and s["completion_time_mean_s"] == pytest.approx(7 * DT)
    assert set(s) == set(EFFICIENCY_METRICS)
    json.dumps(s)


def test_reached_flags_decide_within_tolerance_after_the_start():
    path = _straight(5, 10)
    traj = _traj([[path]], [[(0.5, 0.0)]])
    traj["reached"] = np.zeros((1, 10, 1), dtype=bool)
    traj["reached"][0, 7:] = True  # the env's flags (states 1..T) say home from step 8
    assert efficiency_metrics(traj, _scenario(1))["arrival_step"][0, 0] == 8
    traj["reached"][0, -1] = False
    assert not efficiency_metrics(traj, _scenario(1))["arrived"][0, 0]


def test_starting_home_arrives_at_step_zero_without_a_path_ratio():
    traj = _traj([[[(0.004, 0.0)] * 4]], [[(0.0, 0.0)]])
    eff = efficiency_metrics(traj, _scenario(1))
    assert eff["arrival_step"][0, 0] == 0 and eff["completion_step"][0] == 0
    assert math.isnan(eff["path_ratio"][0, 0])  # nothing to fly: D <= ζ
    assert eff["action_rate_at_target"][0, 0] == 0.0  # pairs t = 1, 2 of the 3 zero actions


def test_single_step_episode_has_no_action_rate():
    eff = efficiency_metrics(_traj([[[(0.1, 0.0), (0.0, 0.0)]]], [[(0.0, 0.0)]]), _scenario(1))
    assert eff["arrival_step"][0, 0] == 1 and eff["path_ratio"][0, 0] == pytest.approx(1.0)
    assert eff["summary"]["action_rate_mean"] is None and eff["summary"]["action_rate_at_target_mean"] is None


def test_efficiency_metrics_bad_inputs():
    good = _traj([[_straight()]], [[(0.5, 0.0)]])
    with pytest.raises(KeyError, match="actions"):
        efficiency_metrics({k: v for k, v in good.items() if k != "actions"}, _scenario(1))
    with pytest.raises(ValueError, match="drones"):
        efficiency_metrics(good, _scenario(2))
    with pytest.raises(ValueError, match="actions"):
        efficiency_metrics({**good, "actions": good["actions"][:, 1:]}, _scenario(1))
    with pytest.raises(ValueError, match="reached"):
        efficiency_metrics({**good, "reached": np.ones((1, 3, 1), dtype=bool)}, _scenario(1))


# ------------------------------------------------------------------------------------ completion_ratio
def test_completion_ratio_on_the_episodes_both_complete():
    a = [10, 20, None, 40]
    b = [5.0, 10.0, 10.0, float("nan")]
    assert completion_ratio(a, b) == pytest.approx(30 / 15)
    assert completion_ratio(b, a) == pytest.approx(15 / 30)
    assert completion_ratio(a, b, episodes=[True, False, True, True]) == pytest.approx(10 / 5)
    assert completion_ratio([None, 3], [4, None]) is None
    # the dicts of efficiency_metrics and evaluate
    eff = {"completion_step": np.array([10.0, 20.0, np.nan, 40.0])}
    assert completion_ratio(eff, {"per_episode": {"completion_step": b}}) == pytest.approx(2.0)
    with pytest.raises(ValueError, match="same episodes"):
        completion_ratio([1, 2], [1, 2, 3])
    with pytest.raises(KeyError):
        completion_ratio({"success": [1]}, [1])
