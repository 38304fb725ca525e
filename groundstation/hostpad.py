"""A gamepad plugged into the ground-station host, read through SDL2's GameController API.

SDL knows the layout of most pads (its controller database) and presents them all as one
Xbox-style controller; this module re-indexes that into the W3C "standard" Gamepad layout the
browser path uses, so ``TargetJog`` and ``PadMapping`` serve both paths unchanged. SDL is
called only from the thread that polls it. No window is needed: background events are on, and
the video driver is SDL's dummy one. Unplugging the pad makes the reading ``None`` — the target
freezes, as with a browser pad.
"""

from __future__ import annotations

import os
import threading
import time
import warnings

import numpy as np
from flyinghand.groundstation.teleop import HostPadError, PadState

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
with warnings.catch_warnings():
    warnings.simplefilter("ignore", UserWarning)  # pysdl2's note that pysdl2-dll supplies SDL
    import sdl2

_B = sdl2
STANDARD_BUTTONS: tuple[int | None, ...] = (
    _B.SDL_CONTROLLER_BUTTON_A,
    _B.SDL_CONTROLLER_BUTTON_B,
    _B.SDL_CONTROLLER_BUTTON_X,
    _B.SDL_CONTROLLER_BUTTON_Y,
    _B.SDL_CONTROLLER_BUTTON_LEFTSHOULDER,
    _B.SDL_CONTROLLER_BUTTON_RIGHTSHOULDER,
    None,  # 6, 7: the triggers, which SDL reports as axes
    None,
    _B.SDL_CONTROLLER_BUTTON_BACK,
    _B.SDL_CONTROLLER_BUTTON_START,
    _B.SDL_CONTROLLER_BUTTON_LEFTSTICK,
    _B.SDL_CONTROLLER_BUTTON_RIGHTSTICK,
    _B.SDL_CONTROLLER_BUTTON_DPAD_UP,
    _B.SDL_CONTROLLER_BUTTON_DPAD_DOWN,
    _B.SDL_CONTROLLER_BUTTON_DPAD_LEFT,
    _B.SDL_CONTROLLER_BUTTON_DPAD_RIGHT,
    _B.SDL_CONTROLLER_BUTTON_GUIDE,
)
"""SDL button for each standard-layout button index."""
STANDARD_AXES = (
    _B.SDL_CONTROLLER_AXIS_LEFTX,
    _B.SDL_CONTROLLER_AXIS_LEFTY,
    _B.SDL_CONTROLLER_AXIS_RIGHTX,
    _B.SDL_CONTROLLER_AXIS_RIGHTY,
)
"""Same order and sign as the standard layout (pushing a stick up is negative)."""
TRIGGERS = {6: _B.SDL_CONTROLLER_AXIS_TRIGGERLEFT, 7: _B.SDL_CONTROLLER_AXIS_TRIGGERRIGHT}
TRIGGER_PRESSED = 0.5
"""A trigger past half travel counts as a pressed button (as the Gamepad API reports it)."""


class HostGamepad:
    """Polls the first game controller on this host; ``latest`` is its newest reading."""

    def __init__(self) -> None:
        sdl2.SDL_SetHint(sdl2.SDL_HINT_JOYSTICK_ALLOW_BACKGROUND_EVENTS, b"1")
        if sdl2.SDL_Init(sdl2.SDL_INIT_GAMECONTROLLER) != 0:
            raise HostPadError(f"SDL game controller init failed: {sdl2.SDL_GetError().decode()}")
        self._gc = None
        self.name = ""
        self.latest: PadState | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def poll(self) -> PadState | None:
        """Read the pad once (opening one that was plugged in, dropping one that was pulled)."""
        sdl2.SDL_GameControllerUpdate()
        if self._gc is not None and not sdl2.SDL_GameControllerGetAttached(self._gc):
            sdl2.SDL_GameControllerClose(self._gc)
            self._gc, self.name = None, ""
        if self._gc is None:
            self._open_first()
        self.latest = None if self._gc is None else self._read(self._gc)
        return self.latest

    def _open_first(self) -> None:
        for i in range(sdl2.SDL_NumJoysticks()):
            if sdl2.SDL_IsGameController(i):
                gc = sdl2.SDL_GameControllerOpen(i)
                if gc:
                    self._gc = gc
                    self.name = (sdl2.SDL_GameControllerName(gc) or b"game controller").decode()
                    return

    @staticmethod
    def _read(gc) -> PadState:
        def axis(a: int) -> float:
            return float(np.clip(sdl2.SDL_GameControllerGetAxis(gc, a) / 32767.0, -1.0, 1.0))

        buttons = []
        for i, b in enumerate(STANDARD_BUTTONS):
            if b is None:
                buttons.append(axis(TRIGGERS[i]) > TRIGGER_PRESSED)
            else:
                buttons.append(bool(sdl2.SDL_GameControllerGetButton(gc, b)))
        return PadState(tuple(axis(a) for a in STANDARD_AXES), tuple(buttons), time.monotonic())

    # --- background polling ----------------------------------------------------------------
    def start(self, rate_hz: float = 50.0) -> None:
        self._thread = threading.Thread(
            target=self._run, args=(1.0 / rate_hz,), name="host-gamepad", daemon=True
        )
        self._thread.start()

    def _run(self, period: float) -> None:
        while not self._stop.wait(period):
            self.poll()

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        if self._gc is not None:
            sdl2.SDL_GameControllerClose(self._gc)
            self._gc = None
        self.latest = None
        sdl2.SDL_QuitSubSystem(sdl2.SDL_INIT_GAMECONTROLLER)
