"""The bench's diagnostic tester (UDS on ISO-TP): :mod:`hil.diag.link` on a node's frames (any
clock), :mod:`hil.diag.client` with udsoncan's client on a bus (``hil diag``)."""
