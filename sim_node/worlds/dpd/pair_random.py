"""The DPD random forces' numbers: counter-based, so that xi_ij = xi_ji comes from (seed, step, the two particle
ids) alone, with no generator state to carry or checkpoint. Shared by the pair kernels (``kernels``) and the
membranes' edge viscosity (``membrane_kernels``).
"""

from __future__ import annotations

import warp as wp

# Hash multipliers as typed constants: a literal above 2^31 in a kernel is emitted as an int32 and wrapped, the
# same bits but a compiler warning per use.
_MIX_A = wp.constant(wp.uint32(0x7FEB352D))
_MIX_B = wp.constant(wp.uint32(0x846CA68B))
_GOLDEN = wp.constant(wp.uint32(0x9E3779B1))
_PAIR_LO = wp.constant(wp.uint32(0x85EBCA77))
_PAIR_HI = wp.constant(wp.uint32(0xC2B2AE3D))


@wp.func
def _mix32(h: wp.uint32) -> wp.uint32:
    """A 32-bit avalanche finaliser (lowbias32): every input bit affects every output bit."""
    h = h ^ (h >> wp.uint32(16))
    h = h * _MIX_A
    h = h ^ (h >> wp.uint32(15))
    h = h * _MIX_B
    h = h ^ (h >> wp.uint32(16))
    return h


@wp.func
def step_seed(step: int, seed: int) -> wp.uint32:
    """The per-step part of the pair hash, computed once per particle instead of once per pair."""
    return _mix32(wp.uint32(seed) ^ _mix32(wp.uint32(step) * _GOLDEN))


@wp.func
def pair_random(pid_i: int, pid_j: int, h_step: wp.uint32) -> float:
    """xi_ij = xi_ji, uniform with zero mean and unit variance, from (sorted pair ids, ``step_seed``) only."""
    lo = wp.uint32(wp.min(pid_i, pid_j))
    hi = wp.uint32(wp.max(pid_i, pid_j))
    h = _mix32(h_step ^ (lo * _PAIR_LO))
    h = _mix32(h ^ (hi * _PAIR_HI))
    u = float(h >> wp.uint32(8)) * (1.0 / 16777216.0)
    return (2.0 * u - 1.0) * 1.7320508075688772
