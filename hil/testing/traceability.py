"""What a test report must say of what it tested (issue 22's traceability): the device under
test as it identified itself over UDS (part number, software version, serial; "did not answer"
where it did not), the versions of the contract (the DBC's, the ICD's requirements, the
diagnostic description's), the bench's version and configuration digest, the date and machine.

The identification comes from the suite's diagnostic run (``record_identification`` in
test_ecu_diagnostics.py, a user property of that test); the rest from this process.
"""

from __future__ import annotations

import datetime
import hashlib
import json
import platform
import socket
from importlib import resources
from typing import Any

IDENTIFICATION_KEY = "hil_identification"


def _digest(text: str) -> str:
    return hashlib.sha256(text.encode("utf-8")).hexdigest()[:16]


def identification_doc(values: dict[int, dict[str, Any]] | None, why: str = "") -> dict[str, Any]:
    """The ECU's identification from a ReadDataByIdentifier of F187 F189 F18C (``values`` by
    DID, as udsoncan parses them), or why there is none."""
    if not values:
        return {"answered": False, "why": why or "the ECU did not answer over UDS"}
    version = values.get(0xF189, {})
    return {"answered": True, "part_number": values.get(0xF187, {}).get("text"),
            "software_version": f"{version.get('major')}.{version.get('minor')}",
            "serial": values.get(0xF18C, {}).get("text")}


def context(cfg: Any, identification: dict[str, Any] | None) -> dict[str, Any]:
    """The report's traceability block."""
    from hil import __version__
    from hil.config import dump
    from hil.contract.codec import DBC_FILE, load_database
    from hil.contract.diagnostics import DESCRIPTION_FILE, load_description
    from hil.testing.requirements import REQUIREMENTS

    dbc_text = resources.files("hil.contract").joinpath(DBC_FILE).read_text(encoding="utf-8")
    desc_text = resources.files("hil.contract").joinpath(DESCRIPTION_FILE).read_text(encoding="utf-8")
    return {
        "ecu": identification or identification_doc(None, "the suite read no identification "
                                                          "(its diagnostic test did not run)"),
        "dbc": {"version": load_database().version, "sha256": _digest(dbc_text)},
        "icd": {"requirements": len(REQUIREMENTS),
                "sha256": _digest(json.dumps(REQUIREMENTS, sort_keys=True))},
        "diagnostics": {"version": load_description().version, "sha256": _digest(desc_text)},
        "bench": {"version": __version__, "config_sha256": _digest(dump(cfg))},
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "machine": {"host": socket.gethostname(), "platform": platform.platform(),
                    "python": platform.python_version()},
    }


def describe(ctx: dict[str, Any]) -> list[str]:
    """The block as lines of text (the verdict table's head, the HTML report's)."""
    ecu = ctx["ecu"]
    who = (f"part {ecu['part_number']}, software {ecu['software_version']}, serial {ecu['serial']}"
           if ecu.get("answered") else f"no identification: {ecu.get('why')}")
    return [f"ECU under test: {who}",
            f"DBC {ctx['dbc']['version']} ({ctx['dbc']['sha256']}), ICD {ctx['icd']['requirements']} "
            f"requirements ({ctx['icd']['sha256']}), diagnostics {ctx['diagnostics']['version']} "
            f"({ctx['diagnostics']['sha256']})",
            f"bench hil {ctx['bench']['version']}, configuration {ctx['bench']['config_sha256']}; "
            f"{ctx['date']} on {ctx['machine']['host']} ({ctx['machine']['platform']})"]
