"""Enumerations of the bus, read from the DBC's value tables (VAL_), never retyped.

Each enum is an :class:`enum.IntEnum` built from one signal's value table; a member's name is the
DBC label in upper case (``"command_timeout"`` -> ``EcuFault.COMMAND_TIMEOUT``). Code names values
by label, so a renamed or missing label fails at import instead of meaning another number, as
opendbc's ``CANDefine.dv`` does. numba kernels take ``int(Enum.MEMBER)`` as module constants.
"""

from __future__ import annotations

from enum import IntEnum

from hil.contract.codec import load_database


def value_enum(enum_name: str, message: str, signal: str) -> type[IntEnum]:
    """The value table of ``message.signal`` as an IntEnum named ``enum_name``."""
    choices = load_database().get_message_by_name(message).get_signal_by_name(signal).choices
    if not choices:
        raise LookupError(f"the DBC has no value table for {message}.{signal}")
    return IntEnum(enum_name, {str(label).upper(): int(value) for value, label in choices.items()})


def label(enum_value: IntEnum) -> str:
    """The DBC label of an enum member (``EcuState.SAFE`` -> ``"safe"``)."""
    return enum_value.name.lower()


def label_of(enum: type[IntEnum], value: int) -> str:
    """The DBC label of ``value`` in ``enum``, or the number itself when the table has none
    (a received value outside the value table, shown as it came)."""
    try:
        return label(enum(value))
    except ValueError:
        return str(value)


#: Each bench node's heartbeat message, by the node's name in lower case (the DBC's sender of
#: every HEARTBEAT_* message), in the DBC's order: {"plant": "HEARTBEAT_PLANT", ...}.
HEARTBEATS: dict[str, str] = {m.senders[0].lower(): m.name for m in load_database().messages
                              if m.name.startswith("HEARTBEAT_") and m.senders}
#: Heartbeat STATE of every bench node (the three heartbeats share one table).
NodeState = value_enum("NodeState", "HEARTBEAT_PLANT", "STATE")
#: BENCH_CONTROL.COMMAND, .SCENARIO and .CLOCK.
Command = value_enum("Command", "BENCH_CONTROL", "COMMAND")
Scenario = value_enum("Scenario", "BENCH_CONTROL", "SCENARIO")
Clock = value_enum("Clock", "BENCH_CONTROL", "CLOCK")
#: GAP_CMD.MODE.
Mode = value_enum("Mode", "GAP_CMD", "MODE")
#: ECU_STATUS.STATE and .FAULT.
EcuState = value_enum("EcuState", "ECU_STATUS", "STATE")
EcuFault = value_enum("EcuFault", "ECU_STATUS", "FAULT")


def scenario_of(case: str) -> Scenario:
    """BENCH_CONTROL.SCENARIO of a configuration case: the value the DBC labels with its name."""
    try:
        return Scenario[case.upper()]
    except KeyError:
        raise ValueError(f"case {case!r} has no BENCH_CONTROL.SCENARIO label in the DBC "
                         f"(labelled: {', '.join(label(s) for s in Scenario)})") from None


def case_of(scenario: int) -> str:
    """The case a BENCH_CONTROL.SCENARIO value names; ``ValueError`` for a value without a label."""
    try:
        return label(Scenario(scenario))
    except ValueError:
        raise ValueError(f"BENCH_CONTROL.SCENARIO {scenario} has no label in the DBC") from None
