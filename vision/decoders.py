"""QR decoders behind one interface: ``decode(gray) -> list[RawDetection]``.

Three back ends (``../shared/docs/FACTS.md`` section 2 has their measured read rates):

- ``"zxing"`` (the default): zxing-cpp. Fast, the best read rate. Its corners follow the symbol
  (``position.top_left`` ... ``bottom_left``) but are integer pixels (about 1 px error), so the
  sensor refines them (``vision.refine``).
- ``"pyzbar"``: zbar through pyzbar. Needs the system library ``libzbar0``. The trap:
  ``Decoded.polygon`` is a convex hull that loses which corner is which; this module reads zbar's
  raw location points through pyzbar's ctypes layer instead. zbar gives them in the order
  TL, BL, BR, TR of the symbol; they are reordered to TL, TR, BR, BL here.
- ``"opencv"``: ``cv2.QRCodeDetectorAruco`` (better read rate than ``cv2.QRCodeDetector`` per
  FACTS.md), the fallback that needs no extra library. Float corners in TL, TR, BR, BL order.

Every decoder returns corners as a float ``(4, 2)`` array of (distorted) image pixels in the
order TL, TR, BR, BL *of the symbol* (as it is read, whatever its rotation in the image).
Pixel coordinates follow OpenCV: the centre of the top-left pixel is (0, 0).

``make_decoder(name)`` picks one by name; when the library is missing it logs a warning and
returns the OpenCV fallback.
"""

from __future__ import annotations

import ctypes
import logging
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import cv2
import numpy as np
from numpy.typing import NDArray

from common.errors import PicarSlamError
from slam.landmark_ids import TagFamily

log = logging.getLogger(__name__)

DECODER_NAMES = ("zxing", "pyzbar", "opencv")
DEFAULT_DECODER = "zxing"


Room = Callable[[], bool]
"""Whether optional work still fits the step's budget (``vision.budget.StepBudget.has_room``)."""


def _always() -> bool:
    return True


class DecoderError(PicarSlamError, ValueError):
    """A decoder was asked for by a name it does not know, or given an unusable image."""


@dataclass(frozen=True)
class RawDetection:
    """One decoded symbol: its text and its four outer corners (TL, TR, BR, BL), pixels.

    ``family`` is the tag family's name (``"qr"`` for everything this module decodes; the
    square markers of ``vision.markers`` set it and their ``tag_id``)."""

    text: str
    corners: NDArray[np.float64]
    decoder: str = ""
    modules: int | None = None  # the symbol's side in modules (cells), when the decoder says
    family: str = TagFamily.QR.value
    tag_id: int | None = None


class Decoder(Protocol):
    """Anything that turns a grayscale uint8 image into decoded QR symbols."""

    name: str

    def decode(self, gray: NDArray[np.uint8], room: Room = ...) -> list[RawDetection]:
        """The symbols in ``gray``; ``room()`` says whether further passes may run (a
        decoder with one pass runs it and need not ask)."""
        ...


def as_gray(image: NDArray[Any]) -> NDArray[np.uint8]:
    """A contiguous 2D uint8 view of ``image`` (BGR is converted); DecoderError if unusable."""
    img = np.asarray(image)
    if img.dtype != np.uint8:
        raise DecoderError(f"image must be uint8, got {img.dtype}")
    if img.ndim == 3 and img.shape[2] == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    elif img.ndim == 3 and img.shape[2] == 1:
        img = img[:, :, 0]
    elif img.ndim != 2:
        raise DecoderError(f"image must be HxW or HxWx3, got shape {img.shape}")
    if img.shape[0] < 21 or img.shape[1] < 21:
        raise DecoderError(f"image of shape {img.shape} is too small to hold a QR code")
    return np.ascontiguousarray(img)


def _valid_corners(c: NDArray[np.float64]) -> bool:
    return c.shape == (4, 2) and bool(np.all(np.isfinite(c)))


# ----------------------------------------------------------------------------- zxing-cpp

ZXING_DEFAULT_PASS = "Default"  # a pass with zxing-cpp's own default options
ZXING_PASSES = (ZXING_DEFAULT_PASS, "FixedThreshold")


@dataclass(frozen=True)
class _Pass:
    """One ``read_barcodes`` call's options."""

    binarizer: Any
    try_rotate: bool
    try_downscale: bool
    try_invert: bool


class ZxingDecoder:
    """zxing-cpp (``import zxingcpp``): QR codes only, integer corners in symbol order.

    Small, far codes (under about 2 px per module) are where reading fails, and two things
    measured on the renders help there, at little cost:

    - ``binarizers``: a pass per entry, results merged. The first, :data:`ZXING_DEFAULT_PASS`
      (``"Default"``), is ``zxingcpp.read_barcodes`` with zxing-cpp's own default options
      (``LocalAverage`` binarizer, ``try_downscale``, ``try_invert``, ``try_rotate``; QR codes
      only, plain text): so the cascade reads at least everything plain ``read_barcodes`` reads
      on any image (on renders of codes on screens, ``vision.looks``, the downscaled search
      reads codes under moire the others miss, and the inverted one reads dark-mode codes; it
      costs about 0.5..0.8 ms more a 640 x 480 frame than a ``FixedThreshold`` first pass). Then
      ``FixedThreshold`` (a global threshold, with this decoder's ``try_*`` options) reads more
      of the small, blurred codes and is cheap. A later pass runs only when the earlier ones
      read nothing or located a code they could not read, unless ``all_passes`` (which costs a
      full pass per frame, to catch a second code that the first pass did not even locate).
    - ``roi_retry``: zxing reports codes it located but could not decode (``return_errors``); the
      region around each is upscaled by ``roi_scale`` (bicubic) and decoded again, with each
      binarizer in turn; if that fails too (and ``rectify``), the located quad is warped to a
      frontal square, which undoes the perspective of a strongly turned code. Corners found in
      the region are mapped back to the frame.

    ``max_retries`` caps the region retries per frame. ``try_downscale`` / ``try_rotate`` /
    ``try_invert`` are zxing's own options.

    ``decode(gray, room)``: ``room`` (a step budget's ``has_room``) is asked before every pass
    after the first and before every region retry (and each pass of one): a pass that has
    started finishes, no new one starts once the budget is spent. The first pass always runs.
    """

    name = "zxing"

    def __init__(
        self,
        binarizers: tuple[str, ...] | list[str] = ZXING_PASSES,
        roi_retry: bool = True,
        roi_scale: float = 2.0,
        roi_margin: float = 0.4,
        try_downscale: bool = False,
        try_rotate: bool = True,
        try_invert: bool = False,
        all_passes: bool = False,
        rectify: bool = True,
        max_retries: int = 8,
    ) -> None:
        import zxingcpp  # noqa: PLC0415 - optional back end

        self._zx = zxingcpp
        if isinstance(binarizers, str):
            binarizers = (binarizers,)
        if not binarizers:
            raise DecoderError("zxing needs at least one binarizer")
        self._passes: list[_Pass] = []
        for b in binarizers:
            if b == ZXING_DEFAULT_PASS:  # zxing-cpp's read_barcodes defaults
                self._passes.append(_Pass(zxingcpp.Binarizer.LocalAverage, True, True, True))
                continue
            try:
                binarizer = getattr(zxingcpp.Binarizer, b)
            except AttributeError as exc:
                raise DecoderError(
                    f"unknown zxing binarizer {b!r}; use {ZXING_DEFAULT_PASS!r} or one of "
                    f"{sorted(zxingcpp.Binarizer.__members__)}"
                ) from exc
            self._passes.append(_Pass(binarizer, try_rotate, try_downscale, try_invert))
        if not roi_scale >= 1.0:
            raise DecoderError(f"roi_scale must be >= 1, got {roi_scale}")
        self._formats = zxingcpp.BarcodeFormat.QRCode
        self._roi_retry = roi_retry
        self._roi_scale = float(roi_scale)
        self._roi_margin = float(roi_margin)
        self._all_passes = all_passes
        self._rectify = rectify
        self._max_retries = int(max_retries)

    def _read(self, img: NDArray[np.uint8], p: _Pass, errors: bool) -> list[Any]:
        return self._zx.read_barcodes(
            img,
            # a BarcodeFormats set made per call: zxing-cpp takes one format as well, but its
            # stubs want the set, and a set kept on the decoder leaks at exit (nanobind warns)
            formats=self._zx.BarcodeFormats(self._formats),
            try_rotate=p.try_rotate,
            try_downscale=p.try_downscale,
            try_invert=p.try_invert,
            binarizer=p.binarizer,
            text_mode=self._zx.TextMode.Plain,
            return_errors=errors,
        )

    @staticmethod
    def _corners(r: Any) -> NDArray[np.float64]:
        p = r.position
        return np.array(
            [
                [p.top_left.x, p.top_left.y],
                [p.top_right.x, p.top_right.y],
                [p.bottom_right.x, p.bottom_right.y],
                [p.bottom_left.x, p.bottom_left.y],
            ],
            dtype=np.float64,
        )

    def _found(self, img: NDArray[np.uint8], room: Room) -> list[Any]:
        for i, p in enumerate(self._passes):
            if i > 0 and not room():
                break
            found = [r for r in self._read(img, p, errors=False) if r.valid]
            if found:
                return found
        return []

    def _retry_upscaled(
        self, gray: NDArray[np.uint8], corners: NDArray[np.float64], room: Room
    ) -> list[RawDetection]:
        h, w = gray.shape
        c = corners.mean(axis=0)
        half = float(np.abs(corners - c).max()) * (1.0 + self._roi_margin) + 4.0
        x0, y0 = int(max(c[0] - half, 0)), int(max(c[1] - half, 0))
        x1, y1 = int(min(c[0] + half, w)), int(min(c[1] + half, h))
        if x1 - x0 < 8 or y1 - y0 < 8:
            return []
        s = self._roi_scale
        roi = np.asarray(
            cv2.resize(gray[y0:y1, x0:x1], None, fx=s, fy=s, interpolation=cv2.INTER_CUBIC),
            np.uint8,
        )
        out = []
        for r in self._found(roi, room):
            # pixel centres: x_roi = (x + 0.5) * s - 0.5
            cr = (self._corners(r) + 0.5) / s - 0.5 + np.array([x0, y0])
            if _valid_corners(cr):
                out.append(RawDetection(r.text, cr, self.name, _modules(r)))
        return out

    def _retry_rectified(
        self, gray: NDArray[np.uint8], corners: NDArray[np.float64], room: Room
    ) -> list[RawDetection]:
        """Warp the located quad to a frontal square (perspective and scale undone), decode."""
        side = float(np.max(np.linalg.norm(np.roll(corners, -1, axis=0) - corners, axis=1)))
        L = float(np.clip(1.5 * side, 126.0, 320.0))
        m = L * self._roi_margin / 2.0  # quiet margin around the square
        size = int(round(L + 2 * m))
        dst = np.array([[m, m], [m + L, m], [m + L, m + L], [m, m + L]]) - 0.5
        try:
            H = cv2.getPerspectiveTransform(corners.astype(np.float32), dst.astype(np.float32))
            warped = np.asarray(
                cv2.warpPerspective(
                    gray, H, (size, size), flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REPLICATE
                ),
                np.uint8,
            )
            Hinv = np.linalg.inv(H)
        except (cv2.error, np.linalg.LinAlgError):
            return []
        out = []
        for r in self._found(warped, room):
            cr = np.asarray(
                cv2.perspectiveTransform(self._corners(r).reshape(-1, 1, 2), Hinv), np.float64
            ).reshape(4, 2)
            if _valid_corners(cr):
                out.append(RawDetection(r.text, cr, self.name, _modules(r)))
        return out

    def _retry_roi(
        self, gray: NDArray[np.uint8], corners: NDArray[np.float64], room: Room
    ) -> list[RawDetection]:
        found = self._retry_upscaled(gray, corners, room)
        if not found and self._rectify and room():
            found = self._retry_rectified(gray, corners, room)
        return found

    def decode(self, gray: NDArray[np.uint8], room: Room = _always) -> list[RawDetection]:
        gray = as_gray(gray)
        out: list[RawDetection] = []
        failed: list[NDArray[np.float64]] = []
        for i, p in enumerate(self._passes):
            if i > 0 and out and not failed and not self._all_passes:
                break  # the first pass read everything it located
            if i > 0 and not room():
                break  # the budget is spent: no new pass
            for r in self._read(gray, p, errors=self._roi_retry):
                corners = self._corners(r)
                if not _valid_corners(corners):
                    continue
                if r.valid:
                    _add_unique(out, RawDetection(r.text, corners, self.name, _modules(r)))
                else:
                    failed.append(corners)
        tried: list[NDArray[np.float64]] = []
        for corners in failed:
            if len(tried) >= self._max_retries:
                break  # a cluttered frame must not cost many region decodes
            if any(_same_place(corners, d.corners) for d in out):
                continue  # read by another pass
            if any(float(np.abs(corners - c).max()) < 0.5 for c in tried):
                continue  # located identically by both passes: one retry is enough
            if not room():
                break  # the budget is spent: no new retry
            tried.append(corners)
            for det in self._retry_roi(gray, corners, room):
                _add_unique(out, det)
        return out


def _modules(r: Any) -> int | None:
    """Side in modules of a zxing QR result (17 + 4 * version), if zxing reports the version."""
    try:
        v = int(r.extra.get("Version"))
    except (AttributeError, TypeError, ValueError):
        return None
    return 17 + 4 * v if 1 <= v <= 40 else None


def _same_place(a: NDArray[np.float64], b: NDArray[np.float64]) -> bool:
    """Two quads of one code: centres closer than a third of the side."""
    side = float(np.linalg.norm(a[1] - a[0]) + np.linalg.norm(a[2] - a[1])) / 2.0
    return float(np.linalg.norm(a.mean(axis=0) - b.mean(axis=0))) < max(side / 3.0, 2.0)


def _add_unique(out: list[RawDetection], det: RawDetection) -> None:
    """Append unless the same text was already read at the same place."""
    for d in out:
        if d.text == det.text and _same_place(det.corners, d.corners):
            return
    out.append(det)


def zxing_default_reads(gray: NDArray[np.uint8]) -> list[RawDetection]:
    """The QR codes plain ``zxingcpp.read_barcodes(gray)`` reads with its default options (all
    formats searched; the QR results kept), its text taken in plain mode as this module's
    decoders give it (the text mode changes how a text is written, not what is read): the
    reference a cascade must never read less than."""
    import zxingcpp  # noqa: PLC0415 - optional back end

    gray = as_gray(gray)
    return [
        RawDetection(r.text, ZxingDecoder._corners(r), "zxing-default", _modules(r))
        for r in zxingcpp.read_barcodes(gray, text_mode=zxingcpp.TextMode.Plain)
        if r.valid and r.format == zxingcpp.BarcodeFormat.QRCode
    ]


def missed_reads(reference: list[RawDetection], ours: list[RawDetection]) -> list[RawDetection]:
    """The symbols of ``reference`` that ``ours`` did not read (same text at the same place)."""
    return [
        r
        for r in reference
        if not any(d.text == r.text and _same_place(r.corners, d.corners) for d in ours)
    ]


# ----------------------------------------------------------------------------- pyzbar / zbar


class PyzbarDecoder:
    """zbar through pyzbar's ctypes layer, reading zbar's raw (ordered) location points.

    pyzbar's own ``decode`` returns ``Decoded.polygon`` as a convex hull, which loses the corner
    order (FACTS.md: 44 % of codes came back rotated). zbar's raw points are TL, BL, BR, TR of
    the symbol; they are returned here as TL, TR, BR, BL.
    """

    name = "pyzbar"

    def __init__(self) -> None:
        from pyzbar import pyzbar as pz  # noqa: PLC0415 - optional back end
        from pyzbar import wrapper as zw  # noqa: PLC0415

        self._pz = pz
        self._zw = zw

    def decode(self, gray: NDArray[np.uint8], room: Room = _always) -> list[RawDetection]:
        gray = as_gray(gray)
        zw = self._zw
        pz = self._pz
        height, width = gray.shape
        pixels = gray.tobytes()
        out: list[RawDetection] = []
        with pz._image_scanner() as scanner:
            zw.zbar_image_scanner_set_config(
                scanner, zw.ZBarSymbol.NONE, zw.ZBarConfig.CFG_ENABLE, 0
            )
            zw.zbar_image_scanner_set_config(
                scanner, zw.ZBarSymbol.QRCODE, zw.ZBarConfig.CFG_ENABLE, 1
            )
            with pz._image() as img:
                zw.zbar_image_set_format(img, pz._FOURCC["L800"])
                zw.zbar_image_set_size(img, width, height)
                buffer = ctypes.cast(ctypes.c_char_p(pixels), ctypes.c_void_p)  # no copy
                zw.zbar_image_set_data(img, buffer, len(pixels), None)
                if zw.zbar_scan_image(scanner, img) < 0:
                    raise DecoderError("zbar refused the image format")
                symbol = zw.zbar_image_first_symbol(img)
                while symbol:
                    n = zw.zbar_symbol_get_loc_size(symbol)
                    if n == 4:
                        raw = np.array(
                            [
                                [
                                    zw.zbar_symbol_get_loc_x(symbol, i),
                                    zw.zbar_symbol_get_loc_y(symbol, i),
                                ]
                                for i in range(4)
                            ],
                            dtype=np.float64,
                        )
                        # zbar: TL, BL, BR, TR  ->  TL, TR, BR, BL
                        corners = raw[[0, 3, 2, 1]]
                        data = ctypes.string_at(
                            zw.zbar_symbol_get_data(symbol), zw.zbar_symbol_get_data_length(symbol)
                        )
                        text = data.decode("utf-8", errors="replace")
                        if _valid_corners(corners):
                            out.append(RawDetection(text, corners, self.name))
                    symbol = zw.zbar_symbol_next(symbol)
        return out


# ----------------------------------------------------------------------------- OpenCV


class OpenCvDecoder:
    """OpenCV's QR detector (``QRCodeDetectorAruco`` by default; ``classic=True`` for the older
    ``QRCodeDetector``). Float corners, TL, TR, BR, BL of the symbol."""

    name = "opencv"

    def __init__(self, classic: bool = False) -> None:
        aruco = getattr(cv2, "QRCodeDetectorAruco", None)  # OpenCV >= 4.8
        if not classic and aruco is None:
            log.warning("this OpenCV has no QRCodeDetectorAruco; using cv2.QRCodeDetector")
        self._det = cv2.QRCodeDetector() if classic or aruco is None else aruco()

    def decode(self, gray: NDArray[np.uint8], room: Room = _always) -> list[RawDetection]:
        gray = as_gray(gray)
        try:
            ok, points = self._det.detectMulti(gray)
        except cv2.error as exc:  # OpenCV raises on some degenerate inputs
            log.debug("OpenCV QR detector failed: %s", exc)
            return []
        if not ok or points is None:
            return []
        out: list[RawDetection] = []
        for pts in points:
            corners = np.asarray(pts, dtype=np.float64).reshape(4, 2)
            if not _valid_corners(corners):
                continue
            try:
                text, _ = self._det.decode(gray, corners.astype(np.float32).reshape(1, 4, 2))
            except (cv2.error, UnicodeDecodeError) as exc:  # non-UTF-8 payloads raise here
                log.debug("OpenCV could not decode a detected QR code: %s", exc)
                continue
            if text:
                out.append(RawDetection(text, corners, self.name))
        return out


# ----------------------------------------------------------------------------- choosing one

_FACTORIES: dict[str, Callable[..., Decoder]] = {
    "zxing": ZxingDecoder,
    "pyzbar": PyzbarDecoder,
    "opencv": OpenCvDecoder,
}


def make_decoder(name: str = DEFAULT_DECODER, **options: Any) -> Decoder:
    """The decoder called ``name`` (one of DECODER_NAMES), built with ``options``.

    When its library cannot be loaded (not installed, or zbar's shared library missing), a
    warning is logged and the OpenCV decoder, which needs nothing beyond cv2, is returned.
    """
    if name not in _FACTORIES:
        raise DecoderError(f"unknown decoder {name!r}; use one of {', '.join(DECODER_NAMES)}")
    try:
        return _FACTORIES[name](**options)
    except TypeError as exc:  # an option this decoder does not take (a typo in a config file)
        raise DecoderError(f"decoder {name!r}: {exc}; check the decoder options") from None
    except (ImportError, OSError) as exc:
        if name == "opencv":
            raise
        log.warning("decoder %r unavailable (%s); falling back to OpenCV's detector", name, exc)
        return OpenCvDecoder()


def available_decoders() -> list[str]:
    """Names of the decoders whose libraries load here."""
    names = []
    for name, factory in _FACTORIES.items():
        try:
            factory()
        except (ImportError, OSError):
            continue
        names.append(name)
    return names
