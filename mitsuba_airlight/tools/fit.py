r"""``airlight fit``: recover medium (and light) parameters from an image by inverse rendering.

Use: ``airlight fit TARGET.exr SCENE --params sigma_t,albedo,g [--iters N] [-o DIR] [--force]``.

The scene is loaded with the ``airlight`` integrator (noise-free, so every iteration's gradient is
exact: no Monte Carlo noise in the optimization; the scene's own ``airlight`` settings are kept) at
the target's resolution, with its sampler replaced by non-jittered stratum centres (``--spp``
rounded up to a square; see :func:`load_fit_scene` for why). The chosen parameters
start from a perturbed copy of the scene's values (``--start perturb``, the default), from the
scene's values (``--start scene``) or from ``--init NAME=VALUE,...``, and ``mi.ad.Adam`` minimizes the
relative squared error (``--loss relative``, :func:`loss_weights`)

.. math::

    \mathcal{L} = \frac{1}{N} \sum_{\text{pixels, channels}}
        \left(\frac{I(\theta) - T}{T + 0.1\,\bar T}\right)^2

(every pixel counts, so the dim fog that carries the attenuation information is not drowned by the
halo; ``--loss l2`` is :math:`\sum (I - T)^2 / \sum T^2`)
through the standard ``mi.render(scene, params)`` + ``dr.backward`` path.

Valid ranges are kept by optimizing unconstrained *latent* variables (:data:`PARAMETERS`):

=============  ===================================  =====================================
parameter      value from latent :math:`x`          range kept
=============  ===================================  =====================================
``sigma_t``    :math:`\sigma_t = e^{x}`             :math:`\sigma_t > 0`
``albedo``     :math:`a = 1/(1+e^{-x})` (logistic)  :math:`0 < a < 1`
``g``          :math:`g = \tanh x`                  :math:`|g| < 1` (:math:`|x| \le` 3.8, i.e. :math:`|g| \le 0.999`)
``intensity``  :math:`I = e^{x}`                    :math:`I > 0`
=============  ===================================  =====================================

Adam's step is then a *relative* step for ``sigma_t``/``intensity`` (``lr = 0.05`` ≈ 5 % per
iteration at most), which suits parameters spanning orders of magnitude. The learning rate decays
geometrically to ``lr × decay`` over the run (default ``decay = 0.1``), so the last iterations
refine instead of oscillating at Adam's step size.

Identifiability: the image depends on ``albedo`` and the light ``intensity`` only through their
product (times ``sigma_t``), so fit at most one of the two. ``sigma_s = albedo × sigma_t`` and
``sigma_t`` are separable only when the image contains paths of different optical lengths (a camera
inside the fog with a point light at an optical distance of order 1, seen at a range of angles — see
:func:`demo_scene_xml`); ``g`` needs rays that pass the light at a range of scattering angles.
The medium's ``scale`` is a plain (non-differentiable) float in Mitsuba 3.9.1, so it cannot be fitted;
fit ``sigma_t`` instead (the image depends on ``scale × sigma_t`` only).

Colour parameters (``sigma_t``, ``albedo``, ``intensity``) are fitted as one grey value when the
scene's start value is grey (all channels equal), per channel otherwise or with ``--per-channel``.

Outputs in ``DIR`` (default ``out/fit_SCENE``): ``fit.json`` (start, recovered and — when known —
true values with relative errors, the loss and parameter history, timings, settings), ``fit.png``
(loss and parameter error against iteration) and ``fitted.exr`` (the render at the recovered
values). All are written atomically; existing files are kept unless ``--force``.

The parameter-error curves need the true values: ``--truth NAME=VALUE,...``; with ``--start perturb``
and no ``--truth`` the scene's own values are taken as the truth (the self-consistency use: the
target was rendered from SCENE), recorded as ``"truth_source": "scene"``.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Mapping, Sequence

import numpy as np

from mitsuba_airlight.tools import options
from mitsuba_airlight.tools.progress import bar as progress_bar

#: the short parameter names: (mi.traverse key suffix, transform)
PARAMETERS = {
    "sigma_t": ("sigma_t.value.value", "log"),
    "albedo": ("albedo.value.value", "logit"),
    "g": ("phase_function.g", "tanh"),
    "intensity": ("intensity.value", "log"),
}
#: latent clamp for tanh (|g| <= 0.999) and the value clips used to initialise latents
G_LATENT_MAX = math.atanh(0.999)
ALBEDO_CLIP = 1e-4
#: the default perturbation of the start (added to the latent variable): sigma_t x e^0.4 = 1.49,
#: albedo 0.8 -> 0.69, g 0.3 -> -0.2, intensity x 1.49
PERTURB = {"log": 0.4, "logit": -0.6, "tanh": -0.5}
DEFAULT_ITERS = 300
DEFAULT_LR = 0.05
DEFAULT_DECAY = 0.1
DEFAULT_SPP = 4


#: loss kinds (``--loss``): the per-pixel weights w of  sum_pixels,channels w (I - T)^2
LOSSES = {
    "relative": "mean over pixels and channels of ((I - T) / (T + eps mean(T)))^2, eps = 0.1",
    "l2": "sum (I - T)^2 / sum T^2",
}
REL_EPS = 0.1


def loss_weights(target: np.ndarray, loss: str = "relative", eps: float = REL_EPS) -> np.ndarray:
    """Per-pixel weights of the loss (they depend on the target only, so the loss stays quadratic in
    the render and Monte Carlo gradient estimates stay unbiased). ``relative`` weighs every pixel by
    its inverse squared target value (floored at ``eps`` × the mean): the dim fog far from the
    light, which carries the attenuation (sigma_t) information, counts as much as the halo; a plain
    ``l2`` loss is dominated by the few pixels next to the light."""
    t = np.asarray(target, dtype=np.float64)
    if loss == "l2":
        return np.full(t.shape, 1.0 / np.sum(t * t))
    if loss == "relative":
        floor = eps * max(float(np.mean(np.abs(t))), 1e-30)
        return 1.0 / (np.square(np.abs(t) + floor) * t.size)
    raise FitError(f"unknown loss '{loss}' (use {', '.join(LOSSES)})")


class FitError(ValueError):
    """Bad fit input (unknown parameter, resolution mismatch, ...): a one-line user message.

    ``argument``: the keyword argument of :func:`fit` / :func:`run_fit` at fault where the message
    is about one (``names``, ``iters``, ``init``, ``truth``), else None; the CLI names its option."""

    def __init__(self, message: str, argument: str | None = None):
        super().__init__(message)
        self.argument = argument


# ---------------------------------------------------------------------------------------------
# transforms
# ---------------------------------------------------------------------------------------------
def to_latent(kind: str, value: np.ndarray) -> np.ndarray:
    """Latent variable of a parameter value (numpy, float64), clipped into the valid range."""
    v = np.asarray(value, dtype=float)
    if kind == "log":
        return np.log(np.maximum(v, 1e-8))
    if kind == "logit":
        v = np.clip(v, ALBEDO_CLIP, 1.0 - ALBEDO_CLIP)
        return np.log(v / (1.0 - v))
    if kind == "tanh":
        return np.clip(np.arctanh(np.clip(v, -0.999, 0.999)), -G_LATENT_MAX, G_LATENT_MAX)
    raise ValueError(kind)


def from_latent_np(kind: str, x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, dtype=float)
    if kind == "log":
        return np.exp(x)
    if kind == "logit":
        return 1.0 / (1.0 + np.exp(-x))
    if kind == "tanh":
        return np.tanh(x)
    raise ValueError(kind)


def from_latent(kind: str, x):
    """The same on Dr.Jit arrays (differentiable)."""
    import drjit as dr
    if kind == "log":
        return dr.exp(x)
    if kind == "logit":
        return dr.rcp(1.0 + dr.exp(-x))
    if kind == "tanh":
        return dr.tanh(x)
    raise ValueError(kind)


def clamp_latent(kind: str, x):
    import drjit as dr
    if kind == "tanh":
        return dr.clip(x, -G_LATENT_MAX, G_LATENT_MAX)
    if kind == "logit":
        return dr.clip(x, -30.0, 30.0)
    return dr.clip(x, -40.0, 40.0)


# ---------------------------------------------------------------------------------------------
# parameters of a scene
# ---------------------------------------------------------------------------------------------
@dataclass
class FitParam:
    name: str          #: as given (short name or full key)
    key: str           #: the mi.traverse key
    kind: str          #: transform: log | logit | tanh
    channels: int      #: components of the scene's value (3 for Color3f, 1 for Float)
    tied: bool         #: one latent value for all channels

    def latent_type(self):
        import mitsuba as mi
        return mi.Float if (self.tied or self.channels == 1) else mi.Color3f


def resolve_params(params, names: Sequence[str], per_channel: bool = False) -> list[FitParam]:
    """Map short names (``sigma_t``, ``albedo``, ``g``, ``intensity``) or full ``mi.traverse`` keys
    to :class:`FitParam`. A short name must match exactly one key (several media or lights: give
    the full key, e.g. ``fog.sigma_t.value.value``)."""
    out = []
    keys = list(params.keys())
    for raw in names:
        name = raw.strip()
        if not name:
            continue
        if name in PARAMETERS:
            suffix, kind = PARAMETERS[name]
            matches = [k for k in keys if k == suffix or k.endswith("." + suffix)]
            if not matches:
                raise FitError(f"the scene has no parameter '{name}' (no mi.traverse key ending in "
                               f"'{suffix}'; is the medium homogeneous with a constant {name}?)")
            if len(matches) > 1:
                raise FitError(f"parameter '{name}' is ambiguous: {', '.join(matches)}; "
                               f"give the full key instead")
            key = matches[0]
        elif name in keys:
            key = name
            kinds = [kd for suf, kd in PARAMETERS.values() if key.endswith(suf)]
            if not kinds:
                raise FitError(f"parameter '{name}' has no known valid range (supported: keys ending "
                               f"in {', '.join(s for s, _ in PARAMETERS.values())})")
            kind = kinds[0]
        else:
            hint = ""
            if name == "scale" or name.endswith(".scale"):
                hint = (" (the medium's 'scale' is a plain float in Mitsuba 3.9.1, not differentiable; "
                        "fit sigma_t instead)")
            raise FitError(f"unknown parameter '{name}': use {', '.join(PARAMETERS)} or a full "
                           f"mi.traverse key{hint}")
        value = np.atleast_1d(np.asarray(params[key], dtype=float)).ravel()
        tied = value.size > 1 and not per_channel and bool(np.all(value == value[0]))
        out.append(FitParam(name, key, kind, int(value.size), tied))
    if not out:
        raise FitError("no parameters to fit", "names")
    if len({p.key for p in out}) != len(out):
        raise FitError("a parameter is listed twice", "names")
    return out


def parse_values(text: str | None) -> dict[str, list[float]]:
    """``"sigma_t=0.3,albedo=0.8,g=0.5"`` (a colour as ``albedo=0.8:0.7:0.6``) -> dict of lists."""
    out: dict[str, list[float]] = {}
    if not text:
        return out
    for item in text.split(","):
        item = item.strip()
        if not item:
            continue
        name, sep, val = item.partition("=")
        if not sep:
            raise FitError(f"'{item}' is not of the form NAME=VALUE")
        try:
            out[name.strip()] = [float(v) for v in val.split(":")]
        except ValueError:
            raise FitError(f"'{item}': value is not a number") from None
        if not all(math.isfinite(v) for v in out[name.strip()]):
            raise FitError(f"'{item}': value must be finite")
    return out


def _lookup(values: Mapping[str, list], p: FitParam):
    for k in (p.name, p.key):
        if k in values:
            return values[k]
    for short, (suffix, _) in PARAMETERS.items():
        if p.key.endswith(suffix) and short in values:
            return values[short]
    return None


def _expand(v, n: int) -> np.ndarray:
    v = np.atleast_1d(np.asarray(v, dtype=float)).ravel()
    if v.size == 1:
        return np.repeat(v, n)
    if v.size != n:
        raise FitError(f"value {v.tolist()} has {v.size} components, expected 1 or {n}")
    return v


def _check_range(p: FitParam, v: np.ndarray, what: str, argument: str | None = None) -> None:
    ok = {"log": np.all(v > 0), "logit": np.all((v >= 0) & (v <= 1)), "tanh": np.all(np.abs(v) < 1)}[p.kind]
    if not ok:
        rng = {"log": "> 0", "logit": "in [0, 1]", "tanh": "in (-1, 1)"}[p.kind]
        raise FitError(f"{what} of '{p.name}' must be {rng}, got {v.tolist()}", argument)


# ---------------------------------------------------------------------------------------------
# the optimization
# ---------------------------------------------------------------------------------------------
@dataclass
class FitResult:
    params: list                          #: FitParam
    start: dict                           #: name -> list of values
    values: dict                          #: recovered (after the last step)
    truth: dict | None                    #: name -> list, or None
    truth_source: str | None
    loss: list = field(default_factory=list)        #: loss at each iteration's parameters
    history: list = field(default_factory=list)     #: name -> list, the values each loss was for
    times: list = field(default_factory=list)       #: wall time (s) since the timed start, after each iteration
    warmup_s: float = 0.0                 #: first (compiling) render + gradient, not in ``times``
    iters: int = 0
    settings: dict = field(default_factory=dict)

    def errors(self, values: Mapping | None = None) -> dict | None:
        """Relative error per parameter (max over channels) of ``values`` (default: recovered)."""
        if self.truth is None:
            return None
        values = self.values if values is None else values
        out = {}
        for name, t in self.truth.items():
            v, t = np.asarray(values[name]), np.asarray(t)
            out[name] = float(np.max(np.abs(v - t) / np.maximum(np.abs(t), 1e-12)))
        return out

    def error_history(self) -> list[float] | None:
        """Max relative parameter error (over parameters and channels) at each iteration."""
        if self.truth is None:
            return None
        return [max(self.errors(h).values()) for h in self.history]

    def final_error(self) -> float | None:
        e = self.errors()
        return None if e is None else max(e.values())

    def time_to(self, tol: float, stay: bool = True) -> float | None:
        """Wall time at which the max relative error first reaches ``tol`` (``stay``: and remains
        there until the end of the run); None if never."""
        eh = self.error_history()
        if eh is None:
            return None
        idx = None
        for i, e in enumerate(eh):
            if e <= tol:
                if idx is None:
                    idx = i
                if not stay:
                    break
            elif stay:
                idx = None
        if idx is None:
            return None
        # the loss/error of iteration i is known once that iteration's render finished
        return self.times[idx]

    def to_json(self) -> dict:
        errs = self.errors()
        return {
            "parameters": {p.name: {"key": p.key, "transform": p.kind, "tied_channels": p.tied,
                                    "start": self.start[p.name], "recovered": self.values[p.name],
                                    "truth": None if self.truth is None else self.truth.get(p.name),
                                    "relative_error": None if errs is None else errs.get(p.name)}
                           for p in self.params},
            "truth_source": self.truth_source,
            "final_loss": self.loss[-1] if self.loss else None,
            "final_max_relative_error": self.final_error(),
            "time_to_1pct_s": self.time_to(0.01),
            "iterations": self.iters,
            "wall_time_s": self.times[-1] if self.times else 0.0,
            "warmup_s": self.warmup_s,
            "settings": self.settings,
            "history": {"loss": self.loss, "time_s": self.times,
                        "values": {p.name: [h[p.name] for h in self.history] for p in self.params}},
        }


def _fmt(v) -> str:
    v = list(np.atleast_1d(v))
    if len(v) == 1 or all(x == v[0] for x in v):
        return "%.4g" % v[0]
    return "(" + ",".join("%.4g" % x for x in v) + ")"


def _to_mi(T, values):
    """An opaque Dr.Jit value of type T (never a literal baked into a kernel)."""
    import drjit as dr
    vals = [float(x) for x in np.atleast_1d(values)]
    x = T(*vals) if len(vals) > 1 else T(vals[0])
    dr.make_opaque(x)
    return x


def _param_value(p: FitParam, latent):
    """The scene parameter (Dr.Jit, attached) for a latent variable."""
    import mitsuba as mi
    v = from_latent(p.kind, latent)
    if p.channels == 3 and p.tied:
        return mi.Color3f(v, v, v)
    return v


def _read(p: FitParam, latent) -> list[float]:
    import drjit as dr
    x = np.atleast_1d(np.asarray(dr.detach(latent), dtype=float)).ravel()
    v = from_latent_np(p.kind, x)
    return [float(a) for a in _expand(v, p.channels)]


def fit(scene, target, names: Sequence[str], iters: int = DEFAULT_ITERS, lr: float = DEFAULT_LR,
        decay: float = DEFAULT_DECAY, spp: int | None = DEFAULT_SPP, seed: int = 0,
        vary_seed: bool = False, start: str = "perturb", init: Mapping | None = None,
        truth: Mapping | None = None, per_channel: bool = False, progress: bool = True,
        warmup: bool = True, callback: Callable | None = None, loss: str = "relative") -> FitResult:
    """Fit ``names`` of ``scene`` (loaded, any differentiable integrator) to ``target`` ((H, W, C)).

    ``start``: ``"perturb"`` (the scene's values moved by :data:`PERTURB` in latent space) or
    ``"scene"``; ``init`` overrides start values per parameter. ``truth``: the true values (for the
    error history); with ``start="perturb"`` and no ``truth`` the scene's values are the truth.
    ``vary_seed``: a new sampler seed each iteration (for Monte Carlo integrators; ``airlight`` is
    deterministic up to pixel jitter, so a fixed seed gives a fixed, smooth objective).
    ``warmup``: one untimed render + gradient first (kernel compilation), excluded from ``times``.
    The scene's parameters are left at the recovered values.
    """
    import drjit as dr
    import mitsuba as mi

    if iters < 1:
        raise FitError(f"the iteration count must be >= 1, got {iters}", "iters")
    if not (lr > 0 and math.isfinite(lr)):
        raise FitError(f"learning rate must be positive, got {lr}")
    if not (0 < decay <= 1):
        raise FitError(f"learning-rate decay must lie in (0, 1], got {decay}")
    params = mi.traverse(scene)
    fps = resolve_params(params, names, per_channel=per_channel)
    film = scene.sensors()[0].film()
    w, h = (int(x) for x in film.size())
    target = np.asarray(target, dtype=np.float32)
    if target.ndim == 2:
        target = target[..., None]
    if target.shape[:2] != (h, w):
        raise FitError(f"target is {target.shape[1]}x{target.shape[0]}, the scene renders {w}x{h}")
    if not np.all(np.isfinite(target)):
        raise FitError("target image has non-finite pixels")
    t64 = target.astype(np.float64)
    if not np.sum(np.square(t64)) > 0:
        raise FitError("target image is black: nothing to fit")
    target_t = mi.TensorXf(target)
    weight_t = mi.TensorXf(loss_weights(target, loss).astype(np.float32))

    scene_vals = {p.name: _expand(np.asarray(params[p.key], dtype=float), p.channels) for p in fps}
    init = dict(init or {})
    start_vals, latents = {}, {}
    for p in fps:
        v = _lookup(init, p)
        if v is not None:
            v = _expand(v, p.channels)
            _check_range(p, v, "start value", "init")
            x = to_latent(p.kind, v)
        else:
            x = to_latent(p.kind, scene_vals[p.name])
            if start == "perturb":
                x = x + PERTURB[p.kind]
            elif start != "scene":
                raise FitError(f"unknown start '{start}' (perturb or scene)")
        if p.tied:
            x = x[:1]
        latents[p.name] = x
        start_vals[p.name] = [float(a) for a in _expand(from_latent_np(p.kind, x), p.channels)]
    truth_source = None
    truth_vals = None
    if truth:
        truth_vals, truth_source = {}, "given"
        for p in fps:
            t = _lookup(truth, p)
            if t is None:
                raise FitError(f"no true value given for '{p.name}'", "truth")
            truth_vals[p.name] = [float(a) for a in _expand(t, p.channels)]
    elif start == "perturb" and not init:
        truth_vals = {k: [float(a) for a in v] for k, v in scene_vals.items()}
        truth_source = "scene"

    opt = mi.ad.Adam(lr=lr)
    for p in fps:
        opt[p.name] = _to_mi(p.latent_type(), latents[p.name])

    def apply():
        for p in fps:
            params[p.key] = _param_value(p, opt[p.name])
        params.update()

    def step(i):
        apply()
        img = mi.render(scene, params, spp=spp or 0, seed=(seed + i) if vary_seed else seed)
        diff = img - target_t
        loss = dr.sum(diff * diff * weight_t, axis=None)
        dr.schedule(loss)
        dr.backward(loss)
        return float(loss.array[0] if hasattr(loss, "array") else loss)

    res = FitResult(params=fps, start=start_vals, values={}, truth=truth_vals, truth_source=truth_source,
                    settings={"iters": iters, "lr": lr, "decay": decay, "spp": spp, "seed": seed,
                              "vary_seed": vary_seed, "start": start, "per_channel": per_channel,
                              "loss": loss, "loss_formula": LOSSES[loss],
                              "transforms": {p.name: p.kind for p in fps}})
    if warmup:
        t0 = time.perf_counter()
        step(0)
        res.warmup_s = time.perf_counter() - t0
        # a fresh optimizer state: the warm-up must not move anything
        opt = mi.ad.Adam(lr=lr)
        for p in fps:
            opt[p.name] = _to_mi(p.latent_type(), latents[p.name])

    bar = progress_bar(iters, "fit", progress)
    t0 = time.perf_counter()
    try:
        for i in range(iters):
            values = {p.name: _read(p, opt[p.name]) for p in fps}
            lval = step(i)
            if not math.isfinite(lval):
                raise FitError(f"the loss became {lval} at iteration {i} (values {values})")
            opt.set_learning_rate(lr * decay ** (i / max(iters - 1, 1)))
            opt.step()
            for p in fps:
                opt[p.name] = clamp_latent(p.kind, opt[p.name])
            dr.eval([opt[p.name] for p in fps])
            el = time.perf_counter() - t0
            res.loss.append(lval)
            res.history.append(values)
            res.times.append(el)
            res.iters = i + 1
            bar.set_postfix_str(f"loss {lval:.3e} " + " ".join(f"{k} {_fmt(v)}" for k, v in values.items()),
                                refresh=False)
            bar.update(1)
            if callback is not None:
                callback(i, lval, values)
    finally:
        bar.close()
        res.values = {p.name: _read(p, opt[p.name]) for p in fps}
        # leave the scene at the recovered values, detached
        for p in fps:
            params[p.key] = _to_mi(type(params[p.key]), res.values[p.name] if p.channels > 1
                                   else res.values[p.name][0])
        params.update()
    return res


# ---------------------------------------------------------------------------------------------
# the demo scene (tests, scripts/fit_compare.py)
# ---------------------------------------------------------------------------------------------
DEMO = {"sigma_t": 0.35, "albedo": 0.75, "g": 0.3, "intensity": 30.0}


def demo_scene_xml(res: int = 32, spp: int = 4, integrator: str | Mapping = "airlight",
                   sigma_t: float = DEMO["sigma_t"], albedo: float = DEMO["albedo"],
                   g: float = DEMO["g"], intensity: float = DEMO["intensity"],
                   sampler: str = "independent", light=(0.9, 0.4, -3.0)) -> str:
    """The fit scene: HG fog filling a 12 m box that the camera looks into from just outside its
    front face (``prbvolpath`` does not support a camera inside a medium), a point light inside at
    optical distance ~1.1 from the camera, seen off-centre, and a diffuse floor 1 m below the
    camera, inside the fog.

    Identifiability (checked with the Jacobian of the weighted residuals w.r.t. the latent
    variables at the truth, tests/test_fit.py): fog alone constrains mainly the overall level
    ``sigma_s e^{-sigma_t |p - o|}`` and the halo shape; its Jacobian's condition number is ~50,
    the weak direction trading sigma_t against albedo. The floor, lit through ``e^{-sigma_t (r + t)}``
    over camera distances from 1 to ~12 m and independent of the albedo, separates sigma_t from
    sigma_s = albedo sigma_t (condition number ~5); g is set by the halo's angular profile (pixel
    rays pass the light at distances from ~0.05 to ~3 m, at scattering angles from ~0 to ~90°).

    ``sampler="stratified"`` gives non-jittered stratum centres (``spp`` a square): the same rays in
    every render whatever the seed, so a gradient pass (which Mitsuba runs with another seed) sees
    exactly the primal's rays. ``integrator``: a name (``volpath``/``prbvolpath`` get
    ``max_depth = 2``, ``airlight`` ``max_crossings = 1``) or a dict."""
    if isinstance(integrator, str):
        integ = {"type": integrator}
        if integrator in ("volpath", "prbvolpath"):
            integ["max_depth"] = 2
    else:
        integ = dict(integrator)
    if integ["type"] == "airlight":
        # the camera ray crosses one medium boundary (the box's front face) before the floor or the
        # far face ends it: following more crossings would only trace idle segments
        integ.setdefault("max_crossings", 1)
    attrs = "".join(f'<integer name="{k}" value="{v}"/>' for k, v in integ.items() if k != "type")
    jitter = '<boolean name="jitter" value="false"/>' if sampler == "stratified" else ""
    lx, ly, lz = (float(c) for c in light)
    return f"""<scene version="3.0.0">
    <integrator type="{integ['type']}">{attrs}</integrator>
    <medium type="homogeneous" id="fog">
        <rgb name="sigma_t" value="{sigma_t!r}"/>
        <rgb name="albedo" value="{albedo!r}"/>
        <phase type="hg"><float name="g" value="{g!r}"/></phase>
    </medium>
    <shape type="cube" id="fog_box">
        <transform name="to_world"><scale value="6"/><translate y="2" z="-6"/></transform>
        <bsdf type="null"/>
        <ref name="interior" id="fog"/>
    </shape>
    <sensor type="perspective" id="sensor">
        <float name="fov" value="70"/>
        <transform name="to_world"><lookat origin="0, 0, 0.05" target="0, 0, -1" up="0, 1, 0"/></transform>
        <sampler type="{sampler}"><integer name="sample_count" value="{spp}"/>{jitter}</sampler>
        <film type="hdrfilm"><integer name="width" value="{res}"/><integer name="height" value="{res}"/>
            <rfilter type="box"/></film>
    </sensor>
    <shape type="rectangle" id="floor">
        <transform name="to_world"><scale value="5.99"/><rotate x="1" angle="-90"/><translate y="-1" z="-6"/></transform>
        <bsdf type="diffuse"><rgb name="reflectance" value="0.5"/></bsdf>
    </shape>
    <emitter type="point" id="lamp">
        <point name="position" x="{lx!r}" y="{ly!r}" z="{lz!r}"/>
        <rgb name="intensity" value="{intensity!r}"/>
    </emitter>
</scene>
"""


# ---------------------------------------------------------------------------------------------
# plot and files
# ---------------------------------------------------------------------------------------------
def plot(res: FitResult, path, force: bool = False, create_dirs: bool = False, title: str = "") -> Path:
    """Loss and relative parameter error (or the parameter values, without a truth) per iteration."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from mitsuba_airlight.tools.io import atomic_path

    it = np.arange(1, res.iters + 1)
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    ax = axes[0]
    ax.semilogy(it, np.maximum(res.loss, 1e-30), color="k")
    ax.set_xlabel("iteration")
    kind = res.settings.get("loss", "relative")
    ax.set_ylabel(f"loss  mean ((I−T) / (T + {REL_EPS:g} mean T))²" if kind == "relative"
                  else "loss  Σ(I−T)² / ΣT²")
    ax.set_title("loss")
    ax.grid(True, which="both", alpha=0.3)
    ax = axes[1]
    for p in res.params:
        vals = np.array([h[p.name] for h in res.history])  # (iters, channels)
        if res.truth is not None:
            t = np.asarray(res.truth[p.name])
            e = np.max(np.abs(vals - t) / np.maximum(np.abs(t), 1e-12), axis=1)
            ax.semilogy(it, np.maximum(e, 1e-8), label=p.name)
        else:
            ax.plot(it, vals[:, 0], label=p.name)
    if res.truth is not None:
        ax.axhline(0.01, color="grey", ls="--", lw=0.8, label="1 %")
        ax.set_ylabel("relative parameter error")
        ax.set_title("parameter error")
    else:
        ax.set_ylabel("value")
        ax.set_title("parameters")
    ax.set_xlabel("iteration")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    with atomic_path(path, force=force, create_dirs=create_dirs, suffix=".png") as tmp:
        fig.savefig(tmp, format="png", dpi=110)
    plt.close(fig)
    return Path(path)


def _resolve_int(value, params, root) -> int:
    """An XML integer attribute that may be a ``$name`` (``-D`` parameter or ``<default>``)."""
    v = str(value)
    if v.startswith("$"):
        name = v[1:]
        v = params.get(name) or next((d.get("value") for d in root.iter("default")
                                      if d.get("name") == name), "1")
    try:
        return max(1, int(float(v)))
    except (TypeError, ValueError):
        return 1


def load_fit_scene(scene_path, integrator=None, spp=DEFAULT_SPP, res=None, params=None,
                   deterministic: bool = True):
    """Load ``scene_path`` for fitting: ``integrator`` None keeps the scene's own integrator when
    it is ``airlight`` (its settings, e.g. ``max_crossings``) and uses ``airlight`` otherwise.

    ``deterministic`` (with airlight): the sensors' sampler becomes ``stratified`` without jitter
    (``spp`` rounded up to a square): every pass then traces the same rays, stratum centres.
    This matters because ``mi.render(scene, params)`` renders the differential pass with a
    different seed than the primal one: with a random sampler the gradient would be that of
    other rays than the loss's (badly so in the pixel that contains a point light, where the
    radiance ~ 1/distance varies by orders of magnitude within the pixel).

    Returns ``(scene, info)`` (:class:`mitsuba_airlight.tools.render.SceneInfo`)."""
    import math as _m
    import xml.etree.ElementTree as ET
    import mitsuba as mi
    from mitsuba_airlight.tools.render import ensure_variant, load_prepared, prepare_scene_xml

    if not mi.variant():
        ensure_variant()
    params = dict(params or {})
    info = prepare_scene_xml(scene_path, integrator=integrator, spp=spp, res=res, params=params)
    if integrator is None and info.integrator.get("type") != "airlight":
        info = prepare_scene_xml(scene_path, integrator="airlight", spp=spp, res=res, params=params)
    if deterministic and info.integrator.get("type") == "airlight":
        text = info.xml
        lead = len(text) - len(text.lstrip("\n"))
        root = ET.fromstring(text.strip())
        for sensor in root.iter("sensor"):
            sampler = sensor.find("sampler")
            n = spp
            if sampler is None:
                sampler = ET.SubElement(sensor, "sampler")
            elif n is None:
                for c in sampler:
                    if c.get("name") == "sample_count":
                        n = _resolve_int(c.get("value"), params, root)
            k = max(1, int(_m.ceil(_m.sqrt(n or 1) - 1e-9)))
            sampler.attrib = {"type": "stratified"}
            for c in list(sampler):
                sampler.remove(c)
            ET.SubElement(sampler, "integer", {"name": "sample_count", "value": str(k * k)})
            ET.SubElement(sampler, "boolean", {"name": "jitter", "value": "false"})
        info.xml = "\n" * lead + ET.tostring(root, encoding="unicode")
    return load_prepared(info)


def run_fit(target_path, scene_path, names, out_dir=None, force=False, integrator=None,
            iters=DEFAULT_ITERS, lr=DEFAULT_LR, decay=DEFAULT_DECAY, spp=DEFAULT_SPP, seed=0,
            start="perturb", init=None, truth=None, per_channel=False, progress=True,
            params=None, log=print, loss="relative") -> FitResult:
    """``airlight fit``: read the target EXR, load the scene at its resolution, fit, write
    ``fit.json``, ``fit.png`` and ``fitted.exr`` into ``out_dir``."""
    from mitsuba_airlight.tools.io import OutputExistsError, check_writable, read_exr, write_exr, write_json
    from mitsuba_airlight.tools.render import SceneError

    target_path, scene_path = Path(target_path), Path(scene_path)
    out = Path(out_dir) if out_dir else Path("out") / f"fit_{scene_path.stem}"
    files = {k: out / f for k, f in (("json", "fit.json"), ("png", "fit.png"), ("exr", "fitted.exr"))}
    if out.exists() and not out.is_dir():
        raise NotADirectoryError(f"output '{out}' is not a directory")
    for f in files.values():  # fail before the expensive part
        if f.exists() and not force:
            raise OutputExistsError(f)
    try:
        target, _ = read_exr(target_path)
    except KeyError as e:
        raise FitError(str(e).strip("'\"")) from None
    except FileNotFoundError:
        raise FileNotFoundError(f"target EXR '{target_path}' not found") from None
    except Exception as e:  # OpenEXR raises plain exceptions for non-EXR files
        raise FitError(f"cannot read target EXR '{target_path}': {e}") from None
    h, w = target.shape[:2]
    scene, info = load_fit_scene(scene_path, integrator=integrator, spp=spp, res=(w, h), params=params)
    spp = info.spp
    try:
        res = fit(scene, target, names, iters=iters, lr=lr, decay=decay, spp=spp, seed=seed,
                  vary_seed=(info.integrator.get("type") != "airlight"), start=start, init=init,
                  truth=truth, per_channel=per_channel, progress=progress, loss=loss)
    except RuntimeError as e:  # Mitsuba/Dr.Jit errors (e.g. a non-differentiable integrator)
        raise SceneError(f"fit failed: {str(e).strip().splitlines()[0]}") from None
    res.settings.update({"target": str(target_path), "scene": str(scene_path),
                         "integrator": info.integrator, "resolution": [w, h]})
    for f in files.values():
        check_writable(f, force=force, create_dirs=True)
    write_json(files["json"], res.to_json(), force=force, create_dirs=True)
    plot(res, files["png"], force=force, title=f"airlight fit: {scene_path.name} → {target_path.name}")
    import mitsuba as mi
    img = np.asarray(mi.render(scene, spp=spp or 0, seed=seed))
    write_exr(files["exr"], img, header={"fit": ", ".join(f"{k}={_fmt(v)}" for k, v in res.values.items())},
              force=force, create_dirs=True)
    if log is not None:
        errs = res.errors()
        for p in res.params:
            e = "" if errs is None else f"  (truth {_fmt(res.truth[p.name])}, error {100 * errs[p.name]:.2f} %)"
            log(f"{p.name:10s} start {_fmt(res.start[p.name])} -> {_fmt(res.values[p.name])}{e}")
        log(f"final loss {res.loss[-1]:.3e} after {res.iters} iterations, {res.times[-1]:.1f} s "
            f"(+{res.warmup_s:.1f} s warm-up/compilation); wrote {files['json']}, {files['png']}, {files['exr']}")
    return res


# ---------------------------------------------------------------------------------------------
# command line
# ---------------------------------------------------------------------------------------------
#: the option of ``airlight fit`` that sets each keyword argument of :func:`run_fit` (FitError.argument)
OPTION_OF = {"names": "--params", "iters": "--iters", "init": "--init", "truth": "--truth"}


def cmd_fit(args) -> int:
    options.setup_variant(args)
    names = [n for n in args.params.split(",") if n.strip()]
    if args.spp is not None and args.spp < 1:
        raise options.CliError(f"impossible sample count '{args.spp}': must be a positive integer")
    try:
        run_fit(args.target, args.scene, names, out_dir=args.output, force=args.force,
                integrator=options.integrator_from(args), iters=args.iters, lr=args.lr,
                decay=args.decay, spp=args.spp, seed=args.seed, start=args.start,
                init=parse_values(args.init), truth=parse_values(args.truth),
                per_channel=args.per_channel, progress=not args.quiet, loss=args.loss,
                params=options.scene_params(args))
    except FitError as e:
        option = OPTION_OF.get(e.argument)
        raise options.CliError(f"{option}: {e}" if option else str(e)) from None
    return 0


def add_parser(subparsers):
    """Register the ``fit`` subcommand on ``subparsers`` (an ``argparse`` sub-parsers action)."""
    s = subparsers.add_parser(
        "fit", help="recover medium parameters from a target image (inverse rendering)",
        description="Optimize the chosen parameters of SCENE (mi.ad.Adam on log sigma_t, logit "
                    "albedo, atanh g, log intensity) so that its airlight render matches TARGET.exr; "
                    "write DIR/fit.json (recovered values), DIR/fit.png (loss and parameter error "
                    "per iteration) and DIR/fitted.exr.")
    s.add_argument("target", metavar="TARGET.exr", help="target image (its resolution is used)")
    options.add_scene_options(
        s, integrator_help="differentiable integrator (default airlight; e.g. prbvolpath -I max_depth=2)")
    s.add_argument("--params", default="sigma_t,albedo,g", metavar="LIST",
                   help="comma-separated: sigma_t, albedo, g, intensity or full mi.traverse keys "
                        "(default sigma_t,albedo,g)")
    s.add_argument("--iters", type=int, default=DEFAULT_ITERS, metavar="N",
                   help=f"Adam iterations (default {DEFAULT_ITERS})")
    s.add_argument("--lr", type=float, default=DEFAULT_LR, help=f"learning rate in latent units (default {DEFAULT_LR})")
    s.add_argument("--decay", type=float, default=DEFAULT_DECAY,
                   help=f"final learning rate as a fraction of --lr, geometric decay (default {DEFAULT_DECAY})")
    s.add_argument("--spp", type=int, default=DEFAULT_SPP, help=f"samples per pixel per iteration (default {DEFAULT_SPP})")
    s.add_argument("--start", choices=("perturb", "scene"), default="perturb",
                   help="start from the scene's values perturbed (default) or as they are")
    s.add_argument("--init", default=None, metavar="NAME=V,...", help="explicit start values (colour: a:b:c)")
    s.add_argument("--truth", default=None, metavar="NAME=V,...",
                   help="true values for the error curves (default with --start perturb: the scene's)")
    s.add_argument("--per-channel", action="store_true", help="fit colour parameters per channel even when grey")
    s.add_argument("--loss", choices=tuple(LOSSES), default="relative",
                   help="relative (default): per-pixel relative squared error; l2: sum (I-T)^2 / sum T^2")
    options.add_output_options(s, "DIR", "output directory (default out/fit_SCENE; created if missing)")
    s.set_defaults(func=cmd_fit)
    return s
