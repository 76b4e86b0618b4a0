"""A landmark's identity: its tag family and its ID in that family, and the filter's key for it.

The ID space is per family (an AprilTag 7 and a QR code 7 are different landmarks), but the
EKF, the map files, the logs and the API key landmarks by one integer. This module is the one
place that maps ``(family, tag_id)`` to that integer and back:

    key = FAMILY_BLOCK * block(family) + tag_id

with the blocks below. QR is block 0, so a QR code's key is its ID (0..9999) exactly as before
families existed: old maps, logs and registries keep their meaning. AprilTag 36h11 is block 1
(keys 10000..10586). A new family takes the next free block; the blocks of existing families
never change.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

from common.errors import PicarSlamError


class TagFamily(StrEnum):
    """The tag families the sensor reads (the value is the name used in files and the API)."""

    QR = "qr"
    APRILTAG_36H11 = "apriltag36h11"


DEFAULT_FAMILY = TagFamily.QR
FAMILY_BLOCK = 10_000
_BLOCK = {TagFamily.QR: 0, TagFamily.APRILTAG_36H11: 1}
# The largest ID of each family: QR by our payload grammar, AprilTag 36h11 by its 587 codes.
MAX_TAG_ID = {TagFamily.QR: 9999, TagFamily.APRILTAG_36H11: 586}
_FAMILY_OF_BLOCK = {b: f for f, b in _BLOCK.items()}


class LandmarkIdError(PicarSlamError, ValueError):
    """An unknown family name, an ID outside its family's range, or a key no family owns."""


@dataclass(frozen=True)
class LandmarkName:
    """A landmark as a person names it: its family and its ID in that family."""

    family: TagFamily
    tag_id: int

    def __str__(self) -> str:
        return f"{self.family.value} {self.tag_id}"


def parse_family(name: str | TagFamily) -> TagFamily:
    """The family called ``name``; LandmarkIdError listing the known names otherwise."""
    try:
        return TagFamily(name)
    except ValueError:
        known = ", ".join(f.value for f in TagFamily)
        raise LandmarkIdError(f"unknown tag family {name!r}; use one of {known}") from None


def landmark_key(family: str | TagFamily, tag_id: int) -> int:
    """The filter's key of tag ``tag_id`` of ``family`` (a QR code's key is its ID)."""
    fam = parse_family(family)
    if isinstance(tag_id, bool) or not isinstance(tag_id, int):
        raise LandmarkIdError(f"a {fam.value} tag ID must be an integer, got {tag_id!r}")
    if not 0 <= tag_id <= MAX_TAG_ID[fam]:
        raise LandmarkIdError(f"{fam.value} tag IDs are 0..{MAX_TAG_ID[fam]}, got {tag_id}")
    return FAMILY_BLOCK * _BLOCK[fam] + tag_id


def split_key(key: int) -> LandmarkName:
    """The family and ID behind a filter key (the inverse of :func:`landmark_key`)."""
    if isinstance(key, bool) or not isinstance(key, int) or key < 0:
        raise LandmarkIdError(f"a landmark key is an integer >= 0, got {key!r}")
    block, tag_id = divmod(key, FAMILY_BLOCK)
    fam = _FAMILY_OF_BLOCK.get(block)
    if fam is None or tag_id > MAX_TAG_ID[fam]:
        raise LandmarkIdError(f"landmark key {key} belongs to no tag family")
    return LandmarkName(fam, tag_id)
