"""Seeded defects of the emulated ECU (``hil ecu --defect NAME``): each one breaks one stated
behaviour of docs/ecu_interface.md, so that the acceptance suite can show it catches it.

A defect is a flag in :class:`Defects`, read by the firmware's handlers; the clean ECU has none.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

from hil.contract.codec import RxPolicy


@dataclass(frozen=True)
class Defects:
    accept_bad_crc: bool = False         # uses GAP_CMD frames whose CRC fails
    ignore_frozen_counter: bool = False  # uses GAP_CMD frames whose counter did not advance
    late_safe: bool = False              # command watchdog at 4x safe_after_cycles
    stuck_safe: bool = False             # never leaves SAFE
    gap_stuck: bool = False              # keeps the first reference it applied
    slow_tracking: bool = False          # reference through a 10 ms first-order lag
    wrong_heartbeat_cycle: bool = False  # an extra HEARTBEAT_ECU every half cycle
    wrong_data_id: bool = False          # ECU_STATUS protected with a wrong DataID
    late_answer: bool = False            # ECU_STATUS sent 1.5 periods after its PLANT_STATE
    babble: bool = False                 # ECU_STATUS repeated BABBLE_FRAMES times per period
    never_safe: bool = False             # never enters SAFE (so never leaves it either)
    crash: bool = False                  # stops at its first PLANT_STATE: sends nothing more
    dtc_never_confirmed: bool = False    # a DTC is pending, never confirmed
    clear_not_clearing: bool = False     # ClearDiagnosticInformation answers, clears nothing
    security_bypassed: bool = False      # calibration written and routines run while locked
    wrong_nrc: bool = False              # NRC requestOutOfRange (0x31) sent as generalReject (0x10)
    late_response: bool = False          # every UDS answer 1.5 P2 after its request

    @classmethod
    def from_names(cls, names: list[str] | tuple[str, ...] = ()) -> Defects:
        """The defects named; ``ValueError`` for an unknown name."""
        unknown = sorted(set(names) - set(DEFECT_NAMES))
        if unknown:
            raise ValueError(f"unknown ECU defect {', '.join(unknown)} "
                             f"(known: {', '.join(DEFECT_NAMES)})")
        return cls(**dict.fromkeys(names, True))

    @property
    def rx_policy(self) -> RxPolicy:
        return RxPolicy(drop_bad_crc=not self.accept_bad_crc,
                        drop_repeated=not self.ignore_frozen_counter)

    @property
    def names(self) -> list[str]:
        return [f.name for f in fields(self) if getattr(self, f.name)]


CLEAN = Defects()
DEFECT_NAMES = tuple(f.name for f in fields(Defects))
#: ``late_safe``: the command watchdog's limit is this many times the stated one.
LATE_SAFE_FACTOR = 4
#: ``slow_tracking``: time constant of the lag on the reference [s].
SLOW_TRACKING_TAU = 10e-3
#: ``late_answer``: the answer leaves this many periods after its PLANT_STATE.
LATE_ANSWER_PERIODS = 1.5
#: ``babble``: copies of ECU_STATUS per period.
BABBLE_FRAMES = 10
#: ``wrong_data_id``: the DataID used for ECU_STATUS is the DBC's XOR this.
WRONG_DATA_ID_XOR = 0x0101
