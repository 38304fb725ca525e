"""The recording controls in each browser's panel: buttons, hotkeys, gamepad buttons.

Only the browser holding control operates the recorder (the lease decides); every browser
sees its state. Hotkeys: R start, S stop and keep, D discard (sent by the page script as
clicks of these buttons). Gamepad: start button = start / stop and keep, Y = discard.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import viser
from flyinghand.groundstation.lease import ControlLease, LeaseError
from flyinghand.groundstation.recorder import EpisodeRecording, RecorderError
from flyinghand.groundstation.teleop import PadState, PressEdge

PAD_TOGGLE = 9
"""Standard layout "start": start recording, or stop and keep."""
PAD_DISCARD = 3
"""Standard layout Y (north)."""
HOTKEYS = {"r": "start", "s": "keep", "d": "discard"}


@dataclass
class RecordControls:
    status: viser.GuiMarkdownHandle
    buttons: dict[str, viser.GuiButtonHandle]
    pad_edges: dict[int, PressEdge] = field(
        default_factory=lambda: {PAD_TOGGLE: PressEdge(), PAD_DISCARD: PressEdge()}
    )


class RecordPanel:
    def __init__(self, recording: EpisodeRecording, lease: ControlLease, task: str) -> None:
        self.recording = recording
        self.lease = lease
        self.task = task
        self.last_result = "not recording"

    def add(self, g: viser.GuiApi, client_id: int, notify) -> RecordControls:
        with g.add_folder("Record"):
            status = g.add_markdown(self.last_result)
            buttons = {
                "start": g.add_button("Start (R)", color="red"),
                "keep": g.add_button("Stop + keep (S)"),
                "discard": g.add_button("Discard (D)"),
                "rerecord": g.add_button("Re-record"),
                "success": g.add_button("Mark success"),
                "failure": g.add_button("Mark failure"),
            }
        for action, b in buttons.items():
            b.on_click(lambda _, a=action: self.act(client_id, a, notify))
        return RecordControls(status, buttons)

    def act(self, client_id: int, action: str, notify) -> None:
        rec = self.recording
        try:
            self.lease.require_controller(client_id, f"recording ({action})")
            if action == "start":
                index = rec.start(self.task)
                self.last_result = f"recording episode {index}"
            elif action == "keep":
                index = rec.keep_in_background(self._kept)
                self.last_result = f"saving episode {index}..."
            elif action == "discard":
                rec.discard()
                self.last_result = "discarded the take"
            elif action == "rerecord":
                self.last_result = f"re-recording episode {rec.rerecord(self.task)}"
            else:
                rec.mark(action == "success")
                self.last_result = f"marked {action}"
        except (LeaseError, RecorderError) as e:
            notify("Recording", str(e))

    def poll(self) -> None:
        """Keep the episode once the task's success is a few seconds old (sim auto-stop)."""
        rec = self.recording
        if rec.auto_stop_due():
            try:
                index = rec.keep_in_background(self._kept)
                self.last_result = f"task succeeded: saving episode {index}..."
            except RecorderError:
                pass  # stopped by hand meanwhile

    def _kept(self, index: int | None, error: str) -> None:
        self.last_result = f"kept episode {index}" if index is not None else f"NOT kept: {error}"

    def on_pad(self, controls: RecordControls, client_id: int, pad: PadState, notify) -> None:
        def pressed(i: int) -> bool:
            return controls.pad_edges[i].pressed(i < len(pad.buttons) and pad.buttons[i])

        if pressed(PAD_TOGGLE):
            self.act(client_id, "keep" if self.recording.recording else "start", notify)
        if pressed(PAD_DISCARD) and self.recording.recording:
            self.act(client_id, "discard", notify)

    def show(self, controls: RecordControls) -> None:
        rec, ep = self.recording, self.recording.episode
        if ep is None:
            controls.status.content = (
                f"{self.last_result} · dataset: {rec.writer.total_episodes} episodes"
            )
            return
        late = f" · {rec.late_samples} late" if rec.late_samples else ""
        controls.status.content = (
            f"**● REC** episode {ep.episode_index} ({self.task}) · {ep.frames / 50:.1f} s, "
            f"{ep.frames} frames{late}"
        )
