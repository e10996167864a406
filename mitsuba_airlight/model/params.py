"""Scene parameters as the model reads them: ``mi.traverse`` once per plugin.

A traversal costs 35-270 us of Python (a scene's the most), and one frame of the lighthouse asked for
52 (the model reads each light's and medium's current parameters wherever it needs them). The
parameters of Mitsuba's C++ plugins are handles that read the plugin's current value at every access
(``params.update()`` through another traversal shows through them), so :func:`traverse` keeps those
across renders: point_fog's frame traversed 3 plugins for ~0.4 ms. A traversal with a parameter held
by value (a Python plugin's) is reused only inside :func:`one_render` (one ``render`` call, in which
no parameter changes); outside it such a plugin is traversed again at every call.

Parameter values read back to the host (:func:`host`, :func:`host_matrix`) are read once per Dr.Jit
variable: a frame whose parameters are the variables of the last frame reads nothing back. Across
renders, what the model derives from a plugin is kept while the plugin's parameters are the same
Dr.Jit variables (:func:`state`, :func:`kept_unchanged`, in a :class:`Slot` of the object that uses
it: a light's parameters and stacks, the occluders' refresh), or, for what it derives on the host from
a plugin's geometry (a mesh's convex pieces, a shape's covering balls), while the host values are
equal (:class:`Kept`).

Imports Mitsuba only (the model's modules build on it).
"""
from __future__ import annotations

import contextlib
import gc

import drjit as dr
import mitsuba as mi
import numpy as np

#: what one render (:func:`one_render`) keeps: ``mi.traverse`` of each plugin (id -> (plugin,
#: parameters)) and :func:`per_render` values; None outside a render, where every call traverses
#: again (``params.update()`` may have changed the values)
_TRAVERSED = None

#: traversals whose every parameter is a live handle (id -> (plugin, parameters)), kept across renders;
#: the plugins are held (their ids are not reused while kept), at most _LIVE_LIMIT of them (then all
#: are dropped: scenes come and go)
_LIVE = {}
_LIVE_LIMIT = 64


@contextlib.contextmanager
def fresh_traversals():
    """The scope of a new scene model: the :data:`_LIVE` traversals are dropped on entry (those of
    scenes that may be gone: as when the limit is reached), and the new ones again if it raises (a
    scene the model refuses by name). Kept, a gone scene's traversals held its media, and Dr.Jit then
    refused every later recording of other scenes, whose virtual calls over the media met instances
    no recording's input holds ("validate(): The frozen function included a virtual function call";
    ``tests/test_frozen_frames.py::test_a_gone_scene_leaves_the_next_scenes_replays``)."""
    _LIVE.clear()
    try:
        yield
    except BaseException:
        _LIVE.clear()
        raise


def _reads_live(params) -> bool:
    """Every parameter of a traversal read through a handle (``value_type`` set: C++ plugins), none
    held by value as it was at the traversal (a Python plugin's ``callback.put``)."""
    return all(entry[1] is not None for entry in params.properties.values())


def traverse(plugin):
    """``mi.traverse(plugin)``: once per plugin where its parameters are live handles, else once per
    plugin and render inside :func:`one_render`. Callers read the parameters; they do not set them."""
    hit = _LIVE.get(id(plugin))
    if hit is not None and hit[0] is plugin:
        return hit[1]
    if _TRAVERSED is not None:
        hit = _TRAVERSED.get(id(plugin))
        if hit is not None and hit[0] is plugin:
            return hit[1]
    params = mi.traverse(plugin)
    if _reads_live(params):
        if len(_LIVE) >= _LIVE_LIMIT:
            _LIVE.clear()
        _LIVE[id(plugin)] = (plugin, params)
    elif _TRAVERSED is not None:
        _TRAVERSED[id(plugin)] = (plugin, params)
    return params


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
    if _TRAVERSED is None or dr.flag(dr.JitFlag.FreezingScope):
        return make()
    k = ("per_render", id(owner)) + tuple(key)
    hit = _TRAVERSED.get(k)
    if hit is None or hit[0] is not owner:
        hit = (owner, make())
        if not dr.flag(dr.JitFlag.SymbolicScope):
            _TRAVERSED[k] = hit
    return hit[1]


#: host reads kept per Dr.Jit variable: index -> (the array, its values). The array is held, so its
#: index is not reused and Dr.Jit copies it before any write (a variable referenced twice is never
#: written in place): the values of a kept index cannot have changed. At most _READ_LIMIT arrays
#: (then all are dropped) of at most _READ_WIDTH entries (a large mesh's buffers, read for its
#: covering balls, are read every time: kept, a mesh animated frame by frame would pile them up)
_READ = {}
_READ_LIMIT = 1024
_READ_WIDTH = 8192


def host(x) -> np.ndarray:
    """The values of a Dr.Jit array (a static array or matrix component by component), flat, in its
    own dtype, read-only. An evaluated or literal variable is read back once: a read waits for the
    kernels in flight (a derivative pass's validation waited for the primal kernel of
    ``mi.render(scene, params)``), and reading a colour whole packed it in a kernel of its own.
    Lazy variables are evaluated together first, then read once each."""
    comps = _components(dr.detach(x))
    lazy = [c for c in comps if c.state not in (dr.VarState.Evaluated, dr.VarState.Literal)]
    if lazy:
        dr.eval(lazy)
    return np.concatenate([_read(c) for c in comps]) if len(comps) > 1 else _read(comps[0])


def host_matrix(m) -> np.ndarray:
    """A width-1 ``Matrix4f`` (e.g. a ``to_world``'s ``.matrix``) as a 4x4 float64 array (:func:`host`)."""
    return np.asarray(host(m), dtype=np.float64).reshape(4, 4)


def _components(x) -> list:
    """The one-level JIT arrays of ``x``, row by row."""
    if dr.depth_v(x) <= 1:
        return [x]
    return [c for row in x for c in _components(row)]


def _read(x) -> np.ndarray:
    def values_of(x):
        return np.atleast_1d(np.asarray(x.numpy())).ravel()
    if dr.width(x) > _READ_WIDTH:
        return values_of(x)
    hit = _READ.get(x.index)
    if hit is None:
        if len(_READ) >= _READ_LIMIT:
            _READ.clear()
        held = type(x)(x)           # (reading a literal evaluates the array read into a new variable)
        values = values_of(x)
        values.setflags(write=False)
        hit = _READ[held.index] = (held, values)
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


def state(plugins, fresh: bool = False):
    """What the parameters of ``plugins`` are, as a hashable key, and the arrays it names: each Dr.Jit
    array's variables (their indices, whether each is differentiated here: ``dr.grad_enabled``
    sees ``dr.suspend_grad``, and whether it is an AD variable at all) and any other value as it is
    (a scalar array by its values). Equal keys, equal parameters (the arrays
    are held with the key: their indices are not reused, and a held variable is not written in place:
    :data:`_READ`). None where a plugin's traversal holds a parameter by value (a Python plugin's).
    Each plugin's part once per render (:func:`per_render`: a light's is asked for by its parameters
    and by the occluders' refresh; ``fresh``: read now, whatever the render, e.g. a derivative pass
    inside a primal pass's scope, where gradients are tracked)."""
    parts = [_state_of(plugin) if fresh else
             per_render(plugin, ("state",), lambda plugin=plugin: _state_of(plugin)) for plugin in plugins]
    if any(part is None for part in parts):
        return None
    return tuple(key for key, _ in parts), [x for _, held in parts for x in held]


def _state_of(plugin):
    """:func:`state` of one plugin."""
    params = traverse(plugin)
    if not _reads_live(params):
        return None
    key, held = [], []
    for name, (handle, kind, node, _) in params.properties.items():
        value = params.get_property(handle, kind, node)
        value = matrix_of(value)
        if not dr.is_jit_v(value):
            # (a scalar array, e.g. a film's size, by its values: its index is 0)
            key.append((name, _literal(value)))
            continue
        # (its variables' JIT and AD indices, read by Dr.Jit at once; held as an array of its own: the
        # value read may be the plugin's member itself, which params.update() reassigns, and holding
        # it would not keep these variables alive)
        key.append((name, _Variables(dr.detail.collect_indices(value)), dr.grad_enabled(value)))
        held.append(type(value)(value))
    return tuple(key), held


def matrix_of(value):
    """A transform's matrix (``mi.Transform4f`` is not a Dr.Jit array), anything else as it is. (Dr.Jit
    arrays have a ``matrix`` too, a new array: a colour's was keyed by its first component alone, its
    AD variables not seen.)"""
    return value if dr.is_array_v(value) else getattr(value, "matrix", value)


class _Variables(tuple):
    """A Dr.Jit parameter's variables in a :func:`state` key: per component its index, the AD
    variable's in the upper 32 bits (``dr.detail.collect_indices``)."""
    __slots__ = ()


def differentiable(st) -> bool:
    """Whether a :func:`state` names an AD variable (gradients enabled on it, suspended or not)."""
    return any(isinstance(entry[1], _Variables) and any(i >> 32 for i in entry[1])
               for part in st[0] for entry in part)


#: plugin id -> (plugin, the names of its traversal's parameters that are not Dr.Jit variables)
_LITERAL_NAMES = {}


def literals(plugin) -> tuple:
    """The parameters of ``plugin`` (and of the plugins below it, as ``mi.traverse`` lists them) that
    are not Dr.Jit variables, with their current values: Python numbers and scalar arrays (a
    medium's ``scale``, a camera's clip distances, a film's size). A traced kernel takes them as
    literals, and a ``dr.freeze`` recording, which reads its inputs' variables afresh at each replay,
    keeps them: a recording's key holds them (a medium's ``scale`` changed through
    ``params.update()`` was replayed at its old value). Which names these are is found once per
    plugin (the kinds of its parameters do not change)."""
    params = traverse(plugin)
    hit = _LITERAL_NAMES.get(id(plugin))
    if hit is None or hit[0] is not plugin:
        if len(_LITERAL_NAMES) >= _LIVE_LIMIT:
            _LITERAL_NAMES.clear()
        names = tuple(n for n in params.keys() if not dr.is_jit_v(matrix_of(params[n])))
        hit = _LITERAL_NAMES[id(plugin)] = (plugin, names)
    return tuple((n, _literal(params[n])) for n in hit[1])


def _literal(value):
    """A parameter that is not a Dr.Jit variable as a hashable value."""
    if dr.is_array_v(value) and dr.depth_v(value) == 1:
        return tuple(value)
    if dr.is_array_v(value):
        return tuple(np.ravel(np.asarray(value)).tolist())
    return value


def keeps_across_renders() -> bool:
    """Whether a value made now may be kept for later renders: not in a symbolic scope (a variable
    made there may not be used outside it) nor in a ``dr.freeze`` recording (which may not use arrays
    made before it)."""
    return not (dr.flag(dr.JitFlag.SymbolicScope) or dr.flag(dr.JitFlag.FreezingScope))


#: inside a recording that was handed kept values as inputs (:func:`provided`): id(slot) -> the input
_PROVIDED = None
#: the slots whose kept values were asked for inside :func:`collected` (None outside)
_COLLECTED = None


class Slot:
    """One value kept on the object that owns the slot (so it lives and goes with it: a module-level
    store would hold every scene rendered, and dropping it when full made a frame's kept values
    depend on the renders before it), with the key it was made for and what it holds alive."""

    def __init__(self):
        self.key, self.value, self.held = None, None, ()

    def get(self, key, make, held=()):
        """``make()``, or the kept value if it was made for an equal ``key`` (whose ids, if any, name
        objects in ``held``, kept alive with it). Only ``make()`` where nothing may be kept
        (:func:`keeps_across_renders`), unless a recording was handed this slot's value
        (:func:`provided`)."""
        if not keeps_across_renders():
            return self._provided(make)
        if self.key is None or self.key != key:
            self.value, self.key, self.held = make(), key, held
        if _COLLECTED is not None and self not in _COLLECTED:
            _COLLECTED.append(self)
        return self.value

    def _provided(self, make):
        """Where nothing may be kept: the value a recording was handed for this slot, or ``make()``."""
        hit = _PROVIDED.get(id(self)) if _PROVIDED is not None else None
        return make() if hit is None else hit


@contextlib.contextmanager
def collected():
    """Yields the list of :class:`Slot` objects whose kept values are asked for inside (in order,
    once each): what a ``dr.freeze`` recording is to be handed (:func:`provided`)."""
    global _COLLECTED
    outer, _COLLECTED = _COLLECTED, []
    try:
        yield _COLLECTED
    finally:
        _COLLECTED = outer


@contextlib.contextmanager
def provided(slots, values):
    """Inside a ``dr.freeze`` recording, whose inputs may be read but no array made before it: each
    of ``slots`` returns its entry of ``values`` (the recording's own copy of the value kept outside,
    passed as an input) instead of making its value anew in the recording."""
    global _PROVIDED
    outer, _PROVIDED = _PROVIDED, {id(s): v for s, v in zip(slots, values)}
    try:
        yield
    finally:
        _PROVIDED = outer


def slot(owner, name: str) -> Slot:
    """The :class:`Slot` ``name`` of ``owner`` (made on first use)."""
    return owner.__dict__.setdefault("_slot_" + name, Slot())


def kept_unchanged(where: Slot, plugins, make, settle=None):
    """``make()``, or the value kept in ``where``, made when the parameters of ``plugins`` were the
    ones they are now (:func:`state`); ``settle(value)``: applied to a value before it is kept (e.g.
    evaluating its arrays). ``make()`` where nothing may be kept (:func:`keeps_across_renders`) or a
    parameter is differentiated."""
    if not keeps_across_renders():      # (before forming the state: Slot.get would make() anyway)
        return where._provided(make)
    now = state(plugins)
    if now is None:
        return make()
    key, held = now
    if any(dr.grad_enabled(x) for x in held):
        # (a value made with derivatives carries its AD graph, which a backward pass consumes: kept,
        # a second derivative pass of the same parameters would get none)
        return make()
    return where.get(key, make if settle is None else (lambda: settle(make())), held)


#: parameters that ``dr.freeze`` does not find where it traverses a recording's inputs, by plugin
#: class: Mitsuba 3.9.1's HG phase function registers no traversal callback for its ``g``, so a
#: replay reads the ``g`` of its recording (its value is a key of every recording that reads it, a
#: host value, but its derivative went nowhere: ``tests/test_frozen_backward.py``)
UNTRAVERSED = {"HGPhaseFunction": ("g",)}
#: inside a recording handed them (:func:`standing_in`): (id(plugin), name) -> the recording's input
_STANDING_IN = None


def untraversed(plugins) -> tuple:
    """((plugin, name), ...) of the parameters of ``plugins`` listed in :data:`UNTRAVERSED`."""
    return tuple((pl, name) for pl in plugins for name in UNTRAVERSED.get(pl.class_name(), ()))


def parameter(plugin, name: str):
    """Parameter ``name`` of ``plugin`` as the trace reads it: ``traverse(plugin)[name]``, or inside
    a recording the input standing in for it (:func:`standing_in`)."""
    if _STANDING_IN is not None:
        hit = _STANDING_IN.get((id(plugin), name))
        if hit is not None:
            return hit
    return traverse(plugin)[name]


@contextlib.contextmanager
def standing_in(pairs, values):
    """Inside a ``dr.freeze`` recording: :func:`parameter` returns for each ``(plugin, name)`` of
    ``pairs`` its entry of ``values`` (the recording's inputs, passed as ``[parameter(plugin, name)
    for ...]``), so that a replay reads the parameter's current variable and its derivative reaches
    it."""
    global _STANDING_IN
    outer = _STANDING_IN
    _STANDING_IN = dict(outer or {})
    _STANDING_IN.update({(id(pl), name): v for (pl, name), v in zip(pairs, values)})
    try:
        yield
    finally:
        _STANDING_IN = outer


@contextlib.contextmanager
def no_collection():
    """Python's cyclic garbage collector paused inside (a ``dr.freeze`` call): an integrator freed by
    a collection in the middle of another's recording (Mitsuba's Python plugins go with the
    collector, and their recordings with them) aborted the process (``tests/test_light_loop.py``, at its
    sixth test, in both runs before the pause)."""
    collecting = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if collecting:
            gc.enable()
