"""Scene parameters as the model reads them: ``mi.traverse`` once per plugin and render.

A traversal costs ~60 us of Python, and one frame of the lighthouse asked for 52 (the model reads
each light's and medium's current parameters wherever it needs them). Inside :func:`one_render`
(one ``render`` call, in which no parameter changes) :func:`traverse` reuses them; outside it, every
call traverses again (``params.update()`` may have changed the values).

Across renders, what the model derives on the host from a plugin's geometry (a mesh's convex pieces,
a shape's covering balls) is kept while the values it was derived from are unchanged (:class:`Kept`).

Imports Mitsuba only (the model's modules build on it).
"""
from __future__ import annotations

import contextlib

import drjit as dr
import mitsuba as mi

#: what one render (:func:`one_render`) keeps: ``mi.traverse`` of each plugin (id -> (plugin,
#: parameters)) and :func:`per_render` values; None outside a render, where every call traverses
#: again (``params.update()`` may have changed the values)
_TRAVERSED = None


def traverse(plugin):
    """``mi.traverse(plugin)``, once per plugin and render inside :func:`one_render` (a traversal costs
    ~60 us of Python, and a frame of the lighthouse asked for 52 of them)."""
    if _TRAVERSED is None:
        return mi.traverse(plugin)
    hit = _TRAVERSED.get(id(plugin))
    if hit is None or hit[0] is not plugin:
        hit = _TRAVERSED[id(plugin)] = (plugin, mi.traverse(plugin))
    return hit[1]


@contextlib.contextmanager
def one_render():
    """A scope in which no parameter changes (one ``render`` call): :func:`traverse` reuses its
    traversals. Nested scopes share the outermost one's."""
    global _TRAVERSED
    outer = _TRAVERSED
    if outer is None:
        _TRAVERSED = {}
    try:
        yield
    finally:
        _TRAVERSED = outer


def per_render(owner, key, make):
    """``make()`` once per ``owner`` and ``key`` inside :func:`one_render` (outside it, every call
    makes it again). Only values made outside symbolic scopes are kept: a variable created inside a
    symbolic loop or ``if`` may not be used outside it."""
    if _TRAVERSED is None:
        return make()
    k = ("per_render", id(owner)) + tuple(key)
    hit = _TRAVERSED.get(k)
    if hit is None or hit[0] is not owner:
        hit = (owner, make())
        if not dr.flag(dr.JitFlag.SymbolicScope):
            _TRAVERSED[k] = hit
    return hit[1]


class Kept:
    """Values derived on the host from a plugin, one per plugin, kept while the key they were derived
    from (e.g. its vertices or its transform, as bytes) is unchanged; the owner is held, so its id is
    not reused while kept. At most ``limit`` owners (then all are dropped: scenes come and go)."""

    def __init__(self, limit: int = 256):
        self._kept = {}
        self._limit = limit

    def get(self, owner, key, make):
        """``make()``, or the value kept for ``owner`` if it was made for an equal ``key``."""
        hit = self._kept.get(id(owner))
        if hit is None or hit[0] is not owner or hit[1] != key:
            if len(self._kept) >= self._limit:
                self._kept.clear()
            hit = self._kept[id(owner)] = (owner, key, make())
        return hit[2]
