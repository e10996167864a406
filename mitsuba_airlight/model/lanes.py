"""Compacting a ray batch to the lanes that need work, without compiling a kernel per batch size.

May import: Mitsuba and Dr.Jit only.
"""
from __future__ import annotations

import drjit as dr
import mitsuba as mi


#: fewest lanes a per-light kernel is traced with: a width-1 input is a scalar in the traced kernel
#: (loaded once and broadcast), so a light reaching one ray would compile a kernel of its own
MIN_LANES = 2


def compacted(mask):
    """(indices of the set lanes of ``mask``, a mask of which of them are real, their number). A light
    that reaches no ray, or one, is still traced, on :data:`MIN_LANES` lanes whose extra results are
    discarded: skipping it would leave its kernel untraced until the first frame where it lights two
    rays, which would then compile mid-animation (a beam turning into view). The extra lanes repeat
    the real one (or lane 0 when there is none: the caller discards them)."""
    idx = dr.compress(mask)
    n = dr.width(idx)
    if n >= MIN_LANES:
        return idx, dr.opaque(mi.Bool, True, n), n  # opaque: the same kernel as the padded case
    real = idx.numpy().tolist() if n else []
    pad = (real[:1] or [0]) * (MIN_LANES - n)
    return mi.UInt32(real + pad), mi.Bool([True] * n + [False] * (MIN_LANES - n)), n
