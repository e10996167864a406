"""Compacting a ray batch to the lanes that need work, without compiling a kernel per batch size.

May import: Mitsuba and Dr.Jit only.
"""
from __future__ import annotations

import importlib
from dataclasses import dataclass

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


#: floats per packet gather (``dr.gather`` of an ``Array4f`` from a flat buffer: one 16-byte load per
#: lane, where a Float gather is one scalar load per lane and value)
PACKET = 4
#: pack stacked values for packet gathers (false: a gather per value, scripts/kernel_profile.py's
#: ``float gathers`` variant)
PACKED = True


@dataclass
class Packed:
    """Stacked values in one flat float32 buffer, entry-major, read back per lane with packet gathers
    (:meth:`gather`).

    The light loops read a light's parameters at a loop index that is the same in every lane, but a
    gather cannot know it: each float32 value cost a gather of its own (8 scalar loads per SIMD packet).
    Read as ``Array4f`` packets, 4 values take one vector load per lane. Measured: 20 values in a
    16-iteration loop over 2^18 lanes, 23.4 ms as Float gathers, 11.3 ms as packets, 7.2 ms with the
    values computed instead of read.

    :meth:`of` ``(tree)``: ``tree`` as :func:`gathered`'s, every array ``n`` entries wide (evaluated
    there, and the buffer formed by a gather from them: one more kernel). :meth:`of_entries`: one tree
    of width-1 values per entry (a light's parameters), the buffer a select chain over them, evaluated
    with whatever the caller evaluates next (no kernel of its own). Leaves that are not float32
    (masks, indices, double-precision values) are gathered as before, and so is a tree that tracks a
    gradient (the light loops are primal-only: no packet gather's adjoint is needed).

    A dataclass, so that ``dr.freeze`` traverses it (a kept stack passed to a recording as an input:
    ``AnalyticBase._segment``): the packed leaves are found again by their position in ``tree``.
    ``flat``: the buffer (None: nothing packed); ``per``: packets per entry; ``packet``: the
    ``Array4f`` type read."""
    tree: object
    flat: object = None
    per: int = 0
    packet: type = None

    @staticmethod
    def of(tree, entries=None) -> "Packed":
        if entries is None:
            dr.eval(_leaves(tree))      # in one kernel (a gather from a lazy array evaluates it alone)
        leaves = [x for x in _leaves(tree) if _packable(x)]
        comps = [c for x in leaves for c in _components(x)]
        if not comps or not PACKED or dr.grad_enabled(leaves):
            return Packed(tree)
        F = type(comps[0])
        per = -(-len(comps) // PACKET)          # packets per entry
        size = per * PACKET
        if entries is None:
            # slot k of entry e is comps[k][e]
            n = max(dr.width(c) for c in comps)
            j = dr.arange(dr.uint32_array_t(F), n * size)
            entry, slot = j // size, j % size
            flat = dr.zeros(F, n * size)
            for k, c in enumerate(comps):
                flat = dr.select(slot == k, dr.gather(F, c, entry), flat)
        else:
            j = dr.arange(dr.uint32_array_t(F), len(entries) * size)
            flat = dr.zeros(F, len(entries) * size)
            for e, one in enumerate(entries):
                mine = [c for x in _leaves(one) if _packable(x) for c in _components(x)]
                if len(mine) != len(comps):     # (entries of another shape would read shifted values)
                    raise ValueError(f"Packed: entry {e} has {len(mine)} float32 values, the stack {len(comps)}")
                for k, c in enumerate(mine):
                    flat = dr.select(j == e * size + k, c, flat)
        return Packed(tree, flat, per, getattr(importlib.import_module(F.__module__), "Array4f"))

    @staticmethod
    def of_entries(entries, stacked_tree) -> "Packed":
        """Packed from ``entries`` (per entry, a tree of width-1 values), ``stacked_tree`` the same
        values stacked (what is gathered where nothing is packed)."""
        return Packed.of(stacked_tree, entries)

    def gather(self, idx):
        """The tree read at ``idx`` (per lane)."""
        if self.flat is None:
            return gathered(self.tree, idx)
        comps = []
        for q in range(self.per):
            v = dr.gather(self.packet, self.flat, idx * self.per + q)
            comps += [v[j] for j in range(PACKET)]
        return _replaced(self.tree, iter(comps), idx)


def _leaves(tree):
    if isinstance(tree, (list, tuple)):
        return [y for x in tree for y in _leaves(x)]
    return [tree] if dr.is_array_v(tree) else []


def _packable(x) -> bool:
    """A float32 JIT array, or a static array of them (a Point3f, a Color3f)."""
    return dr.is_jit_v(x) and dr.type_v(x) == dr.VarType.Float32 and dr.depth_v(x) <= 2 and \
        not dr.is_complex_v(x) and not dr.is_matrix_v(x)


def _components(x) -> list:
    return [x] if dr.depth_v(x) == 1 else [x[j] for j in range(len(x))]


def _rebuilt(x, comps):
    return comps[0] if dr.depth_v(x) == 1 else type(x)(*comps)


def _replaced(tree, comps, idx):
    """``tree`` with its packable leaves rebuilt, in order, from the packet values ``comps`` (an
    iterator) and the others gathered at ``idx``."""
    if isinstance(tree, (list, tuple)):
        return type(tree)(_replaced(x, comps, idx) for x in tree)
    if dr.is_array_v(tree):
        if not _packable(tree):
            return dr.gather(type(tree), tree, idx)
        return _rebuilt(tree, [next(comps) for _ in _components(tree)])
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
