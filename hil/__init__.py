"""Active-damper HIL bench: plant emulator, LQR/LQG supervisor and piezo-driver ECU over CAN."""

__version__ = "0.1.0"
