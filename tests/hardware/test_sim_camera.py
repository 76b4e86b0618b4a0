"""The simulated camera: frame timing, laziness, the ring buffer, drops, pan/tilt, geometry."""

from __future__ import annotations

import dataclasses
import math

import cv2
import numpy as np
import pytest

from hardware.interfaces import Camera, CameraMount
from hardware.sim.car import make_sim_car
from hardware.sim.config import SimConfig
from hardware.sim.world import World, WorldLandmark, default_world
from slam.observe import observe


def _car(config: SimConfig | None = None, world: World | None = None, seed: int = 0):
    return make_sim_car(world or default_world(), config, realtime=False, seed=seed)


def test_interfaces() -> None:
    car = _car()
    assert isinstance(car.camera, Camera) and isinstance(car.mount, CameraMount)
    assert car.simulated and car.truth is not None


def test_frames_since_gives_the_frames_in_the_half_open_interval_at_fps() -> None:
    cfg = SimConfig(camera_fps=40.0)
    car = _car(cfg)
    car.clock.advance(0.5)
    frames = car.camera.frames_since(0.0)
    stamps = np.array([f.stamp for f in frames])
    assert len(frames) == 20
    assert np.allclose(stamps, 0.025 * np.arange(1, 21), atol=1e-12)
    # all but the newest grey (the sensor reads grey), the newest in colour (it is shown)
    assert all(f.image.shape == (480, 640) and f.image.dtype == np.uint8 for f in frames[:-1])
    assert frames[-1].image.shape == (480, 640, 3) and frames[-1].image.dtype == np.uint8
    later = car.camera.frames_since(0.2)
    assert [f.stamp for f in later] == pytest.approx(list(stamps[8:]))
    assert all(f.stamp > 0.2 for f in later)
    assert car.camera.frames_since(0.5) == []
    # t exactly on a frame stamp excludes that frame; between stamps, the next one is first
    assert car.camera.frames_since(0.475)[0].stamp == pytest.approx(0.5)
    assert car.camera.frames_since(0.4749)[0].stamp == pytest.approx(0.475)
    assert car.camera.rendered == 20  # asked twice, rendered once


def test_frames_are_rendered_only_when_asked_and_the_buffer_is_bounded() -> None:
    cfg = SimConfig(camera_fps=40.0, camera_buffer=30)
    car = _car(cfg)
    car.clock.advance(100.0)
    assert car.camera.rendered == 0
    frames = car.camera.frames_since(0.0)
    assert len(frames) == 30  # the ring buffer holds the newest 30
    assert frames[-1].stamp == pytest.approx(100.0)
    assert frames[0].stamp == pytest.approx(100.0 - 29 * 0.025)
    assert car.camera.rendered == 30
    latest = car.camera.latest()
    assert latest is not None and latest.stamp == pytest.approx(100.0)
    assert car.camera.rendered == 30


def test_fast_loop_renders_exactly_the_frames_it_asks_for() -> None:
    car = _car(SimConfig(camera_fps=40.0))
    t_prev = 0.0
    for _ in range(6):
        car.clock.advance(0.5)
        assert len(car.camera.frames_since(t_prev)) == 20
        t_prev = car.clock.now()
    assert car.camera.rendered == 120


def test_same_seed_same_frames_different_seed_different_noise() -> None:
    a, b, c = _car(seed=3), _car(seed=3), _car(seed=4)
    for car in (a, b, c):
        car.clock.advance(0.1)
    fa, fb, fc = (car.camera.frames_since(0.05)[0].image for car in (a, b, c))
    assert np.array_equal(fa, fb)
    assert not np.array_equal(fa, fc)


def test_drop_and_resume_and_staleness() -> None:
    car = _car(SimConfig(camera_fps=40.0))
    assert car.camera.staleness() == math.inf  # no frame yet at t = 0
    car.clock.advance(1.0)
    assert car.camera.staleness() == pytest.approx(0.0, abs=1e-9)
    car.camera.drop_frames()  # the USB stream dies at t = 1.0
    car.clock.advance(2.0)
    assert car.camera.frames_since(1.0) == []
    assert car.camera.staleness() == pytest.approx(2.025)  # last frame at 0.975
    latest = car.camera.latest()
    assert latest is None  # 0.975 has left the 40-frame buffer
    car.camera.resume()
    car.clock.advance(0.1)
    frames = car.camera.frames_since(1.0)
    assert [f.stamp for f in frames] == pytest.approx([3.0 + 0.025 * k for k in range(5)])
    assert car.camera.staleness() == pytest.approx(0.0, abs=1e-9)
    # a timed drop window
    car.camera.drop_frames(0.2, start=3.5)
    car.clock.advance(0.6)
    stamps = [f.stamp for f in car.camera.frames_since(3.1)]
    assert not any(3.5 - 1e-9 <= s < 3.7 - 1e-9 for s in stamps)
    assert len(stamps) == 24 - 8


def test_closed_camera_gives_nothing() -> None:
    car = _car()
    car.clock.advance(0.5)
    car.close()
    assert car.camera.frames_since(0.0) == [] and car.camera.latest() is None
    assert car.camera.staleness() == math.inf


def test_mount_clamps_and_frames_use_the_pan_of_their_time() -> None:
    cfg = SimConfig()
    car = _car(cfg)
    car.mount.set_pan_tilt(3.0, -3.0)
    assert (car.mount.pan, car.mount.tilt) == (cfg.pan_limit, cfg.tilt_min)
    car.mount.set_pan_tilt(0.0, 0.0)
    car.clock.advance(0.25)
    car.mount.set_pan_tilt(0.4, 0.1)
    car.clock.advance(0.25)
    infos = car.camera.frame_infos_since(0.0)  # rendered now, after both settings
    assert all((i.pan, i.tilt) == (0.0, 0.0) for i in infos if i.stamp < 0.25)
    assert all((i.pan, i.tilt) == (0.4, 0.1) for i in infos if i.stamp >= 0.25)
    with pytest.raises(ValueError, match="finite"):
        car.mount.set_pan_tilt(float("nan"), 0.0)


def test_frames_are_rendered_from_the_true_pose_at_their_own_time() -> None:
    car = _car(SimConfig().noiseless())
    car.drive.apply(0.25, 0.3)
    car.clock.advance(2.0)
    infos = car.camera.frame_infos_since(1.0)
    for info in infos[::7]:
        assert np.allclose(info.pose, car.truth.pose_at(info.stamp), atol=1e-12)
    # the poses really move along the path between frames
    steps = np.linalg.norm(np.diff([i.pose[:2] for i in infos], axis=0), axis=1)
    assert np.allclose(steps, 0.25 * 0.025, rtol=1e-3)


def _single_tag_world(r: float, bearing: float, offset: tuple[float, float]) -> World:
    lx = offset[0] + r * math.cos(bearing)
    ly = offset[1] + r * math.sin(bearing)
    lm = WorldLandmark(3, lx, ly, math.atan2(-ly, -lx) + 0.2, 0.2, 0.22)
    return World(bounds=(-1.0, -3.0, 4.0, 3.0), landmarks=[lm], start=(0.0, 0.0, 0.0))


@pytest.mark.parametrize(
    ("pan", "tilt", "bearing"), [(0.0, 0.0, 0.0), (0.3, 0.0, 0.4), (-0.2, 0.15, -0.35)]
)
def test_exact_corners_give_the_true_range_and_bearing(
    pan: float, tilt: float, bearing: float
) -> None:
    """The renderer's exact corners through PnP and the mounting give the truth to 1e-9:
    the simulated camera's pose (map <- base_link <- optical) is composed right."""
    cfg = SimConfig().ideal()
    _, t_bo = cfg.mounting.transform(pan, tilt)
    world = _single_tag_world(1.0, bearing, (t_bo[0], t_bo[1]))
    car = _car(cfg, world)
    car.mount.set_pan_tilt(pan, tilt)
    car.clock.advance(0.1)
    info = car.camera.frame_infos_since(0.0)[-1]
    assert info.render.visible == (3,)
    h = 0.1
    obj = np.array([[-h, h, 0], [h, h, 0], [h, -h, 0], [-h, -h, 0]], dtype=np.float64)
    ok, _, tvec = cv2.solvePnP(
        obj, info.render.corners[3], car.camera.model.K, None, flags=cv2.SOLVEPNP_IPPE_SQUARE
    )
    assert ok
    R_bo, t_bo = cfg.mounting.transform(pan, tilt)
    p = R_bo @ tvec.reshape(3) + t_bo
    rng = math.hypot(p[0] - t_bo[0], p[1] - t_bo[1])
    brg = math.atan2(p[1] - t_bo[1], p[0] - t_bo[0])
    lm = world.landmarks[0]
    z, _, _ = observe(car.truth.pose_at(info.stamp), lm.xy, (t_bo[0], t_bo[1]))
    assert rng == pytest.approx(z[0], abs=1e-9)
    assert brg == pytest.approx(z[1], abs=1e-9)
    assert p[2] == pytest.approx(lm.height, abs=1e-9)


def test_render_frames_off_gives_cheap_blank_frames() -> None:
    car = _car(dataclasses.replace(SimConfig(), render_frames=False))
    car.clock.advance(0.5)
    frames = car.camera.frames_since(0.0)
    assert len(frames) == 20 and car.camera.rendered == 0
    assert frames[0].image.shape == (480, 640) and int(frames[0].image.max()) == 128
    assert frames[-1].image.shape == (480, 640, 3) and int(frames[-1].image.min()) == 128


def test_recipes_render_the_same_frames_here_and_in_another_process() -> None:
    """``recipes_since`` renders nothing and names the frames ``frames_since`` gives; the camera's
    renderer turns them into the same images, in this process and in a spawned one (the
    service's perception process), from a pickled copy."""
    import multiprocessing
    import pickle
    from concurrent.futures import ProcessPoolExecutor

    from hardware.sim.camera import RecipeFrame, grey_but_newest

    car = _car(seed=5)
    car.mount.set_pan_tilt(0.3, 0.05)
    car.drive.apply(0.2, 0.1)
    car.clock.advance(0.3)
    car.mount.set_pan_tilt(-0.2, 0.0)  # pan changes mid-step: each frame has its own
    car.clock.advance(0.2)
    recipes = car.camera.recipes_since(0.0)
    assert car.camera.rendered == 0
    frames = car.camera.frames_since(0.0)
    assert [r.stamp for r in recipes] == [f.stamp for f in frames]
    assert {r.pan for r in recipes} == {0.3, -0.2}
    renderer = pickle.loads(pickle.dumps(car.camera.renderer))
    greys = grey_but_newest(len(recipes))
    lazy = [RecipeFrame(r, renderer, g) for r, g in zip(recipes, greys, strict=True)]
    assert not any(f.rendered for f in lazy)
    assert all(np.array_equal(a.image, f.image) for a, f in zip(lazy, frames, strict=True))
    picked = [recipes[i] for i in (0, 9, 19)]
    with ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn")) as pool:
        there = list(pool.map(car.camera.renderer.render, picked, [True, True, False]))
    for r, render in zip(picked, there, strict=True):
        here = frames[r.index - recipes[0].index]
        assert np.array_equal(render.image, here.image) and render.image.any()


def test_a_frame_is_grey_or_colour_by_its_place_in_the_batch_and_cached_as_each() -> None:
    """Frame 20 is the newest of one batch (colour) and an older one of the next (grey): each
    is the renderer's image of its kind, and each kind is rendered once."""
    car = _car(seed=2)
    car.drive.apply(0.2, 0.1)
    car.clock.advance(0.5)
    first = car.camera.frames_since(0.0)
    car.clock.advance(0.025)
    second = car.camera.frames_since(0.0)
    assert first[-1].stamp == second[-2].stamp == pytest.approx(0.5)
    assert car.camera.rendered == 20 + 2  # frame 20 in grey, frame 21 in colour
    recipe = car.camera.recipe(20)
    colour = car.camera.renderer.render(recipe).image
    grey = car.camera.renderer.render(recipe, grey=True).image
    assert np.array_equal(first[-1].image, colour) and np.array_equal(second[-2].image, grey)
    assert grey.shape == colour.shape[:2] and second[-1].image.ndim == 3
    assert np.array_equal(first[0].image, second[0].image)  # the same grey frame, cached
    latest = car.camera.latest()
    assert latest is not None and latest.image is second[-1].image  # colour, cached
    # the grey frame is the colour one's grey, up to the noise (0.668 x 3 grey levels)
    d = grey.astype(float) - cv2.cvtColor(colour, cv2.COLOR_BGR2GRAY)
    assert abs(float(d.mean())) < 0.1 and float(d.std()) < 3.5


def test_a_grey_recipe_frame_gives_its_colour_image_on_request() -> None:
    from hardware.sim.camera import RecipeFrame

    car = _car(seed=4)
    car.clock.advance(0.1)
    recipe = car.camera.recipes_since(0.0)[-1]
    frame = RecipeFrame(recipe, car.camera.renderer, grey=True)
    assert frame.image.ndim == 2 and frame.rendered
    assert np.array_equal(frame.colour_image(), car.camera.renderer.render(recipe).image)
    colour = RecipeFrame(recipe, car.camera.renderer)
    assert colour.colour_image() is colour.image
