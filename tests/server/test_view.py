"""The viser view: only changed items are sent, and a click on the ground sets a goal only for a
viewer holding the token."""

from __future__ import annotations

import socket
from collections.abc import Iterator
from dataclasses import dataclass, field, replace

import numpy as np
import pytest
import viser
from viser.infra import Message

from server.state import LandmarkEstimate, LoopState, Truth
from server.view import ViserMap, ground_hit

TOKEN = "secret-token-0123456789"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def state(step: int, lm_xy: tuple[float, float] = (1.0, 0.5), n_trail: int = 5) -> LoopState:
    trail = np.column_stack([np.linspace(0, 1, n_trail), np.zeros(n_trail), np.zeros(n_trail)])
    return LoopState(
        step=step,
        stamp=step * 0.5,
        mode="circle",
        fault=None,
        simulated=True,
        pose=np.array([0.1 * step, 0.0, 0.2]),
        pose_cov=np.diag([1e-3, 2e-3, 1e-3]),
        landmarks=(LandmarkEstimate(7, np.array(lm_xy), np.diag([4e-3, 1e-3])),),
        trail=trail,
        path=None,
        route=None,
        command=(0.1, 0.2),
        health={},
        truth=Truth(np.array([0.0, 0.0, 0.0]), {7: np.array([1.0, 0.52])}),
    )


@dataclass
class FakeClient:
    client_id: int
    notes: list[tuple[str, str]] = field(default_factory=list)

    def add_notification(self, title: str, body: str, **_: object) -> None:
        self.notes.append((title, body))


@dataclass
class FakeClick:
    """What the view reads of viser's SceneClickEvent (passed for one: ``ignore[arg-type]``)."""

    client: FakeClient
    ray_origin: tuple[float, float, float]
    ray_direction: tuple[float, float, float]

    @property
    def client_id(self) -> int:
        return self.client.client_id


View = tuple[ViserMap, list[Message], list[tuple[float, float]]]  # the map, sent, goals


@pytest.fixture
def view() -> Iterator[View]:
    server = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    goals: list[tuple[float, float]] = []

    def on_goal(x: float, y: float) -> str:
        goals.append((x, y))
        return "ok"

    sent: list[Message] = []
    original = server._websock_server.queue_message

    def counting(message: Message) -> None:
        sent.append(message)
        original(message)

    server._websock_server.queue_message = counting  # type: ignore[method-assign]
    v = ViserMap(server, (-2.0, -1.5, 2.0, 1.5), token=TOKEN, on_goal_click=on_goal)
    yield v, sent, goals
    server.stop()


def test_only_changed_items_are_sent(view: View) -> None:
    v, sent, _ = view
    v.publish(state(1))
    first = len(sent)
    assert first > 5
    sent.clear()
    v.publish(state(1))  # nothing changed
    assert sent == []
    v.publish(state(2))  # only the car moved (pose, its ellipse) - not the landmark
    names = {getattr(m, "name", "") for m in sent}
    assert names and not any("/landmarks/" in n for n in names), names
    sent.clear()
    v.publish(
        replace(state(2), landmarks=(LandmarkEstimate(7, np.array([1.1, 0.5]), np.eye(2) * 4e-3),))
    )
    assert any("/landmarks/7" in getattr(m, "name", "") for m in sent)


def test_the_trail_is_sent_in_frozen_chunks(view: View) -> None:
    v, sent, _ = view
    v.publish(state(1, n_trail=450))
    sent.clear()
    v.publish(state(1, n_trail=451))
    names = {getattr(m, "name", "") for m in sent if "/trail/" in getattr(m, "name", "")}
    assert names == {"/trail/2"}, names  # chunks 0 and 1 are frozen, only the newest is re-sent


def test_ground_hit() -> None:
    assert ground_hit((0.0, 0.0, 2.0), (1.0, 0.0, -1.0)) == pytest.approx((2.0, 0.0))
    assert ground_hit((0.0, 0.0, 2.0), (1.0, 0.0, 0.0)) is None  # parallel to the ground
    assert ground_hit((0.0, 0.0, 2.0), (0.0, 0.0, 1.0)) is None  # looking up


@dataclass
class Box:
    value: str


def two_viewers(v: ViserMap) -> tuple[FakeClient, FakeClient]:
    """Viewer a typed the token in its Token box, viewer b a guess."""
    a, b = FakeClient(1), FakeClient(2)
    v._client_tokens[1] = Box(TOKEN)
    v._client_tokens[2] = Box("guess")
    return a, b


def test_a_click_sets_a_goal_only_with_the_token(view: View) -> None:
    v, _, goals = view
    a, b = two_viewers(v)
    v._clicked(FakeClick(b, (0.0, 0.0, 1.0), (0.5, 0.25, -1.0)))  # type: ignore[arg-type]
    assert goals == [] and b.notes and b.notes[0][0] == "Not allowed"
    v._clicked(FakeClick(a, (0.0, 0.0, 1.0), (0.5, 0.25, -1.0)))  # type: ignore[arg-type]
    assert goals == [pytest.approx((0.5, 0.25))] and a.notes == [("Goal", "ok")]


@dataclass
class FakeToggle:
    """What the view reads of viser's GuiEvent (passed for one: ``ignore[arg-type]``)."""

    client: FakeClient

    @property
    def client_id(self) -> int:
        return self.client.client_id


def test_show_truth_flips_for_everyone_only_with_the_token(view: View) -> None:
    v, _, _ = view
    a, b = two_viewers(v)
    v.show_truth._impl.value = False  # what viser does with a viewer's click, before callbacks
    v._truth_toggled(FakeToggle(b))  # type: ignore[arg-type]
    assert v.show_truth.value is True and v.truth_root.visible  # put back for all
    assert b.notes and b.notes[0][0] == "Not allowed"
    v.show_truth._impl.value = False
    v._truth_toggled(FakeToggle(a))  # type: ignore[arg-type]
    assert v.show_truth.value is False and not v.truth_root.visible and a.notes == []
    v.show_truth.value = True  # the server itself may always set it
    assert v.truth_root.visible
