"""Tag pose, planar range and bearing in base_link, the report's formulas, and the pose fix."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from vision.camera import CameraModel
from vision.decoders import make_decoder
from vision.mounting import CameraMounting
from vision.pose import (
    PoseError,
    camera_pose_from_tag,
    car_pose_from_tag,
    object_points,
    pixel_bearing,
    quad_center,
    range_bearing,
    report_lateral_offset,
    solve_tag_pose,
    tag_rotation_in_map,
)
from vision.refine import refine_corners
from vision.render import TagPlacement, render_frame
from vision.scenes import tag_scene

K = CameraModel.default().K


def project_tag(mount: CameraMounting, pan: float, tilt: float, tag: TagPlacement, car=(0, 0, 0)):
    """Exact undistorted pixels of the tag's corners for a car at ``car`` (x, y, yaw)."""
    R_bo, t_bo = mount.transform(pan, tilt)
    c, s = math.cos(car[2]), math.sin(car[2])
    R_mb = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    R_mo = R_mb @ R_bo
    t_mo = R_mb @ t_bo + np.array([car[0], car[1], 0.0])
    P = tag.square_corners()  # map, TL TR BR BL
    p_opt = (P - t_mo) @ R_mo  # R_mo^T (P - t)
    uv = p_opt @ K.T
    return uv[:, :2] / uv[:, 2:3], R_mo, t_mo


def test_pnp_recovers_exact_pose_and_planar_range() -> None:
    mount = CameraMounting(x=0.1, y=0.0, z=0.5, lens_offset=0.02)  # camera well above the tag
    tag = TagPlacement(1, 1.2, 0.3, 0.1, math.pi - 0.4, 0.10)
    px, _, t_mo = project_tag(mount, 0.0, 0.0, tag)
    pose = solve_tag_pose(px, K, 0.10)
    rb = range_bearing(pose, mount, 0.0, 0.0)
    ox, oy = rb.sensor_offset
    assert (ox, oy) == pytest.approx((0.12, 0.0))
    planar = math.hypot(1.2 - ox, 0.3 - oy)
    dz = 0.5 - 0.1
    assert rb.range_m == pytest.approx(planar, abs=1e-6)
    assert rb.range_3d_m == pytest.approx(math.sqrt(planar**2 + dz**2), abs=1e-6)
    assert rb.range_3d_m - rb.range_m > 0.05  # the 3D distance is clearly longer here
    assert rb.bearing_rad == pytest.approx(math.atan2(0.3 - oy, 1.2 - ox), abs=1e-7)
    assert rb.facing_rad == pytest.approx(math.pi - 0.4, abs=1e-6)
    assert rb.tag_base == pytest.approx([1.2, 0.3, 0.1], abs=1e-6)


def test_pan_and_tilt_enter_the_bearing() -> None:
    mount = CameraMounting()
    tag = TagPlacement(1, 0.8, 0.9, 0.2, -2.0, 0.10)
    for pan, tilt in [(0.6, 0.0), (0.8, 0.15), (0.7, -0.1)]:
        px, _, t_mo = project_tag(mount, pan, tilt, tag)
        rb = range_bearing(solve_tag_pose(px, K, 0.10), mount, pan, tilt)
        ox, oy = rb.sensor_offset
        assert (ox, oy) == pytest.approx(tuple(t_mo[:2]), abs=1e-9)
        assert rb.bearing_rad == pytest.approx(math.atan2(0.9 - oy, 0.8 - ox), abs=1e-6)
        assert rb.range_m == pytest.approx(math.hypot(0.8 - ox, 0.9 - oy), abs=1e-6)


def test_report_formula_is_a_lateral_offset_not_an_angle() -> None:
    mount = CameraMounting(x=0.0, y=0.0, z=0.12, lens_offset=0.0)
    tag = TagPlacement(1, 1.0, -0.35, 0.12, math.pi, 0.10)  # head-on, 0.35 m to the right
    px, _, _ = project_tag(mount, 0.0, 0.0, tag)
    pose = solve_tag_pose(px, K, 0.10)
    u = quad_center(px)[0]
    lateral = report_lateral_offset(u, pose.t[2], K)
    assert lateral == pytest.approx(0.35, abs=1e-6)  # metres to the right, not radians
    true_bearing = math.atan2(-0.35, 1.0)
    assert pixel_bearing(px, K) == pytest.approx(true_bearing, abs=1e-6)
    assert range_bearing(pose, mount).bearing_rad == pytest.approx(true_bearing, abs=1e-6)
    assert abs(lateral - true_bearing) > 0.6


def test_diagonal_intersection_is_the_projected_centre() -> None:
    mount = CameraMounting(x=0.0, y=0.0, z=0.12, lens_offset=0.0)
    tag = TagPlacement(1, 0.4, 0.1, 0.12, math.pi + 1.0, 0.10)  # strongly turned, close
    px, R_mo, t_mo = project_tag(mount, 0.0, 0.0, tag)
    centre = (np.array([tag.x, tag.y, tag.z]) - t_mo) @ R_mo
    uv = K @ centre
    truth = uv[:2] / uv[2]
    assert np.linalg.norm(quad_center(px) - truth) < 1e-6
    assert np.linalg.norm(px.mean(axis=0) - truth) > 0.2  # the corner mean is biased


@pytest.mark.parametrize("pan", [0.0, 0.5])
def test_pose_fix_from_one_surveyed_tag(pan: float) -> None:
    mount = CameraMounting()
    car = (0.7, -0.4, 0.9)
    tag = TagPlacement(1, 1.5, 1.2, 0.15, -2.0, 0.10)
    px, R_mo, t_mo = project_tag(mount, pan, 0.0, tag, car)
    pose = solve_tag_pose(px, K, 0.10)
    R_est, t_est = camera_pose_from_tag(pose, (tag.x, tag.y, tag.z), tag.facing)
    assert np.allclose(R_est, R_mo, atol=1e-6) and np.allclose(t_est, t_mo, atol=1e-6)
    est = car_pose_from_tag(range_bearing(pose, mount, pan, 0.0), (tag.x, tag.y), tag.facing)
    assert est == pytest.approx(car, abs=1e-6)
    R_t, _ = tag.pose()
    assert np.allclose(tag_rotation_in_map(tag.facing), R_t)


def test_degenerate_and_edge_on_quads_are_refused() -> None:
    with pytest.raises(PoseError, match="convex"):
        solve_tag_pose([[0, 0], [10, 0], [0, 10], [10, 10]], K, 0.1)  # crossed
    with pytest.raises(PoseError, match="area"):
        solve_tag_pose([[100, 100], [102, 100], [102, 101], [100, 101]], K, 0.1)
    with pytest.raises(PoseError, match="finite"):
        solve_tag_pose([[0.0, 0.0], [np.nan, 0.0], [1.0, 1.0], [0.0, 1.0]], K, 0.1)
    with pytest.raises(PoseError, match="size"):
        solve_tag_pose([[0, 0], [10, 0], [10, 10], [0, 10]], K, 0.0)
    # a tag turned 85 deg away: a thin sliver
    h = 0.05
    P = np.array([[-h, h, 0], [h, h, 0], [h, -h, 0], [-h, -h, 0]])
    a = math.radians(85)
    R = np.array([[math.cos(a), 0, math.sin(a)], [0, -1, 0], [math.sin(a), 0, -math.cos(a)]])
    q = P @ R.T + [0, 0, 0.5]
    uv = q @ K.T
    with pytest.raises(PoseError, match="edge-on"):
        solve_tag_pose(uv[:, :2] / uv[:, 2:3], K, 0.1)


def test_object_points_order_matches_ippe_square() -> None:
    pts = object_points(0.2)
    assert pts.tolist() == [[-0.1, 0.1, 0], [0.1, 0.1, 0], [0.1, -0.1, 0], [-0.1, -0.1, 0]]


def test_render_decode_refine_pnp_at_one_metre() -> None:
    """The whole chain on renders: range within 1 %, bearing within 0.2 deg at 1 m."""
    rng = np.random.default_rng(42)
    cam = CameraModel.default()
    mount = CameraMounting(x=0.0, y=0.0, z=0.12, lens_offset=0.0)  # = the scene's camera
    dec = make_decoder("zxing")
    checked = 0
    for _ in range(6):
        sc = tag_scene(1.0, float(rng.uniform(-0.8, 0.8)), rng, blur_sigma=0.7, noise_sigma=4.0)
        gray = np.asarray(cv2.cvtColor(sc.render(rng).image, cv2.COLOR_BGR2GRAY), np.uint8)
        dets = dec.decode(gray)
        if not dets:
            continue
        ref = refine_corners(gray, dets[0].corners, cam)
        assert ref.refined
        rb = range_bearing(solve_tag_pose(ref.corners_undistorted, cam.K, 0.10), mount)
        assert abs(rb.range_m - sc.range_m) / sc.range_m < 0.01
        assert abs(math.degrees(rb.bearing_rad - sc.bearing_rad)) < 0.2
        checked += 1
    assert checked >= 4


def test_render_with_pan_gives_base_link_bearing() -> None:
    """A camera panned left sees a tag; the bearing comes back in base_link, not camera."""
    cam = CameraModel.default()
    mount = CameraMounting()
    pan = 0.5
    R_bo, t_bo = mount.transform(pan, 0.0)
    b = 0.55
    tag = TagPlacement(
        3, t_bo[0] + 1.0 * math.cos(b), t_bo[1] + 1.0 * math.sin(b), 0.12, b + math.pi, 0.10
    )
    r = render_frame(cam, R_bo, t_bo, (tag,), np.random.default_rng(0), 0.5, 2.0)
    gray = np.asarray(cv2.cvtColor(r.image, cv2.COLOR_BGR2GRAY), np.uint8)
    det = make_decoder("zxing").decode(gray)[0]
    ref = refine_corners(gray, det.corners, cam)
    rb = range_bearing(solve_tag_pose(ref.corners_undistorted, cam.K, 0.10), mount, pan, 0.0)
    assert rb.bearing_rad == pytest.approx(b, abs=math.radians(0.2))
    assert rb.range_m == pytest.approx(1.0, rel=0.01)
