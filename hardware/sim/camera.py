"""The simulated pan/tilt head and the simulated camera.

:class:`SimCamera` implements :class:`hardware.interfaces.Camera`. Frames exist at the times
``t0 + k / fps`` (k = 1, 2, ...) and are rendered only when asked for, from the TRUE pose at each
frame's own time (interpolated between physics ticks) and the pan/tilt the head had then, through
:func:`vision.render.render_frame` with the camera model (``CameraModel.default()`` or the
``camera_file``). The camera's pose in the map is ``map <- base_link`` (the true pose, z = 0)
composed with ``CameraMounting.transform(pan, tilt)``. Each frame's image noise is seeded by
``(seed, k)``, so a frame looks the same whenever it is rendered.

Like the real camera, only the newest ``camera_buffer`` frames can be had: ``frames_since(t)``
returns the frames with stamps in ``(t, now]`` that are still in that window, oldest first.

Grey frames: the sensor reads only grey, and only the newest frame of a batch is shown (the
dashboard, the recorder). So in a batch (``frames_since``, ``frame_infos_since``, the perception
process's recipes) every frame but the newest is rendered grey (HxW, ``render_frame(...,
grey=True)``: within rounding the grey of the colour frame, a third of the bytes), the newest
in colour (:func:`grey_but_newest`); ``latest()`` is in colour.

Rendering elsewhere: :meth:`SimCamera.recipes_since` gives the same frames as
:class:`FrameRecipe` (index, stamp, true pose, pan/tilt: a few numbers each) without rendering
them, and :attr:`SimCamera.renderer` (a :class:`SimRenderer`, picklable: lens, tags, mounting,
seed, blur, noise) renders a recipe into exactly the image ``frames_since`` gives. The service's
perception process holds a copy of the renderer and renders only the frames it uses, so the
loop's process does not render at all (:class:`RecipeFrame` renders on first access).

Fault injection: :meth:`SimCamera.drop_frames` makes the camera deliver nothing for a while (a
dropped USB stream), so ``staleness()`` grows; :meth:`SimCamera.stall` also makes a read of
frames (``frames_since``, ``recipes_since``, ``latest``) block in the caller meanwhile, as a
camera driver call that hangs does (``staleness()`` never blocks: the loop's watch reads it);
:meth:`SimCamera.resume` ends both. A stall blocks only on a real-time clock (on a fast clock,
which only the loop moves, it is a drop).
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from numpy.typing import NDArray

from hardware.interfaces import Frame
from hardware.sim.config import SimConfig
from hardware.sim.physics import SimPhysics
from hardware.sim.world import World
from vision.camera import CameraModel
from vision.mounting import CameraMounting
from vision.render import Render, TagPlacement, render_frame

FloatArray = NDArray[np.float64]


class SimMount:
    """Implements :class:`hardware.interfaces.CameraMount`: angles clamped to the configured
    limits, effective at once; remembers when each setting was made, so a frame rendered later
    uses the pan/tilt of its own time."""

    def __init__(self, physics: SimPhysics) -> None:
        self._clock = physics.clock
        cfg = physics.config
        self._pan_limit = cfg.pan_limit
        self._tilt_range = (cfg.tilt_min, cfg.tilt_max)
        self._history: list[tuple[float, float, float]] = [(-math.inf, 0.0, 0.0)]
        self._max = 256

    def set_pan_tilt(self, pan: float, tilt: float) -> None:
        if not (math.isfinite(pan) and math.isfinite(tilt)):
            raise ValueError(f"pan and tilt must be finite, got pan={pan!r}, tilt={tilt!r}")
        p = min(max(float(pan), -self._pan_limit), self._pan_limit)
        t = min(max(float(tilt), self._tilt_range[0]), self._tilt_range[1])
        now = self._clock.now()
        while len(self._history) > 1 and self._history[-1][0] >= now:
            self._history.pop()  # a later setting at the same instant replaces the earlier
        self._history.append((now, p, t))
        if len(self._history) > self._max:
            del self._history[: -self._max // 2]

    def at(self, t: float) -> tuple[float, float]:
        """(pan, tilt) in effect at clock time ``t``."""
        for stamp, p, tl in reversed(self._history):
            if stamp <= t:
                return p, tl
        return self._history[0][1], self._history[0][2]

    @property
    def pan(self) -> float:
        return self._history[-1][1]

    @property
    def tilt(self) -> float:
        return self._history[-1][2]


def tag_placements(world: World) -> list[TagPlacement]:
    """The world's landmarks as the renderer's tags."""
    return [
        TagPlacement(
            tag_id=lm.tag_id,
            x=lm.x,
            y=lm.y,
            z=lm.height,
            facing=lm.facing,
            size_m=lm.size_m,
            family=lm.family.value,
        )
        for lm in world.landmarks
    ]


def camera_pose_in_map(
    pose: FloatArray, R_base_optical: FloatArray, t_base_optical: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """``(R_world_optical, t_world_optical)`` for base_link at planar ``pose`` (z = 0)."""
    c, s = math.cos(pose[2]), math.sin(pose[2])
    R_mb = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    R = R_mb @ R_base_optical
    t = R_mb @ t_base_optical + np.array([pose[0], pose[1], 0.0])
    return R, t


@dataclass(frozen=True)
class FrameRecipe:
    """What it takes to render simulated frame ``index``: its stamp, the true planar pose then
    and the head's pan and tilt then."""

    index: int
    stamp: float
    pose: FloatArray
    pan: float
    tilt: float


@dataclass(frozen=True)
class SimRenderer:
    """Renders :class:`FrameRecipe` s of one simulated camera (picklable; the same recipe gives
    the same image in any process: its noise is seeded by ``(seed, index)``)."""

    model: CameraModel
    tags: tuple[TagPlacement, ...]
    mounting: CameraMounting
    seed: int
    blur_sigma: float
    noise_sigma: float
    background: bool
    render_frames: bool = True

    @classmethod
    def of(cls, world: World, config: SimConfig, model: CameraModel, seed: int) -> SimRenderer:
        return cls(
            model,
            tuple(tag_placements(world)),
            config.mounting,
            int(seed),
            config.blur_sigma,
            config.image_noise_sigma,
            config.background,
            config.render_frames,
        )

    def render(self, recipe: FrameRecipe, grey: bool = False) -> Render:
        """The recipe's frame, in colour or (``grey``) in one channel."""
        if not self.render_frames:
            return blank_render(self.model.height, self.model.width, grey)
        R, t = camera_pose_in_map(recipe.pose, *self.mounting.transform(recipe.pan, recipe.tilt))
        return render_frame(
            self.model,
            R,
            t,
            self.tags,
            np.random.default_rng([self.seed, recipe.index]),
            blur_sigma=self.blur_sigma,
            noise_sigma=self.noise_sigma,
            background=self.background,
            grey=grey,
        )


def grey_but_newest(n: int) -> list[bool]:
    """Which frames of a batch of ``n`` (oldest first) are rendered grey: all but the newest."""
    return [i < n - 1 for i in range(n)]


@lru_cache(maxsize=4)
def blank_render(height: int, width: int, grey: bool = False) -> Render:
    """The mid-grey frame of ``render_frames=False`` (one, read-only, per size and kind)."""
    img = np.full((height, width) if grey else (height, width, 3), 128, np.uint8)
    img.setflags(write=False)
    return Render(image=img, corners={}, visible=())


class RecipeFrame:
    """A :class:`hardware.interfaces.Frame` look-alike whose image is rendered from its recipe
    the first time it is read (so frames nobody looks at cost nothing), in colour or (``grey``)
    in one channel."""

    def __init__(self, recipe: FrameRecipe, renderer: SimRenderer, grey: bool = False) -> None:
        self.recipe = recipe
        self.stamp = recipe.stamp
        self.grey = grey
        self._renderer = renderer
        self._image: NDArray[np.uint8] | None = None

    @property
    def image(self) -> NDArray[np.uint8]:
        if self._image is None:
            self._image = self._renderer.render(self.recipe, self.grey).image
        return self._image

    def colour_image(self) -> NDArray[np.uint8]:
        """The frame in colour (rendered again in colour if it is a grey frame)."""
        return self._renderer.render(self.recipe).image if self.grey else self.image

    @property
    def rendered(self) -> bool:
        return self._image is not None


@dataclass(frozen=True)
class SimFrameInfo:
    """What the simulator knows about a rendered frame (for tests and the "show truth" view);
    ``render.image`` is grey (HxW) for a frame rendered grey."""

    index: int
    stamp: float
    pose: FloatArray
    pan: float
    tilt: float
    render: Render


class SimCamera:
    """Implements :class:`hardware.interfaces.Camera` for the simulated car."""

    def __init__(
        self,
        physics: SimPhysics,
        mount: SimMount,
        config: SimConfig,
        camera: CameraModel | None = None,
        seed: int = 0,
    ) -> None:
        self.physics = physics
        self.mount = mount
        self.config = config
        if camera is None:
            camera = (
                CameraModel.load(config.camera_file)
                if config.camera_file is not None
                else CameraModel.default()
            )
        self.model = camera
        self.renderer = SimRenderer.of(physics.world, config, camera, seed)
        self._period = 1.0 / config.camera_fps
        self._t0 = physics.clock.now()
        self._cache: dict[tuple[int, bool], SimFrameInfo] = {}  # (index, grey) -> the frame
        self._drops: list[tuple[float, float]] = []
        self._stall_until = -math.inf  # clock time a stalled read returns at
        self._resumed = threading.Event()
        self._closed = False
        self.rendered = 0  # frames rendered so far (each at most once while in the buffer)

    # ------------------------------------------------------------------ frame bookkeeping
    def stamp_of(self, k: int) -> float:
        return self._t0 + k * self._period

    def _last_index(self, now: float) -> int:
        return math.floor((now - self._t0) / self._period + 1e-9)

    def _dropped(self, stamp: float) -> bool:
        return any(a <= stamp < b for a, b in self._drops)

    def recipe(self, k: int) -> FrameRecipe:
        stamp = self.stamp_of(k)
        pan, tilt = self.mount.at(stamp)
        return FrameRecipe(k, stamp, self.physics.pose_at(stamp), pan, tilt)

    def _render(self, k: int, grey: bool = False) -> SimFrameInfo:
        info = self._cache.get((k, grey))
        if info is not None:
            return info
        r = self.recipe(k)
        info = SimFrameInfo(k, r.stamp, r.pose, r.pan, r.tilt, self.renderer.render(r, grey))
        self._cache[k, grey] = info
        if self.config.render_frames:
            self.rendered += 1
        return info

    def _window(self) -> tuple[int, int]:
        """Indices (first, last) of the frames still in the ring buffer now."""
        self.physics.advance()
        k_last = self._last_index(self.physics.clock.now())
        k_first = max(1, k_last - self.config.camera_buffer + 1)
        for key in [key for key in list(self._cache) if key[0] < k_first]:  # other threads read
            self._cache.pop(key, None)
        return k_first, k_last

    # ------------------------------------------------------------------ Camera
    def frames_since(self, t: float) -> list[Frame]:
        self._wait_stall()
        return [Frame(i.stamp, i.render.image) for i in self.frame_infos_since(t)]

    def frame_infos_since(self, t: float) -> list[SimFrameInfo]:
        """Like :meth:`frames_since`, with the truth of each frame (pose, pan/tilt, corners);
        every frame but the newest grey."""
        ks = self._indices_since(t)
        return [self._render(k, grey) for k, grey in zip(ks, grey_but_newest(len(ks)), strict=True)]

    def recipes_since(self, t: float) -> list[FrameRecipe]:
        """The frames :meth:`frames_since` would give, as recipes for :attr:`renderer` (none
        is rendered here)."""
        self._wait_stall()
        return [self.recipe(k) for k in self._indices_since(t)]

    def _indices_since(self, t: float) -> list[int]:
        if self._closed:
            return []
        k_first, k_last = self._window()
        if math.isfinite(t):
            k_first = max(k_first, math.floor((t - self._t0) / self._period + 1e-9) + 1)
        return [
            k
            for k in range(k_first, k_last + 1)
            if self.stamp_of(k) > t and not self._dropped(self.stamp_of(k))
        ]

    def _newest_index(self) -> int | None:
        k_first, k_last = self._window()
        k = k_last
        while k >= 1:
            stamp = self.stamp_of(k)
            hit = next(((a, b) for a, b in self._drops if a <= stamp < b), None)
            if hit is None:
                return k
            k = math.ceil((hit[0] - self._t0) / self._period - 1e-9) - 1
        return None

    def latest(self) -> Frame | None:
        self._wait_stall()
        if self._closed:
            return None
        k_first, _ = self._window()
        k = self._newest_index()
        if k is None or k < k_first:
            return None
        info = self._render(k)
        return Frame(info.stamp, info.render.image)

    def staleness(self) -> float:
        if self._closed:
            return math.inf
        k = self._newest_index()
        if k is None:
            return math.inf
        return max(0.0, self.physics.clock.now() - self.stamp_of(k))

    def close(self) -> None:
        self._closed = True
        self._cache.clear()

    # ------------------------------------------------------------------ fault injection
    def drop_frames(self, duration: float = math.inf, start: float | None = None) -> None:
        """Deliver no frames with stamps in ``[start, start + duration)`` (default from now on)."""
        if not duration > 0.0:
            raise ValueError(f"drop duration must be > 0, got {duration!r}")
        a = self.physics.clock.now() if start is None else float(start)
        self._drops.append((a, a + duration))

    def stall(self, duration: float) -> None:
        """From now for ``duration`` s: no frames, and a read blocks until the stall ends."""
        if not (duration > 0.0 and math.isfinite(duration)):
            raise ValueError(f"stall duration must be a finite number > 0, got {duration!r}")
        self.drop_frames(duration)
        self._resumed.clear()
        self._stall_until = self.physics.clock.now() + duration

    def _wait_stall(self) -> None:
        clock = self.physics.clock
        if not getattr(clock, "realtime", True):
            return
        left = self._stall_until - clock.now()
        if left > 0.0:
            self._resumed.wait(left / getattr(clock, "rate", 1.0))

    def resume(self) -> None:
        """End every drop and stall now (frames from now on are delivered again)."""
        now = self.physics.clock.now()
        self._drops = [(a, min(b, now)) for a, b in self._drops if a < now]
        self._stall_until = -math.inf
        self._resumed.set()
