"""The renderer: corners match the image content and the projection, codes decode, visibility."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
import zxingcpp

from vision.camera import CameraModel
from vision.mounting import R_BASE_OPTICAL0
from vision.payload import encode_payload, parse_payload
from vision.render import QUIET_MODULES, TagPlacement, render_frame
from vision.scenes import facts_scene, tag_scene

WIDE = CameraModel.from_params(
    330.0, 332.0, 318.0, 243.0, 640, 480, dist=(-0.28, 0.07, 0.0008, -0.0005, -0.006)
)
T0 = np.array([0.0, 0.0, 0.12])


def _corners_zx(res: zxingcpp.Barcode) -> np.ndarray:
    p = res.position
    return np.array(
        [[q.x, q.y] for q in (p.top_left, p.top_right, p.bottom_right, p.bottom_left)], float
    )


def _roll(angle: float) -> np.ndarray:
    """The level camera rolled about its optical axis."""
    c, s = math.cos(angle), math.sin(angle)
    return R_BASE_OPTICAL0 @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@pytest.mark.parametrize("camera", [CameraModel.default(), WIDE], ids=["pinhole", "wide"])
def test_corners_are_the_projection_of_the_3d_corners(camera: CameraModel) -> None:
    rng = np.random.default_rng(0)
    tag = TagPlacement(3, 0.9, 0.15, 0.18, math.pi - 0.3, 0.12)
    r = render_frame(camera, R_BASE_OPTICAL0, T0, [tag], rng)
    corners_o = (tag.square_corners() - T0) @ R_BASE_OPTICAL0
    np.testing.assert_allclose(r.corners[3], camera.project(corners_o), atol=1e-9)
    # TL is up-left of BR in the image for an upright card seen from its front
    tl, tr, br, bl = r.corners[3]
    assert tl[0] < tr[0] and bl[0] < br[0] and tl[1] < bl[1] and tr[1] < br[1]
    # The truth pose puts the PnP object points on those corners.
    R_ot, t_ot = r.poses[3]
    s = tag.size_m / 2
    obj = np.array([[-s, s, 0], [s, s, 0], [s, -s, 0], [-s, -s, 0]])
    np.testing.assert_allclose(camera.project(obj @ R_ot.T + t_ot), r.corners[3], atol=1e-9)


@pytest.mark.parametrize("camera", [CameraModel.default(), WIDE], ids=["pinhole", "wide"])
def test_image_edges_lie_on_the_true_code_outline(camera: CameraModel) -> None:
    """Scan across the code's left and right outer edges (through the finder patterns): the
    50 % grey crossing lies where the projection of the 3D edge point says, to 0.1 px."""
    # about 4 px per module in both cameras: the finder's 1-module ring is resolved
    tag = TagPlacement(1, 0.7 * camera.fx / 600.0, 0.03, 0.14, math.pi + 0.2, 0.10)
    r = render_frame(
        camera,
        R_BASE_OPTICAL0,
        T0,
        [tag],
        np.random.default_rng(1),
        blur_sigma=0.8,
        noise_sigma=0.0,
        background=False,
    )
    grey = r.image[..., 1].astype(float)
    R_wt, t_wt = tag.pose()
    m = tag.size_m / 21.0
    errors = []
    # Rows through the middle of the TL/TR finder patterns (module row 3.5 from the top), and
    # through the BL finder (row 17.5): outer edge at x = -s/2 (left) and +s/2 (right, top only).
    for row, side in [(3.5, -1), (3.5, +1), (17.5, -1), (2.5, -1), (4.5, +1)]:
        y_local = tag.size_m / 2 - row * m
        p = np.array([side * tag.size_m / 2, y_local, 0.0]) @ R_wt.T + t_wt
        u, v = camera.project((p[None] - T0) @ R_BASE_OPTICAL0)[0]
        iv = int(round(v))
        # Sample the row at the nearest integer v: correct the expected u by the edge slope.
        p2 = np.array([side * tag.size_m / 2, y_local - m, 0.0]) @ R_wt.T + t_wt
        u2, v2 = camera.project((p2[None] - T0) @ R_BASE_OPTICAL0)[0]
        u_at = u + (iv - v) * (u2 - u) / (v2 - v)
        xs = np.arange(int(u_at) - 6, int(u_at) + 7)
        prof = grey[iv, xs]
        level = (prof.max() + prof.min()) / 2
        # the crossing from white (quiet zone) to black (finder) going inward
        if side < 0:
            k = np.nonzero((prof[:-1] > level) & (prof[1:] <= level))[0][0]
        else:
            k = np.nonzero((prof[:-1] <= level) & (prof[1:] > level))[0][-1]
        x_cross = xs[k] + (prof[k] - level) / (prof[k] - prof[k + 1])
        errors.append(x_cross - u_at)
    assert np.max(np.abs(errors)) < 0.1, errors


@pytest.mark.parametrize("camera", [CameraModel.default(), WIDE], ids=["pinhole", "wide"])
@pytest.mark.parametrize("roll_deg", [0.0, 90.0, 180.0, -35.0])
def test_codes_decode_with_the_payload_and_symbol_corner_order(
    camera: CameraModel, roll_deg: float
) -> None:
    rng = np.random.default_rng(2)
    k = camera.fx / 600.0  # the same pixels per module in both cameras
    tags = [
        TagPlacement(17, 0.6 * k, 0.0, 0.12, math.pi + 0.25, 0.10),
        TagPlacement(4021, 1.0 * k, 0.35 * k, 0.12, math.pi - 0.2, 0.10),
    ]
    r = render_frame(
        camera, _roll(math.radians(roll_deg)), T0, tags, rng, blur_sigma=0.5, noise_sigma=2.0
    )
    assert r.visible == (17, 4021)
    found = {}
    for res in zxingcpp.read_barcodes(r.image):
        p = parse_payload(res.text)
        assert p is not None
        found[p.tag_id] = res
    ok, texts, _, _ = cv2.QRCodeDetector().detectAndDecodeMulti(r.image)
    cv_texts = set(texts) if ok else set()
    # Through the wide lens zxing-cpp 3.1 misses some clean codes (the far one, 2.7 px per
    # module, and the near one at some rolls) that read once cropped: the near one must then be
    # read by OpenCV.
    for tid in (17, 4021) if not camera.has_distortion else (17,):
        text = encode_payload(tid, 0.10)
        if tid not in found:
            assert camera.has_distortion and text in cv_texts
            continue
        assert found[tid].text == text
        # zxing's corners follow the symbol: of the four cyclic orders, the truth's fits best
        # (zxing's corners are integers, from a projective fit that ignores lens distortion)
        zx = _corners_zx(found[tid])
        errs = [np.abs(np.roll(zx, k, axis=0) - r.corners[tid]).max() for k in range(4)]
        assert int(np.argmin(errs)) == 0
        assert errs[0] < (2.5 if not camera.has_distortion else 6.0)
    assert found or camera.has_distortion


def test_same_seed_same_image_other_seed_other_noise() -> None:
    tags = [TagPlacement(5, 1.0, 0.0, 0.12, math.pi)]
    a = render_frame(WIDE, R_BASE_OPTICAL0, T0, tags, np.random.default_rng(9))
    b = render_frame(WIDE, R_BASE_OPTICAL0, T0, tags, np.random.default_rng(9))
    c = render_frame(WIDE, R_BASE_OPTICAL0, T0, tags, np.random.default_rng(10))
    assert np.array_equal(a.image, b.image)
    assert not np.array_equal(a.image, c.image)
    assert a.image.shape == (480, 640, 3) and a.image.dtype == np.uint8
    np.testing.assert_array_equal(a.corners[5], c.corners[5])


def test_noise_and_blur_have_the_requested_size() -> None:
    tags: list[TagPlacement] = []
    cam = CameraModel.default()
    clean = render_frame(
        cam,
        R_BASE_OPTICAL0,
        T0,
        tags,
        np.random.default_rng(0),
        blur_sigma=0.0,
        noise_sigma=0.0,
        background=False,
    )
    noisy = render_frame(
        cam,
        R_BASE_OPTICAL0,
        T0,
        tags,
        np.random.default_rng(0),
        blur_sigma=0.0,
        noise_sigma=4.0,
        background=False,
    )
    d = noisy.image.astype(float) - clean.image.astype(float)
    assert abs(d.std() - 4.0) < 0.1 and abs(d.mean()) < 0.05


def test_back_faces_edge_on_and_behind_are_not_readable() -> None:
    cam = CameraModel.default()
    tags = [
        TagPlacement(1, 1.0, 0.3, 0.12, 0.0),  # faces away from the camera: its back is seen
        TagPlacement(2, 1.0, 0.0, 0.12, math.pi / 2 + 0.05),  # nearly edge-on (87 deg)
        TagPlacement(3, -1.0, 0.0, 0.12, 0.0),  # behind the camera, facing it
        TagPlacement(4, 1.0, -0.3, 0.12, math.pi - math.radians(70)),  # steep but readable
    ]
    r = render_frame(
        cam, R_BASE_OPTICAL0, T0, tags, np.random.default_rng(3), blur_sigma=0.4, noise_sigma=0.0
    )
    assert r.visible == (4,)
    assert r.drawn == (1, 2, 4)
    texts = {res.text for res in zxingcpp.read_barcodes(r.image)}
    assert texts <= {encode_payload(4, 0.1)}
    # the back of tag 1 is a plain card: uniform where the code would be
    c = cam.project((tags[0].square_corners(0.06) - T0) @ R_BASE_OPTICAL0)
    x0, y0 = np.ceil(c.min(axis=0)).astype(int)
    x1, y1 = np.floor(c.max(axis=0)).astype(int)
    patch = r.image[y0:y1, x0:x1, 0].astype(float)
    assert patch.std() < 3.0


def test_occluded_and_cut_off_codes_are_not_reported() -> None:
    cam = CameraModel.default()
    tags = [
        TagPlacement(1, 2.0, 0.0, 0.12, math.pi),  # hidden behind tag 2
        TagPlacement(2, 1.0, 0.0, 0.12, math.pi),
        TagPlacement(3, 1.0, 0.53, 0.12, math.pi),  # straddles the left image border
    ]
    r = render_frame(cam, R_BASE_OPTICAL0, T0, tags, np.random.default_rng(4))
    assert r.visible == (2,)
    assert r.drawn == (1, 2, 3)


def test_bad_arguments_are_refused() -> None:
    cam = CameraModel.default()
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="rotation"):
        render_frame(cam, np.eye(3) * 2, T0, [], rng)
    with pytest.raises(ValueError, match="unique"):
        render_frame(cam, R_BASE_OPTICAL0, T0, [TagPlacement(1, 1, 0, 0, 0)] * 2, rng)
    with pytest.raises(ValueError, match="size_m"):
        render_frame(cam, R_BASE_OPTICAL0, T0, [TagPlacement(1, 1, 0, 0, math.pi, 0.0)], rng)


def test_foreign_text_is_rendered() -> None:
    scene = tag_scene(0.5, 0.0, np.random.default_rng(5), tag_id=1, text="HELLO WORLD")
    r = scene.render(np.random.default_rng(5))
    (res,) = zxingcpp.read_barcodes(r.image)
    assert res.text == "HELLO WORLD" and parse_payload(res.text) is None


def test_facts_scenes_keep_the_tag_in_view_and_read_near() -> None:
    rng = np.random.default_rng(11)
    read = 0
    for _ in range(30):
        scene = facts_scene(rng, range_m=(0.3, 0.6))
        (tag,) = scene.tags
        assert 0.3 <= scene.range_m <= 0.6 and abs(scene.yaw_rad) <= math.radians(60)
        assert math.hypot(tag.x, tag.y) == pytest.approx(scene.range_m)
        r = scene.render(rng)
        assert r.visible == (tag.tag_id,)
        texts = [res.text for res in zxingcpp.read_barcodes(r.image)]
        assert all(t == tag.payload for t in texts)
        read += bool(texts)
    assert read >= 24  # FACTS.md: zxing reads about 91 % at 0.3..0.6 m
    assert QUIET_MODULES == 4
