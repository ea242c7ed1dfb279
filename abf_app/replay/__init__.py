"""Recordings read back: as arrays (``recording``), as a Rerun scene (``scene``, ``abf-replay``) and as the
paper's figures of one run (``figures``, gathered with the others by ``abf-figures``)."""

from abf_ros.recording.reader import Recording, read_recording

__all__ = ["Recording", "read_recording"]
