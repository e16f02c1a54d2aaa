"""Signal heads as the sensors see them (robustdrive.sim.actors)."""

from __future__ import annotations

import numpy as np
import pytest

from robustdrive.sim.actors import HOUSING_COLOR, LIGHT_COLORS, Signals, light_render_boxes
from robustdrive.sim.town import make_town


@pytest.fixture(scope="module")
def signals() -> Signals:
    return Signals(make_town("eval"))


def test_each_plate_shows_its_light_state_and_housings_stay_dark(signals):
    plate_light = signals.head_boxes[1]
    assert len(plate_light) == sum(len(light.heads) for light in signals.lights) > 0
    seen = set()
    for t in np.arange(0.0, 120.0, 1.7):
        boxes = light_render_boxes(signals, float(t))
        states = [signals.light_state(k, float(t)) for k in plate_light]
        seen |= set(states)
        assert (boxes.color[1::2] == np.array([LIGHT_COLORS[s] for s in states], np.uint8)).all()
        assert (boxes.color[0::2] == HOUSING_COLOR).all()
        assert boxes.emissive[1::2].all() and not boxes.emissive[0::2].any()
    assert seen == set(LIGHT_COLORS), "a cycle of the phase plan shows red, yellow and green"


def test_the_head_geometry_is_built_once_and_frames_do_not_share_colours(signals):
    a, b = light_render_boxes(signals, 0.0), light_render_boxes(signals, 50.0)
    assert signals.head_boxes is signals.head_boxes
    assert np.shares_memory(a.xy, b.xy), "the geometry is the cached one"
    assert not np.shares_memory(a.color, b.color) and not np.shares_memory(a.color, signals.head_boxes[0].color)
