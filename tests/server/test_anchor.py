"""The anchored start's hold in the core (server/anchor.py): only on a map with no landmark,
which readings end it (fused ones, not refused), that a route holds as a circle does, that a
stop ends it, and its time limit from the first step; the config key."""

from __future__ import annotations

import numpy as np
import pytest

from server.anchor import START_OBSERVE_S, GateState, StartGate, start_gate
from server.config import ConfigError, LoopSection, config_from_mapping
from server.core import ResetMap, StartCircle, StartRoute, StepInputs, Stop
from server.navigator import STOP
from server.perception import Perceived
from server.state import GoalPose
from tests.server.test_core import CIRCLE, make_core, reading
from vision.observation import Observation


def still(*obs: Observation) -> StepInputs:
    return StepInputs(Perceived(list(obs)), [(0.0, (0.0, 0.0))])


def test_the_gate_goes_on_a_fused_reading_and_times_out_from_its_first_step() -> None:
    gate = StartGate(2.0)
    assert gate.check(10.0, 0) is GateState.HOLD and gate.opened_at == 10.0
    assert gate.check(11.5, 0) is GateState.HOLD
    assert "1.5 of 2.0 s" in gate.waiting(11.5)
    assert gate.check(12.0, 0) is GateState.TIMED_OUT
    assert StartGate(2.0).check(0.0, 1) is GateState.GO
    assert start_gate(0.0) is None and start_gate(START_OBSERVE_S) is not None
    with pytest.raises(ValueError, match=">= 0 s"):
        start_gate(-1.0)


def test_a_refused_reading_does_not_end_the_hold_a_new_landmark_does() -> None:
    core = make_core(start_observe_s=5.0)
    core.apply(StartCircle())
    broken = Observation(1, float("nan"), 0.1, np.diag([1e-4, 1e-4]), stamp=0.4)
    r = core.step(still(broken), 0.5)
    assert r.state.health["observations_refused"] == 1
    assert r.command == STOP and r.state.mode == "circle"
    assert "observing before driving" in (r.state.message or "")
    r = core.step(still(reading(core, 1, (1.5, 0.2), 0.9)), 1.0)
    assert r.state.health["observations_new"] == 1
    assert r.command == CIRCLE and r.state.message == "driving a circle"


def test_on_a_map_with_landmarks_a_drive_starts_at_once_and_a_reset_anchors_again() -> None:
    core = make_core(start_observe_s=5.0)
    core.step(still(reading(core, 1, (1.5, 0.2), 0.4)), 0.5)  # idle: maps landmark 1
    core.apply(StartCircle())
    assert core.step(still(), 1.0).command == CIRCLE  # nothing in view: drives all the same
    core.apply(ResetMap())
    core.apply(StartCircle())
    r = core.step(still(), 1.5)
    assert r.command == STOP and "observing before driving" in (r.state.message or "")


def test_a_route_holds_too_and_a_stop_ends_the_hold() -> None:
    core = make_core(start_observe_s=5.0)
    goal = GoalPose(1.0, 0.0)
    pose, view = core.plan_view()
    legs = tuple(core.navigator.plan_route(pose, [goal], "visibility", view))
    core.apply(StartRoute((goal,), "visibility", legs))
    r = core.step(still(), 0.5)
    assert r.state.mode == "goal" and r.command == STOP
    r = core.step(still(reading(core, 4, (-1.0, 1.0), 0.9)), 1.0)
    assert r.state.mode == "goal" and r.command.speed > 0.0
    assert r.state.message == "Driving to the goal"

    core.apply(ResetMap())  # a new map: anchored again
    core.apply(StartCircle())
    core.apply(Stop("pressed"))
    r = core.step(still(), 1.5)
    assert r.state.mode == "idle" and r.state.message == "pressed"
    core.apply(StartCircle())  # a new drive: a new hold, its time from its own first step
    for k in range(10):
        r = core.step(still(), 2.0 + 0.5 * k)
        assert r.state.mode == "circle" and r.command == STOP
    r = core.step(still(), 7.0)
    assert r.state.mode == "idle" and "no landmark seen in 5.0 s" in (r.state.message or "")


def test_the_config_key_has_the_constant_default_and_refuses_a_negative() -> None:
    assert LoopSection().start_observe_s == START_OBSERVE_S
    with pytest.raises(ConfigError, match=r"loop\.start_observe_s: must be >= 0 \(got -1"):
        config_from_mapping({"loop": {"start_observe_s": -1.0}})
