"""The one minimum image: numpy and Warp give the same nearest image, and only along periodic axes."""

from __future__ import annotations

import numpy as np
import warp as wp

from abf_ros.periodic import minimum_image, minimum_image_wp


@wp.kernel
def _images(d: wp.array(dtype=wp.vec3), box: wp.vec3, out: wp.array(dtype=wp.vec3)):
    i = wp.tid()
    out[i] = minimum_image_wp(d[i], box)


@wp.kernel
def _images_along(d: wp.array(dtype=wp.vec3), box: wp.vec3, periodic: wp.vec3i, out: wp.array(dtype=wp.vec3)):
    i = wp.tid()
    out[i] = minimum_image_wp(d[i], box, periodic)


def test_numpy_and_warp_take_the_same_nearest_image():
    rng = np.random.default_rng(0)
    box = np.array([3.0, 5.0, 7.5], dtype=np.float32)
    d = (rng.uniform(-3, 3, (1000, 3)) * box).astype(np.float32)
    got = minimum_image(d, box)
    assert got.dtype == np.float32 and np.all(np.abs(got) <= box / 2 * (1 + 1e-6))
    assert np.allclose(np.round((d - got) / box), (d - got) / box, atol=1e-4)  # whole periods removed
    out = wp.zeros(len(d), dtype=wp.vec3, device="cpu")
    wp.launch(_images, dim=len(d), inputs=[wp.array(d, dtype=wp.vec3, device="cpu"), wp.vec3(*box), out],
              device="cpu")
    np.testing.assert_array_equal(out.numpy(), got)


def test_only_periodic_axes_wrap_and_the_input_stays():
    d = np.array([[4.0, 4.0, -4.0]])
    got = minimum_image(d, (5.0, 5.0, 5.0), (True, False, True))
    np.testing.assert_array_equal(got, [[-1.0, 4.0, 1.0]])
    np.testing.assert_array_equal(d, [[4.0, 4.0, -4.0]])
    assert minimum_image(np.array([1, 3, 0]), (4.0, 4.0, 4.0)).tolist() == [1.0, -1.0, 0.0]


def test_warp_wraps_only_the_flagged_axes_as_numpy_does():
    rng = np.random.default_rng(1)
    box = np.array([3.0, 5.0, 7.5], dtype=np.float32)
    d = (rng.uniform(-3, 3, (500, 3)) * box).astype(np.float32)
    out = wp.zeros(len(d), dtype=wp.vec3, device="cpu")
    wp.launch(_images_along, dim=len(d), inputs=[wp.array(d, dtype=wp.vec3, device="cpu"), wp.vec3(*box),
                                                  wp.vec3i(1, 0, 1), out], device="cpu")
    got = out.numpy()
    np.testing.assert_array_equal(got, minimum_image(d, box, (True, False, True)))
    np.testing.assert_array_equal(got[:, 1], d[:, 1])
