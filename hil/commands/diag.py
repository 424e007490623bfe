"""``hil diag``: the bench's UDS tester (ISO 14229 on ISO-TP) against the ECU on any bus:
``hil ecu`` on the embedded bus (alone or during ``hil run``) or a real ECU.

Sub-commands: ``identification``, ``dtc`` (with snapshots and extended data), ``clear``,
``read DID...``, ``write DID FIELD=VALUE...``, ``security``, ``routine NAME``, ``reset``. DIDs,
routines and DTCs by the names of hil/contract/diagnostics.yaml (or a number, ``0xF187``).
Exit 0 on a positive answer, 1 on a negative one (its code named) or none within P2/P2*, 2 for
bad input. ``--json``: one document on stdout.
"""

from __future__ import annotations

import argparse
import sys
from typing import Any

from hil.config import Config
from hil.transport.connect import BusUnavailable, add_bus_arguments, bus_from_args, open_bus

ACTIONS = ("identification", "dtc", "clear", "read", "write", "security", "routine", "reset")
IDENTIFICATION = ("part_number", "software_version", "serial_number")


def register(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    p = sub.add_parser("diag", help="UDS diagnostics of the ECU: identification, DTCs, DIDs, "
                                    "security, routines")
    dsub = p.add_subparsers(dest="diag_command", required=True, metavar="ACTION")

    def action(name: str, help_: str) -> argparse.ArgumentParser:
        a = dsub.add_parser(name, parents=[common], help=help_)
        add_bus_arguments(a)
        a.add_argument("--stack", choices=("user", "kernel"), default="user",
                       help="ISO-TP: can-isotp in this process (default, any bus), or the kernel's "
                            "(SocketCAN only)")
        a.set_defaults(func=run)
        return a

    action("identification", "part number, software version, serial number")
    d = action("dtc", "the DTCs by status mask, each with its snapshot and occurrence counter")
    d.add_argument("--mask", default="0xFF", help="status mask (default 0xFF: every bit)")
    c = action("clear", "ClearDiagnosticInformation: every DTC, or one (--dtc)")
    c.add_argument("--dtc", help="one DTC: its name (command_timeout) or code (0x500187)")
    r = action("read", "ReadDataByIdentifier")
    r.add_argument("dids", nargs="+", metavar="DID", help="names or numbers (0x0100)")
    w = action("write", "WriteDataByIdentifier (extended session, unlocked: done for you)")
    w.add_argument("did", metavar="DID")
    w.add_argument("values", nargs="+", metavar="FIELD=VALUE", help="every field of the DID")
    action("security", "extended session and SecurityAccess (seed and key)")
    t = action("routine", "RoutineControl start, and its result (extended session, unlocked)")
    t.add_argument("routine", metavar="NAME")
    action("reset", "ECUReset (hard): the ECU restarts through INIT")


def _number(text: str) -> int:
    return int(text, 0)


def _did(desc, text: str):
    from hil.cli import UsageError
    try:
        return desc.dids[_number(text)] if text[:1].isdigit() else desc.did(text)
    except (KeyError, ValueError):
        raise UsageError(f"unknown DID {text!r}; known: "
                         + ", ".join(f"{d.name} (0x{d.id:04X})" for d in desc.dids.values())) from None


def _show(field: str, value: Any) -> str:
    return f"{field}={value:.6g}" if isinstance(value, float) else f"{field}={value}"


def _dtc_doc(desc, dtc) -> dict[str, Any]:
    from firmware_sim.dtc import status_names
    spec = next((d for d in desc.dtcs if d.code == dtc.id), None)
    return {"code": f"0x{dtc.id:06X}", "label": spec.label if spec else None,
            "fault": spec.name if spec else None, "status": f"0x{dtc.status.get_byte_as_int():02X}",
            "status_bits": status_names(dtc.status.get_byte_as_int())}


def _unlocked(client, desc) -> None:
    client.change_session(desc.sessions["extended"])
    client.unlock_security_access(desc.security_level)


def _serve(args: argparse.Namespace, client, desc) -> tuple[dict[str, Any], list[str]]:
    """The action; ``(json document, text lines)``."""
    from hil.cli import UsageError
    act = args.diag_command
    if act in ("identification", "read"):
        dids = ([desc.did(n) for n in IDENTIFICATION] if act == "identification"
                else [_did(desc, t) for t in args.dids])
        values = client.read_data_by_identifier([d.id for d in dids]).service_data.values
        doc = {d.name: values[d.id] for d in dids}
        return doc, [f"{d.name} (0x{d.id:04X}): " + ", ".join(_show(k, v) for k, v in values[d.id].items())
                     + (f" {d.unit}" if d.unit else "") for d in dids]
    if act == "dtc":
        mask = _number(args.mask)
        found = client.get_dtc_by_status_mask(mask).service_data.dtcs
        rows, lines = [], []
        for dtc in found:
            row = _dtc_doc(desc, dtc)
            snap = client.get_dtc_snapshot_by_dtc_number(dtc.id, desc.snapshot_record).service_data.dtcs
            records = snap[0].snapshots if snap else []
            row["snapshot"] = {desc.dids[s.did].name: s.data for s in records}
            ext = client.get_dtc_extended_data_by_dtc_number(dtc.id, desc.extended_record).service_data.dtcs
            data = ext[0].extended_data[0].raw_data if ext and ext[0].extended_data else None
            row["occurrences"] = desc.extended_codec.decode(data)["occurrences"] if data else 0
            rows.append(row)
            lines.append(f"{row['label']} {row['code']} {row['fault']}: status {row['status']} "
                         f"({', '.join(row['status_bits'])}), occurrences {row['occurrences']}")
            if row["snapshot"]:
                lines.append("  snapshot: " + "; ".join(
                    f"{k} " + ", ".join(_show(f, v) for f, v in val.items())
                    for k, val in row["snapshot"].items()))
        return {"mask": f"0x{mask:02X}", "dtcs": rows}, lines or [f"no DTC matches mask 0x{mask:02X}"]
    if act == "clear":
        group = 0xFFFFFF
        if args.dtc:
            try:
                group = _number(args.dtc) if args.dtc[:1].isdigit() else desc.dtc(args.dtc).code
            except (KeyError, ValueError) as exc:
                raise UsageError(str(exc)) from None
        client.clear_dtc(group)
        return {"cleared": f"0x{group:06X}"}, [f"cleared 0x{group:06X}"]
    if act == "write":
        did = _did(desc, args.did)
        if not did.writable:
            raise UsageError(f"{did.name} is read only")
        try:
            given = dict(v.split("=", 1) for v in args.values)
            values = {f: float(given[f]) for f in did.codec.fields}
        except (KeyError, ValueError):
            raise UsageError(f"{did.name}: give every field as FIELD=VALUE: "
                             + ", ".join(did.codec.fields)) from None
        _unlocked(client, desc)
        client.write_data_by_identifier(did.id, values)
        return {did.name: values, "written": True}, [f"{did.name} (0x{did.id:04X}) written: {values}"]
    if act == "security":
        _unlocked(client, desc)
        return {"session": "extended", "unlocked": True}, ["extended session, security level "
                                                           f"{desc.security_level} unlocked"]
    if act == "routine":
        try:
            routine = desc.routine(args.routine)
        except KeyError as exc:
            raise UsageError(str(exc)) from None
        _unlocked(client, desc)
        resp = client.start_routine(routine.id)
        result = routine.result.decode(resp.service_data.routine_status_record)
        status = {0: "running", 1: "passed", 2: "failed"}.get(result["status"], str(result["status"]))
        doc = {"routine": routine.name, **result, "status": status}
        return doc, [f"{routine.name}: {status}, {result['steps_done']} steps, worst |GAP - ref| "
                     f"{result['worst_error'] * 1e6:.3g} µm"]
    if act == "reset":
        client.ecu_reset(1)
        return {"reset": "hard"}, ["ECUReset hard: the ECU restarts"]
    raise UsageError(f"unknown action {act}")


def run(args: argparse.Namespace, cfg: Config) -> int:
    import udsoncan.exceptions as ux

    from hil.cli import UsageError, print_json
    from hil.contract.diagnostics import load_description
    from hil.diag.client import connect, connect_kernel

    desc = load_description()
    name = f"hil diag {args.diag_command}"
    if not args.verbose:     # udsoncan logs each negative answer itself; the one line is ours
        import logging
        for logger in ("UdsClient", "Connection", "isotp", "PythonIsoTpConnection"):
            logging.getLogger(logger).setLevel(logging.CRITICAL + 1)
    try:
        spec, cfg_bus = bus_from_args(args, cfg.bus)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    if spec is None:
        raise UsageError("give --bus (udp_loopback:239.74.163.2:43113 as hil run prints it, vcan0, ...)")
    from hil.transport.connect import parse_spec, socketcan_available

    try:
        interface, channel = parse_spec(spec)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    kernel = args.stack == "kernel"
    if kernel and interface != "socketcan":
        raise UsageError(f"--stack kernel: the kernel's ISO-TP is on SocketCAN only, not {interface}")
    if kernel and not socketcan_available():
        print(f"{name}: no SocketCAN on this machine: --stack kernel needs it", file=sys.stderr)
        return 1
    bus = None
    if not kernel:
        from hil.contract.codec import load_database
        try:
            bus = open_bus(spec, cfg_bus, receive_ids=[
                load_database().get_message_by_name(desc.response).frame_id])
        except ValueError as exc:
            raise UsageError(str(exc)) from None
        except BusUnavailable as exc:
            print(f"{name}: {exc}", file=sys.stderr)
            return 1
    failure = None
    try:
        with (connect_kernel(channel, desc) if kernel else connect(bus, desc)) as client:
            doc, lines = _serve(args, client, desc)
    except ux.NegativeResponseException as exc:
        r = exc.response
        failure = (f"negative response 0x{r.code:02X} {r.code_name} to "
                   f"{r.service.get_name() if r.service else 'the request'}")
    except ux.TimeoutException as exc:
        failure = f"no answer from the ECU within P2/P2* ({exc})"
    except (ux.InvalidResponseException, ux.UnexpectedResponseException) as exc:
        failure = f"invalid answer: {exc}"
    except OSError as exc:
        failure = f"the bus {spec} failed: {exc}"
    finally:
        if bus is not None:
            bus.shutdown()
    if failure is not None:
        if args.json:
            print_json({"ok": False, "error": failure})
        print(f"{name}: {failure}", file=sys.stderr)
        return 1
    if args.json:
        print_json({"ok": True, **doc})
    else:
        print("\n".join(lines))
    return 0
