"""The generated diagnostic tables of the ECU's interface control document (docs/ecu_interface.md,
section "Diagnostics"), from the one description (:mod:`hil.contract.diagnostics`): timing,
services, data identifiers, routines and DTCs. ``hil dbc doc`` writes them between their own
markers, beside the DBC's tables (:mod:`hil.contract.icd`).
"""

from __future__ import annotations

import udsoncan

from hil.contract.diagnostics import Description, Did

BEGIN = "<!-- BEGIN GENERATED diagnostics by `hil dbc doc`: do not edit, regenerate -->"
END = "<!-- END GENERATED diagnostics -->"


def _nrc(code: int) -> str:
    return f"0x{code:02X} {udsoncan.Response.Code.get_name(code)}"


def _did_row(d: Did) -> str:
    fields = ", ".join(d.codec.fields)
    scale = "" if all(k is None for k in d.codec.scales) else \
        ", ".join("1" if k is None else f"{k:g}" for k in d.codec.scales)
    write = f"{d.write_session}, security level {d.write_security}" if d.writable else "read only"
    ranges = "; ".join(f"[{lo:g}, {hi:g}]" for lo, hi in d.ranges)
    return (f"| 0x{d.id:04X} | {d.name} | {d.codec.spec} | {fields} | {scale} | {d.unit} | {write} | "
            f"{ranges} | {d.meaning} |")


def render(desc: Description) -> str:
    """The tables, between :data:`BEGIN` and :data:`END`."""
    out = [BEGIN, "",
           f"Description version {desc.version}. Requests on {desc.request_physical} (physical) and "
           f"{desc.request_functional} (functional, single frames), answers on {desc.response}; "
           f"ISO-TP normal addressing, TX_DL {desc.frame_length}, padding 0x{desc.padding:02X}; the "
           f"ECU's flow control: STmin {desc.stmin_ms} ms, block size {desc.block_size}.", "",
           "| timing | value |", "|---|---|",
           f"| P2server_max | {desc.p2 * 1e3:g} ms |",
           f"| P2*server_max | {desc.p2_star * 1e3:g} ms |",
           f"| S3server | {desc.s3 * 1e3:g} ms |",
           f"| NRC 0x78 repeated every | {desc.pending_every * 1e3:g} ms |",
           f"| ECUReset: INIT for | {desc.init_time * 1e3:g} ms |",
           f"| security: attempts before the delay | {desc.max_attempts} |",
           f"| security: delay | {desc.security_delay:g} s |", "",
           "### Services", "",
           "| SID | service | sessions | sub-functions | negative responses |", "|---|---|---|---|---|"]
    for s in desc.services.values():
        subs = ", ".join(f"0x{x:02X}" for x in s.subfunctions) or "none"
        out.append(f"| 0x{s.id:02X} | {s.name} | {', '.join(s.sessions)} | {subs} | "
                   f"{'; '.join(_nrc(c) for c in s.nrcs)} |")
    out += ["", "Sessions: " + ", ".join(f"{k} 0x{v:02X}" for k, v in desc.sessions.items()) + ".", "",
            "### Data identifiers", "",
            "| DID | name | codec | fields | scale | unit | write | ranges | meaning |",
            "|---|---|---|---|---|---|---|---|---|"]
    out += [_did_row(d) for d in desc.dids.values()]
    out += ["", "### Routines", "",
            "| RID | name | session | security | steps [m] | step time | tolerance | result | meaning |",
            "|---|---|---|---|---|---|---|---|---|"]
    for r in desc.routines.values():
        steps = ", ".join(f"{x:g}" for x in r.steps)
        out.append(f"| 0x{r.id:04X} | {r.name} | {r.session} | {r.security} | {steps} | "
                   f"{r.step_time * 1e3:g} ms | {r.tolerance:g} m | {r.result.spec} "
                   f"({', '.join(r.result.fields)}) | {r.meaning} |")
    out += ["", "### DTCs", "",
            f"Status availability mask 0x{desc.dtc_availability:02X}; confirmed after "
            f"{desc.confirm_periods} consecutive failed evaluations; snapshot record "
            f"0x{desc.snapshot_record:02X} (DIDs "
            + ", ".join(f"0x{d:04X} {desc.dids[d].name}" for d in desc.snapshot_dids)
            + f"); extended data record 0x{desc.extended_record:02X} (occurrence counter, "
            f"{desc.extended_codec.spec}).", "",
            "| DTC | code | fault | meaning |", "|---|---|---|---|"]
    out += [f"| {d.label} | 0x{d.code:06X} | {d.name} | {d.meaning} |" for d in desc.dtcs]
    return "\n".join(out + ["", END])
