"""Testing an ECU on the bench: the Bench API, the pytest plugin, the acceptance suite, reports."""
