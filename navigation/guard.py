"""The collision guard: every drive command is checked against the map before it reaches the motors.

Whatever chose the command (circle, route, manual drive), :func:`guard_command` predicts the
car's body over a short horizon of the command held constant - the exact arcs of the car's own
motion model (:class:`slam.motion.BicycleModel`, vectorised in :func:`predict_poses`) - and checks
it against the landmarks' stands, the extra obstacles and the arena walls (a :class:`GuardScene`).
A command whose prediction keeps clear is passed on unchanged (the same object); otherwise the
guard, in this order, slows it a little (steering kept), bends it (nearby steering values, the
side with more room first), slows it more, and finally stops the car, with a reason written for
the person at the dashboard ("slowed: landmark 8's stand 0.20 m ahead").

The margins are the car's, not the planner's: the body disc (``CarBody``: its radius and how far
ahead of the rear axle it is centred) must stay outside each stand, grown by ``k_sigma`` times the
1-sigma uncertainty of the landmark's position relative to the car (:func:`relative_covariances`
from the joint SLAM covariance: early in a map both are uncertain in the map frame but well known
relative to each other); the walls and extra obstacles are fixed in the map frame, so there the
car's own position sigma counts. The planning margin is not added, so a path the follower
drives - its own simulations keep clear of the planner's bigger discs, up to its small
``clearance_allowance`` - is not touched. A car already inside the guarded margin may move as long
as its prediction never goes deeper than where it is: reversing away from a stand is allowed.

:func:`pick_circle` chooses the circle mode's circle: the configured one when its whole lap keeps
clear of the map, else the other side or a tighter one, else a refusal with the reason.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from enum import StrEnum
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from navigation.command import DriveCommand
from navigation.geometry2d import polygon_signed_distance
from navigation.path import NoPathError
from navigation.world import Bounds, major_semi_axes

FloatArray = NDArray[np.float64]

WALL = "the arena wall"
NO_CIRCLE = "no_circle"  # the NoPathError reason of a refused circle
_EPS = 1e-9
SLOW_SCALES = (0.75, 0.5, 0.35, 0.25, 0.18, 0.12, 0.08)  # of the speed, tried in turn


class GuardAction(StrEnum):
    """What the guard did to a command."""

    CLEAR = "clear"  # passed on unchanged
    SLOWED = "slowed"  # speed scaled down, steering kept
    BENT = "bent"  # steering changed (speed kept)
    STOPPED = "stopped"  # speed zero


@dataclass(frozen=True)
class GuardConfig:
    """``horizon_s``: how long a command is held before the car could brake (s: the loop's
    period plus its delays - the next step can change it); then it brakes at ``decel`` (m/s^2)
    to a stop, and that whole prediction must keep clear (so a stop at the next step always
    does); ``samples`` points along it; ``k_sigma`` how many 1-sigma of position uncertainty
    grow the car's body; ``min_speed`` (m/s) the slowest a slowed command may drive (below it the
    guard stops); ``bend_step`` and ``max_bend`` (rad) the steering offsets tried."""

    horizon_s: float = 0.6
    decel: float = 0.6
    samples: int = 24
    k_sigma: float = 2.0
    min_speed: float = 0.04
    bend_step: float = 0.1
    max_bend: float = 0.3

    def __post_init__(self) -> None:
        for name in ("horizon_s", "decel", "min_speed", "bend_step", "max_bend"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0.0):
                raise ValueError(f"guard config: {name} must be a finite number > 0, got {v!r}")
        if not (math.isfinite(self.k_sigma) and self.k_sigma >= 0.0):
            raise ValueError(f"guard config: k_sigma must be finite and >= 0, got {self.k_sigma!r}")
        if not (isinstance(self.samples, int) and self.samples >= 2):
            raise ValueError(f"guard config: samples must be an integer >= 2, got {self.samples!r}")

    def travel(self, speed: float) -> FloatArray:
        """(samples + 1,) signed arc lengths (m) of the prediction at ``speed``: held for
        ``horizon_s``, then braking at ``decel`` to a stop."""
        v = abs(speed)
        total = v * self.horizon_s + v * v / (2.0 * self.decel)
        return math.copysign(1.0, speed) * np.linspace(0.0, total, self.samples + 1)


@dataclass(frozen=True)
class CarBody:
    """The car's body as a disc: ``radius`` (m) centred ``offset`` (m) ahead of the rear axle
    (the pose's point); ``wheelbase`` (m) and ``max_steering`` (rad) for its motion."""

    radius: float
    offset: float
    wheelbase: float
    max_steering: float


@dataclass(frozen=True, eq=False)
class GuardScene:
    """What the body centre must keep clear of: discs (``centers``, ``radii`` already grown by
    the body and the uncertainty, ``labels`` for the reasons), the walls (``box``: the region the
    body centre may occupy) and polygons (raw outlines; the body centre keeps ``polygon_margin``
    from them)."""

    centers: FloatArray
    radii: FloatArray
    labels: tuple[str, ...]
    box: Bounds
    polygons: tuple[FloatArray, ...] = ()
    polygon_margin: float = 0.0


@dataclass(frozen=True)
class GuardVerdict:
    """The command to drive, what the guard did, why (None when clear) and the predicted
    smallest clearance of the command driven (m; inf when standing still)."""

    command: DriveCommand
    action: GuardAction
    reason: str | None = None
    clearance_m: float = math.inf

    def summary(self) -> dict[str, object]:
        """JSON-ready, for the published health."""
        c = self.clearance_m
        return {
            "action": self.action.value,
            "reason": self.reason,
            "clearance_m": None if not math.isfinite(c) else round(c, 4),
            "speed": self.command.speed,
            "steering": self.command.steering,
        }


def position_sigma(pose_cov: ArrayLike | None) -> float:
    """1-sigma major semi-axis (m) of a pose covariance's position block (0 when None)."""
    if pose_cov is None:
        return 0.0
    c = np.asarray(pose_cov, dtype=float)
    return float(major_semi_axes(c[:2, :2])[0])


def relative_covariances(cov: ArrayLike) -> FloatArray:
    """(N, 2, 2) covariance of each landmark's position relative to the car's, from the joint
    SLAM covariance (state ``x, y, theta, l1x, l1y, ...``): ``P_ll + P_pp - P_pl - P_lp``."""
    P = np.asarray(cov, dtype=float)
    n = (P.shape[0] - 3) // 2
    if P.shape != (3 + 2 * n, 3 + 2 * n):
        raise ValueError(f"a SLAM covariance is (3 + 2N) square, got shape {P.shape}")
    k = np.arange(n)
    blocks = P[3:, 3:].reshape(n, 2, n, 2)[k, :, k, :]  # (n, 2, 2) diagonal blocks
    cross = P[:2, 3:].reshape(2, n, 2).transpose(1, 0, 2)  # (n, 2, 2): [k, a, b] = P[a, l_k b]
    rel: FloatArray = blocks + P[None, :2, :2] - cross - np.transpose(cross, (0, 2, 1))
    return rel


def make_scene(
    body: CarBody,
    bounds: Bounds,
    stand_radius: float,
    centers: ArrayLike,
    relative_covs: ArrayLike,
    ids: Sequence[int] = (),
    pose_cov: ArrayLike | None = None,
    polygons: Sequence[ArrayLike] = (),
    k_sigma: float = 2.0,
) -> GuardScene:
    """The scene for a map: landmark means (N, 2), their covariances relative to the car
    (N, 2, 2; :func:`relative_covariances`) and ids, and the car's pose covariance (for the walls
    and polygons). The arena ``bounds`` are the real walls (not moved in)."""
    C = np.asarray(centers, dtype=float).reshape(-1, 2)
    s_rel = major_semi_axes(relative_covs) if C.shape[0] else np.zeros(0)
    radii = stand_radius + body.radius + k_sigma * s_rel
    if len(ids) == C.shape[0]:
        labels = tuple(f"landmark {i}'s stand" for i in ids)
    else:
        labels = tuple(f"the stand at ({x:.2f}, {y:.2f})" for x, y in C)
    grow = body.radius + k_sigma * position_sigma(pose_cov)
    xmin, ymin, xmax, ymax = bounds
    return GuardScene(
        C,
        np.asarray(radii, dtype=float).reshape(-1),
        labels,
        (xmin + grow, ymin + grow, xmax - grow, ymax - grow),
        tuple(np.asarray(p, dtype=float).reshape(-1, 2) for p in polygons),
        grow,
    )


def predict_arcs(
    pose: ArrayLike, lengths: ArrayLike, steering: ArrayLike, wheelbase: float
) -> FloatArray:
    """(K, T, 3) poses after driving each signed arc length of ``lengths`` (K, T) at the
    steering of its row (K,) from ``pose``: the exact arcs of ``BicycleModel.move`` (chord form),
    vectorised; theta is not wrapped."""
    x, y, th = (float(v) for v in np.asarray(pose, dtype=float)[:3])
    s = np.asarray(lengths, dtype=float)
    d = s * np.tan(np.asarray(steering, dtype=float).reshape(-1, 1)) / wheelbase  # heading change
    chord = s * np.sinc(d / (2.0 * math.pi))  # s * sin(d/2) / (d/2)
    phi = th + 0.5 * d
    return np.stack([x + chord * np.cos(phi), y + chord * np.sin(phi), th + d], axis=-1)


def predict_poses(
    pose: ArrayLike, commands: ArrayLike, times: ArrayLike, wheelbase: float
) -> FloatArray:
    """(K, T, 3) poses after holding each (speed, steering) row of ``commands`` (K, 2) for each
    of ``times`` (T,) from ``pose`` (:func:`predict_arcs`)."""
    u = np.asarray(commands, dtype=float).reshape(-1, 2)
    return predict_arcs(
        pose, u[:, 0:1] * np.asarray(times, dtype=float)[None, :], u[:, 1], wheelbase
    )


def body_centres(poses: FloatArray, offset: float) -> FloatArray:
    """(..., 2) centres of the body disc ``offset`` ahead of the rear axle of (..., 3) poses."""
    return poses[..., :2] + offset * np.stack([np.cos(poses[..., 2]), np.sin(poses[..., 2])], -1)


def scene_clearance(scene: GuardScene, points: ArrayLike) -> tuple[FloatArray, NDArray[np.intp]]:
    """(M,) signed clearance of body centres (M, 2) and (M,) which obstacle is nearest: disc
    index, ``-1`` the wall, ``-2 - k`` polygon ``k``."""
    p = np.asarray(points, dtype=float).reshape(-1, 2)
    xmin, ymin, xmax, ymax = scene.box
    best = np.minimum(
        np.minimum(p[:, 0] - xmin, xmax - p[:, 0]), np.minimum(p[:, 1] - ymin, ymax - p[:, 1])
    )
    which = np.full(p.shape[0], -1, dtype=np.intp)
    if scene.radii.size:
        d = p[:, None, :] - scene.centers[None, :, :]
        c = np.hypot(d[..., 0], d[..., 1]) - scene.radii[None, :]
        k = np.argmin(c, axis=1)
        ck = c[np.arange(p.shape[0]), k]
        closer = ck < best
        best = np.where(closer, ck, best)
        which = np.where(closer, k, which)
    for j, poly in enumerate(scene.polygons):
        c = polygon_signed_distance(p, poly) - scene.polygon_margin
        closer = c < best
        best = np.where(closer, c, best)
        which = np.where(closer, -2 - j, which)
    return best, which


def label(scene: GuardScene, which: int) -> str:
    if which == -1:
        return WALL
    if which >= 0:
        return scene.labels[which]
    return f"obstacle {-2 - which + 1}"


class Candidate(NamedTuple):
    """A command the guard may drive instead: what it is, and its rank (bends of the same size
    share one; the roomier of them wins)."""

    action: GuardAction
    speed: float
    steering: float
    rank: int


def candidates(command: DriveCommand, body: CarBody, config: GuardConfig) -> list[Candidate]:
    """The commands the guard tries, the command itself first: slowed a little, bent (both
    sides, growing), slowed more (down to ``min_speed``)."""
    v, g = command.speed, command.steering
    slow = [s for s in SLOW_SCALES if abs(v) * s >= config.min_speed]
    if abs(v) > config.min_speed and (not slow or abs(v) * slow[-1] > config.min_speed):
        slow.append(config.min_speed / abs(v))
    rows = [Candidate(GuardAction.CLEAR, v, g, 0)]
    rows += [Candidate(GuardAction.SLOWED, v * s, g, len(rows) + i) for i, s in enumerate(slow[:2])]
    lim = body.max_steering
    seen = {g}
    for k in range(1, max(1, round(config.max_bend / config.bend_step)) + 1):
        rank = len(rows)
        for sign in (1.0, -1.0):
            b = min(max(g + sign * k * config.bend_step, -lim), lim)
            if b not in seen:
                seen.add(b)
                rows.append(Candidate(GuardAction.BENT, v, b, rank))
    rank = len(rows)
    rows += [Candidate(GuardAction.SLOWED, v * s, g, rank + i) for i, s in enumerate(slow[2:])]
    return rows


def guard_command(
    pose: ArrayLike,
    command: DriveCommand,
    scene: GuardScene,
    body: CarBody,
    config: GuardConfig,
) -> GuardVerdict:
    """Check ``command`` from ``pose`` (see the module doc): the command itself when its
    prediction keeps clear, else a slowed, bent or stopping command with the reason."""
    if command.speed == 0.0:
        return GuardVerdict(command, GuardAction.CLEAR)
    mine = _prediction(pose, [(command.speed, command.steering)], config, scene, body)[0][0]
    if np.all(mine >= min(0.0, float(mine[0])) - _EPS):
        return GuardVerdict(command, GuardAction.CLEAR, None, float(mine.min()))
    rows = candidates(command, body, config)
    clear, which = _prediction(pose, [(r.speed, r.steering) for r in rows], config, scene, body)
    floor = min(0.0, float(clear[0, 0])) - _EPS  # inside the margin: no deeper than now
    worst = clear.min(axis=1)
    ok = np.all(clear >= floor, axis=1)
    first = int(np.argmax(clear[0] < floor))  # the first sample of the command that is too close
    what = label(scene, int(which[0, first]))
    ahead = "ahead" if command.speed > 0.0 else "behind"
    where = f"{what} {abs(config.travel(command.speed)[first]):.2f} m {ahead}"
    choice = _best(rows, ok, worst)
    if choice is None:
        back = "backwards" if command.speed > 0.0 else "forwards"
        reason = f"stopped: {where}; drive {back} or choose a goal"
        return GuardVerdict(DriveCommand.stop(command.steering), GuardAction.STOPPED, reason, 0.0)
    action, v, g, _ = rows[choice]
    reason = f"slowed: {where}" if action is GuardAction.SLOWED else f"steered away from {where}"
    return GuardVerdict(DriveCommand(float(v), float(g)), action, reason, float(worst[choice]))


def _prediction(
    pose: ArrayLike,
    commands: Sequence[tuple[float, float]],
    config: GuardConfig,
    scene: GuardScene,
    body: CarBody,
) -> tuple[FloatArray, NDArray[np.intp]]:
    """(K, T) clearance of the body and the nearest obstacle along each command's prediction."""
    lengths = np.array([config.travel(v) for v, _ in commands])
    poses = predict_arcs(pose, lengths, [g for _, g in commands], body.wheelbase)
    clear, which = scene_clearance(scene, body_centres(poses, body.offset).reshape(-1, 2))
    return clear.reshape(lengths.shape), which.reshape(lengths.shape)


def _best(rows: list[Candidate], ok: NDArray[np.bool_], worst: FloatArray) -> int | None:
    """The acceptable candidate of the best rank; of equal ranks (two bends), the roomier."""
    good = [i for i in range(len(rows)) if ok[i]]
    if not good:
        return None
    top = min(rows[i].rank for i in good)
    return max((i for i in good if rows[i].rank == top), key=lambda i: worst[i])


def lap_clearance(
    pose: ArrayLike, command: DriveCommand, scene: GuardScene, body: CarBody, samples: int = 180
) -> tuple[float, int]:
    """Smallest clearance (m) of the body over one full lap of a constant circle command from
    ``pose``, and which obstacle it is nearest there (see :func:`scene_clearance`)."""
    kappa = math.tan(abs(command.steering)) / body.wheelbase
    if kappa <= 0.0 or command.speed == 0.0:
        raise ValueError(f"a circle needs speed and steering, got {command!r}")
    t_lap = 2.0 * math.pi / (kappa * abs(command.speed))
    times = np.linspace(0.0, t_lap, samples + 1)
    poses = predict_poses(pose, [[command.speed, command.steering]], times, body.wheelbase)
    c, which = scene_clearance(scene, body_centres(poses[0], body.offset))
    k = int(np.argmin(c))
    return float(c[k]), int(which[k])


def circle_candidates(
    preferred: DriveCommand, max_steering: float, n: int = 4
) -> list[DriveCommand]:
    """The configured circle, the same on the other side, then tighter ones up to full lock."""
    g = min(abs(preferred.steering), max_steering)
    side = 1.0 if preferred.steering >= 0.0 else -1.0
    out = []
    for mag in np.linspace(g, max_steering, n + 1) if g < max_steering else [g]:
        out += [DriveCommand(preferred.speed, float(s * mag)) for s in (side, -side)]
    return out


def pick_circle(
    pose: ArrayLike,
    preferred: DriveCommand,
    scene: GuardScene,
    body: CarBody,
    margin: float,
) -> DriveCommand:
    """The circle to drive from ``pose``: the first candidate (:func:`circle_candidates`) whose
    whole lap keeps ``margin`` (m) clear of the guarded obstacles, else the roomiest that keeps
    clear at all; NoPathError (reason :data:`NO_CIRCLE`, with what to do) when none does."""
    cands = circle_candidates(preferred, body.max_steering)
    laps = [lap_clearance(pose, c, scene, body) for c in cands]
    for c, (gap, _) in zip(cands, laps, strict=True):
        if gap >= margin:
            return c
    k = int(np.argmax([gap for gap, _ in laps]))
    if laps[k][0] >= 0.0:
        return cands[k]
    gap, which = laps[k]
    radius = body.wheelbase / math.tan(abs(cands[k].steering))
    raise NoPathError(
        NO_CIRCLE,
        f"no circle from here keeps clear: even the roomiest (radius {radius:.2f} m) would come "
        f"{-gap:.2f} m too close to {label(scene, which)}; drive the car into open space (a goal "
        "near the middle of the arena) and start the circle there",
    )
