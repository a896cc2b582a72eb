"""The uSkin WebSocket client against a fake xela_server on 127.0.0.1: both encodings, several sensors,
the rotation mapping, taring, stale frames, malformed frames, gaps and reconnection."""

import json
import time

import numpy as np
import pytest

from fakes.xela_server import FakeXelaServer, idle_source
from ttnpb.config import ConfigError, from_dict
from ttnpb.robot.mycobot.config import XelaConfig
from ttnpb.robot.mycobot.xela import (
    RAW_ZERO,
    StaleFrameError,
    XelaClient,
    XelaError,
    XelaFrameError,
    decode_data,
    from_pad_order,
    parse_message,
    to_pad_order,
)
from ttnpb.sensor.layout import TAXEL_XY_MM, as_grid
from ttnpb.sim.config import SensorConfig

FAST = dict(tare_duration=0.2, min_tare_frames=5, connect_timeout=2.0, reconnect_interval=0.05)


def _client(server, **overrides):
    config = from_dict(XelaConfig, {"port": server.port, **FAST, **overrides})
    return XelaClient(config)


def _pressed(sensor_id):
    """Sensor 1: taxel 0 (front left) pressed 300 counts in z and sheared +40 along pad x; sensor 2 idle."""
    raw = idle_source(sensor_id)
    if sensor_id == 1:
        raw[0, 2] += 300.0
        raw[0, 0] += 40.0
    return raw


# -- parsing ---------------------------------------------------------------------------------------


def test_both_data_encodings_decode_to_the_same_counts():
    counts = (RAW_ZERO + np.arange(72) - 36).astype(int)
    hex_text = ",".join(f"{c:04X}" for c in counts)
    assert np.array_equal(decode_data(hex_text, "s"), decode_data(counts.tolist(), "s"))
    assert decode_data(hex_text, "s").shape == (24, 3)
    assert decode_data(hex_text, "s")[1, 0] == RAW_ZERO - 33  # x of taxel 1 is the 4th value


@pytest.mark.parametrize(
    "entry, field",
    [
        ({"taxels": 24, "data": "zz12," * 71 + "8000"}, "data"),
        ({"taxels": 24, "data": [32768] * 70}, "data"),
        ({"taxels": 24, "data": [32768] * 71 + ["a"]}, "data"),
        ({"taxels": 24, "data": {"x": 1}}, "data"),
        ({"taxels": 16, "data": [32768] * 72}, "taxels"),
        ({"taxels": 24}, "'data'"),
    ],
)
def test_malformed_sensor_entries_name_the_field(entry, field):
    text = json.dumps({"message": 1, "time": 1.0, "sensors": 1, "1": entry})
    with pytest.raises(XelaFrameError, match=field):
        parse_message(text, 1)


def test_malformed_messages_are_clear_errors():
    with pytest.raises(XelaFrameError, match="not JSON"):
        parse_message("{nope", 1)
    with pytest.raises(XelaFrameError, match="message: expected a JSON object, got list"):
        parse_message(json.dumps([1, 2]), 1)
    with pytest.raises(XelaFrameError, match=r"message\['1'\]: expected an object, got list"):
        parse_message(json.dumps({"message": 1, "1": [32768] * 72}), 1)
    for bad, seen in ((65536, "32768..65536"), (-1, "-1..32768")):
        with pytest.raises(XelaFrameError, match=rf"counts must lie in 0..65535, got {seen}"):
            parse_message(json.dumps({"message": 1, "1": {"data": [32768] * 71 + [bad]}}), 1)
    with pytest.raises(XelaFrameError, match=r"no sensor '3'.*\['1', '2'\]"):
        parse_message(json.dumps({"message": 1, "1": {}, "2": {}}), 3)
    with pytest.raises(XelaFrameError, match="message.time"):
        parse_message(json.dumps({"message": 1, "time": "noon", "1": {"data": [32768] * 72}}), 1)


def test_welcome_message_is_not_a_frame():
    assert parse_message(json.dumps({"message": "Welcome", "version": "1.7.6"}), 1) is None
    assert parse_message(json.dumps({"type": "welcome"}), 1) is None


# -- mapping onto the pad --------------------------------------------------------------------------


@pytest.mark.parametrize("rotation", [0, 1, 2, 3])
def test_rotation_round_trips(rotation):
    values = np.random.default_rng(rotation).normal(size=(24, 3))
    assert np.allclose(to_pad_order(from_pad_order(values, rotation), rotation), values)


def test_half_turn_maps_the_first_streamed_taxel_to_the_last_pad_taxel_and_flips_shear():
    streamed = np.zeros((24, 3))
    streamed[0] = (5.0, 7.0, 100.0)
    pad = to_pad_order(streamed, 2)
    assert np.argmax(pad[:, 2]) == 23
    assert np.allclose(pad[23], (-5.0, -7.0, 100.0))


def test_quarter_turn_moves_taxels_and_their_forces_alike():
    """Force vectors turn with the grid: feed the taxels' own pad positions as in-plane 'forces'; after a
    quarter turn each streamed value must equal that taxel's position in the turned (6 x 4) grid."""
    as_vectors = np.zeros((24, 3))
    as_vectors[:, 0] = TAXEL_XY_MM[:, 0] / 7.24  # in taxel pitches, so both grids share one unit
    as_vectors[:, 1] = TAXEL_XY_MM[:, 1] / 7.17
    streamed = from_pad_order(as_vectors, 1)
    rows, cols = np.divmod(np.arange(24), 4)  # the streamed grid is 6 rows of 4
    expected = np.stack([1.5 - cols, 2.5 - rows], axis=1)  # same convention: column -> -x, row -> -y
    assert np.allclose(streamed[:, :2], expected)


# -- the live client -------------------------------------------------------------------------------


@pytest.mark.parametrize("encoding", ["hex", "list"])
def test_client_reads_the_configured_sensor_and_tares(encoding):
    with FakeXelaServer(sensors=(1, 2), encoding=encoding, source=_pressed) as server:
        for sensor_id in (1, 2):
            with _client(server, sensor_id=sensor_id) as client:
                raw = client.read_latest(max_age=0.1).raw
                assert np.allclose(raw, _pressed(sensor_id))
                client.tare()
                assert np.allclose(client.baseline, _pressed(sensor_id))
                assert np.allclose(client.read_latest(0.1).forces, 0.0)
                assert client.server_welcome is not None and client.server_welcome["message"] == "Welcome"


def test_units_are_gain_times_signed_counts_above_the_baseline():
    with FakeXelaServer(source=idle_source) as server, \
            _client(server, gain=0.5, axis_signs=[1, -1, 1]) as client:
        client.tare()
        server.source = _pressed
        time.sleep(0.05)
        forces = client.read_latest(0.1).forces
    assert forces[0, 2] == pytest.approx(0.5 * 300.0)
    assert forces[0, 0] == pytest.approx(0.5 * 40.0)
    assert np.allclose(np.delete(forces, 0, axis=0), 0.0)


def test_rotation_setting_puts_the_press_on_the_right_pad_taxel():
    with FakeXelaServer(rotation=2, source=_pressed) as server, _client(server, rotation=2) as client:
        raw = client.read_latest(0.1).raw
    assert np.argmax(raw[:, 2]) == 0  # the server turned the grid; the client turned it back
    assert as_grid(raw[:, 2])[0, 0] == raw[0, 2]


def test_stale_frame_is_an_error_and_the_stream_recovers_from_a_gap():
    with FakeXelaServer() as server, _client(server) as client:
        client.read_latest(0.1)
        server.pause(0.35)
        time.sleep(0.25)
        with pytest.raises(StaleFrameError, match="ms old"):
            client.read_latest(0.1)
        assert client.age() > 0.1
        time.sleep(0.25)
        assert client.read_latest(0.1).age < 0.1


def _wait_until(condition, timeout=5.0):
    deadline = time.monotonic() + timeout
    while not condition() and time.monotonic() < deadline:
        time.sleep(0.02)
    return condition()


def test_frames_that_keep_arriving_late_are_stale_by_the_server_time_stamps():
    """A backlog in the server or the network: frames keep arriving, each stamped longer before it
    arrives; their arrival time alone made them look fresh."""
    with FakeXelaServer() as server, _client(server) as client:
        frame = server.frame
        backlog = {"s": 0.0}

        def late_frame():  # stamped ``backlog`` seconds before it is sent
            message = json.loads(frame())
            message["time"] -= backlog["s"]
            return json.dumps(message)

        server.frame = late_frame
        assert _wait_until(lambda: client.stats.frames > 5)
        assert client.read_latest(0.1).age < 0.1
        backlog["s"] = 0.3
        assert _wait_until(lambda: client.stats.lag > 0.25), client.stats.lag
        with pytest.raises(StaleFrameError, match=r"ms old .*frames arrive later than the server stamped "
                           r"them .*a step back of the server's clock: taring again takes a new reference"):
            client.read_latest(0.1)
        assert client.stats.frames > 5 and client.age() > 0.25  # they did arrive, each 0.3 s late
        backlog["s"] = 0.0
        assert _wait_until(lambda: client.age() < 0.05)
        assert client.read_latest(0.1).age < 0.1
        # the clocks' offset cancels: a server whose clock is an hour behind is not late. Its frames look an
        # hour late against the reference from before the step until a taring takes a new one; the wait lets
        # the frames stamped before the step, still in flight, arrive before it (else one of them would set
        # the new reference and every frame after the step would look late)
        backlog["s"] = 3600.0
        assert _wait_until(lambda: client.stats.lag > 3000.0), client.stats.lag
        client.tare(0.2)  # a new reference
        assert client.read_latest(0.1).age < 0.1


def test_client_reconnects_after_a_drop():
    with FakeXelaServer() as server, _client(server) as client:
        server.drop_connections()
        deadline = time.monotonic() + 2.0
        while server.connections < 2 and time.monotonic() < deadline:
            time.sleep(0.02)
        time.sleep(0.1)
        assert server.connections >= 2
        assert client.stats.reconnects >= 1
        assert client.read_latest(0.1).age < 0.1


def test_malformed_frames_are_skipped_counted_and_reported():
    with FakeXelaServer() as server, _client(server) as client:
        for _ in range(3):
            server.inject(json.dumps({"message": 9, "1": {"taxels": 24, "data": "12,34"}}))
        time.sleep(0.15)
        assert client.stats.malformed == 3
        assert "expected 72 values" in client.stats.last_error
        assert client.read_latest(0.1).age < 0.1  # good frames keep coming


def test_no_server_fails_to_connect_with_a_clear_error():
    with FakeXelaServer() as server:
        port = server.port
    config = from_dict(XelaConfig, {"port": port, "connect_timeout": 0.3})
    with pytest.raises(XelaError, match=f"127.0.0.1:{port}.*xela_server"):
        XelaClient(config).connect()


def test_taring_without_frames_fails():
    with FakeXelaServer() as server, _client(server) as client:
        server.pause(1.5)
        time.sleep(0.05)
        with pytest.raises(XelaError, match=r"uSkin taring: only 1 frames in 0.5 s \(need 5\)"):
            client.tare(0.5)  # the newest frame counts once, not at each of the ten waits for another


def test_taring_averages_every_new_frame_of_its_duration():
    calls = {1: 0}

    def drifting(sensor_id):  # z of every taxel one count higher at each frame
        calls[sensor_id] = calls.get(sensor_id, 0) + 1
        raw = idle_source(sensor_id)
        raw[:, 2] += calls[sensor_id]
        return raw

    with FakeXelaServer(source=drifting) as server, _client(server) as client:
        client.read_latest(0.1)
        before = calls[1]
        baseline = client.tare(0.3)  # about 30 frames at 100 Hz
        after = calls[1]
    offset = baseline[:, 2] - idle_source(1)[:, 2]
    assert after - before >= 10
    assert np.allclose(offset, offset[0])
    # their mean: half way through the taring (the last frame alone would be at its end)
    assert abs(offset[0] - (before + after) / 2) < (after - before) / 4, (before, offset[0], after)
    np.testing.assert_allclose(baseline[:, :2], idle_source(1)[:, :2])


def test_config_rejects_bad_values_naming_the_field():
    with pytest.raises(ConfigError, match="skin.rotation"):
        from_dict(XelaConfig, {"rotation": 4}, "skin")
    with pytest.raises(ConfigError, match=r"axis_signs\[1\]"):
        from_dict(XelaConfig, {"axis_signs": [1, 2, 1]}, "skin")
    with pytest.raises(ConfigError, match="unknown key"):
        from_dict(XelaConfig, {"sensor": 1}, "skin")
    assert XelaConfig(units_per_newton=200.0).max_taxel_force == pytest.approx(600.0)  # 3 N


def test_default_force_calibration_matches_the_simulated_skin():
    assert XelaConfig().units_per_newton == SensorConfig().gain  # mean Fz 200 = 5 N in both
