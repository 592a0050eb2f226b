"""The dashboard's camera panel: exact outlines of ellipsoids in the image, drawn on the frame the
hazard tracker read, served as JPEG, and fed by the loop at each hazard measurement."""

from __future__ import annotations

import itertools

import cv2
import numpy as np
import pytest
from fastapi.testclient import TestClient
from scipy.spatial.transform import Rotation

from edge_runtime.bench.scenes import hazard_local_ellipsoid, make_episode
from edge_runtime.device_map import DEVICE_MAPS_DIR, load_device_map
from edge_runtime.loop.episode import SimEpisodeDriver, deployed_config
from edge_runtime.loop.hazard_estimate import HazardEstimate
from edge_runtime.perception.geometry import project, project_ellipsoid
from edge_runtime.robots import so101_shield
from edge_runtime.server.app import create_app
from edge_runtime.server.scene_view import SceneView
from edge_runtime.shield.guard_poser import GuardPoser
from edge_runtime.telemetry import Telemetry
from hardware.camera import Extrinsics, Intrinsics
from hardware.sim.camera import SimRGBDCamera
from hardware.sim.scene import SceneSpec
from hardware.sim.world import SimWorld

INTR = Intrinsics(600.0, 610.0, 320.0, 240.0, 640, 480)
EXT = Extrinsics(Rotation.from_euler("xyz", [-2.2, 0.1, 0.3]).as_matrix(), np.array([0.1, -0.6, 0.5]))


def _in_outline(uv: np.ndarray, outline) -> np.ndarray:
    """Each point's squared normalized radius in the outline's frame (1 on the outline)."""
    (c, axes, angle) = outline
    a = np.radians(angle)
    e1, e2 = np.array([np.cos(a), np.sin(a)]), np.array([-np.sin(a), np.cos(a)])
    d = uv - c
    return (d @ e1 / axes[0]) ** 2 + (d @ e2 / axes[1]) ** 2


def test_the_projected_outline_is_the_ellipsoids_silhouette():
    """Every surface point projects inside the outline, and the outline is touched: it is the
    silhouette, not a bound that might be loose or cut the ellipsoid."""
    rng = np.random.default_rng(7)
    checked = 0
    for t in range(60):
        rot = Rotation.random(random_state=t).as_matrix()
        axes = rng.uniform(0.01, 0.12, 3)
        in_cam = np.array([rng.uniform(-0.2, 0.2), rng.uniform(-0.2, 0.2), rng.uniform(0.3, 1.2)])
        center = EXT.rotation @ in_cam + EXT.translation
        outline = project_ellipsoid(center, rot, axes, INTR, EXT)
        if outline is None:  # reaches behind the image plane
            assert in_cam[2] < np.max(axes) * 1.01
            continue
        d = rng.normal(size=(20_000, 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        uv, _ = project(center + (d * axes) @ rot.T, INTR, EXT)
        r = _in_outline(uv, outline)
        assert r.max() < 1 + 1e-6 and r.max() > 0.97
        checked += 1
    assert checked > 50


def test_an_ellipsoid_reaching_behind_the_camera_has_no_outline():
    center = EXT.translation + EXT.rotation @ np.array([0.0, 0.0, 0.05])  # 5 cm ahead of the lens
    assert project_ellipsoid(center, np.eye(3), np.full(3, 0.1), INTR, EXT) is None
    assert project_ellipsoid(center, np.eye(3), np.full(3, 0.02), INTR, EXT) is not None


@pytest.fixture(scope="module")
def rendered():
    world = SimWorld(SceneSpec(hazard_position=(0.25, 0.0)))
    world.reset(np.zeros(5))
    with SimRGBDCamera(world) as cam:
        frame, seg = cam.read(), cam.read_segmentation()
    local = hazard_local_ellipsoid(world.model, world.hazard_body)
    hazard = local.transformed(np.eye(3), world.hazard_position())
    mask = np.isin(
        seg, [g for g in range(world.model.ngeom) if world.model.geom_bodyid[g] == world.hazard_body]
    )
    return world, frame, hazard, mask


def test_the_hazard_outline_covers_the_rendered_hazard(rendered):
    """The simulator's camera, its pose convention and the projection agree: the true hazard's
    outline covers the pixels the renderer says are the hazard."""
    _, frame, hazard, mask = rendered
    outline = project_ellipsoid(
        hazard.center, hazard.rotation, hazard.semi_axes, frame.intrinsics, frame.extrinsics
    )
    vs, us = np.nonzero(mask)
    inside = _in_outline(np.column_stack((us, vs)).astype(float), outline) <= 1.0
    assert mask.sum() > 100 and inside.mean() > 0.98


@pytest.mark.parametrize("made", ["of a shield", "for a robot"])
def test_the_guard_poser_agrees_with_the_shield(made):
    from edge_runtime.robots import so101
    from edge_runtime.shield import ShieldConfig

    shield = so101_shield(ShieldConfig(guards=("gripper", "forearm_mid", "upper_arm")))
    poser = (
        GuardPoser.of(shield)
        if made == "of a shield"
        else GuardPoser.for_robot(so101(), shield.config.guards)
    )
    rng = np.random.default_rng(3)
    for _ in range(5):
        q = rng.uniform(shield.kin.lower, shield.kin.upper)
        for (c, r, a), ell in zip(poser.poses(q), shield.guard_poses(q), strict=True):
            np.testing.assert_allclose(c, ell.center, atol=1e-12)
            np.testing.assert_allclose(r, ell.rotation, atol=1e-12)
            np.testing.assert_allclose(a, ell.semi_axes)


def _magenta(rgb: np.ndarray) -> np.ndarray:
    return (rgb[..., 0] > 180) & (rgb[..., 1] < 90) & (rgb[..., 2] > 150)


def test_an_offer_is_drawn_once_and_served_as_jpeg(rendered):
    world, frame, hazard, _ = rendered
    shield = so101_shield()
    view = SceneView()
    assert view.image() is None  # nothing offered yet
    client = TestClient(create_app(Telemetry(), None, lambda: None, lambda: None, scene=view))
    r = client.get("/camera.jpg")
    assert r.status_code == 404 and "no camera frame" in r.json()["detail"]

    latest = {"frame": frame}
    view.bind(lambda: latest["frame"], GuardPoser.of(shield))
    est = HazardEstimate(hazard, np.zeros(3), radius=0.02)
    view.offer(12, world.arm_q(), [est])
    image = view.image()
    assert image is not None and image.step == 12 and image.hazards == 1 and image.guards == 5
    assert view.image() is image  # one drawing per offer, whatever the number of readers
    drawn = cv2.cvtColor(
        cv2.imdecode(np.frombuffer(image.jpeg, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB
    )
    assert drawn.shape == frame.color.shape
    # the magenta outline (grown by 2 cm) lies around the hazard's projected center
    (u, v), axes, _ = project_ellipsoid(
        hazard.center, hazard.rotation, hazard.semi_axes + 0.02, frame.intrinsics, frame.extrinsics
    )
    assert not _magenta(frame.color).any()
    ys, xs = np.nonzero(_magenta(drawn))
    assert len(xs) > 100
    dist = np.hypot(xs - u, ys - v)
    assert dist.min() > 0.6 * axes[1] and dist.max() < 1.2 * axes[0] + 4

    r = client.get("/camera.jpg")
    assert r.status_code == 200 and r.headers["content-type"] == "image/jpeg"
    assert r.headers["x-scene-step"] == "12" and r.headers["x-hazards-drawn"] == "1"
    assert r.content == image.jpeg

    view.bind(None, None)  # the next episode has no camera-tracked hazard: nothing stale is shown
    view.offer(13, world.arm_q(), [est])
    assert view.image() is None


def test_a_deployed_episode_offers_each_tracked_frame_with_its_estimate():
    """The loop hands the view the frame it measured the hazard on, at each measurement."""
    dmap = load_device_map(DEVICE_MAPS_DIR / "sim.yaml")
    view = SceneView()
    drv = SimEpisodeDriver(dmap, realtime=False, view=view)
    seen = []

    def on_step(k: int) -> None:
        image = view.image()
        if image is not None and (not seen or seen[-1][0] != image.step):
            seen.append((image.step, image.hazards, image.guards, image.frame_timestamp))

    drv.run(make_episode(2031, 0), "orbit25", deployed_config(dmap), on_step=on_step)
    steps = [s for s, *_ in seen]
    assert len(seen) > 5 and steps == sorted(steps)
    assert all(h == 1 for _, h, _, _ in seen)  # the hazard estimate is in view in every frame
    assert all(g >= 1 for _, _, g, _ in seen)
    stamps = [t for *_, t in seen]
    assert all(b > a for a, b in itertools.pairwise(stamps))  # a new frame each time
