"""The live view (``fly --live``): a real WebSocket client speaking Foxglove's protocol (subprotocol
``foxglove.sdk.v1``) subscribes during a flight and receives the flight: the advertised channels carry the
MCAP log's topics and JSON schemas, and the ``/pose`` frames show the vehicle where it is (ENU: up positive,
~1 m after a 1 m takeoff)."""

from __future__ import annotations

import asyncio
import json
import struct
from pathlib import Path

import pytest
from mcap.reader import make_reader

from flightsvc.api import FlightService
from flightsvc.errors import ConfigError
from flightsvc.telemetry.live import parse_live_address

websockets = pytest.importorskip("websockets")
pytest.importorskip("foxglove")


def test_address_parsing() -> None:
    assert parse_live_address(None) == ("127.0.0.1", 8765)
    assert parse_live_address(":9000") == ("127.0.0.1", 9000)
    assert parse_live_address("0.0.0.0:1") == ("0.0.0.0", 1)
    with pytest.raises(ConfigError, match="HOST:PORT"):
        parse_live_address("here:there")
    with pytest.raises(ConfigError, match="give a log path"):
        FlightService.simulate("crazyflie21", link="memory", live="127.0.0.1:0")


@pytest.mark.sitl
def test_foxglove_client_receives_the_flight(tmp_path: Path) -> None:
    log = tmp_path / "live.mcap"
    got: dict[str, list[dict]] = {"/pose": [], "/reference": []}
    advertised: dict[str, dict] = {}

    async def client(url: str, stop: asyncio.Event) -> None:
        async with websockets.connect(url, subprotocols=["foxglove.sdk.v1"]) as ws:
            subs: dict[int, str] = {}
            while not stop.is_set():
                try:
                    m = await asyncio.wait_for(ws.recv(), 0.5)
                except TimeoutError:
                    continue
                if isinstance(m, str):
                    d = json.loads(m)
                    if d.get("op") == "advertise":
                        new = []
                        for ch in d["channels"]:
                            advertised[ch["topic"]] = ch
                            if ch["topic"] in got:
                                sid = len(subs) + 1
                                subs[sid] = ch["topic"]
                                new.append({"id": sid, "channelId": ch["id"]})
                        if new:
                            await ws.send(json.dumps({"op": "subscribe", "subscriptions": new}))
                elif m[0] == 0x01:  # message data: opcode, subscription id, log time, payload
                    sid, _t = struct.unpack_from("<IQ", m, 1)
                    got[subs[sid]].append(json.loads(m[13:]))

    async def fly() -> None:
        async with FlightService.simulate("crazyflie21", link="memory", log=log, live="127.0.0.1:0") as svc:
            assert svc.live is not None
            stop = asyncio.Event()
            task = asyncio.create_task(client(svc.live.url, stop))
            await svc.takeoff(1.0)
            await svc.follow("hover:time_s=3", controller="lqi")
            await asyncio.sleep(0.5)
            stop.set()
            await task

    asyncio.run(fly())
    assert len(got["/pose"]) > 50 and len(got["/reference"]) > 50, {k: len(v) for k, v in got.items()}
    last = got["/pose"][-1]["pose"]["position"]
    assert abs(last["z"] - 1.0) < 0.1 and abs(last["x"]) < 0.1 and abs(last["y"]) < 0.1, last  # ENU, up +
    # the same channels and schemas as the log
    schemas = {}
    with open(log, "rb") as f:
        for sch, ch, _msg in make_reader(f).iter_messages():
            schemas.setdefault(ch.topic, sch)
    for topic in ("/pose", "/reference", "/setpoint", "/events"):
        ch = advertised[topic]
        assert ch["encoding"] == "json" and ch["schemaName"] == schemas[topic].name, topic
        assert json.loads(ch["schema"]) == json.loads(schemas[topic].data), topic
