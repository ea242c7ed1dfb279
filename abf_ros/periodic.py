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


@wp.func
def minimum_image_wp(d: wp.vec3, box: wp.vec3) -> wp.vec3:
    """``d`` by its nearest image in a box of edge lengths ``box`` that wraps along every axis."""
    return wp.vec3(d[0] - box[0] * wp.round(d[0] / box[0]), d[1] - box[1] * wp.round(d[1] / box[1]),
                   d[2] - box[2] * wp.round(d[2] / box[2]))
