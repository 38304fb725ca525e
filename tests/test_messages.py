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
    bad = msgspec.msgpack.encode({"schema": msg.SCHEMA_VERSION, "ee_pos": [0, 0]})
    with pytest.raises(msg.MessageError, match="ee_pos"):
        msg.decode(bad, msg.EETarget)


def test_unknown_mode_request_is_rejected():
    bad = msgspec.msgpack.encode({"schema": msg.SCHEMA_VERSION, "request": "fly_away"})
    with pytest.raises(msg.MessageError, match="request"):
        msg.decode(bad, msg.ModeCommand)


def test_schema_mismatch_is_named():
    t = msg.EETarget(schema=99, ee_pos=(0, 0, 1))
    with pytest.raises(msg.SchemaMismatch, match="schema 99"):
        msg.decode(msg.encode(t), msg.EETarget)
    # Another schema whose fields do not fit this build's is still a schema mismatch...
    other = msgspec.msgpack.encode({"schema": 99, "ee_pos": "somewhere"})
    with pytest.raises(
        msg.SchemaMismatch, match=f"schema 99, this build speaks {msg.SCHEMA_VERSION}"
    ):
        msg.decode(other, msg.EETarget)


@pytest.mark.parametrize(
    "payload",
    [
        msgspec.msgpack.encode({"schema": "1", "ee_pos": [0, 0, 1]}),  # wrong type at $.schema
        msgspec.msgpack.encode("a string, not a map"),
        msgspec.msgpack.encode([1, 2, 3]),
        b"\xc1",
    ],
)
def test_a_payload_of_the_wrong_type_is_malformed_not_a_schema_mismatch(payload):
    # ...but a wrong type anywhere, the schema field included, is malformed.
    with pytest.raises(msg.MessageError) as err:
        msg.decode(payload, msg.EETarget)
    assert not isinstance(err.value, msg.SchemaMismatch)


def test_errors_never_echo_a_payload():
    huge = msgspec.msgpack.encode({"schema": msg.SCHEMA_VERSION, "request": "x" * 50_000})
    with pytest.raises(msg.MessageError) as err:
        msg.decode(huge, msg.ModeCommand)
    assert "Invalid enum value" in str(err.value)
    assert len(str(err.value)) < 160
    assert msg.bounded("a\x00b\nc" + "z" * 500) == "a?b?c" + "z" * 194 + "…"
    assert len(msg.bounded("z" * 500)) == msg.MAX_REASON_CHARS
    assert msg.bounded("short") == "short"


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


def test_a_solve_is_accepted_unless_the_controller_fell_back():
    from flyinghand.shared.messages import FALLBACK, solve_accepted

    for status in ("", "ok", "success", "max_iter"):  # max_iter: RTI's fixed iteration count
        assert solve_accepted(status), status
    assert not solve_accepted(f"{FALLBACK}max_iter")
    assert not solve_accepted(f"{FALLBACK}error_3")


def test_solver_status_codes_keep_outcome_and_whether_it_was_flown():
    from flyinghand.shared.messages import FALLBACK, SOLVER_STATUSES, solver_status_code

    def name(status: str) -> str:
        return SOLVER_STATUSES[solver_status_code(status)]

    assert name("") == "none"
    assert name("max_iter") == "max_iter" and name("ok") == "ok"
    assert name(f"{FALLBACK}nan") == "fallback:nan"
    assert name("error_7") == "error" and name(f"{FALLBACK}error_7") == "fallback:error"
    assert len(set(SOLVER_STATUSES)) == len(SOLVER_STATUSES)
