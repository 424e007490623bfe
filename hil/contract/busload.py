"""Bus budget: worst-case load of the DBC's cyclic frames, and the value ranges signals must cover.

Worst-case frame length, 11-bit identifier, n data bytes.

Classic CAN (Davis, Burns, Bril, Lukkien, "Controller Area Network (CAN) schedulability analysis:
refuted, revisited and revised", Real-Time Systems 35, 2007): the bits from SOF to the end of the
CRC are bit-stuffed: SOF 1 + ID 11 + RTR 1 + IDE 1 + r0 1 + DLC 4 + data 8n + CRC 15 = 34 + 8n.
After five equal bits a stuff bit is inserted, and the stuff bit begins the next run, so the worst
case is one stuff bit after the first 5 bits and after every 4 more: floor((34 + 8n - 1) / 4).
Unstuffed tail: CRC delimiter 1, ACK slot 1, ACK delimiter 1, EOF 7, interframe space 3 = 13.
Total 8n + 47 + floor((34 + 8n - 1) / 4) bits at the bit rate.

CAN FD (ISO 11898-1:2015 frame format, same worst-case stuffing argument):

- Dynamic stuffing covers SOF to the end of the data field. Arbitration-phase part, at the nominal
  rate: SOF 1 + ID 11 + RRS 1 + IDE 1 + FDF 1 + res 1 + BRS 1 = 17 bits (BRS counted whole at
  the nominal rate, conservative). Data-phase part: ESI 1 + DLC 4 + data 8n = 5 + 8n bits.
  Worst-case dynamic stuff bits over the 22 + 8n bits: s = floor((22 + 8n - 1) / 4), of which at
  most floor((17 - 1) / 4) = 4 fall in the arbitration phase; they are charged there (the slower
  rate), the other s - 4 at the data rate.
- The CRC field is not dynamically stuffed: stuff count 4 bits + CRC (17 bits for n <= 16, 21 bits
  above) carry fixed stuff bits, one before the stuff count and one after every 4 bits:
  6 for CRC17 (4 + 17 = 21 bits), 7 for CRC21 (25 bits). All at the data rate.
- Tail at the nominal rate (the switch back happens inside the CRC delimiter, charged whole):
  CRC delimiter 1 + ACK 1 + ACK delimiter 1 + EOF 7 + IFS 3 = 13 bits.

Time = (17 + 4 + 13) / f_nominal + (5 + 8n + s - 4 + 4 + CRC + fixed stuff) / f_data.
Every FD frame of the DBC uses the bit-rate switch.

The load of a message is its worst-case frame time divided by its cycle time; the total is the sum
(each frame sent once per cycle, no retransmissions). A message sent on event (the diagnostic
ISO-TP frames) has no cycle time; its worst case is one frame every ``GenMsgDelayTime`` (the
smallest gap between two of its frames, the attribute of the DBC), which its senders keep: the
ECU's ISO-TP flow control asks the tester for STmin = that gap and the ECU sends its consecutive
frames no faster, one request is served at a time (docs/diagnostics.md). Request and response
are both charged at that rate at once, though UDS is half duplex (a bound, not an estimate).
"""

from __future__ import annotations

import math
from typing import Any

from cantools.database import Database, Message

from hil.config_types import BusConfig, Config

FD_ARBITRATION_BITS = 17       # SOF, ID, RRS, IDE, FDF, res, BRS
FD_CONTROL_DATA_BITS = 5       # ESI, DLC (data phase, before the data bytes)
TAIL_BITS = 13                 # CRC delimiter, ACK slot, ACK delimiter, EOF, IFS
STUFF_COUNT_BITS = 4
DELAY_ATTRIBUTE = "GenMsgDelayTime"


def classic_frame_bits(n: int) -> int:
    """Worst-case bits of a classic CAN frame with an 11-bit id and ``n`` <= 8 data bytes."""
    return 8 * n + 47 + (34 + 8 * n - 1) // 4


def fd_frame_time(n: int, nominal_bitrate: float, data_bitrate: float) -> float:
    """Worst-case duration [s] of a CAN FD frame with an 11-bit id and ``n`` data bytes."""
    stuff = (FD_ARBITRATION_BITS + FD_CONTROL_DATA_BITS + 8 * n - 1) // 4
    stuff_arbitration = min(stuff, (FD_ARBITRATION_BITS - 1) // 4)
    crc, fixed_stuff = (17, 6) if n <= 16 else (21, 7)
    nominal_bits = FD_ARBITRATION_BITS + stuff_arbitration + TAIL_BITS
    data_bits = (FD_CONTROL_DATA_BITS + 8 * n + stuff - stuff_arbitration
                 + STUFF_COUNT_BITS + crc + fixed_stuff)
    return nominal_bits / nominal_bitrate + data_bits / data_bitrate


def frame_time(message: Message, cfg_bus: BusConfig) -> float | None:
    """Worst-case frame time [s] of ``message`` on the configured bus; None if it cannot be sent
    there (an FD frame on a classic bus)."""
    if message.is_fd:
        return fd_frame_time(message.length, cfg_bus.bitrate, cfg_bus.data_bitrate) \
            if cfg_bus.fd else None
    return classic_frame_bits(message.length) / cfg_bus.bitrate if message.length <= 8 else None


def min_interval_ms(message: Message) -> int | None:
    """``GenMsgDelayTime`` of an event message [ms] (the smallest gap between two of its frames),
    None when the DBC gives none."""
    attrs = message.dbc.attributes if message.dbc is not None else {}
    delay = attrs.get(DELAY_ATTRIBUTE)
    return int(delay.value) if delay is not None and int(delay.value) > 0 else None


def bus_load(db: Database, cfg_bus: BusConfig) -> dict[str, Any]:
    """Per-message and total worst-case load (fraction of bus time) on the configured bus: a
    cyclic message once per cycle, an event message once per ``GenMsgDelayTime``."""
    rows, errors, total = [], [], 0.0
    for m in db.messages:
        t = frame_time(m, cfg_bus)
        interval = m.cycle_time or min_interval_ms(m)
        cycle = interval / 1000.0 if interval else None
        if t is None:
            errors.append(f"{m.name}: CAN FD frame of {m.length} bytes on a classic bus (bus.fd false)")
        load = t / cycle if t is not None and cycle else 0.0
        total += load
        rows.append({"name": m.name, "id": m.frame_id, "length": m.length, "fd": bool(m.is_fd),
                     "cycle_ms": interval, "event": not m.cycle_time, "senders": list(m.senders),
                     "receivers": sorted(m.receivers), "frame_us": None if t is None else t * 1e6,
                     "load": load})
    return {"bitrate": cfg_bus.bitrate, "data_bitrate": cfg_bus.data_bitrate,
            "fd": cfg_bus.fd, "messages": rows, "total": total, "errors": errors}


def required_ranges(cfg: Config) -> dict[tuple[str, str], tuple[float, float]]:
    """Conservative static bounds ``(message, signal) -> (lo, hi)`` the DBC ranges must cover.

    A first, physics-based version until simulated extremes are fed in: road amplitude A (largest
    bump, or 0.05 m for other profiles), road velocity pi*A*v/L (steepest Hanning bump); positions
    within 2A (overshoot of a second-order response at most 100 %), velocities within 2 road
    velocities, deflection and Vx by the triangle inequality; accelerations from the force balance
    with every term at its bound; valve-core force as the pressure on the unbalanced stem, doubled
    for the flow force.
    """
    veh, dmp, road = cfg.vehicle, cfg.damper, cfg.road
    speed = road.speed
    bumps = road.bumps if road.profile == "bumps" else ()
    amp = max((b.height for b in bumps), default=0.05)
    v_road = max((math.pi * b.height * speed / b.length for b in bumps), default=1.0)
    pos, vel = 2 * amp, 2 * v_road
    defl, vx = 2 * pos, 2 * vel
    f_damper = dmp.c_max * vx
    acc_body = (veh.ks * defl + f_damper) / veh.ms
    acc_wheel = (veh.ks * defl + f_damper + veh.kp * (pos + amp)
                 + veh.cp * (vel + v_road)) / veh.mr
    area = math.pi / 4
    dp = f_damper / (area * dmp.bellows_diameter ** 2)
    f_valve = 2 * dp * area * dmp.stem_diameter ** 2
    ticks = math.ceil(cfg.simulation.duration / cfg.bench.tick)
    sym = {("PLANT_STATE", "YS"): pos, ("PLANT_STATE", "YR"): pos,
           ("PLANT_STATE", "DYS"): vel, ("PLANT_STATE", "DYR"): vel,
           ("PLANT_STATE", "VX"): vx, ("PLANT_STATE", "DEFLECTION"): defl,
           ("PLANT_STATE", "ACC_BODY"): acc_body, ("PLANT_STATE", "ACC_WHEEL"): acc_wheel,
           ("PLANT_ROAD", "ROAD_HEIGHT"): amp, ("PLANT_ROAD", "ROAD_VELOCITY"): v_road,
           ("ECU_STATUS", "F_VALVE"): f_valve,
           ("ECU_STATUS", "F_PZT"): cfg.valve.force_limit}
    out = {key: (-v, v) for key, v in sym.items()}
    gap = (dmp.gap_min, dmp.gap_max)
    out.update({("GAP_CMD", "GAP_REF"): gap, ("ECU_STATUS", "GAP"): gap,
                ("GAP_CMD", "C_OPT"): (dmp.c_min, dmp.c_max),
                ("PLANT_ROAD", "DISTANCE"): (0.0, speed * cfg.simulation.duration)})
    out.update({(m, "TICK"): (0, ticks) for m in ("PLANT_STATE", "PLANT_ROAD", "GAP_CMD", "ECU_STATUS")})
    return out
