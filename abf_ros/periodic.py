"""The periodic minimum image, once for numpy and once for Warp kernels.

A displacement d in a box that wraps with period L along an axis is the same as d - L k for any integer k; the
minimum image is the one with |d| <= L / 2 on every periodic axis: d - L round(d / L). Both versions compute
exactly that expression (round half to even in numpy, half away from zero in Warp: they differ only for a
displacement of exactly L / 2, where both images are equally near).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import warp as wp


def minimum_image(d: np.ndarray, lengths: Sequence[float] | np.ndarray,
                  periodic: Sequence[bool] | np.ndarray | None = None) -> np.ndarray:
    """``d`` (..., 3) by its nearest periodic image, along the axes ``periodic`` marks (default: all) of a box
    of edge ``lengths`` (3,); a new array of ``d``'s float type (integers become float64), ``d`` is left as it is."""
    d = np.asarray(d)
    d = d.astype(np.result_type(d.dtype, np.float16))
    lengths = np.asarray(lengths, dtype=float)
    for a in range(3):
        if periodic is None or periodic[a]:
            d[..., a] -= lengths[a] * np.round(d[..., a] / lengths[a])
    return d


#: The flags of a box that wraps along every axis (the DPD box), ``minimum_image_wp``'s default.
EVERY_AXIS = wp.vec3i(1, 1, 1)


@wp.func
def minimum_image_wp(d: wp.vec3, box: wp.vec3, periodic: wp.vec3i = EVERY_AXIS) -> wp.vec3:
    """``d`` by its nearest image along the axes ``periodic`` marks (1; default: all) of a box of edge lengths
    ``box``."""
    y = d
    for a in range(3):
        if periodic[a] != 0:
            y[a] = d[a] - box[a] * wp.round(d[a] / box[a])
    return y
