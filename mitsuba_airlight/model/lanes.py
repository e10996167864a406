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


def gathered(tree, idx):
    """``tree`` (nested lists/tuples of Dr.Jit arrays, Python values left as they are) with every array
    read at ``idx``: stacked per-light values read back per lane."""
    if isinstance(tree, (list, tuple)):
        return type(tree)(gathered(x, idx) for x in tree)
    if dr.is_array_v(tree):
        return dr.gather(type(tree), tree, idx)
    return tree


def stacked(values):
    """Width-1 arrays of one type as one array of ``len(values)`` entries, by a select chain: one lazy
    expression, evaluated in one kernel (a scatter per entry launched a kernel each)."""
    if len(values) == 1:
        return type(values[0])(values[0])
    lane = dr.arange(mi.UInt32, len(values))
    # every entry by a select: widened as ``values[0] + zeros``, an emitter's intensity (a Color3f of
    # literals) came back widened *in place* (Dr.Jit 1.5), corrupting a value that is reused
    out = dr.zeros(type(values[0]), len(values))
    for j, x in enumerate(values):
        out = dr.select(lane == j, x, out)
    return out


def loop_sum(n: int, width: int, term, label: str):
    """Σ_{i < n} ``term(i)`` (a Spectrum per lane, ``i`` a UInt32 of ``width`` lanes) in one symbolic
    loop: ``term`` is traced once, whatever ``n``."""
    def body(i, acc):
        return i + 1, acc + term(i)
    return dr.while_loop((dr.zeros(mi.UInt32, width), dr.zeros(mi.Spectrum, width)), lambda i, acc: i < n, body,
                         label=label)[1]
