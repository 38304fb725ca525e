"""Recording episodes from a live link: the onboard service (twin, realtime, cameras at 30 Hz)
in a child process, the recorder sampling it at 50 Hz over Zenoh on 127.0.0.1."""

import json
import os
import time

import numpy as np
import pyarrow.parquet as pq
import pytest
from flyinghand.groundstation.dataset.check import check_dataset, dataset_info
from flyinghand.groundstation.dataset.layout import EPISODES_PATH, data_path
from flyinghand.groundstation.recorder import MODES, EpisodeRecording, RecorderError
from flyinghand.shared.pose import EEPose


@pytest.fixture(scope="module")
def link():
    from flyinghand.groundstation.link import VehicleLink
    from flyinghand.shared.transport import TransportConfig
    from flyinghand.webui.app import onboard_process

    with onboard_process("--start", "hover", "--camera-rate", "30") as (_, endpoint):
        os.nice(2)  # the sampler and encoders yield to the onboard loop on these two cores
        link = VehicleLink(TransportConfig(connect=(endpoint,)))
        try:
            deadline = time.monotonic() + 60
            while time.monotonic() < deadline and len(link.cameras) < 2:
                time.sleep(0.1)
            assert len(link.cameras) == 2, "no camera frames from the onboard service"
            yield link
        finally:
            link.close()


COMMAND = EEPose.of((0.4, 0.1, 1.1), (1.0, 0.0, 0.0, 0.0), 0.25)
CAMS = {"base": (480, 640), "ee": (480, 640)}


def test_records_commanded_action_measured_state_and_both_cameras(link, tmp_path):
    rec = EpisodeRecording(tmp_path, link, lambda: COMMAND, CAMS)
    t0 = time.monotonic()
    assert rec.start("rotate_valve") == 0
    time.sleep(2.0)
    link.send_mode("estop")  # an event during the episode
    time.sleep(0.5)
    elapsed = time.monotonic() - t0  # start to stop (keep then waits for the encoders)
    assert rec.keep() == 0
    assert check_dataset(tmp_path) == []
    info = dataset_info(tmp_path)
    assert info["cameras"] == ["observation.images.base", "observation.images.ee"]
    assert rec.late_samples == 0
    assert abs(info["frames"] - elapsed * 50) <= 3  # every 50 Hz slot from start to keep
    t = pq.read_table(data_path(tmp_path, 0))
    action = np.stack(t.column("action").to_numpy(zero_copy_only=False))
    assert np.allclose(action, [0.4, 0.1, 1.1, 1.0, 0.0, 0.0, 0.0, 0.25])
    state = np.stack(t.column("observation.state").to_numpy(zero_copy_only=False))
    assert np.ptp(state[:, 2]) > 0 and not np.allclose(state[:, :3], COMMAND.pos, atol=1e-3)
    modes = [MODES[int(m)] for m in t.column("mode").to_pylist()]  # shape [1]: a scalar
    assert modes[-1] == "ESTOP" and modes[0] != "ESTOP"
    events = json.loads(pq.read_table(tmp_path / EPISODES_PATH).column("events")[0].as_py())
    assert any(e["kind"] == "estop" for e in events), events


def test_a_stalled_sampler_catches_up_with_each_slots_own_data(link, tmp_path):
    """The machine starves the sampler for 0.6 s (here: one row takes that long to hand over);
    the slots inside the stall are still recorded, each from the state that had arrived by its
    own time, so nothing is lost and the stall does not show as repeated rows."""
    rec = EpisodeRecording(tmp_path, link, lambda: COMMAND, CAMS)
    t0 = time.monotonic()
    rec.start("peg_in_hole")
    add_frame = rec.episode.add_frame
    calls = []

    def stalling(values, images):
        calls.append(time.monotonic())
        if len(calls) == 20:
            time.sleep(0.6)
        add_frame(values, images)

    rec.episode.add_frame = stalling
    time.sleep(2.0)
    elapsed = time.monotonic() - t0
    assert rec.keep() == 0
    assert rec.late_samples == 0
    info = dataset_info(tmp_path)
    assert abs(info["frames"] - elapsed * 50) <= 3
    t = pq.read_table(data_path(tmp_path, 0))
    stamps = t.column("timestamp").to_numpy()
    assert np.allclose(np.diff(stamps), 0.02)
    base = np.stack(t.column("observation.base_pose").to_numpy(zero_copy_only=False))
    stall = base[20:50]  # the slots recorded in the burst after the stall
    repeats = np.sum(np.all(np.diff(stall, axis=0) == 0, axis=1))
    # A sampler that took the newest state on waking would repeat all 29; a few repeats are a
    # loaded machine delivering the 100 Hz state in bursts (5 seen beside a full core).
    assert repeats <= 10, f"{repeats} of 29 rows in the stall repeat the row before"


def test_discard_rerecord_and_refusals(link, tmp_path):
    rec = EpisodeRecording(tmp_path, link, lambda: COMMAND, CAMS)
    rec.start("pick_and_place")
    with pytest.raises(RecorderError, match="already recording"):
        rec.start("pick_and_place")
    time.sleep(0.5)
    assert rec.rerecord("pick_and_place") == 0  # the first take is gone, same index
    time.sleep(0.5)
    rec.mark(success=False)
    assert rec.keep() == 0
    with pytest.raises(RecorderError, match="not recording"):
        rec.keep()
    assert dataset_info(tmp_path)["episodes"] == 1
    assert pq.read_table(tmp_path / EPISODES_PATH).column("success").to_pylist() == [False]
    nothing = EpisodeRecording(tmp_path / "b", link, lambda: None, CAMS)
    with pytest.raises(RecorderError, match="nothing to record yet"):
        nothing.start("pick_and_place")


def test_task_success_from_onboard_marks_the_take_and_stops_it_a_few_seconds_later(link, tmp_path):
    """A TASK_SUCCESS status, stored by the link as its status subscriber stores what onboard
    publishes (the transport of statuses is tested in test_zenoh_integration), marks the episode
    a success and makes it due to stop AUTO_STOP_S later."""
    from flyinghand.groundstation.recorder import AUTO_STOP_S
    from flyinghand.shared import messages as msg

    rec = EpisodeRecording(tmp_path, link, lambda: COMMAND, CAMS)
    rec.start("peg_in_hole")
    time.sleep(0.3)
    status = msg.Status(
        seq=1,
        code=msg.StatusCode.TASK_SUCCESS,
        accepted=True,
        reason="task success",
        mode=msg.Mode.TRACKING,
    )
    sent = time.monotonic()
    link.statuses.append(status)
    link.status_total += 1
    while time.monotonic() - sent < AUTO_STOP_S + 3 and not rec.auto_stop_due():
        time.sleep(0.02)
    waited = time.monotonic() - sent
    assert rec.auto_stop_due() and rec.success is True
    assert AUTO_STOP_S - 0.1 <= waited <= AUTO_STOP_S + 1.0
    assert rec.keep() == 0
    row = pq.read_table(tmp_path / EPISODES_PATH).to_pylist()[0]
    assert row["success"] is True
    assert any(e["kind"] == "task_success" for e in json.loads(row["events"]))


def test_a_kept_episode_gets_a_rerun_recording_that_rerun_verifies_a_discarded_one_none(
    link, tmp_path
):
    import subprocess

    from flyinghand.groundstation.monitor import _rerun_binary

    rec = EpisodeRecording(tmp_path, link, lambda: COMMAND, CAMS, rerun=True)
    rec.start("peg_in_hole")
    time.sleep(1.0)
    rec.discard()
    assert not (tmp_path / "rerun" / "episode_000000.rrd").exists()
    assert rec.start("peg_in_hole") == 0
    time.sleep(1.5)
    assert rec.keep() == 0
    rrd = tmp_path / "rerun" / "episode_000000.rrd"
    assert rrd.stat().st_size > 10_000  # poses and both cameras' JPEGs
    r = subprocess.run([_rerun_binary(), "rrd", "verify", str(rrd)], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr
    assert check_dataset(tmp_path) == []  # the dataset beside it is whole
