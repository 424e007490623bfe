"""Emulated piezo-driver ECU, written like its firmware."""
