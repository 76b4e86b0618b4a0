"""The live 3D map in viser: landmarks with ID labels and 95 % ellipses, the car and its ellipse,
the trail, the planned path and goal, the camera's field of view, and (in simulation, toggleable)
the true car and landmarks; surveyed landmarks with their error to the estimate.

Only changed items are sent: every item remembers what it last sent (shapes that moved less
than a millimetre are not), landmarks whose estimate did not change are skipped before their
ellipse is computed, the changed ones' ellipses are computed together, and the trail is sent in
frozen chunks so a step re-sends only the newest one. All of that is done once per state for
every viewer, on the view's own thread (the service wraps it in an OffThread, never on the
loop's); viser 1.1 then serialises each batch of messages once per connected viewer on its own
thread, which is why the messages per step are kept few.

Clicking the ground sets a goal, for a viewer that typed the API token into its own "Token" box
(per viewer, never shared between viewers).
"""

from __future__ import annotations

import hmac
import logging
import math
import threading
from collections.abc import Callable

import numpy as np
import viser

from server.state import LoopState
from slam.ellipse import covariance_ellipse, covariance_ellipses
from slam.geometry import yaw_to_wxyz

log = logging.getLogger(__name__)

EST = (30, 100, 230)
TRUTH = (20, 170, 60)
SURVEY = (120, 120, 120)
CAR = (240, 140, 30)
PATH = (200, 40, 160)
TRAIL_CHUNK = 200
TRUTH_RING_R = 0.06
_RING_T = np.linspace(0.0, 2.0 * np.pi, 24, endpoint=False)
Z = 0.01
SHAPE_TOL_M = 1e-3  # outlines and markers move less than this unsent: under a pixel of the arena
POSE_TOL = 1e-4  # the car's pose [m, rad]: finer, it moves smoothly


def polyline_segments(points: np.ndarray, z: float = Z, closed: bool = False) -> np.ndarray:
    """(N, 2) polyline -> (M, 2, 3) segments for ``add_line_segments``."""
    p = np.asarray(points, dtype=float).reshape(-1, 2)
    if closed:
        p = np.vstack([p, p[:1]])
    if len(p) < 2:
        p = np.vstack([p, p]) if len(p) else np.zeros((2, 2))
    xyz = np.column_stack([p, np.full(len(p), z)])
    return np.stack([xyz[:-1], xyz[1:]], axis=1)


def ground_hit(origin: tuple[float, float, float], direction: tuple[float, float, float]):
    """Where a click ray meets the ground plane z = 0, or None when it points away from it."""
    o = np.asarray(origin, dtype=float)
    d = np.asarray(direction, dtype=float)
    if abs(d[2]) < 1e-9:
        return None
    s = -o[2] / d[2]
    if s <= 0:
        return None
    hit = o + s * d
    return float(hit[0]), float(hit[1])


class ViserMap:
    """Keeps a viser scene in step with the published :class:`LoopState`."""

    def __init__(
        self,
        server: viser.ViserServer,
        bounds: tuple[float, float, float, float],
        *,
        token: str | None = None,
        on_goal_click: Callable[[float, float], str] | None = None,
        camera_hfov: float = math.radians(56.0),
        fov_range: float = 1.5,
        camera_x: float = 0.1,
    ) -> None:
        self.server = server
        self.bounds = bounds
        self._token = token
        self._on_goal_click = on_goal_click
        self._last: dict[str, np.ndarray] = {}
        self._handles: dict[str, object] = {}
        self._trail_frozen = 0
        self._publish_lock = threading.Lock()
        server.gui.configure_theme(control_width="small", show_share_button=False)
        scene = server.scene
        scene.set_up_direction("+z")
        xmin, ymin, xmax, ymax = bounds
        cx, cy = (xmin + xmax) / 2, (ymin + ymax) / 2
        scene.add_grid(
            "/grid",
            width=xmax - xmin,
            height=ymax - ymin,
            plane="xy",
            cell_size=0.25,
            section_size=1.0,
            position=(cx, cy, 0.0),
        )
        span = max(xmax - xmin, ymax - ymin)
        server.initial_camera.look_at = (cx, cy, 0.0)
        server.initial_camera.position = (cx, cy - 0.45 * span, 0.65 * span)
        corners = np.array([[xmin, ymin], [xmax, ymin], [xmax, ymax], [xmin, ymax]])
        scene.add_line_segments(
            "/arena", polyline_segments(corners, 0.005, closed=True), (60, 60, 60), thickness=0.015
        )
        self.car = scene.add_frame("/car", axes_length=0.12, axes_radius=0.006)
        scene.add_box("/car/body", CAR, (0.24, 0.15, 0.07), position=(0.09, 0.0, 0.05))
        half = camera_hfov / 2
        fov = np.array(
            [
                [
                    [camera_x, 0, Z],
                    [camera_x + fov_range * math.cos(half), fov_range * math.sin(half), Z],
                ],
                [
                    [camera_x, 0, Z],
                    [camera_x + fov_range * math.cos(half), -fov_range * math.sin(half), Z],
                ],
            ]
        )
        scene.add_line_segments("/car/fov", fov, (250, 200, 40), thickness=0.008)
        self.truth_root = scene.add_frame("/truth", show_axes=False)
        self.truth_car = scene.add_frame("/truth/car", axes_length=0.1, axes_radius=0.004)
        scene.add_box(
            "/truth/car/body", TRUTH, (0.24, 0.15, 0.02), position=(0.09, 0, 0.01), opacity=0.4
        )
        # One control for every viewer (the scene is shared): only a viewer with the token may
        # flip it, as only such a viewer may set a goal.
        self.show_truth = server.gui.add_checkbox("Show truth (simulation)", initial_value=True)
        self._truth_shown = True
        self.show_truth.on_update(self._truth_toggled)
        self._client_tokens: dict[int, object] = {}
        server.on_client_connect(self._client_connected)
        server.on_client_disconnect(self._client_disconnected)
        scene.on_click()(self._clicked)

    # -- viewers and clicks ---------------------------------------------------------------------
    def _client_connected(self, client: viser.ClientHandle) -> None:
        if self._token is not None:
            box = client.gui.add_text("Token (to set goals by click)", initial_value="")
            self._client_tokens[client.client_id] = box
        client.gui.add_markdown("Click the ground to send the car there.")

    def _client_disconnected(self, client: viser.ClientHandle) -> None:
        self._client_tokens.pop(client.client_id, None)

    def _clicked(self, event: viser.SceneClickEvent) -> None:
        hit = ground_hit(event.ray_origin, event.ray_direction)
        if hit is None or self._on_goal_click is None:
            return
        if not self._holds_token(event.client_id):
            event.client.add_notification(
                "Not allowed",
                "Type the API token in the Token box to set goals.",
                auto_close_seconds=4.0,
            )
            return
        answer = self._on_goal_click(*hit)
        event.client.add_notification("Goal", answer, auto_close_seconds=4.0)

    def _holds_token(self, client_id: int) -> bool:
        """Whether the viewer typed the API token in its Token box (always, without a token)."""
        if self._token is None:
            return True
        box = self._client_tokens.get(client_id)
        typed = str(getattr(box, "value", "")) if box is not None else ""
        return hmac.compare_digest(typed.encode(), self._token.encode())

    def _truth_toggled(self, event: viser.GuiEvent) -> None:
        """A viewer flipped "Show truth": kept with the token, put back for all without it."""
        if event.client_id is not None and not self._holds_token(event.client_id):
            # back, for every viewer. viser 1.1 defines the setter of `value` apart from its
            # getter (another method between them), which mypy reads as a read-only property
            self.show_truth.value = self._truth_shown  # type: ignore[misc]
            if event.client is not None:
                event.client.add_notification(
                    "Not allowed",
                    "Type the API token in the Token box to show or hide the truth.",
                    auto_close_seconds=4.0,
                )
            return
        self._truth_shown = bool(self.show_truth.value)
        self._apply_truth_visibility()

    def _apply_truth_visibility(self) -> None:
        self.truth_root.visible = self._truth_shown

    # -- change tracking ------------------------------------------------------------------------
    def _changed(self, name: str, value: np.ndarray, tol: float = SHAPE_TOL_M) -> bool:
        """Whether ``value`` moved by more than ``tol`` (any element) since it was last sent;
        if so it is remembered as sent. ``tol`` 0: any change at all."""
        old = self._last.get(name)
        if (
            old is not None
            and old.shape == value.shape
            and (old.size == 0 or float(np.abs(old - value).max()) <= tol)
        ):
            return False
        self._last[name] = value.copy()
        return True

    def _lines(self, name: str, segments: np.ndarray, color, thickness: float = 0.01) -> None:
        if not self._changed(name, segments):
            return
        h = self._handles.get(name)
        if h is None:
            self._handles[name] = self.server.scene.add_line_segments(
                name, segments, color, thickness=thickness
            )
        else:
            h.points = segments  # type: ignore[attr-defined]

    def _sphere(self, name: str, xy: np.ndarray, color, radius: float = 0.03) -> None:
        pos = np.array([xy[0], xy[1], radius])
        if not self._changed(name, pos):
            return
        h = self._handles.get(name)
        if h is None:
            self._handles[name] = self.server.scene.add_icosphere(
                name, radius=radius, color=color, position=tuple(pos)
            )
        else:
            h.position = tuple(pos)  # type: ignore[attr-defined]

    def _label(self, name: str, text: str, xy: np.ndarray) -> None:
        pos = np.array([xy[0], xy[1], 0.12])
        if not self._changed(name, pos, tol=5e-3):
            return
        h = self._handles.get(name)
        if h is None:
            self._handles[name] = self.server.scene.add_label(
                name, text, position=tuple(pos), anchor="bottom-center"
            )
        else:
            h.position = tuple(pos)  # type: ignore[attr-defined]

    # -- the update ------------------------------------------------------------------------------
    def publish(self, state: LoopState) -> None:
        with self._publish_lock, self.server.atomic():  # the first scene, then the view's thread
            self._publish_car(state)
            self._publish_landmarks(state)
            self._publish_trail(state.trail)
            path = state.path[:, :2] if state.path is not None and len(state.path) else None
            self._publish_path(path, state)
            self._publish_truth(state)
            self._publish_surveyed(state)

    def _publish_car(self, state: LoopState) -> None:
        pose = state.pose
        key = np.array([pose[0], pose[1], pose[2]])
        if self._changed("/car", key, tol=POSE_TOL):
            self.car.position = (float(pose[0]), float(pose[1]), 0.0)
            self.car.wxyz = tuple(yaw_to_wxyz(float(pose[2])))
        e = covariance_ellipse(pose[:2], state.pose_cov[:2, :2], 0.95, 48)
        self._lines("/car_ellipse", polyline_segments(e.points, closed=True), CAR, 0.008)

    def _publish_landmarks(self, state: LoopState) -> None:
        """The landmarks whose estimate changed (a step without a reading leaves the EKF's
        landmark means and covariances as they were): their ellipses in one computation."""
        moved = [
            lm
            for lm in state.landmarks
            if self._changed(
                f"/landmarks/{lm.landmark_id}/estimate",
                np.concatenate([lm.mean, lm.cov.ravel()]),
                tol=0.0,
            )
        ]
        ellipses = covariance_ellipses(
            np.array([lm.mean for lm in moved]).reshape(-1, 2),
            np.array([lm.cov for lm in moved]).reshape(-1, 2, 2),
            0.95,
            48,
        )
        for lm, e in zip(moved, ellipses, strict=True):
            base = f"/landmarks/{lm.landmark_id}"
            self._sphere(f"{base}/point", lm.mean, EST)
            self._lines(f"{base}/ellipse", polyline_segments(e.points, closed=True), EST, 0.008)
            self._label(f"{base}/label", f"{lm.landmark_id}", lm.mean)

    def _publish_trail(self, trail: np.ndarray) -> None:
        n = len(trail)
        if n < 2:
            return
        if n < self._trail_frozen * TRAIL_CHUNK:  # the trail restarted (map reset)
            for k in range(self._trail_frozen + 1):
                self.server.scene.remove_by_name(f"/trail/{k}")
                self._handles.pop(f"/trail/{k}", None)
                self._last.pop(f"/trail/{k}", None)
            self._trail_frozen = 0
        while (self._trail_frozen + 1) * TRAIL_CHUNK < n:
            k = self._trail_frozen
            seg = trail[k * TRAIL_CHUNK : (k + 1) * TRAIL_CHUNK + 1, :2]
            self._lines(f"/trail/{k}", polyline_segments(seg), CAR, 0.006)
            self._trail_frozen += 1
        k = self._trail_frozen
        self._lines(f"/trail/{k}", polyline_segments(trail[k * TRAIL_CHUNK :, :2]), CAR, 0.006)

    def _publish_path(self, path: np.ndarray | None, state: LoopState) -> None:
        visible = path is not None
        if path is not None:
            self._lines("/path", polyline_segments(path, 0.02), PATH, 0.02)
        h = self._handles.get("/path")
        if h is not None and getattr(h, "visible", True) != visible:
            h.visible = visible  # type: ignore[attr-defined]
        goal = None
        if state.route is not None and state.route.state == "driving":
            g = state.route.goals[state.route.leg]
            goal = np.array([g.x, g.y, g.heading if g.heading is not None else 0.0])
        gh = self._handles.get("/goal")
        if goal is None:
            if gh is not None and gh.visible:  # type: ignore[attr-defined]
                gh.visible = False  # type: ignore[attr-defined]
            return
        if gh is None:
            gh = self.server.scene.add_frame("/goal", axes_length=0.15, axes_radius=0.01)
            self._handles["/goal"] = gh
        if self._changed("/goal", goal, tol=POSE_TOL):
            gh.position = (float(goal[0]), float(goal[1]), 0.0)  # type: ignore[attr-defined]
            gh.wxyz = tuple(yaw_to_wxyz(float(goal[2])))  # type: ignore[attr-defined]
        gh.visible = True  # type: ignore[attr-defined]

    def _publish_truth(self, state: LoopState) -> None:
        if state.truth is None:
            if self.truth_root.visible:
                self.truth_root.visible = False
            return
        p = state.truth.pose
        if self._changed("/truth/car", np.asarray(p, dtype=float), tol=POSE_TOL):
            self.truth_car.position = (float(p[0]), float(p[1]), 0.0)
            self.truth_car.wxyz = tuple(yaw_to_wxyz(float(p[2])))
        for lid, xy in state.truth.landmarks.items():  # a ring: visible around a good estimate
            if not self._changed(f"/truth/landmarks/{lid}/center", np.asarray(xy), tol=0.0):
                continue
            ring = xy + TRUTH_RING_R * np.column_stack([np.cos(_RING_T), np.sin(_RING_T)])
            self._lines(
                f"/truth/landmarks/{lid}", polyline_segments(ring, 0.004, True), TRUTH, 0.012
            )

    def _publish_surveyed(self, state: LoopState) -> None:
        est = {lm.landmark_id: lm.mean for lm in state.landmarks}
        for lid, xy in state.surveyed.items():
            self._sphere(f"/surveyed/{lid}/point", np.asarray(xy)[:2], SURVEY, 0.02)
            if lid in est:
                seg = np.array([[[xy[0], xy[1], Z], [est[lid][0], est[lid][1], Z]]])
                self._lines(f"/surveyed/{lid}/error", seg, (220, 30, 30), 0.006)
