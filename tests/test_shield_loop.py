"""Closed-loop behaviour: a kinematic SO-101 driven into a hazard, with and without the shield."""

import numpy as np
import pytest

from edge_runtime.robots import so101_shield
from edge_runtime.shield import Ellipsoid, Shield, ShieldConfig, max_separation
from edge_runtime.shield.hazard_input import HazardInput


def _min_true_distance(shield: Shield, q: np.ndarray, hazard: Ellipsoid) -> float:
    return min(
        max_separation(g.center, g.shape_matrix, hazard.center, hazard.shape_matrix)[0]
        for g in shield.guard_poses(q)
    )


def _drive(shield: Shield | None, steps: int, hazard_at, u_nom: np.ndarray, q0: np.ndarray):
    probe = so101_shield()
    q = q0.copy()
    worst = np.inf
    for t in range(steps):
        hz = hazard_at(t)
        if shield is None:
            u = u_nom
        else:
            u = shield.filter(q, u_nom, [hz]).command
        q = q + 0.05 * u
        worst = min(worst, _min_true_distance(probe, q, hz))
    return worst


@pytest.fixture(scope="module")
def scene():
    """Pan the arm so that the forearm sweeps through a hazard placed on its path."""
    probe = so101_shield()
    q0 = np.array([-0.7, -0.3, 0.6, 0.3, 0.0])
    u_nom = np.array([0.9, 0.0, 0.0, 0.0, 0.0])
    q_end = q0 + 30 * 0.05 * u_nom
    hazard = Ellipsoid.sphere(probe.guard_poses(q_end)[3].center, 0.03)  # forearm_mid at the end
    assert _min_true_distance(probe, q0, hazard) > 0.01, "scene must start clear"
    return q0, hazard, u_nom


def test_unshielded_motion_hits_and_shield_keeps_clear(scene):
    q0, hazard, u_nom = scene
    unshielded = _drive(None, 30, lambda t: hazard, u_nom, q0)
    assert unshielded < -0.02, "scene must collide without the shield"
    shield = so101_shield(ShieldConfig(command_limit=3.0))
    shielded = _drive(shield, 30, lambda t: hazard, u_nom, q0)
    # Sample-and-hold at 20 Hz allows millimetres of overshoot; the guards carry a 5 mm fit
    # margin over the link geometry, so the link itself stays clear.
    assert shielded > -5e-3, f"shield let a guard penetrate by {-shielded * 1e3:.1f} mm"
    assert shield.stats.corrected > 0


def test_hazard_velocity_term_reacts_earlier_to_an_approaching_hazard():
    probe = so101_shield()
    q0 = np.array([0.0, -0.3, 0.6, 0.3, 0.0])
    gripper = probe.guard_poses(q0)[0]
    start = gripper.center + np.array([0.0, 0.25, 0.0])
    vel = np.array([0.0, -0.25, 0.0])  # 0.25 m/s straight at the gripper

    def hazard_at(t):
        return Ellipsoid.sphere(start + vel * 0.05 * t, 0.03)

    results = {}
    for use in (False, True):
        shield = so101_shield(ShieldConfig(command_limit=3.0, hazard_velocity=use))
        q = q0.copy()
        worst = np.inf
        for t in range(30):
            r = shield.filter(q, np.zeros(5), [HazardInput(hazard_at(t), vel)])
            q = q + 0.05 * r.command
            worst = min(worst, _min_true_distance(probe, q, hazard_at(t + 1)))
        results[use] = worst
    assert results[True] > results[False]
