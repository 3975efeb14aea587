"""The live view: a real Foxglove WebSocket server (foxglove-sdk) on loopback, and a real WebSocket
client (websockets) that speaks the Foxglove WebSocket protocol: it reads the advertised channels,
subscribes, and decodes and validates what arrives. Then the whole daemon serving it."""

from __future__ import annotations

import asyncio
import contextlib
import json
import socket
import struct
import time
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import jsonschema  # type: ignore[import-untyped]
import pytest
import websockets

from service.recording import channels
from service.recording.live import LiveView
from service.tracking.telemetry import TrackerStep
from service.tracking.types import Pose2D, WheelSpeeds
from tests.daemon_harness import straight_config

SUBPROTOCOL = "foxglove.sdk.v1"
_MESSAGE_DATA = 0x01


def make_step(i: int) -> TrackerStep:
    return TrackerStep(
        t_s=0.01 * i, dt_s=0.01, pose=Pose2D(0.01 * i, 0.02, 0.1), pose_measured_monotonic_s=100.0 + 0.01 * i,
        desired=Pose2D(0.01 * i, 0.0, 0.0), v_d_mps=1.0, w_d_radps=0.0, e_D_m=0.0, e_L_m=-0.02,
        e_theta_rad=-0.1, v_s_mps=0.01, beta_rad=0.02, v_c_raw_mps=1.0, w_c_raw_radps=0.1, v_c_mps=1.0,
        w_c_radps=0.1, limited_by=(), wheels=WheelSpeeds(9.5, 10.5), finished=False, controller="discrete")


class FoxgloveClient:
    """The client side of the Foxglove WebSocket protocol, as the Foxglove app speaks it."""

    def __init__(self, ws: Any) -> None:
        self.ws = ws
        self.channels: dict[str, dict[str, Any]] = {}
        self._by_subscription: dict[int, str] = {}
        self.validators: dict[str, jsonschema.Draft202012Validator] = {}

    async def advertised(self, timeout_s: float = 10.0) -> dict[str, dict[str, Any]]:
        while not self.channels:
            message = await asyncio.wait_for(self.ws.recv(), timeout_s)
            if isinstance(message, str):
                body = json.loads(message)
                if body["op"] == "advertise":
                    self.channels = {c["topic"]: c for c in body["channels"]}
        return self.channels

    async def subscribe(self, *topics: str) -> None:
        subscriptions = []
        for n, topic in enumerate(topics, start=len(self._by_subscription) + 1):
            channel = self.channels[topic]
            self._by_subscription[n] = topic
            self.validators[topic] = jsonschema.Draft202012Validator(json.loads(channel["schema"]))
            subscriptions.append({"id": n, "channelId": channel["id"]})
        await self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subscriptions}))

    async def messages(self, timeout_s: float = 10.0) -> AsyncIterator[tuple[str, int, dict[str, Any]]]:
        """(topic, log time ns, message) of each MessageData frame, validated against its schema."""
        while True:
            frame = await asyncio.wait_for(self.ws.recv(), timeout_s)
            if isinstance(frame, str):
                continue  # status, advertise of channels added later
            opcode, subscription, log_time_ns = struct.unpack_from("<BIQ", frame)
            assert opcode == _MESSAGE_DATA
            topic = self._by_subscription[subscription]
            message = json.loads(frame[13:])
            self.validators[topic].validate(message)
            yield topic, log_time_ns, message


@contextlib.asynccontextmanager
async def connected(port: int) -> AsyncIterator[FoxgloveClient]:
    async with websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=[SUBPROTOCOL], max_size=None) as ws:
        assert ws.subprotocol == SUBPROTOCOL
        yield FoxgloveClient(ws)


def test_the_live_view_advertises_the_log_channels_and_streams_decodable_messages() -> None:
    async def main() -> None:
        live = LiveView(port=0)
        live.open()
        try:
            path = [(0.0, 0.0), (3.0, 0.0), (3.0, 2.0)]
            # written before anyone connects: the planned path is sent again to late clients
            live.write(channels.TOPIC_PLANNED_PATH, channels.planned_path_message(path, time.time_ns()))
            async with connected(live.port) as client:
                advertised = await client.advertised()
                assert set(advertised) == set(channels.CHANNELS)  # the log's channels, the log's schemas
                for topic, channel in advertised.items():
                    spec = channels.CHANNELS[topic]
                    assert channel["schemaName"] == spec.schema_name
                    assert channel["encoding"] == "json" and channel["schemaEncoding"] == "jsonschema"
                    assert json.loads(channel["schema"]) == json.loads(spec.schema_bytes())
                await client.subscribe("/tracker/step", "/pose", "/tf", "/path/planned", "/state", "/can/rx")
                await asyncio.sleep(0.2)  # the server applies the subscription on its own threads
                steps = [make_step(i) for i in range(50)]
                t0_ns = time.time_ns()
                for n, step in enumerate(steps):
                    live.write_step(step, log_time_ns=t0_ns + n * 10_000_000)
                live.write("/state", channels.state_message(1.0, "arming", "tracking", "armed"))
                frame = {"t_monotonic_s": 5.0, "lag_s": 0.0, "arbitration_id": 0x29, "dlc": 8, "data_hex": "00" * 8,
                         "is_error_frame": False, "is_remote_frame": False, "node_id": 1}
                live.tap("/can/rx", frame)
                got: dict[str, list[tuple[int, dict[str, Any]]]] = {}
                async for topic, log_time_ns, message in client.messages():
                    got.setdefault(topic, []).append((log_time_ns, message))
                    if len(got.get("/tracker/step", [])) == len(steps) and "/state" in got \
                            and "/path/planned" in got and "/can/rx" in got:
                        break
            assert [channels.step_from_message(m) for _, m in got["/tracker/step"]] == steps
            assert [t for t, _ in got["/tracker/step"]] == [t0_ns + n * 10_000_000 for n in range(50)]
            assert len(got["/pose"]) == len(steps) and got["/pose"][0][1]["frame_id"] == "local_ned"
            assert channels.planned_path_from_message(got["/path/planned"][0][1]) == path
            assert got["/state"][0][1]["to_state"] == "tracking"
            # raw traffic in the log's layout (a batch), valid against the schema the channel advertises
            [(_, batch)] = got["/can/rx"]
            jsonschema.Draft202012Validator(channels.CHANNELS["/can/rx"].schema).validate(batch)
            assert channels.raw_records(batch, "/can/rx") == [frame]
        finally:
            live.close()
        live.close()  # twice is safe

    asyncio.run(main())


def test_a_stuck_client_holds_nothing_up() -> None:
    """A client that subscribes and never reads: writing goes on, and another client still gets the stream."""
    async def main() -> None:
        live = LiveView(port=0, client_backlog_messages=64, queue_max_messages=256)
        live.open()
        try:
            async with connected(live.port) as stuck, connected(live.port) as fresh:
                await stuck.advertised()
                await stuck.subscribe("/tracker/step", "/pose", "/desired_pose", "/tf")
                await fresh.advertised()
                await fresh.subscribe("/tracker/step")
                await asyncio.sleep(0.2)
                for i in range(20_000):  # far more than the stuck client's backlog and the queue
                    live.write_step(make_step(i))
                    if i % 1000 == 0:
                        await asyncio.sleep(0)  # let the fresh client's reader run
                for _ in range(500):  # the queue drops what does not fit; wait for the rest to go out
                    if live.stats().queue_depth == 0:
                        break
                    await asyncio.sleep(0.01)
                live.write_step(make_step(99_999))
                last = None
                async for _, _, message in fresh.messages():
                    last = channels.step_from_message(message)
                    if last.t_s == pytest.approx(999.99):
                        break
                assert last is not None and last.t_s == pytest.approx(999.99)
            stats = live.stats()
            assert stats.messages_sent > 0 and stats.messages_dropped > 0  # dropped, counted, never waited
        finally:
            live.close()

    asyncio.run(main())


def test_a_busy_port_is_a_clear_error_naming_the_address() -> None:
    from service.recording.live import LiveViewError

    with socket.socket() as holder:
        holder.bind(("127.0.0.1", 0))
        holder.listen()
        port = holder.getsockname()[1]
        with pytest.raises(LiveViewError, match=f"127.0.0.1:{port}"):
            LiveView(port=port).open()


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return int(probe.getsockname()[1])


def test_neurotrack_run_serves_the_live_view_of_its_run(tmp_path: Path) -> None:
    """The embedded demo daemon on a short path; a Foxglove client watches it from start to stop."""
    from service.cli import run_daemon
    from service.config import CONFIG_DIR, DaemonConfig, parse_model
    from tests.daemon_harness import merge

    port = _free_port()
    data = merge(straight_config(), {"live": {"enabled": True, "host": "127.0.0.1", "port": port},
                                     "can": {"channel": "test-live-0"}})
    config = parse_model(DaemonConfig, data, "test config")

    async def watch() -> dict[str, list[dict[str, Any]]]:
        seen: dict[str, list[dict[str, Any]]] = {}
        for _ in range(200):  # until the daemon serves
            try:
                async with connected(port) as client:
                    await client.advertised()
                    await client.subscribe("/tracker/step", "/state", "/path/planned", "/wheels/command")
                    with contextlib.suppress(TimeoutError, websockets.ConnectionClosed):
                        async for topic, _, message in client.messages(timeout_s=5.0):
                            seen.setdefault(topic, []).append(message)
                    return seen
            except OSError:
                await asyncio.sleep(0.05)
        return seen

    async def main() -> tuple[Any, dict[str, list[dict[str, Any]]]]:
        watcher = asyncio.create_task(watch())
        summary = await run_daemon(config, CONFIG_DIR, "test", "test config")
        return summary, await watcher

    summary, seen = asyncio.run(main())
    assert summary.exit_code == 0, summary.ended_by
    assert seen.get("/tracker/step"), "no step reached the live client"
    assert any(m["to_state"] == "stopping" for m in seen["/state"])
    assert channels.planned_path_from_message(seen["/path/planned"][0]) == [(0.0, 0.0), (3.0, 0.0)]
    # the stopping ramp after tracking is streamed too
    assert [m for m in seen["/wheels/command"] if m["state"] == "stopping"]


def test_the_live_address_comes_from_the_config_or_the_command_line() -> None:
    from service.cli import _with_live_address
    from service.config import ConfigError, DaemonConfig, parse_model

    config = DaemonConfig()
    assert (config.live.enabled, config.live.host, config.live.port) == (True, "127.0.0.1", 8765)
    served = _with_live_address(config, "127.0.0.2:9000")
    assert (served.live.enabled, served.live.host, served.live.port) == (True, "127.0.0.2", 9000)
    assert not _with_live_address(config, None).live.enabled
    with pytest.raises(ConfigError, match="HOST:PORT"):
        _with_live_address(config, "9000")
    with pytest.raises(ConfigError, match=r"live\.host"):
        parse_model(DaemonConfig, {"live": {"host": "rover.local"}}, "rover.yaml")
