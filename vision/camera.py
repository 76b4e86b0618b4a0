"""The camera model (pinhole + OpenCV lens distortion) and the camera file.

Pixel convention (OpenCV's): the centre of pixel (col, row) is at the continuous coordinate
(u, v) = (col, row); u grows to the right, v downwards. Points in the camera optical frame are
z forward, x right, y down (REP-103).

The camera file is JSON (what :meth:`CameraModel.save` writes by default)::

    {"format": "picar-slam-camera", "version": 1,
     "image_width": 640, "image_height": 480,
     "camera_matrix": [[fx, 0, cx], [0, fy, cy], [0, 0, 1]],
     "distortion_coefficients": [k1, k2, p1, p2, k3],
     "rms_px": 0.21}                                      # optional, informational

:meth:`CameraModel.load` also reads the YAML/XML that OpenCV's ``cv2.FileStorage`` writes (the
keys ``camera_matrix``, ``distortion_coefficients``, ``image_width``, ``image_height``, as in
OpenCV's calibration sample) and the ROS ``camera_info`` YAML (same keys, matrices given as
``{rows, cols, data}``). Every problem raises :class:`CameraFileError` naming the key.
"""

from __future__ import annotations

import json
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from common.errors import PicarSlamError

log = logging.getLogger(__name__)

FORMAT = "picar-slam-camera"
VERSION = 1
DIST_LENGTHS = (4, 5, 8, 12, 14)
# cv2.undistortPoints runs a fixed 5 iterations by default, which leaves ~0.1 px of error at the
# corners of a strongly distorted image; iterate to convergence instead.
UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-10)
MAX_IMAGE_SIDE = 20000
NEWTON_STEPS = 12
NEWTON_TOL_PX = 1e-3


class CameraFileError(PicarSlamError, ValueError):
    """A camera file (or camera parameters) that cannot be used.

    ``key`` names the offending entry (``None`` when the file as a whole is unreadable).
    """

    def __init__(self, message: str, *, key: str | None = None, path: str | Path | None = None):
        self.key = key
        self.path = None if path is None else str(path)
        where = f"{self.path}: " if self.path else ""
        what = f"key '{key}': " if key else ""
        super().__init__(f"{where}{what}{message}")


def _as_matrix(value: Any, key: str) -> NDArray[np.float64]:
    try:
        K = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise CameraFileError(f"must be a 3x3 matrix of numbers ({exc})", key=key) from None
    if K.size == 9:
        K = K.reshape(3, 3)
    if K.shape != (3, 3):
        raise CameraFileError(f"must be a 3x3 matrix, got shape {K.shape}", key=key)
    if not np.all(np.isfinite(K)):
        raise CameraFileError("contains a non-finite number", key=key)
    fx, fy = K[0, 0], K[1, 1]
    if not (fx > 0 and fy > 0):
        raise CameraFileError(f"focal lengths fx={fx:g}, fy={fy:g} must be positive", key=key)
    if K[1, 0] != 0 or not np.allclose(K[2], [0.0, 0.0, 1.0]):
        raise CameraFileError("must have the form [[fx, s, cx], [0, fy, cy], [0, 0, 1]]", key=key)
    return K


def _as_dist(value: Any, key: str) -> NDArray[np.float64]:
    try:
        d = np.asarray(value, dtype=float).ravel()
    except (TypeError, ValueError) as exc:
        raise CameraFileError(f"must be a list of numbers ({exc})", key=key) from None
    if d.size not in DIST_LENGTHS:
        raise CameraFileError(
            f"must have 4, 5, 8, 12 or 14 coefficients (k1 k2 p1 p2 [k3 ...]), got {d.size}",
            key=key,
        )
    if not np.all(np.isfinite(d)):
        raise CameraFileError("contains a non-finite number", key=key)
    if d.size < 5:
        d = np.concatenate([d, np.zeros(5 - d.size)])
    return d


def _as_size(value: Any, key: str) -> int:
    if isinstance(value, bool):
        raise CameraFileError(f"must be a positive integer, got {value!r}", key=key)
    try:
        f = float(value)
    except (TypeError, ValueError):
        raise CameraFileError(f"must be a positive integer, got {value!r}", key=key) from None
    if not math.isfinite(f) or f != int(f) or not 0 < f <= MAX_IMAGE_SIDE:
        raise CameraFileError(
            f"must be a positive integer up to {MAX_IMAGE_SIDE}, got {value!r}", key=key
        )
    return int(f)


def _readonly(a: NDArray[np.float64]) -> NDArray[np.float64]:
    a = np.array(a, dtype=float)
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class CameraModel:
    """A pinhole camera with OpenCV's distortion model.

    ``K`` is the 3x3 intrinsic matrix, ``dist`` the distortion coefficients
    (k1, k2, p1, p2, k3[, k4, k5, k6[, s1..s4[, tx, ty]]]), ``width`` x ``height`` the image size in
    pixels. The arrays are stored read-only. Construction validates everything and raises
    :class:`CameraFileError` on bad values.
    """

    K: NDArray[np.float64]
    dist: NDArray[np.float64]
    width: int
    height: int
    # Per-camera caches (e.g. the renderer's distortion maps); not part of the value.
    _cache: dict[str, Any] = field(
        default_factory=dict, init=False, repr=False, compare=False, hash=False
    )

    def __post_init__(self) -> None:
        object.__setattr__(self, "K", _readonly(_as_matrix(self.K, "camera_matrix")))
        object.__setattr__(self, "dist", _readonly(_as_dist(self.dist, "distortion_coefficients")))
        object.__setattr__(self, "width", _as_size(self.width, "image_width"))
        object.__setattr__(self, "height", _as_size(self.height, "image_height"))

    # ----------------------------------------------------------------- construction
    @classmethod
    def default(cls) -> CameraModel:
        """640x480, fx = fy = 600, principal point at (320, 240), no distortion."""
        K = np.array([[600.0, 0.0, 320.0], [0.0, 600.0, 240.0], [0.0, 0.0, 1.0]])
        return cls(K=K, dist=np.zeros(5), width=640, height=480)

    @classmethod
    def from_params(
        cls,
        fx: float,
        fy: float,
        cx: float,
        cy: float,
        width: int,
        height: int,
        dist: ArrayLike = (0.0, 0.0, 0.0, 0.0, 0.0),
    ) -> CameraModel:
        K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
        return cls(K=K, dist=np.asarray(dist, dtype=float), width=width, height=height)

    # ----------------------------------------------------------------- properties
    @property
    def fx(self) -> float:
        return float(self.K[0, 0])

    @property
    def fy(self) -> float:
        return float(self.K[1, 1])

    @property
    def cx(self) -> float:
        return float(self.K[0, 2])

    @property
    def cy(self) -> float:
        return float(self.K[1, 2])

    @property
    def size(self) -> tuple[int, int]:
        """``(width, height)``, the order OpenCV wants."""
        return (self.width, self.height)

    @property
    def has_distortion(self) -> bool:
        return bool(np.any(self.dist != 0.0))

    @property
    def key(self) -> tuple[float, ...]:
        """A hashable value identifying the model (for caches keyed by camera)."""
        return (*self.K.ravel().tolist(), *self.dist.tolist(), self.width, self.height)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, CameraModel):
            return NotImplemented
        return self.key == other.key

    def __hash__(self) -> int:
        return hash(self.key)

    def cache(self) -> dict[str, Any]:
        """A dictionary that lives with this camera object, for derived data (render maps)."""
        return self._cache

    # ----------------------------------------------------------------- geometry
    def half_fov(self) -> tuple[float, float]:
        """Half the horizontal and vertical field of view (radians) through the principal
        point, through the lens distortion (the pinhole formula understates a wide lens)."""
        W, H = self.width, self.height
        cx, cy = self.cx, self.cy
        edge = np.array([[0.0, cy], [W - 1.0, cy], [cx, 0.0], [cx, H - 1.0]])
        xy = self.undistort_normalized(edge)
        if not np.all(np.isfinite(xy)):
            # A lens whose model folds inside the image: fall back to the pinhole field of view.
            xy = (edge - [cx, cy]) / [self.fx, self.fy]
        hx = min(abs(math.atan(xy[0, 0])), abs(math.atan(xy[1, 0])))
        hy = min(abs(math.atan(xy[2, 1])), abs(math.atan(xy[3, 1])))
        return hx, hy

    def undistort_pixels(self, px: ArrayLike) -> NDArray[np.float64]:
        """Distorted pixel coordinates (N, 2) -> undistorted pixel coordinates with the same K.

        Iterates to convergence (OpenCV's default of 5 iterations is not enough for a wide lens).
        """
        p = np.asarray(px, dtype=np.float64)
        if p.ndim == 1:
            p = p.reshape(1, 2)
        if p.ndim != 2 or p.shape[1] != 2:
            raise ValueError(f"undistort_pixels wants an (N, 2) array, got shape {p.shape}")
        if p.shape[0] == 0:
            return np.zeros((0, 2))
        if not self.has_distortion:
            return p.copy()
        xy = self.undistort_normalized(p)
        return (
            xy * [self.fx, self.fy]
            + [self.cx, self.cy]
            + np.c_[self.K[0, 1] * xy[:, 1], np.zeros(len(xy))]
        )

    def undistort_normalized(self, px: ArrayLike) -> NDArray[np.float64]:
        """Distorted pixels (N, 2) -> normalized ideal coordinates (x/z, y/z) of their rays.

        OpenCV's fixed-point iteration, then Newton steps on the exact projection, so that it
        converges also near the image corners of a strongly distorted wide lens (where the
        fixed-point iteration alone can diverge). Pixels outside the lens model's monotonic
        region come back as NaN.
        """
        p = np.asarray(px, dtype=np.float64).reshape(-1, 2)
        if p.shape[0] == 0:
            return np.zeros((0, 2))
        if not self.has_distortion:
            y = (p[:, 1] - self.cy) / self.fy
            x = (p[:, 0] - self.cx - self.K[0, 1] * y) / self.fx
            return np.c_[x, y]
        start = np.asarray(
            cv2.undistortPoints(
                p.reshape(-1, 1, 2), self.K, self.dist, criteria=UNDISTORT_CRITERIA
            ),
            np.float64,
        ).reshape(-1, 2)
        # Most pixels: OpenCV's answer already reprojects exactly (and lies where the lens is
        # locally invertible); only the others need Newton steps.
        err = self._residual(start, p)
        done = err < NEWTON_TOL_PX
        if np.all(done):
            return start
        best = np.where(done[:, None], start, np.nan)
        todo = np.nonzero(~done)[0]
        q = p[todo]
        start_b = (q - [self.cx, self.cy]) / [self.fx, self.fy]
        best_err = np.full(len(todo), np.inf)
        sub = np.full((len(todo), 2), np.nan)
        for s0 in (start[todo], start_b):
            xy, e = self._newton(s0, q)
            better = e < best_err
            sub[better] = xy[better]
            best_err[better] = e[better]
        sub[~(best_err < NEWTON_TOL_PX)] = np.nan
        best[todo] = sub
        return best

    def _residual(
        self, xy: NDArray[np.float64], target: NDArray[np.float64]
    ) -> NDArray[np.float64]:
        """Reprojection error (px) of normalized points: inf where a point is not finite or the
        lens folds there (det <= 0)."""
        finite = np.all(np.isfinite(xy), axis=1)
        P = np.c_[np.where(finite[:, None], xy, 0.0), np.ones(len(xy))].reshape(-1, 1, 3)
        uv, J = cv2.projectPoints(P, np.zeros(3), np.zeros(3), self.K, self.dist)
        r = uv.reshape(-1, 2) - target
        err = np.hypot(r[:, 0], r[:, 1])
        Jt = J[:, 3:5].reshape(-1, 2, 2)
        det = Jt[:, 0, 0] * Jt[:, 1, 1] - Jt[:, 0, 1] * Jt[:, 1, 0]
        err[~(det > 0) | ~finite] = np.inf
        err[~np.isfinite(err)] = np.inf
        return err

    def _newton(
        self, xy: NDArray[np.float64], target: NDArray[np.float64]
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        xy = np.where(np.isfinite(xy), xy, 0.0)
        for _ in range(NEWTON_STEPS):
            P = np.c_[xy, np.ones(len(xy))].reshape(-1, 1, 3)
            uv, J = cv2.projectPoints(P, np.zeros(3), np.zeros(3), self.K, self.dist)
            r = uv.reshape(-1, 2) - target
            err = np.hypot(r[:, 0], r[:, 1])
            if np.all(err < NEWTON_TOL_PX * 1e-3):
                break
            # d(uv)/d(tvec x, y) equals d(uv)/d(point x, y) at z = 1 (rvec = tvec = 0).
            Jt = J[:, 3:5].reshape(-1, 2, 2)
            det = Jt[:, 0, 0] * Jt[:, 1, 1] - Jt[:, 0, 1] * Jt[:, 1, 0]
            ok = np.abs(det) > 1e-12
            safe = np.where(ok, det, 1.0)
            dx = (Jt[:, 1, 1] * r[:, 0] - Jt[:, 0, 1] * r[:, 1]) / safe
            dy = (-Jt[:, 1, 0] * r[:, 0] + Jt[:, 0, 0] * r[:, 1]) / safe
            step = np.c_[dx, dy]
            step[~ok] = 0.0
            # A damped step: never jump further than 0.5 in normalized units at once.
            norm = np.hypot(step[:, 0], step[:, 1])
            scale = np.minimum(1.0, 0.5 / np.maximum(norm, 1e-300))
            xy -= step * scale[:, None]
        # Points where the projection is not locally invertible (folded lens) are not solutions.
        return xy, self._residual(xy, target)

    def project(self, points_optical: ArrayLike) -> NDArray[np.float64]:
        """Points (N, 3) in the optical frame -> distorted pixels (N, 2).

        Points at or behind the camera (z <= 0) come back as NaN.
        """
        P = np.asarray(points_optical, dtype=np.float64)
        if P.ndim == 1:
            P = P.reshape(1, 3)
        if P.ndim != 2 or P.shape[1] != 3:
            raise ValueError(f"project wants an (N, 3) array, got shape {P.shape}")
        out = np.full((P.shape[0], 2), np.nan)
        front = P[:, 2] > 0
        if np.any(front):
            uv, _ = cv2.projectPoints(
                P[front].reshape(-1, 1, 3), np.zeros(3), np.zeros(3), self.K, self.dist
            )
            out[front] = uv.reshape(-1, 2)
        return out

    def project_undistorted(self, points_optical: ArrayLike) -> NDArray[np.float64]:
        """Points (N, 3) in the optical frame -> ideal (undistorted) pinhole pixels (N, 2)."""
        P = np.asarray(points_optical, dtype=np.float64).reshape(-1, 3)
        out = np.full((P.shape[0], 2), np.nan)
        front = P[:, 2] > 0
        q = P[front]
        uvw = q @ self.K.T
        out[front] = uvw[:, :2] / uvw[:, 2:3]
        return out

    def scaled(self, width: int, height: int) -> CameraModel:
        """The same lens at another resolution (the same field of view)."""
        sx, sy = width / self.width, height / self.height
        K = self.K.copy()
        K[0] *= sx
        K[1] *= sy
        # Keep pixel-centre convention: the continuous image edge -0.5 maps to -0.5.
        K[0, 2] = (self.cx + 0.5) * sx - 0.5
        K[1, 2] = (self.cy + 0.5) * sy - 0.5
        return CameraModel(K=K, dist=self.dist.copy(), width=width, height=height)

    # ----------------------------------------------------------------- files
    def to_dict(self) -> dict[str, Any]:
        return {
            "format": FORMAT,
            "version": VERSION,
            "image_width": self.width,
            "image_height": self.height,
            "camera_matrix": self.K.tolist(),
            "distortion_coefficients": self.dist.tolist(),
        }

    @classmethod
    def from_dict(cls, data: Any, path: str | Path | None = None) -> CameraModel:
        if not isinstance(data, dict):
            raise CameraFileError("must be a JSON object with camera keys", path=path)
        fmt = data.get("format", FORMAT)
        if fmt != FORMAT:
            raise CameraFileError(f"expected '{FORMAT}', got {fmt!r}", key="format", path=path)
        version = data.get("version", VERSION)
        if version != VERSION:
            raise CameraFileError(
                f"version {version!r} is not supported (this program reads version {VERSION})",
                key="version",
                path=path,
            )
        for key in ("camera_matrix", "distortion_coefficients", "image_width", "image_height"):
            if key not in data:
                raise CameraFileError("is missing", key=key, path=path)
        try:
            return cls(
                K=_matrix_value(data["camera_matrix"], "camera_matrix"),
                dist=_matrix_value(data["distortion_coefficients"], "distortion_coefficients"),
                width=data["image_width"],
                height=data["image_height"],
            )
        except CameraFileError as exc:
            raise CameraFileError(_strip(exc), key=exc.key, path=path) from None

    def save(self, path: str | Path, *, extra: dict[str, Any] | None = None) -> None:
        """Write the camera file: JSON, or OpenCV YAML/XML when the name ends in .yaml/.yml/.xml.

        ``extra`` adds informational entries (for example ``rms_px``) to the file.
        """
        path = Path(path)
        if path.suffix.lower() in (".yaml", ".yml", ".xml"):
            fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
            try:
                fs.write("image_width", self.width)
                fs.write("image_height", self.height)
                fs.write("camera_matrix", self.K)
                fs.write("distortion_coefficients", self.dist.reshape(1, -1))
                for k, v in (extra or {}).items():
                    if isinstance(v, (int, float)):
                        fs.write(k, float(v))
            finally:
                fs.release()
            return
        data = self.to_dict()
        data.update(extra or {})
        path.write_text(json.dumps(data, indent=2) + "\n", encoding="utf-8")

    @classmethod
    def load(cls, path: str | Path) -> CameraModel:
        """Read a camera file (JSON, or OpenCV / ROS YAML). Raises :class:`CameraFileError`."""
        path = Path(path)
        try:
            text = path.read_text(encoding="utf-8")
        except FileNotFoundError:
            raise CameraFileError("no such file (run 'picar-slam calibrate')", path=path) from None
        except (OSError, UnicodeDecodeError) as exc:
            raise CameraFileError(f"cannot read the file ({exc})", path=path) from None
        stripped = text.lstrip()
        if stripped.startswith("{") or path.suffix.lower() == ".json":
            try:
                data = json.loads(text)
            except json.JSONDecodeError as exc:
                raise CameraFileError(f"is not valid JSON ({exc})", path=path) from None
            return cls.from_dict(data, path=path)
        return cls._load_filestorage(path, text)

    @classmethod
    def _load_filestorage(cls, path: Path, text: str) -> CameraModel:
        fs = None
        try:
            # FileStorage needs the YAML directive; ROS camera_info files do not have it.
            if path.suffix.lower() != ".xml" and not text.lstrip().startswith("%YAML"):
                fs = cv2.FileStorage(
                    "%YAML:1.0\n" + text, cv2.FILE_STORAGE_READ | cv2.FILE_STORAGE_MEMORY
                )
            else:
                fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
        except (cv2.error, SystemError) as exc:
            msg = str(exc).strip().splitlines()[-1] if str(exc).strip() else "parse error"
            raise CameraFileError(
                f"is neither JSON nor an OpenCV YAML/XML file ({msg})", path=path
            ) from None
        try:
            return cls._read_filestorage(fs, path)
        except (cv2.error, SystemError) as exc:
            raise CameraFileError(
                f"cannot be read as an OpenCV YAML/XML file ({exc})", path=path
            ) from None
        finally:
            fs.release()

    @classmethod
    def _read_filestorage(cls, fs: cv2.FileStorage, path: Path) -> CameraModel:
        if not fs.isOpened():
            raise CameraFileError("cannot be parsed as OpenCV YAML/XML", path=path)
        data: dict[str, Any] = {}
        for key in ("camera_matrix", "distortion_coefficients"):
            data[key] = _fs_matrix(fs.getNode(key), key, path)
        for key in ("image_width", "image_height"):
            node = fs.getNode(key)
            if node.empty() or node.isNone():
                raise CameraFileError("is missing", key=key, path=path)
            if not node.isInt() and not node.isReal():
                raise CameraFileError("must be a positive integer", key=key, path=path)
            data[key] = node.real()
        return cls.from_dict(data, path=path)


def _strip(exc: CameraFileError) -> str:
    msg = str(exc)
    prefix = f"key '{exc.key}': " if exc.key else ""
    return msg[len(prefix) :] if msg.startswith(prefix) else msg


def _matrix_value(value: Any, key: str) -> Any:
    """Accept a nested list, a flat list, or a ``{rows, cols, data}`` mapping (ROS, OpenCV)."""
    if isinstance(value, dict):
        if "data" not in value:
            raise CameraFileError("a mapping must have 'data' (and 'rows', 'cols')", key=key)
        data = value["data"]
        rows, cols = value.get("rows"), value.get("cols")
        try:
            arr = np.asarray(data, dtype=float)
        except (TypeError, ValueError):
            raise CameraFileError("'data' must be a list of numbers", key=key) from None
        if rows is not None and cols is not None:
            try:
                arr = arr.reshape(int(rows), int(cols))
            except (TypeError, ValueError):
                raise CameraFileError(
                    f"'data' has {arr.size} numbers, not rows x cols = {rows} x {cols}", key=key
                ) from None
        return arr
    return value


def _fs_matrix(node: cv2.FileNode, key: str, path: Path) -> Any:
    if node.empty() or node.isNone():
        raise CameraFileError("is missing", key=key, path=path)
    if node.isMap():
        # Both OpenCV's !!opencv-matrix (rows, cols, dt, data) and ROS's (rows, cols, data).
        data_node = node.getNode("data")
        if data_node.empty() or not data_node.isSeq():
            raise CameraFileError("must be a matrix (with a 'data' list)", key=key, path=path)
        rows = node.getNode("rows")
        cols = node.getNode("cols")
        return {
            "rows": None if rows.empty() else rows.real(),
            "cols": None if cols.empty() else cols.real(),
            "data": [data_node.at(i).real() for i in range(data_node.size())],
        }
    if node.isSeq():
        return [node.at(i).real() for i in range(node.size())]
    raise CameraFileError("must be a matrix", key=key, path=path)
