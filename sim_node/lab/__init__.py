"""sim_node.lab: the emulated lab that stands for the hardware (amplifier and coils, swimmer, camera) behind the same
interfaces a real lab offers: the amplifier line protocol over tcp or a pseudo-terminal, and camera frames."""
