"""Sub-commands of ``hil``; each module registers itself in :func:`hil.cli.build_parser`."""
