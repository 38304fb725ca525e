import msgspec
import pytest
from flyinghand.shared import messages as msg
from flyinghand.shared.keys import Keys
from flyinghand.shared.transport import TransportConfig, TransportConfigError, zenoh_config


def test_round_trip_keeps_every_field():
    t = msg.EETarget(
        seq=7, stamp=1.5, ee_pos=(0.1, 0.2, 1.3), ee_quat=(1, 0, 0, 0), gripper=0.5, source="gizmo"
    )
    assert msg.decode(msg.encode(t), msg.EETarget) == t
    f = msg.CameraFrame(camera="ee", width=640, height=480, jpeg=b"\xff\xd8abc", capture_stamp=2.0)
    assert msg.decode(msg.encode(f), msg.CameraFrame).jpeg == b"\xff\xd8abc"


def test_garbage_and_wrong_type_are_named():
    with pytest.raises(msg.MessageError, match="not a valid EETarget"):
        msg.decode(b"\x00garbage", msg.EETarget)
    with pytest.raises(msg.MessageError, match="missing required field `ee_pos`"):
        msg.decode(msg.encode(msg.ModeCommand(request="arm")), msg.EETarget)
    bad = msgspec.msgpack.encode({"schema": 1, "ee_pos": [0, 0]})
    with pytest.raises(msg.MessageError, match="ee_pos"):
        msg.decode(bad, msg.EETarget)


def test_unknown_mode_request_is_rejected():
    bad = msgspec.msgpack.encode({"schema": 1, "request": "fly_away"})
    with pytest.raises(msg.MessageError, match="request"):
        msg.decode(bad, msg.ModeCommand)


def test_schema_mismatch_is_named():
    t = msg.EETarget(schema=99, ee_pos=(0, 0, 1))
    with pytest.raises(msg.MessageError, match="schema 99"):
        msg.decode(msg.encode(t), msg.EETarget)


def test_keys_refuse_wildcards():
    assert Keys("uam1").ee_target == "flyinghand/uam1/cmd/ee_target"
    with pytest.raises(ValueError, match="vehicle id"):
        Keys("uam/*")


def test_transport_defaults_are_safe_and_bad_endpoints_named():
    cfg = TransportConfig()
    assert cfg.mode == "peer" and not cfg.multicast_scouting
    z = zenoh_config(TransportConfig(listen=("tcp/127.0.0.1:7447",)))
    assert "127.0.0.1:7447" in z.get_json("listen/endpoints")
    assert z.get_json("scouting/multicast/enabled") == "false"
    with pytest.raises(TransportConfigError, match="'127.0.0.1:7447' is not of the form"):
        zenoh_config(TransportConfig(listen=("127.0.0.1:7447",)))
    with pytest.raises(TransportConfigError, match="client mode needs"):
        zenoh_config(TransportConfig(mode="client"))
