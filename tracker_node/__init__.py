"""tracker_node: camera frames -> the ABF's position in the capillary frame, by blob detection."""
