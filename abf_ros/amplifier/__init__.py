"""The coil amplifier's line protocol, and an emulated amplifier that speaks it (for the lab emulator and tests)."""
