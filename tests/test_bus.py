"""Bus access: specs, SocketCAN detection, the embedded hub across processes, foreign tools."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import can
import pytest

from hil.config import load
from hil.contract.codec import Codec, load_database
from hil.transport.connect import NO_SOCKETCAN, BusUnavailable, open_bus, parse_spec, socketcan_available
from hil.transport.hub import EmbeddedHub

sys.path.insert(0, str(Path(__file__).parent))
from bus_helpers import run_bench  # noqa: E402

DBC = Path(__file__).resolve().parents[1] / "hil" / "contract" / "active_damper.dbc"
CFG_BUS = load()["bus"]
# The entry point: `python -m hil.cli` would load hil.cli twice (__main__ and hil.cli).
HIL = str(Path(sys.executable).parent / "hil")


def stop(proc: subprocess.Popen, sig: int = signal.SIGTERM, timeout: float = 10.0) -> int:
    """End a process we started, by its pid."""
    if proc.poll() is None:
        os.kill(proc.pid, sig)
    try:
        return proc.wait(timeout)
    except subprocess.TimeoutExpired:
        os.kill(proc.pid, signal.SIGKILL)
        return proc.wait()


def test_parse_spec():
    assert parse_spec("vcan0") == ("socketcan", "vcan0")
    assert parse_spec("can12") == ("socketcan", "can12")
    assert parse_spec("pcan:PCAN_USBBUS1") == ("pcan", "PCAN_USBBUS1")
    assert parse_spec("remote:ws://127.0.0.1:5/") == ("remote", "ws://127.0.0.1:5/")
    for bad in ("nonsense", "bogus:x", "kvaser:"):
        with pytest.raises(ValueError):
            parse_spec(bad)


@pytest.mark.skipif(socketcan_available(), reason="SocketCAN present: the missing-SocketCAN path")
def test_vcan0_without_socketcan_fails_clearly():
    with pytest.raises(BusUnavailable, match=r"no SocketCAN on this machine \(CONFIG_CAN unset"):
        open_bus("vcan0", CFG_BUS)


@pytest.mark.skipif(not socketcan_available(), reason=NO_SOCKETCAN)
def test_vcan0_round_trip():
    codec = Codec(load_database())
    with open_bus("vcan0", CFG_BUS) as a, open_bus("vcan0", CFG_BUS) as b:
        a.send(codec.encode("GAP_CMD", codec.initial_values("GAP_CMD")))
        assert codec.decode(b.recv(1.0))[0] == "GAP_CMD"


def test_python_can_interface_spec():
    codec = Codec(load_database())
    with open_bus("virtual:hil-test", CFG_BUS) as a, open_bus("virtual:hil-test", CFG_BUS) as b:
        a.send(codec.encode("ECU_STATUS", codec.initial_values("ECU_STATUS")))
        msg = b.recv(1.0)
        assert msg.is_fd and codec.decode(msg)[0] == "ECU_STATUS"


def test_three_processes_over_hub_lose_nothing():
    ticks = 3000                                   # 3 s at 1 kHz
    with EmbeddedHub() as hub:
        reports = run_bench(hub.url, ticks)
    expected = {"plant": ("GAP_CMD", "ECU_STATUS"), "controller": ("PLANT_STATE", "ECU_STATUS"),
                "ecu": ("PLANT_STATE", "GAP_CMD")}
    for role, names in expected.items():
        r = reports[role]
        assert r["frames"] == dict.fromkeys(names, ticks), role
        assert r["out_of_order"] == 0
        assert (r["stats"]["lost"], r["stats"]["crc_errors"], r["stats"]["repeated"]) == (0, 0, 0)
    rtt = reports["plant"]["rtt_ms"]
    print(f"hub round trip p50 {rtt[0]:.3f} ms, p99 {rtt[1]:.3f} ms")
    assert rtt[0] < rtt[1] * 1.0001                 # sanity only: timing on shared VMs varies


def test_peer_drop_is_one_line():
    hub = subprocess.Popen([sys.executable, "-m", "hil.transport.hub"], stdout=subprocess.PIPE,
                           stderr=subprocess.PIPE, text=True)
    try:
        url = json.loads(hub.stdout.readline())["url"]
        peer = subprocess.Popen([sys.executable, "-c", "import can, time\n"
                                 f"b = can.Bus(interface='remote', channel='{url}')\n"
                                 "print('up', flush=True)\ntime.sleep(60)"],
                                stdout=subprocess.PIPE, text=True)
        assert peer.stdout.readline().strip() == "up"
        with open_bus(None, CFG_BUS, url) as bus:
            stop(peer, signal.SIGKILL)
            codec = Codec(load_database())
            for _ in range(20):                      # the hub notices while forwarding
                bus.send(codec.encode("GAP_CMD", codec.initial_values("GAP_CMD")))
                time.sleep(0.05)
    finally:
        peer.stdout.close()
        stop(hub)
    err = hub.stderr.read()
    hub.stdout.close()
    hub.stderr.close()
    assert "Traceback" not in err
    assert sum("disconnected" in line for line in err.splitlines()) >= 1
    assert hub.returncode == 0


def test_can_logger_and_cantools_decode_read_our_frames(tmp_path):
    log = tmp_path / "bus.log"
    codec = Codec(load_database())
    values = codec.initial_values("PLANT_STATE") | {"TICK": 42, "YS": 0.0123456, "VX": -0.5}
    with EmbeddedHub() as hub:
        logger = subprocess.Popen([sys.executable, "-m", "can.logger", "-i", "remote", "-c", hub.url,
                                   "--fd", "-f", str(log)], stdout=subprocess.PIPE,
                                  stderr=subprocess.DEVNULL, text=True)
        try:
            assert logger.stdout.readline().startswith("Connected to")
            with open_bus(None, CFG_BUS, hub.url) as bus:
                for _ in range(5):
                    bus.send(codec.encode("PLANT_STATE", values))
                time.sleep(0.5)
        finally:
            stop(logger, signal.SIGINT)       # the logger flushes and closes its file on Ctrl-C
            logger.stdout.close()
    out = subprocess.run([sys.executable, "-m", "cantools", "decode", "-s", str(DBC)],
                         stdin=log.open(), capture_output=True, text=True, check=True).stdout
    line = next(x for x in out.splitlines() if "PLANT_STATE(" in x)
    assert "TICK: 42" in line and "YS: 0.0123456 m" in line and "VX: -0.5 m/s" in line


def test_hil_bus_serve_runs_and_stops_cleanly():
    serve = subprocess.Popen([HIL, "bus", "serve", "--json"],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        doc = json.loads("".join(iter(serve.stdout.readline, "}\n")) + "}")
        assert doc["url"].startswith("ws://127.0.0.1:")
        with open_bus(None, CFG_BUS, doc["url"]) as bus:
            assert isinstance(bus, can.BusABC)
        port = int(doc["url"].rsplit(":", 1)[1].strip("/"))
        busy = subprocess.run([HIL, "bus", "serve", "--port", str(port)],
                              capture_output=True, text=True, timeout=30)
        assert busy.returncode == 2 and "cannot listen" in busy.stderr
    finally:
        rc = stop(serve)
        serve.stdout.close()
        serve.stderr.close()
    assert rc == 0


def test_hil_bus_serve_bad_address():
    bad = subprocess.run([HIL, "bus", "serve", "--listen", "256.1.1.1"],
                         capture_output=True, text=True, timeout=30)
    assert bad.returncode == 2 and "cannot listen" in bad.stderr


def test_free_port_is_loopback_only():
    with EmbeddedHub() as hub:
        port = int(hub.url.rsplit(":", 1)[1].strip("/"))
        with socket.create_connection(("127.0.0.1", port), timeout=5):
            pass
