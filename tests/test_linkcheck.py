"""A SocketCAN link against the bench's bus: read from the kernel, never reconfigured."""

from __future__ import annotations

from hil.transport.linkcheck import LinkInfo, link_info, problems

NOMINAL, DATA = 1_000_000, 5_000_000


def can0(**kw) -> LinkInfo:
    base = dict(name="can0", exists=True, kind="can", up=True, mtu=72, state="ERROR-ACTIVE",
                bitrate=NOMINAL, data_bitrate=DATA, fd=True)
    return LinkInfo(**{**base, **kw})


def test_a_link_set_up_as_the_bus_has_no_problem():
    assert problems(can0(), NOMINAL, DATA, fd=True) == []
    assert problems(LinkInfo("vcan0", True, "vcan", True, 72), NOMINAL, DATA, fd=True) == []


def test_each_problem_is_one_line_with_its_remedy():
    (down,) = problems(can0(up=False), NOMINAL, DATA, True)
    assert down.startswith("can0 is down") and "ip link set can0 up" in down
    (rate,) = problems(can0(bitrate=500_000), NOMINAL, DATA, True)
    assert "500000 bit/s nominal" in rate and "bitrate 1000000 dbitrate 5000000 fd on" in rate
    (drate,) = problems(can0(data_bitrate=2_000_000), NOMINAL, DATA, True)
    assert "2000000 bit/s in the data phase" in drate
    no_fd = problems(can0(fd=False, mtu=16), NOMINAL, DATA, True)
    assert any("MTU 16" in p for p in no_fd) and any("not in CAN FD mode" in p for p in no_fd)
    (off,) = problems(can0(state="BUS-OFF"), NOMINAL, DATA, True)
    assert "BUS-OFF" in off
    (vmtu,) = problems(LinkInfo("vcan0", True, "vcan", True, 16), NOMINAL, DATA, True)
    assert "ip link set vcan0 mtu 72" in vmtu
    assert problems(LinkInfo("vcan0", True, "vcan", True, 16), NOMINAL, DATA, fd=False) == []
    (none,) = problems(LinkInfo("can7", False), NOMINAL, DATA, True)
    assert "no interface can7" in none


def test_link_info_reads_sysfs(tmp_path):
    (tmp_path / "vcan9").mkdir()
    (tmp_path / "vcan9" / "flags").write_text("0xc0\n")      # IFF_NOARP | IFF_RUNNING, not UP
    (tmp_path / "vcan9" / "mtu").write_text("72\n")
    info = link_info("vcan9", root=tmp_path)
    assert info.exists and not info.up and info.mtu == 72 and info.kind == "vcan"
    assert not link_info("vcan8", root=tmp_path).exists
