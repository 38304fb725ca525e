"""Episode recording on the ground: samples the link at 50 Hz into a LeRobotDataset.

Each row: the **action** is the EE target + gripper the pilot commanded (never the measured
pose: a policy trained on measured poses learns to sit still); **observation.state** is the
measured EE pose and gripper, plus both camera images (the newest frame at the sample instant,
held until the next one arrives: 30 Hz cameras in a 50 Hz dataset). Extra columns: base pose,
joint angles, MPC solve time and status, L1 estimates, link latency, mode. Events (mode changes,
rejections, e-stop, take-over) are stored with the episode.

The sampler runs in its own thread, a little behind real time, and builds each 50 Hz row from
the link's timed histories, so a stalled sampler catches up instead of dropping rows; the video
encoders run in theirs (``dataset.video``), so recording never waits on a codec and never touches
the onboard loop.
"""

from __future__ import annotations

import json
import threading
import time
from bisect import bisect_right
from collections import deque
from collections.abc import Callable
from pathlib import Path

import numpy as np
from flyinghand.groundstation.dataset.layout import (
    DatasetError,
    ImageFormat,
    VectorFeature,
    VideoFeature,
)
from flyinghand.groundstation.dataset.writer import DatasetWriter, EpisodeRecorder
from flyinghand.groundstation.link import HISTORY_LEN, VehicleLink
from flyinghand.shared import messages as msg
from flyinghand.shared.messages import Mode
from flyinghand.shared.pose import EEPose
from flyinghand.shared.realtime import take_realtime_priority
from flyinghand.shared.vehicle import default_params

FPS = round(default_params().rates.record_hz)
"""Dataset rows per second (``vehicle.toml [rates] record_hz``)."""
SAMPLER_RT_PRIORITY = 10
"""SCHED_FIFO priority of the 50 Hz sampler thread (below the onboard loop's 20): it works
~0.1 ms per row and must not wait behind encoders or the UI; 0 leaves it at normal priority."""
LAG_S = 0.1
"""Rows are built this far behind real time: by then every stream's message for the slot has
arrived (state 100 Hz, cameras 30 Hz, all through the network thread)."""
AUTO_STOP_S = 3.0
"""A recording ends this long after onboard reports the task's success (sim)."""
POSE = ("x", "y", "z", "qw", "qx", "qy", "qz")
MODES = tuple(Mode)
VECTORS = (
    VectorFeature("action", (*POSE, "gripper")),
    VectorFeature("observation.state", (*POSE, "gripper")),
    VectorFeature("observation.base_pose", POSE),
    VectorFeature("observation.joints", ("theta1", "theta2", "theta3", "theta4")),
    VectorFeature("mpc.solve_ms", ("solve_ms",)),
    VectorFeature("mpc.ok", ("ok",)),
    VectorFeature("mpc.status", ("status_index",), categories=msg.SOLVER_STATUSES),
    VectorFeature("l1.wrench", ("fx", "fy", "fz", "tx", "ty", "tz")),
    VectorFeature("link.latency_ms", ("latency_ms",)),
    VectorFeature("mode", ("mode_index",), categories=tuple(m.value for m in MODES)),
)
"""``mpc.ok`` is 1 where the controller flew the tick's solve (``messages.solve_accepted``);
``mpc.status`` and ``mode`` hold indices into their ``categories`` (in info.json);
``link.latency_ms`` is NaN until measured."""


def camera_features(cameras: dict[str, tuple[int, int]]) -> tuple[VideoFeature, ...]:
    """Video features for cameras given as name -> (height, width)."""
    return tuple(VideoFeature(f"observation.images.{n}", h, w) for n, (h, w) in cameras.items())


def frame_values(
    cmd: EEPose,
    state: msg.VehicleState,
    *,
    solve_ms: float,
    solver_status: str | None,
    l1_wrench: tuple[float, ...] | list[float],
    latency_ms: float,
) -> dict[str, list[float]]:
    """One row's vector columns (``VECTORS``); NaN for what is not known (yet).
    ``solver_status``: the controller's status for the row's tick (None: no controller ran)."""
    status = solver_status or ""
    return {
        "action": [float(v) for v in cmd.row()],
        "observation.state": [*state.ee_pos, *state.ee_quat, state.gripper],
        "observation.base_pose": [*state.base_pos, *state.base_quat],
        "observation.joints": list(state.theta),
        "mpc.solve_ms": [solve_ms],
        "mpc.ok": [float(bool(status) and msg.solve_accepted(status))],
        "mpc.status": [float(msg.solver_status_code(status))],
        "l1.wrench": list(l1_wrench),
        "link.latency_ms": [latency_ms],
        "mode": [float(MODES.index(state.mode))],
    }


class RecorderError(RuntimeError):
    pass


class EpisodeRecording:
    """Controls for one recording session: start, keep, discard, re-record, mark."""

    def __init__(
        self,
        root: str | Path,
        link: VehicleLink,
        command: Callable[[], EEPose | None],
        cameras: dict[str, tuple[int, int]],
        *,
        codec: str = "h264",
        image_format: ImageFormat = "video",
        rt_priority: int = SAMPLER_RT_PRIORITY,
        scene: dict | None = None,
        rerun: bool = False,
    ) -> None:
        """``scene`` (task, seed, layout), when the twin flies one of its tasks, is stored with
        every episode so ``flyinghand replay`` can rebuild the world. ``rerun``: each kept
        episode also gets ``rerun/episode_NNNNNN.rrd`` beside the dataset (``rerun FILE``)."""
        self.link = link
        self.rerun_dir = Path(root) / "rerun" if rerun else None
        self._rrd: EpisodeRrd | None = None
        self.command = command
        self.rt_priority = rt_priority
        self.scene = scene
        self.cameras = tuple(cameras)
        self.writer = DatasetWriter(
            root,
            fps=FPS,
            vectors=VECTORS,
            videos=camera_features(cameras),
            codec=codec,
            image_format=image_format,
        )
        self.episode: EpisodeRecorder | None = None
        self.success: bool | None = None
        self.slots = 0
        """50 Hz slots between start and stop of every episode kept or discarded so far (the
        recorder is idle between episodes): what a lossless recording has as rows."""
        self.late_samples = 0
        """50 Hz slots that could not be recorded (each is a row missing): only a stall longer
        than the link's histories (seconds) loses any."""
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._status_seen = 0
        self.auto_stop_at: float | None = None
        """Monotonic time at which the episode should be kept (the task succeeded)."""
        self._lock = threading.Lock()
        self._finishing: threading.Thread | None = None

    @property
    def recording(self) -> bool:
        return self.episode is not None

    def start(self, task: str) -> int:
        """Start recording an episode of ``task``; returns its episode index."""
        with self._lock:
            if self.episode is not None:
                raise RecorderError("already recording: keep or discard the episode first")
            if self._finishing is not None:
                raise RecorderError("still saving the last episode: try again in a moment")
            if self._sample() is None:
                raise RecorderError("nothing to record yet: no vehicle state, target or images")
            self.episode = self.writer.start_episode(task)
            if self.rerun_dir is not None:
                self._rrd = EpisodeRrd(self.link, self.rerun_dir, self.episode.episode_index)
            if self.scene is not None:
                self.episode.add_event("scene", json.dumps(self.scene))
            self.success = None
            self.auto_stop_at = None
            self._status_seen = self.link.status_total
            self._stop = threading.Event()  # per episode: an old sampler never revives
            self._thread = threading.Thread(
                target=self._run, args=(self.episode, self._stop), name="recorder", daemon=True
            )
            self._thread.start()
            return self.episode.episode_index

    def auto_stop_due(self, now: float | None = None) -> bool:
        """True once the task succeeded AUTO_STOP_S ago while recording."""
        t = time.monotonic() if now is None else now
        return self.recording and self.auto_stop_at is not None and t >= self.auto_stop_at

    def mark(self, success: bool) -> None:
        self.success = success
        if self.episode is not None:
            self.episode.add_event("marked", "success" if success else "failure")

    def event(self, kind: str, detail: str = "") -> None:
        if self.episode is not None:
            self.episode.add_event(kind, detail)

    def keep(self) -> int:
        """Stop and make the episode part of the dataset; returns its index."""
        ep = self._halt()
        index = ep.keep(success=self.success)
        self._close_rrd(keep=True)
        return index

    def keep_in_background(self, done: Callable[[int | None, str], None]) -> int:
        """Stop now; finish encoding and commit in a thread (UI callbacks must not wait on a
        codec: an e-stop could be queued behind them). ``done(index or None, message)`` runs
        when it is finished. Returns the episode's index."""
        with self._lock:
            ep, sampler = self._detach()
            success = self.success
            rrd, self._rrd = self._rrd, None

        def finish() -> None:
            try:
                if sampler is not None:
                    sampler.join()  # it may be waiting on a full encoder queue
                index = ep.keep(success=success)
                if rrd is not None:
                    rrd.close(keep=True)
                done(index, "")
            except DatasetError as exc:
                if rrd is not None:
                    rrd.close(keep=False)
                done(None, str(exc))
            finally:
                self._finishing = None

        self._finishing = threading.Thread(target=finish, name="recorder-keep", daemon=True)
        self._finishing.start()
        return ep.episode_index

    def wait_finished(self, timeout: float = 60.0) -> None:
        t = self._finishing
        if t is not None:
            t.join(timeout)

    def discard(self) -> None:
        with self._lock:
            ep, sampler = self._detach()
        ep.discard()  # aborting the encoders first frees a sampler blocked on a full queue
        if sampler is not None:
            sampler.join(timeout=5.0)
        self._close_rrd(keep=False)

    def rerecord(self, task: str) -> int:
        """Throw the current take away and start the same episode again."""
        if self.episode is not None:
            self.discard()
        return self.start(task)

    def close(self) -> None:
        """Stop; an unfinished episode is discarded (it was never part of the dataset), one
        being saved is finished first."""
        if self.episode is not None:
            self.discard()
        self.wait_finished()

    def _close_rrd(self, *, keep: bool) -> None:
        rrd, self._rrd = self._rrd, None
        if rrd is not None:
            rrd.close(keep=keep)

    def _detach(self) -> tuple[EpisodeRecorder, threading.Thread | None]:
        """Stop sampling (without waiting) and hand over the episode; call with the lock."""
        ep = self.episode
        if ep is None:
            raise RecorderError("not recording")
        self._stop.set()
        self.episode = None
        return ep, self._thread

    def _halt(self) -> EpisodeRecorder:
        with self._lock:
            ep, sampler = self._detach()
        if sampler is not None:
            sampler.join()
        return ep

    # --- sampling --------------------------------------------------------------------------
    def _sample(self) -> tuple[dict, dict] | None:
        """A row from what is newest now (None: something is missing); ``start`` asks this."""
        return self._row_at(time.monotonic(), self.command())

    def _row_at(self, t: float, cmd: EEPose | None) -> tuple[dict, dict] | None:
        """The row for monotonic time ``t``: each stream's newest message that had arrived by
        then, from the link's timed histories (None: a stream has nothing that old)."""
        state = self.link.state.at(t)
        streams = [self.link.cameras.get(n) for n in self.cameras]
        frames = [None if s is None else s.at(t) for s in streams]
        if not isinstance(state, msg.VehicleState) or cmd is None:
            return None
        if any(not isinstance(f, msg.CameraFrame) for f in frames):
            return None
        tel = self.link.telemetry.at(t)
        tel = tel if isinstance(tel, msg.Telemetry) else None
        lat = self.link.latency.samples
        values = frame_values(
            cmd,
            state,
            solve_ms=tel.solve_ms if tel else np.nan,
            solver_status=tel.solver_status if tel else None,
            l1_wrench=tel.l1_wrench if tel else [np.nan] * 6,
            latency_ms=lat[-1] if lat else np.nan,
        )
        images = {
            f"observation.images.{n}": f.jpeg  # type: ignore[union-attr]
            for n, f in zip(self.cameras, frames, strict=True)
        }
        return values, images

    def _run(self, ep: EpisodeRecorder, stop: threading.Event) -> None:
        """Slot k of the episode is monotonic time t0 + k/FPS. Rows are built LAG_S behind real
        time from the link's timed histories, so a sampler the machine starved for a while
        catches up with every slot's own data instead of losing rows. The command is sampled
        on every wake and held between wakes (it is the one stream with no history of its
        own): across a stall, the slots inside it carry the command from before it."""
        if self.rt_priority > 0:
            take_realtime_priority(self.rt_priority, "recorder sampler")
        period = 1.0 / FPS
        commands: deque[tuple[float, EEPose]] = deque(maxlen=HISTORY_LEN)
        t0 = time.monotonic()
        first = self.command()
        if first is not None:
            commands.append((t0, first))
        k = 0
        while True:
            stopping = stop.is_set()
            now = time.monotonic()
            cmd = self.command()
            if cmd is not None:
                commands.append((now, cmd))
            horizon = now if stopping else now - LAG_S  # at stop: everything up to now
            while t0 + k * period <= horizon:
                t = t0 + k * period
                k += 1
                self.slots += 1
                i = bisect_right(commands, t, key=lambda e: e[0])
                row = self._row_at(t, commands[i - 1][1] if i else None)
                if row is None:
                    self.late_samples += 1  # a slot older than what the histories keep
                    continue
                try:
                    ep.add_frame(*row)
                except DatasetError as exc:
                    ep.add_event("error", str(exc))
                    return
            self._log_statuses(ep)
            rrd = self._rrd
            if rrd is not None:
                rrd.poll()
            if stopping:
                return
            stop.wait(max(0.0, t0 + k * period + LAG_S - time.monotonic()))

    def _log_statuses(self, ep: EpisodeRecorder) -> None:
        total, statuses = self.link.status_total, list(self.link.statuses)
        for st in statuses[len(statuses) - min(total - self._status_seen, len(statuses)) :]:
            if st.code == msg.StatusCode.MODE_CHANGED:
                ep.add_event("mode", st.reason)
            elif st.code == msg.StatusCode.TASK_SUCCESS:
                ep.add_event("task_success", st.reason)
                self.success = True
                if self.auto_stop_at is None:
                    self.auto_stop_at = time.monotonic() + AUTO_STOP_S
            elif not st.accepted:
                ep.add_event("rejected", f"[{st.code}] {st.reason}")
            elif st.reason.startswith("e-stop"):
                ep.add_event("estop", st.reason)
        self._status_seen = total


class EpisodeRrd:
    """One episode as a Rerun recording (``monitor.MonitorLog`` over the same link), in a file
    that is removed when the episode is discarded."""

    def __init__(self, link: VehicleLink, folder: Path, index: int) -> None:
        import rerun as rr
        from flyinghand.groundstation.monitor import MonitorLog, blueprint

        folder.mkdir(parents=True, exist_ok=True)
        self.path = folder / f"episode_{index:06d}.rrd"
        self.rec = rr.RecordingStream("flyinghand", recording_id=f"episode-{index:06d}")
        self.rec.set_sinks(
            rr.FileSink(str(self.path)), default_blueprint=blueprint(sorted(link.cameras))
        )
        self.log = MonitorLog(link, self.rec)
        self._lock = threading.Lock()

    def poll(self) -> None:
        with self._lock:
            if self.rec is not None:
                self.log.poll()

    def close(self, *, keep: bool) -> None:
        with self._lock:
            rec, self.rec = self.rec, None
        if rec is None:
            return
        rec.flush(timeout_sec=5.0)
        rec.disconnect()
        if not keep:
            self.path.unlink(missing_ok=True)
