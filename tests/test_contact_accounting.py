"""safe_torchrl.evaluation.contact_accounting (the UI contact probe's split of contact-steps) on a hand-built record."""

import numpy as np

from safe_torchrl.evaluation import contact_accounting


def test_contacts_are_split_into_start_contacts_and_contacts_after_a_drone_was_free():
    r = 0.01
    e, t, n = 2, 3, 2
    positions = np.zeros((e, t + 1, n, 2))
    positions[0, 0] = [[0.0, 0.0], [0.015, 0.0]]  # episode 0 starts with its drones touching (< 2r)
    positions[1, 0] = [[0.0, 0.0], [0.5, 0.0]]    # episode 1 starts free and stays free
    team = np.zeros((e, t, n), bool)
    obstacle = np.zeros((e, t, n), bool)
    team[0, 0] = True         # still touching after step 1: a start contact, not avoidable
    obstacle[0, 2, 0] = True  # drone 1 was free after step 2, touches an obstacle after step 3
    record = {"positions": positions, "targets": np.ones((e, n, 2)), "obstacles": np.full((e, 1, 2), 2.0),
              "radii": np.full((e, 1), 0.1), "collision_team": team, "collision_obstacle": obstacle}
    got = contact_accounting(record, r)
    assert got["episodes_starting_in_contact"] == 1 and got["drones_starting_in_contact"] == 2
    assert got["contact_steps"] == 3 and got["episodes_with_contact"] == 1
    assert got["contact_steps_in_episodes_starting_in_contact"] == 3 and got["contact_steps_in_other_episodes"] == 0
    assert got["contact_steps_after_free"] == 1 and got["episodes_with_contact_after_free"] == 1
    assert got["last_contact_step_max"] == 3 and got["last_contact_step_median"] == 3
    assert got["contact_steps_per_drone_per_episode"] == 3 / (e * n)

    obstacle[0, 2, 0] = False  # without the late contact every contact is the start's
    got = contact_accounting(record, r)
    assert got["contact_steps_after_free"] == 0 and got["last_contact_step_max"] == 1
    team[0, 0] = False  # a start contact parted by the first step is no contact-step: no episode has one
    got = contact_accounting(record, r)
    assert got["episodes_starting_in_contact"] == 1 and got["episodes_with_contact"] == 0
    assert "slack_steps" not in got  # no shield diagnostics in the record, no slack keys


def test_slack_steps_are_split_like_the_contacts():
    r = 0.01
    e, t, n = 2, 4, 2
    positions = np.zeros((e, t + 1, n, 2))
    positions[0, 0] = [[0.0, 0.0], [0.015, 0.0]]  # episode 0 starts touching
    positions[1, 0] = [[0.0, 0.0], [0.5, 0.0]]    # episode 1 starts free
    team = np.zeros((e, t, n), bool)
    team[0, 0] = True  # episode 0: both drones still touch at state 1, free from state 2
    slack = np.zeros((e, t, n))
    slack[0, 0] = 0.1    # at the touching start: no safe action (2 agent-steps, in contact)
    slack[0, 1, 1] = 0.2  # drone 2 at state 1, still touching
    slack[0, 2, 0] = 0.3  # drone 1 at state 2, free: a slack step while free
    slack[1, 3, 1] = 0.4  # episode 1, last step, free
    record = {"positions": positions, "targets": np.ones((e, n, 2)), "obstacles": np.full((e, 1, 2), 2.0),
              "radii": np.full((e, 1), 0.1), "collision_team": team, "collision_obstacle": np.zeros_like(team),
              "slack": slack}
    got = contact_accounting(record, r)
    assert got["slack_steps"] == 5
    assert got["slack_steps_in_episodes_starting_in_contact"] == 4 and got["slack_steps_in_other_episodes"] == 1
    assert got["slack_steps_while_free"] == 2  # episode 0 state 2 and episode 1 state 3
    assert got["last_slack_step_max"] == 4
