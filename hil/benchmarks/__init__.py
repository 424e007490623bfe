"""Benchmarks behind ``hil bench``: they print ratios measured side by side in one run."""
