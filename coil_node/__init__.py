"""coil_node: /field/coils set points -> a current amplifier, with the driver's own limits and safety."""
