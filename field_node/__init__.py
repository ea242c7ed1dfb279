"""The field room: rotating-field synthesis, coil models and safety, and the node a coil driver would take."""
