"""The host gamepad path, driven by an SDL virtual game controller (SDL's own emulator)."""

import numpy as np
import pytest
from flyinghand.groundstation.hostpad import HostGamepad, sdl2
from flyinghand.groundstation.teleop import PadMapping, TargetJog

MAP = PadMapping()


@pytest.fixture
def pad():
    host = HostGamepad()
    index = sdl2.SDL_JoystickAttachVirtual(sdl2.SDL_JOYSTICK_TYPE_GAMECONTROLLER, 6, 15, 0)
    assert index >= 0, sdl2.SDL_GetError()
    yield host, index
    host.close()
    sdl2.SDL_JoystickDetachVirtual(index)


def _virtual(host: HostGamepad):
    return sdl2.SDL_GameControllerGetJoystick(host._gc)


def test_host_pad_reads_in_the_standard_layout(pad):
    host, _ = pad
    state = host.poll()
    assert state is not None and host.name == "Virtual Controller"
    assert len(state.axes) == 4 and len(state.buttons) == 17
    js = _virtual(host)
    sdl2.SDL_JoystickSetVirtualAxis(js, 1, -32768)  # left stick fully up
    sdl2.SDL_JoystickSetVirtualAxis(js, 5, 30000)  # right trigger mostly pulled
    sdl2.SDL_JoystickSetVirtualButton(js, 10, 1)  # SDL right shoulder
    sdl2.SDL_JoystickSetVirtualButton(js, 4, 1)  # SDL back
    state = host.poll()
    assert state.axes[MAP.x] == -1.0 and state.axes[MAP.z] == 0.0
    assert state.buttons[MAP.deadman] and state.buttons[MAP.gripper_close]
    assert state.buttons[MAP.estop] and not state.buttons[MAP.gripper_open]
    assert sum(state.buttons) == 3


def test_host_pad_moves_the_target_only_with_the_deadman_and_freezes_when_pulled(pad):
    host, index = pad
    host.poll()
    js = _virtual(host)
    jog = TargetJog(np.zeros(3), np.eye(3))
    sdl2.SDL_JoystickSetVirtualAxis(js, 1, -32768)
    s = host.poll()
    assert not jog.step(s, s.stamp, 0.1)  # stick without the deadman
    sdl2.SDL_JoystickSetVirtualButton(js, 10, 1)
    s = host.poll()
    assert jog.step(s, s.stamp, 0.1)
    assert jog.pos == pytest.approx([0.03, 0.0, 0.0])
    sdl2.SDL_JoystickDetachVirtual(index)  # unplugged mid-motion
    assert host.poll() is None
    assert not jog.step(host.latest, s.stamp + 0.05, 0.1)
    assert jog.pos == pytest.approx([0.03, 0.0, 0.0])
    assert host.name == ""
