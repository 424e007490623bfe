"""A SocketCAN link's state and bit timing, as the kernel has them, against what the bench needs.

The bench never reconfigures a link: setting bit rates needs privileges and would change a bus
other devices share. It reads the link from the kernel — up or down and its MTU from sysfs, a CAN
controller's state, bit rates and control modes from netlink through ``ip -details -json link
show`` (iproute2) — and says in one line what is wrong and the command that would fix it.
"""

from __future__ import annotations

import json
import shutil
import subprocess
from dataclasses import dataclass
from pathlib import Path

SYS_NET = Path("/sys/class/net")
IFF_UP = 0x1
CANFD_MTU = 72
#: Controller states in which a CAN controller takes part in the bus (``ip -d link``'s names).
ACTIVE_STATES = ("ERROR-ACTIVE", "ERROR-WARNING")


@dataclass(frozen=True)
class LinkInfo:
    """One network interface as the kernel describes it."""

    name: str
    exists: bool
    kind: str | None = None          #: ``vcan``, ``can`` (a controller), ``vxcan``, ...
    up: bool = False                 #: administratively up (IFF_UP)
    mtu: int | None = None           #: 16: classic CAN only, 72: CAN FD
    state: str | None = None         #: a controller's: ERROR-ACTIVE, ERROR-PASSIVE, BUS-OFF, STOPPED
    bitrate: int | None = None       #: nominal bit rate [bit/s] (controllers only)
    data_bitrate: int | None = None  #: CAN FD data bit rate [bit/s]
    fd: bool | None = None           #: the controller's FD mode (ctrlmode FD)


def link_info(name: str, root: Path = SYS_NET) -> LinkInfo:
    """What the kernel says of the interface ``name`` (``exists`` False where there is none)."""
    base = root / name
    if not base.exists():
        return LinkInfo(name, exists=False)
    flags = int((base / "flags").read_text(), 16)
    mtu = int((base / "mtu").read_text())
    details = _ip_details(name)
    info = details.get("linkinfo", {})
    data = info.get("info_data", {})
    kind = info.get("info_kind") or ("vcan" if name.startswith("vcan") else None)
    ctrlmode = data.get("ctrlmode")
    return LinkInfo(
        name, True, kind=kind, up=bool(flags & IFF_UP), mtu=mtu, state=data.get("state"),
        bitrate=data.get("bittiming", {}).get("bitrate"),
        data_bitrate=data.get("data_bittiming", {}).get("bitrate"),
        fd=None if ctrlmode is None else "FD" in ctrlmode)


def _ip_details(name: str) -> dict:
    """``ip -details -json link show NAME``'s record, or {} without iproute2."""
    ip = shutil.which("ip") or next((p for p in ("/sbin/ip", "/usr/sbin/ip") if Path(p).exists()), None)
    if ip is None:
        return {}
    try:
        out = subprocess.run([ip, "-details", "-json", "link", "show", name], capture_output=True,
                             text=True, timeout=10, check=True).stdout
        doc = json.loads(out)
    except (OSError, subprocess.SubprocessError, ValueError):
        return {}
    return doc[0] if isinstance(doc, list) and doc else {}


def problems(info: LinkInfo, bitrate: int, data_bitrate: int, fd: bool) -> list[str]:
    """What keeps ``info`` from carrying the bench's bus (``bitrate``, ``data_bitrate``, ``fd``:
    the bus configuration), each in one line with its remedy; [] when nothing does."""
    n = info.name
    if not info.exists:
        return [f"there is no interface {n} (`ip link show` lists the CAN links; a virtual one: "
                f"`ip link add dev {n} type vcan && ip link set {n} mtu 72 up`)"]
    setup = (f"`ip link set {n} type can bitrate {bitrate}"
             + (f" dbitrate {data_bitrate} fd on" if fd else "") + "`")
    found = []
    if not info.up:
        found.append(f"{n} is down: `ip link set {n} up`" + (f" (after {setup})" if info.kind == "can"
                                                              else ""))
    if fd and info.mtu is not None and info.mtu < CANFD_MTU:
        found.append(f"{n} carries no CAN FD frames (MTU {info.mtu}); the DBC's frames are CAN FD: "
                     + (f"{setup}" if info.kind == "can" else f"`ip link set {n} mtu 72`"))
    if info.kind == "can":
        if info.up and info.state not in ACTIVE_STATES and info.state is not None:
            found.append(f"{n}'s controller is {info.state}: it does not take part in the bus "
                         f"(`ip link set {n} down && ip link set {n} up` restarts it)")
        if info.bitrate is not None and info.bitrate != bitrate:
            found.append(f"{n} runs at {info.bitrate} bit/s nominal, the bench's bus at {bitrate}: "
                         f"{setup}")
        if fd and info.fd is False:
            found.append(f"{n} is not in CAN FD mode: {setup}")
        if fd and info.data_bitrate is not None and info.data_bitrate != data_bitrate:
            found.append(f"{n} runs at {info.data_bitrate} bit/s in the data phase, the bench's "
                         f"bus at {data_bitrate}: {setup}")
    return found


def check_link(name: str, bitrate: int, data_bitrate: int, fd: bool) -> list[str]:
    """:func:`problems` of the interface ``name`` as the kernel has it now."""
    return problems(link_info(name), bitrate, data_bitrate, fd)
