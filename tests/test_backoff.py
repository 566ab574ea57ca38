"""The safety module's back-off (beyond the paper, issue 22): off by default, a short reverse
while the policy's t_1 says the robot is in contact."""

from __future__ import annotations

from exaug.navigation.navigator import NavSettings, nav_step, safety


def test_backoff_is_off_by_default_and_reverses_only_in_contact():
    assert NavSettings().backoff == 0.0
    assert safety(0.4, 0.5, 0.05, 0.5, 1.0, 0.25) == (0.0, 0.5, True)  # the paper: a pivot only
    assert safety(0.4, 0.5, 0.05, 0.5, 1.0, 0.25, backoff=0.1) == (-0.1, 0.5, True)  # in contact: reverse too
    assert safety(0.4, 0.0, 0.1, 0.5, 1.0, 0.25, backoff=0.1, backoff_trav=0.1) == (-0.1, 0.25, True)
    assert safety(0.4, 0.5, 0.3, 0.5, 1.0, 0.25, backoff=0.1) == (0.0, 0.5, True)  # blocked ahead: pivot
    assert safety(0.4, 0.5, 0.6, 0.5, 1.0, 0.25, backoff=0.1) == (0.4, 0.5, False)  # free: drive
    assert safety(0.4, 0.5, None, 0.5, 1.0, 0.25, backoff=0.1) == (0.4, 0.5, False)  # no traversability head


def test_nav_step_applies_the_settings_backoff():
    import numpy as np

    out = {"vel": np.array([[[0.3, 0.2]] * 4]), "waypoints": np.array([[[1.0, 0.0, 0.0]] * 4]),
           "trav": np.array([[0.02] * 4])}
    v, w, info = nav_step(0, 3, out, [1], NavSettings(backoff=0.08), 1.0)
    assert (v, w, info["pivot"]) == (-0.08, 0.25, True)
    v, w, _ = nav_step(0, 3, out, [1], NavSettings(), 1.0)
    assert v == 0.0


def test_safety_steps_reads_the_least_traversability_of_the_first_waypoints():
    """Beyond the paper: with safety_steps h the safety module pivots when any of t_1..t_h is
    blocked; h = 1 (the default) is the paper's t_1 alone."""
    import numpy as np
    import pytest

    out = {"vel": np.array([[[0.3, 0.2]] * 4]), "waypoints": np.array([[[1.0, 0.0, 0.0]] * 4]),
           "trav": np.array([[0.9, 0.8, 0.3, 0.1]])}
    assert NavSettings().safety_steps == 1
    v, w, info = nav_step(0, 3, out, [1], NavSettings(), 1.0)
    assert (v, info["pivot"], info["t1"]) == (0.3, False, 0.9)
    v, w, info = nav_step(0, 3, out, [1], NavSettings(safety_steps=2), 1.0)
    assert (v, info["pivot"], info["t1"]) == (0.3, False, 0.8)
    v, w, info = nav_step(0, 3, out, [1], NavSettings(safety_steps=3), 1.0)
    assert (v, w, info["pivot"], info["t1"]) == (0.0, 0.25, True, 0.3)
    with pytest.raises(ValueError, match="safety_steps"):
        NavSettings(safety_steps=0)
