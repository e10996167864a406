"""Scene loading with overrides, multi-pass rendering with error estimates, and the airlight/volpath
comparison; shared by the ``airlight`` CLI and ``scripts/``.

* :func:`load_scene` loads ANY Mitsuba 3 XML file, replacing its ``<integrator>``, the sensors'
  sampler ``sample_count`` and film ``width``/``height`` (the XML is edited with ElementTree and
  loaded with ``mi.load_string``, relative paths resolved against the scene file's directory).
  Bad input raises :class:`SceneError` with a one-line message (what the CLI prints).
* :func:`render` renders in passes (independent seeds, averaged) and returns the mean image, the
  per-pixel standard error of that mean (from the pass-to-pass variance, ≥ 4 passes) and timings.
* :func:`render_to_file` = ``airlight render``; :func:`compare` = ``airlight compare``.

Integrator names (:data:`INTEGRATORS`): ``airlight`` (this package's analytic single scattering),
``volpath`` (Mitsuba's, with ``max_depth = 2``: single scattering + direct surface light, the ground
truth), ``volpath_full`` (``max_depth = -1``), ``equiangular``, ``raymarch``; any other name is passed
through as ``{"type": name}``; a dict is a full specification (``{"type": ..., param: value}``).
"""
from __future__ import annotations

import copy
import json
import math
import re
import sys
import time
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping

import numpy as np

from mitsuba_airlight.errors import SceneError, scene_error_in  # noqa: F401  (SceneError: part of this module's API)
from mitsuba_airlight.tools.progress import bar as progress_bar

MAX_RESOLUTION = 16384
#: samples (pixels × spp) per pass when the number of passes is automatic (≈ 0.3 s of volpath here)
MAX_SAMPLES_PER_PASS = 1 << 24
DEFAULT_VARIANT = "llvm_ad_rgb"

INTEGRATORS: dict[str, dict] = {
    "airlight": {"type": "airlight"},
    "volpath": {"type": "volpath", "max_depth": 2},
    "volpath_full": {"type": "volpath", "max_depth": -1},
    "equiangular": {"type": "equiangular"},
    "raymarch": {"type": "raymarch"},
}
#: the ground truth of ``compare``: single scattering + direct surface lighting
REFERENCE = {"type": "volpath", "max_depth": 2}


# ---------------------------------------------------------------------------------------------
# variant, integrator specifications, resolution
# ---------------------------------------------------------------------------------------------
def ensure_variant(variant: str | None = None) -> str:
    """Set ``variant`` (or :data:`DEFAULT_VARIANT` if none is active) and register this package's
    plugins for it. Raises :class:`SceneError` for an unknown variant."""
    import mitsuba as mi
    import mitsuba_airlight

    if variant is None:
        variant = mi.variant() or DEFAULT_VARIANT
    if variant != mi.variant():
        if variant not in mi.variants():
            raise SceneError(f"unknown Mitsuba variant '{variant}' (available: {', '.join(mi.variants())})")
        mi.set_variant(variant)
    try:
        mitsuba_airlight.register()
    except mitsuba_airlight.AirlightEnvironmentError as e:
        raise SceneError(str(e)) from None
    except Exception as e:  # a broken plugin module must not block Mitsuba's own integrators
        global _register_warned
        if not _register_warned:
            _register_warned = True
            print(f"airlight: warning: registering this package's integrators failed "
                  f"({type(e).__name__}: {e}); only Mitsuba's own plugins are available", file=sys.stderr)
    return variant


_register_warned = False


def integrator_spec(integrator) -> dict:
    """A name (see :data:`INTEGRATORS`) or a dict -> a dict with ``type`` and parameters."""
    if isinstance(integrator, Mapping):
        spec = dict(integrator)
        if "type" not in spec:
            raise SceneError(f"integrator specification {spec} has no 'type'")
        return spec
    if not isinstance(integrator, str) or not integrator:
        raise SceneError(f"invalid integrator {integrator!r}")
    return copy.deepcopy(INTEGRATORS.get(integrator, {"type": integrator}))


def parse_resolution(res) -> tuple[int, int] | None:
    """``"WxH"`` / ``(w, h)`` / ``None`` -> ``(w, h)``; raises :class:`SceneError` unless both are
    integers in ``1..16384``."""
    if res is None:
        return None
    if isinstance(res, str):
        m = re.fullmatch(r"\s*([^xX*, ]+)\s*[xX*,]\s*([^xX*, ]+)\s*", res)
        if not m:
            raise SceneError(f"impossible resolution '{res}': expected WIDTHxHEIGHT, e.g. 256x256")
        parts = m.groups()
    else:
        try:
            parts = tuple(res)
        except TypeError:
            raise SceneError(f"impossible resolution {res!r}: expected (width, height)") from None
        if len(parts) != 2:
            raise SceneError(f"impossible resolution {res!r}: expected (width, height)")
    out = []
    for p in parts:
        try:
            f = float(p)
        except (TypeError, ValueError):
            f = math.nan
        if not math.isfinite(f) or f != int(f):
            raise SceneError(f"impossible resolution '{_fmt_res(res)}': width and height must be integers")
        out.append(int(f))
    w, h = out
    if not (1 <= w <= MAX_RESOLUTION and 1 <= h <= MAX_RESOLUTION):
        raise SceneError(f"impossible resolution '{_fmt_res(res)}': width and height must be in "
                         f"1..{MAX_RESOLUTION}")
    return w, h


def _fmt_res(res) -> str:
    return res.strip() if isinstance(res, str) else "x".join(str(r) for r in res)


def _check_spp(spp) -> int | None:
    if spp is None:
        return None
    try:
        ok = float(spp) == int(spp) and int(spp) >= 1
    except (TypeError, ValueError):
        ok = False
    if not ok:
        raise SceneError(f"impossible sample count '{spp}': must be a positive integer")
    return int(spp)


# ---------------------------------------------------------------------------------------------
# XML editing
# ---------------------------------------------------------------------------------------------
def _xml_value(v):
    """Python value -> (Mitsuba XML tag, value string)."""
    if isinstance(v, bool):
        return "boolean", "true" if v else "false"
    if isinstance(v, (int, np.integer)):
        return "integer", str(int(v))
    if isinstance(v, (float, np.floating)):
        return "float", repr(float(v))
    if isinstance(v, (list, tuple)) and len(v) == 3:
        return "rgb", ", ".join(repr(float(x)) for x in v)
    return "string", str(v)


def _integrator_element(spec: dict, tail: str | None) -> ET.Element:
    el = ET.Element("integrator", {"type": str(spec["type"])})
    for k, v in spec.items():
        if k == "type":
            continue
        tag, s = _xml_value(v)
        ET.SubElement(el, tag, {"name": str(k), "value": s})
    el.tail = tail
    return el


def _set_named(parent: ET.Element, tag: str, name: str, value: str) -> None:
    for child in parent:
        if child.get("name") == name:
            child.set("value", value)
            return
    el = ET.SubElement(parent, tag, {"name": name, "value": value})
    el.tail = ""


def _defaults(root: ET.Element, params: Mapping[str, str]) -> dict[str, str]:
    d = {el.get("name"): el.get("value") for el in root.iter("default") if el.get("name")}
    d.update({k: str(v) for k, v in params.items()})
    return d


_PARAM_NAME = re.compile(r"[A-Za-z_]\w*$")


def _apply_params(path: Path, root: ET.Element, params: Mapping[str, str]) -> None:
    """Write the scene parameters into the XML as ``<default>`` values (replacing the scene's own
    default, or added first in the scene) instead of passing them to ``mi.load_string`` as keyword
    arguments: there a parameter named like one of its own keywords (``parallel``, ``optimize``)
    would be taken as that keyword. A name no ``$name`` refers to is refused, as Mitsuba would."""
    text = ET.tostring(root, encoding="unicode")
    unused = [k for k in params if not re.search(r"\$" + re.escape(k) + r"(?!\w)", text)]
    bad = [k for k in params if not _PARAM_NAME.match(k)]
    if bad:
        raise SceneError(f"invalid scene parameter name '{bad[0]}': expected letters, digits and '_'")
    if unused and not any(True for _ in root.iter("include")):  # an included file may use them
        raise SceneError(f"scene '{path}' does not use the parameter(s) "
                         f"{', '.join('$' + k for k in unused)}")
    existing = {el.get("name"): el for el in root.iter("default")}
    for k, v in params.items():
        if k in existing:
            existing[k].set("value", str(v))
        else:  # first in the scene, on the line of <scene>: the file's line numbers are kept
            el = ET.Element("default", {"name": k, "value": str(v)})
            el.tail = ""
            root.insert(0, el)


def _resolve(value: str | None, env: Mapping[str, str]):
    if value is None:
        return None
    s = re.sub(r"\$(\w+)", lambda m: env.get(m.group(1), m.group(0)), value)
    for conv in (int, float):
        try:
            return conv(s)
        except ValueError:
            pass
    return {"true": True, "false": False}.get(s, s)


def _element_spec(el: ET.Element, env) -> dict:
    spec = {"type": re.sub(r"\$(\w+)", lambda m: env.get(m.group(1), m.group(0)), el.get("type") or "")}
    for child in el:
        if child.get("name") and child.get("value") is not None:
            spec[child.get("name")] = _resolve(child.get("value"), env)
    return spec


def _parse_xml(path: Path, text: str) -> ET.Element:
    parser = ET.XMLParser(target=ET.TreeBuilder(insert_comments=True))
    try:
        parser.feed(text)
        return parser.close()
    except ET.ParseError as e:
        line, col = e.position
        lines = text.splitlines()
        src = lines[line - 1].strip() if 0 < line <= len(lines) else ""
        msg = re.sub(r": line \d+, column \d+$", "", str(e))
        raise SceneError(f"malformed XML in '{path}' at line {line}, column {col + 1}: {msg}"
                         + (f" (line {line}: {src[:80]})" if src else "")) from None


@dataclass
class SceneInfo:
    """What :func:`load_scene` did: the effective settings, for headers and ``metrics.json``."""
    path: Path
    integrator: dict
    spp: int | None = None
    resolution: tuple[int, int] | None = None
    params: dict = field(default_factory=dict)
    xml: str = ""


def prepare_scene_xml(path, integrator=None, spp=None, res=None, params: Mapping | None = None) -> SceneInfo:
    """Read ``path`` and apply the overrides; returns a :class:`SceneInfo` whose ``xml`` is the text
    to load (line numbers preserved, so Mitsuba's messages point at the user's file). ``params``:
    the scene's ``$name`` parameters (a mapping, so that no name collides with these keywords:
    Mitsuba's own test scenes call their resolution ``res``)."""
    params = dict(params or {})
    path = Path(path)
    if not path.exists():
        raise SceneError(f"scene file '{path}' not found")
    if path.is_dir():
        raise SceneError(f"scene file '{path}' is a directory")
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise SceneError(f"cannot read scene file '{path}': {e}") from None
    res = parse_resolution(res)
    spp = _check_spp(spp)
    root = _parse_xml(path, text)
    if root.tag != "scene":
        raise SceneError(f"'{path}' is not a Mitsuba scene: its root element is <{root.tag}>, not <scene>")
    env = _defaults(root, params)
    _apply_params(path, root, params)

    # integrator: replace the top-level one(s) in place, or insert one first
    old = [el for el in root if el.tag == "integrator"]
    if integrator is not None:
        spec = integrator_spec(integrator)
        idx = list(root).index(old[0]) if old else 0
        tail = old[0].tail if old else None
        for el in old:
            root.remove(el)
        root.insert(idx, _integrator_element(spec, tail))
    elif old:
        spec = _element_spec(old[0], env)
    else:
        spec = {"type": "path"}  # Mitsuba's default

    sensors = [el for el in root if el.tag == "sensor"]
    if (spp is not None or res is not None) and not sensors:
        raise SceneError(f"'{path}' has no <sensor> at the top level to set the sample count/resolution of")
    for sensor in sensors:
        if spp is not None:
            sampler = sensor.find("sampler")
            if sampler is None:
                sampler = ET.SubElement(sensor, "sampler", {"type": "independent"})
                sampler.tail = ""
            _set_named(sampler, "integer", "sample_count", str(spp))
        if res is not None:
            film = sensor.find("film")
            if film is None:
                film = ET.SubElement(sensor, "film", {"type": "hdrfilm"})
                film.tail = ""
            for child in list(film):  # a crop window of the old size would be out of bounds
                if child.get("name", "").startswith("crop_"):
                    film.remove(child)
            _set_named(film, "integer", "width", str(res[0]))
            _set_named(film, "integer", "height", str(res[1]))

    body = ET.tostring(root, encoding="unicode")
    start = text.find("<" + root.tag)
    xml = "\n" * text.count("\n", 0, max(start, 0)) + body
    return SceneInfo(path=path, integrator=spec, spp=spp, resolution=res,
                     params={k: str(v) for k, v in params.items()}, xml=xml)


def _short_mitsuba_error(e: Exception, info: SceneInfo) -> str:
    msg = str(e).strip()
    first = msg.splitlines()[0] if msg else type(e).__name__
    rest = " ".join(x.strip() for x in msg.splitlines()[1:])
    loc = ""
    m = re.search(r"(?:At|While loading|Error while loading) string \(line (\d+), col (\d+)\):\s*", first)
    m_line = None
    if m:
        loc = f"{info.path}:{m.group(1)}: "
        m_line = m.group(1)
        first = first[m.end():]
    first = re.sub(r"\[[\w.]+:\d+\]\s*", "", first).strip()
    m = re.search(r'failed to instantiate (\w+) plugin of type "([^"]+)": \[PluginManager\] Plugin "[^"]+" not found',
                  first)
    if m:
        kind, name = m.groups()
        hint = ""
        if kind == "integrator" and name in INTEGRATORS:
            hint = (f" (this package's '{name}' integrator is not registered: is its module written, "
                    f"and was mitsuba_airlight.register() called after mi.set_variant()?)")
        return f"{loc}unsupported {kind} plugin '{name}': Mitsuba has no plugin of that name{hint}"
    m = re.search(r"Found unused parameters:", first)
    if m:
        names = re.findall(r"\$(\w+)=", rest)
        return f"scene '{info.path}' does not use the parameter(s) {', '.join('$' + n for n in names) or rest}"
    text = (first + (" " + rest if rest else "")).strip()
    if m_line is not None:
        text += _offending_parameter(info, int(m_line), text)
    if len(text) > 300:
        text = text[:297] + "..."
    return f"{loc}cannot load scene: {text}" if loc else f"cannot load scene '{info.path}': {text}"


def _offending_parameter(info: SceneInfo, line: int, message: str) -> str:
    """Mitsuba names the plugin that failed and the bad value (e.g. ``Invalid RGB reflectance value
    [-1, -1, -1]``) but not the parameter: find the child of the plugin element at ``line`` whose
    value (``$name`` resolved) is the one quoted. '' when none matches (or it is ambiguous)."""
    nums = re.findall(r"\[([-+0-9.eE,\s]+)\]", message) or re.findall(r"value (-?[0-9.eE+-]+)", message)
    if not nums:
        return ""
    try:
        bad = [float(x) for x in re.split(r"[,\s]+", nums[0].strip()) if x]
    except ValueError:
        return ""
    lines = info.xml.splitlines()
    defaults = dict(re.findall(r'<default\s+name="(\w+)"\s+value="([^"]*)"', info.xml))
    defaults.update({k: str(v) for k, v in info.params.items()})
    found, depth = [], 0
    for ln in lines[line - 1:line + 60]:
        for name, value in re.findall(r'name="(\w+)"\s+value="([^"]*)"', ln):
            if value.startswith("$"):
                value = defaults.get(value[1:], value)
            try:
                vals = [float(x) for x in re.split(r"[,\s]+", value.strip()) if x]
            except ValueError:
                continue
            if vals and all(any(abs(v - b) <= 1e-6 * max(1.0, abs(b)) for v in vals) for b in bad):
                found.append((name, value))
        depth += ln.count("<") - ln.count("</") * 2 - ln.count("/>")
        if depth <= 0 and found:
            break
    names = sorted({n for n, _ in found})
    if len(names) != 1:
        return ""
    return f" (parameter '{names[0]}' = {found[0][1]})"


def load_scene_info(path, integrator=None, spp=None, res=None, params: Mapping | None = None):
    """:func:`load_scene`, also returning the :class:`SceneInfo` (effective spp and resolution
    filled in from the loaded scene)."""
    import mitsuba as mi

    if not mi.variant():
        ensure_variant()
    info = prepare_scene_xml(path, integrator=integrator, spp=spp, res=res, params=params)
    return load_prepared(info)


def load_prepared(info):
    """Load the XML of a :class:`SceneInfo` (from :func:`prepare_scene_xml`, possibly edited),
    resolving relative file names against the scene's folder; fills in resolution and spp."""
    import mitsuba as mi

    fr = mi.file_resolver()
    saved = [fr[i] for i in range(len(fr))]
    fr.prepend(str(info.path.resolve().parent))
    try:
        try:
            scene = mi.load_string(info.xml)  # the parameters are in the XML (see _apply_params)
        except Exception:
            # again without parallel loading, which can report a dependent object's "Child object
            # ... has not been instantiated yet" instead of the error that failed the child (seen
            # once in CI): the serial load raises that error
            scene = mi.load_string(info.xml, parallel=False)
    except Exception as e:  # Mitsuba raises RuntimeError for everything
        raise SceneError(_short_mitsuba_error(e, info)) from None
    finally:
        fr.clear()
        for p in saved:
            fr.append(p)
    sensors = scene.sensors()
    if not sensors:
        raise SceneError(f"scene '{info.path}' has no sensor (camera)")
    w, h = (int(x) for x in sensors[0].film().size())
    if not (1 <= w <= MAX_RESOLUTION and 1 <= h <= MAX_RESOLUTION):
        raise SceneError(f"impossible resolution {w}x{h} in scene '{info.path}': width and height must "
                         f"be in 1..{MAX_RESOLUTION}")
    info.resolution = (w, h)
    info.spp = int(sensors[0].sampler().sample_count())
    return scene, info


def load_scene(path, integrator=None, spp=None, res=None, params: Mapping | None = None):
    """Load a Mitsuba XML scene, overriding its integrator (a name or a dict), sample count and film
    resolution ``(w, h)`` / ``"WxH"``; ``params`` are the scene's ``$name`` parameters (``<default>``
    overrides). Raises :class:`SceneError` with a one-line message."""
    return load_scene_info(path, integrator=integrator, spp=spp, res=res, params=params)[0]


# ---------------------------------------------------------------------------------------------
# rendering
# ---------------------------------------------------------------------------------------------
@dataclass
class RenderResult:
    image: np.ndarray                 #: (H, W, C) float32 mean over passes
    stderr: np.ndarray | None         #: (H, W, C) standard error of ``image`` (None with < 4 passes)
    wall_time_s: float                #: time of the averaged passes (first one included)
    spp: int                          #: total samples per pixel averaged
    passes: int
    spp_per_pass: int
    seed: int
    pass_times_s: list = field(default_factory=list)
    warmup_s: float = 0.0             #: time of discarded calibration renders (``seconds`` mode)

    @property
    def compile_time_s(self) -> float:
        """Estimated kernel compilation time: first pass minus the median of the others."""
        t = self.pass_times_s
        if len(t) >= 2:
            return max(0.0, t[0] - float(np.median(t[1:])))
        return 0.0


def render_image(scene, spp: int, seed: int) -> np.ndarray:
    """One ``mi.render`` as an (H, W, C) float32 array; the SceneError of an invalid scene is raised
    as itself (``mi.render`` wraps it in a RuntimeError, see :mod:`mitsuba_airlight.errors`)."""
    import mitsuba as mi

    try:
        img = mi.render(scene, spp=int(spp), seed=int(seed) & 0xFFFFFFFF)
    except RuntimeError as e:  # mi.render wraps the integrator's SceneError: unwrap it
        cause = scene_error_in(e)
        if cause is not None:
            raise cause.with_traceback(None) from None
        raise
    a = np.array(img, dtype=np.float32)
    return a[..., None] if a.ndim == 2 else a


def _pass_seed(seed: int, k: int) -> int:
    return (int(seed) * 65537 + k) & 0xFFFFFFFF


class _Welford:
    """Running per-pixel mean and variance of the passes (no stack of images kept in memory)."""

    def __init__(self):
        self.n, self.mean, self.m2 = 0, None, None

    def append(self, x: np.ndarray) -> None:
        x = x.astype(np.float64)
        self.n += 1
        if self.mean is None:
            self.mean, self.m2 = x.copy(), np.zeros_like(x)
            return
        d = x - self.mean
        self.mean += d / self.n
        self.m2 += d * (x - self.mean)

    def __len__(self) -> int:
        return self.n

    def stderr(self) -> np.ndarray:
        return np.sqrt(self.m2 / (self.n - 1) / self.n)


def _pow2_floor(n: int) -> int:
    return 1 << (max(1, int(n)).bit_length() - 1)


def render(scene, spp: int | None = None, seed: int = 0, passes: int | None = None, progress: bool = True,
           seconds: float | None = None, min_passes: int = 1,
           max_samples_per_pass: int = MAX_SAMPLES_PER_PASS, label: str = "render") -> RenderResult:
    """Render ``scene`` (its first sensor) and average passes with independent seeds.

    * ``spp`` (default: the sensor's sample count) in ``passes`` passes (default: as many as keep a
      pass under ``max_samples_per_pass`` samples, at least ``min_passes``); every pass gets the same
      ``ceil(spp / passes)`` spp so the total may round up (see ``RenderResult.spp``).
    * ``seconds``: equal-time mode: after two discarded 1-spp calibration renders (kernel compilation,
      speed), render equal power-of-two-spp passes until ``seconds`` are used (at least
      ``max(min_passes, 4)`` passes); ``spp`` is then an upper bound, if given.

    The standard error of the mean is ``std(passes, ddof=1) / sqrt(passes)`` per pixel and channel,
    returned when there are ≥ 4 passes (fewer give a useless variance estimate).
    """
    w, h = (int(x) for x in scene.sensors()[0].film().size())
    npix = max(1, w * h)
    if spp is None and seconds is None:
        spp = int(scene.sensors()[0].sampler().sample_count())
    warm = 0.0
    if seconds is not None:
        if not seconds > 0:
            raise SceneError(f"impossible time budget {seconds} s: must be positive")
        t0 = time.perf_counter()
        render_image(scene, 1, _pass_seed(seed, 0xFFFF))
        t1 = time.perf_counter()
        render_image(scene, 1, _pass_seed(seed, 0xFFFE))
        t_spp = max(time.perf_counter() - t1, 1e-6)
        warm = time.perf_counter() - t0
        n_min = max(min_passes, 4)
        est_spp = max(n_min, int(seconds / t_spp))
        if spp is not None:
            est_spp = min(est_spp, int(spp))
        n_target = max(n_min, math.ceil(est_spp * npix / max_samples_per_pass))
        spp_pp = _pow2_floor(max(1, est_spp // n_target))
        max_passes = None if spp is None else max(n_min, math.ceil(int(spp) / spp_pp))
        bar = progress_bar(None, label, progress, unit="pass")
        imgs, times, t_start = _Welford(), [], time.perf_counter()
        while True:
            ts = time.perf_counter()
            imgs.append(render_image(scene, spp_pp, _pass_seed(seed, len(imgs))))
            times.append(time.perf_counter() - ts)
            el = time.perf_counter() - t_start
            bar.update(1)
            if len(imgs) >= n_min and (el + float(np.median(times)) > seconds
                                       or (max_passes is not None and len(imgs) >= max_passes)):
                break
    else:
        spp = int(spp)
        if spp < 1:
            raise SceneError(f"impossible sample count {spp}: must be a positive integer")
        if passes is None:
            passes = max(int(min_passes), math.ceil(spp * npix / max_samples_per_pass))
        passes = max(1, min(int(passes), spp))
        if spp % passes:  # prefer a nearby pass count that divides spp (no rounding up)
            passes = next((c for c in range(passes, min(spp, 2 * passes) + 1) if spp % c == 0), passes)
        spp_pp = math.ceil(spp / passes)
        passes = math.ceil(spp / spp_pp)
        bar = progress_bar(passes, label, progress and passes > 1, unit="pass")
        imgs, times = _Welford(), []
        for k in range(passes):
            ts = time.perf_counter()
            imgs.append(render_image(scene, spp_pp, _pass_seed(seed, k)))
            times.append(time.perf_counter() - ts)
            bar.update(1)
    n = len(imgs)
    mean = imgs.mean.astype(np.float32)
    se = imgs.stderr().astype(np.float32) if n >= 4 else None
    bar.close()
    return RenderResult(image=mean, stderr=se, wall_time_s=float(sum(times)), spp=n * spp_pp, passes=n,
                        spp_per_pass=spp_pp, seed=int(seed), pass_times_s=[float(t) for t in times],
                        warmup_s=warm)


def time_render(scene, spp: int | None = None, seed: int = 0, repeats: int = 3,
                max_total_s: float = 30.0) -> dict:
    """Benchmark a deterministic render: one warm-up (kernel compilation), then ``repeats`` timed
    renders (fewer if they would exceed ``max_total_s``). Returns the image, the median time, the
    estimated compile time (warm-up minus median) and all times."""
    if spp is None:
        spp = int(scene.sensors()[0].sampler().sample_count())
    t0 = time.perf_counter()
    img = render_image(scene, spp, seed)
    first = time.perf_counter() - t0
    times = []
    for _ in range(max(1, int(repeats))):
        ts = time.perf_counter()
        img = render_image(scene, spp, seed)
        times.append(time.perf_counter() - ts)
        if sum(times) + first > max_total_s:
            break
    med = float(np.median(times))
    return {"image": img, "median_s": med, "first_s": float(first), "compile_s": max(0.0, first - med),
            "times_s": [float(t) for t in times], "spp": int(spp)}


# ---------------------------------------------------------------------------------------------
# headers and the two commands
# ---------------------------------------------------------------------------------------------
def _versions() -> dict:
    import mitsuba as mi
    import drjit as dr
    import mitsuba_airlight

    return {"mitsuba": mi.__version__, "drjit": dr.__version__, "mitsuba_airlight": mitsuba_airlight.__version__}


def exr_header(info: SceneInfo, result: RenderResult | None = None, **extra) -> dict[str, str]:
    """The string attributes written into an EXR: scene, integrator settings, sampling and timing."""
    import mitsuba as mi

    v = _versions()
    hdr = {
        "scene": str(info.path),
        "integrator": str(info.integrator.get("type")),
        "integrator_settings": json.dumps(info.integrator, sort_keys=True),
        "variant": str(mi.variant()),
        "resolution": f"{info.resolution[0]}x{info.resolution[1]}" if info.resolution else "",
        "scene_params": json.dumps(info.params, sort_keys=True),
        "mitsuba_version": v["mitsuba"],
        "drjit_version": v["drjit"],
        "airlight_version": v["mitsuba_airlight"],
        "date": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }
    if result is not None:
        hdr.update({
            "spp": str(result.spp), "passes": str(result.passes), "spp_per_pass": str(result.spp_per_pass),
            "seed": str(result.seed), "render_time_s": f"{result.wall_time_s:.6g}",
            "compile_time_s": f"{result.compile_time_s:.6g}",
        })
    hdr.update({k: str(v) for k, v in extra.items()})
    return hdr


def output_paths(scene_path, output=None) -> tuple[Path, Path, bool]:
    """``airlight render`` outputs: ``(exr, png, create_dirs)``. Default ``out/<scene>.exr``; an
    existing directory (or a path ending in '/') gets ``<scene>.exr`` inside it (created if needed)."""
    stem = Path(scene_path).stem
    if output is None:
        exr, create = Path("out") / f"{stem}.exr", True
    else:
        s = str(output)
        p = Path(s)
        if s.endswith(("/", "\\")) or p.is_dir():
            exr, create = p / f"{stem}.exr", True
        else:
            if p.suffix.lower() != ".exr":
                raise SceneError(f"output '{p}' must be an .exr file (or a directory)")
            exr, create = p, False
    return exr, exr.with_suffix(".png"), create


def _check_outputs(paths, force: bool, create_dirs: bool) -> None:
    """Refuse existing outputs (unless ``force``) and missing directories (unless ``create_dirs``)
    before any work, without creating anything yet (a failed load leaves no empty directory)."""
    from mitsuba_airlight.tools import io

    for p in paths:
        p = Path(p)
        if create_dirs and not p.parent.exists():
            continue  # will be created; nothing can exist in it yet
        io.check_writable(p, force=force, create_dirs=False)


def render_to_file(scene_path, output=None, integrator=None, spp=None, res=None, force=False,
                   seed=0, passes=None, exposure=None, progress=True, params=None, log=print) -> dict:
    """``airlight render``: load (with overrides), render, write the EXR (with a ``stderr`` layer when
    ≥ 4 passes were averaged) and a PNG preview next to it. Returns a summary dict."""
    from mitsuba_airlight.tools import io

    exr, png, create = output_paths(scene_path, output)
    _check_outputs((exr, png), force, create)
    scene, info = load_scene_info(scene_path, integrator=integrator, spp=spp, res=res, params=params)
    if create:
        exr.parent.mkdir(parents=True, exist_ok=True)
    result = render(scene, info.spp, seed=seed, passes=passes, progress=progress,
                    label=f"{info.integrator['type']}")
    header = exr_header(info, result)
    data = result.image if result.stderr is None else {"": result.image, "stderr": result.stderr}
    io.write_exr(exr, data, header, force=force, create_dirs=create)
    io.write_png(png, result.image, exposure=exposure, force=force, create_dirs=create)
    if log:
        log(f"wrote {exr} ({info.resolution[0]}x{info.resolution[1]}, {result.spp} spp, "
            f"{info.integrator['type']}, {result.wall_time_s:.2f} s) and {png}")
    return {"exr": exr, "png": png, "info": info, "result": result}


def _nice_limit(x: float, choices=(0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0, 5.0)) -> float:
    for c in choices:
        if x <= c:
            return c
    return choices[-1]


def _colorbar(fig, ax, im) -> None:
    from mpl_toolkits.axes_grid1 import make_axes_locatable

    cax = make_axes_locatable(ax).append_axes("right", size="5%", pad=0.05)
    fig.colorbar(im, cax=cax)
    cax.tick_params(labelsize=7)


def _compare_figure(path, a, b, rel, de, exposure, titles, force) -> None:
    from matplotlib.figure import Figure
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from mitsuba_airlight.tools import io

    h, w = a.shape[:2]
    pw = 4.0
    ph = pw * h / w
    fig = Figure(figsize=(4 * pw + 1.2, ph + 0.9), dpi=max(100, int(round(w / pw))))
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, 4, gridspec_kw={"wspace": 0.25})
    for ax, img, title in zip(axes[:2], (a, b), titles[:2]):
        ax.imshow(io.to_srgb8(img, exposure=exposure), interpolation="nearest")
        ax.set_title(title, fontsize=9)
    sig = rel[np.isfinite(rel)]
    lim = _nice_limit(float(np.percentile(np.abs(sig), 99)) if sig.size else 0.01)
    im = axes[2].imshow(np.clip(rel, -lim, lim), cmap="RdBu_r", vmin=-lim, vmax=lim, interpolation="nearest")
    axes[2].set_title(titles[2], fontsize=9)
    _colorbar(fig, axes[2], im)
    dmax = max(1.0, float(np.percentile(de, 99)))
    im = axes[3].imshow(de, cmap="magma", vmin=0.0, vmax=dmax, interpolation="nearest")
    axes[3].set_title(titles[3], fontsize=9)
    _colorbar(fig, axes[3], im)
    for ax in axes:
        ax.set_xticks([])
        ax.set_yticks([])
    with io.atomic_path(path, force=force, create_dirs=True, suffix=".png") as tmp:
        fig.savefig(tmp, format="png", bbox_inches="tight")


def compare(scene_path, spp=None, seconds=None, out_dir=None, force=False, *, res=None, integrator="airlight",
            reference=None, repeats=3, seed=0, exposure=None, progress=True, params=None, passes=None,
            log=print) -> dict:
    """``airlight compare``: ``integrator`` (default ``airlight``; rendered once and timed: median of
    ``repeats`` after a warm-up whose extra time is reported as compile time) against ``reference``
    (default ``volpath`` with ``max_depth = 2``) at equal spp, or with ``seconds`` of wall time for the
    reference, in ``passes`` passes (default: at least 16, or one per spp if fewer, for the per-pixel standard
    error: with few passes its t-distribution makes the 4σ test loose). Writes into ``out_dir``
    (default ``out/<scene>``, created): ``compare.png`` (test | reference | signed relative error of the
    luminance | ΔE2000), ``compare.exr`` (layers: test, reference, reference_stderr, relerr, deltaE),
    ``<test>.png``, ``<reference>.png`` and ``metrics.json``. Returns the metrics dict (+ ``files``)."""
    from mitsuba_airlight.tools import io, metrics

    test_spec = integrator_spec(integrator)
    ref_spec = integrator_spec(reference if reference is not None else REFERENCE)
    tname = str(test_spec["type"])
    rname = str(ref_spec["type"])
    if rname == tname:
        rname = f"{rname}_reference"
    out_dir = Path(out_dir) if out_dir is not None else Path("out") / Path(scene_path).stem
    if out_dir.exists() and not out_dir.is_dir():
        raise SceneError(f"output '{out_dir}' exists and is not a directory")
    files = {"compare_png": out_dir / "compare.png", "compare_exr": out_dir / "compare.exr",
             "test_png": out_dir / f"{tname}.png", "reference_png": out_dir / f"{rname}.png",
             "metrics": out_dir / "metrics.json"}
    _check_outputs(files.values(), force, True)

    scene_t, info_t = load_scene_info(scene_path, integrator=test_spec, spp=spp, res=res, params=params)
    scene_r, info_r = load_scene_info(scene_path, integrator=ref_spec, spp=info_t.spp, res=info_t.resolution,
                                      params=params)
    out_dir.mkdir(parents=True, exist_ok=True)
    spp = info_t.spp
    if log:
        log(f"{tname}: {info_t.resolution[0]}x{info_t.resolution[1]}, {spp} spp (warm-up + {repeats} timed)")
    tt = time_render(scene_t, spp, seed=seed, repeats=repeats)
    a = tt["image"]
    rr = render(scene_r, None if seconds is not None else spp, seed=seed + 1, progress=progress,
                seconds=seconds, passes=passes, min_passes=16, label=rname)
    b, se = rr.image, rr.stderr
    if exposure is None:
        exposure = io.auto_exposure(a if np.any(a > 0) else b)
    m = metrics.compare_images(a, b, se, exposure=exposure)
    rel = metrics.signed_relative_error(a, b)
    de = metrics.delta_e2000_map(a, b, exposure)
    ref_render_s = max(rr.wall_time_s - rr.compile_time_s, 1e-12)
    timing = {
        "test": {"integrator": test_spec, "spp": spp, "median_s": tt["median_s"], "compile_s": tt["compile_s"],
                 "first_s": tt["first_s"], "times_s": tt["times_s"]},
        "reference": {"integrator": ref_spec, "spp": rr.spp, "passes": rr.passes, "spp_per_pass": rr.spp_per_pass,
                      "wall_s": rr.wall_time_s, "compile_s": rr.compile_time_s, "render_s": ref_render_s,
                      "calibration_s": rr.warmup_s},
        "mode": "equal_time" if seconds is not None else "equal_spp",
        "seconds": seconds,
    }
    speed = ref_render_s / max(tt["median_s"], 1e-12)
    summary = {
        "scene": str(info_t.path), "resolution": list(info_t.resolution), "variant": _mi_variant(),
        "test": tname, "reference": rname, "exposure": exposure,
        "metrics": m,
        "timing": timing,
        "speed_ratio": speed,
        "speed_ratio_definition": "reference render time (compile excluded) / test median render time",
        "versions": _versions(),
    }
    # figure and images
    t_title = f"{tname}: {spp} spp, {tt['median_s'] * 1e3:.1f} ms"
    r_title = f"{rname}: {rr.spp} spp, {ref_render_s:.2f} s"
    agree = m.get("agreement_4sigma")
    rel_title = f"signed rel. error (Y)  relRMSE {m['relative_rmse']:.3g}" + (
        f", 4σ {agree * 100:.1f}%" if agree is not None else "")
    de_title = f"ΔE2000  mean {m['deltaE2000_mean']:.2f}, p95 {m['deltaE2000_p95']:.2f}"
    _compare_figure(files["compare_png"], a, b, rel, de, exposure, (t_title, r_title, rel_title, de_title), force)
    layers = {tname: a, rname: b, "relerr": rel.astype(np.float32), "deltaE": de.astype(np.float32)}
    if se is not None:
        layers[f"{rname}_stderr"] = se
    hdr = exr_header(info_t, None, reference=json.dumps(ref_spec, sort_keys=True), spp=spp,
                     reference_spp=rr.spp, test_time_s=f"{tt['median_s']:.6g}",
                     reference_time_s=f"{ref_render_s:.6g}", speed_ratio=f"{speed:.6g}")
    io.write_exr(files["compare_exr"], layers, hdr, force=force, create_dirs=True)
    io.write_png(files["test_png"], a, exposure=exposure, force=force, create_dirs=True)
    io.write_png(files["reference_png"], b, exposure=exposure, force=force, create_dirs=True)
    summary["files"] = {k: str(v) for k, v in files.items()}
    io.write_json(files["metrics"], summary, force=force, create_dirs=True)
    if log:
        log(f"{tname} {tt['median_s'] * 1e3:.1f} ms (compile {tt['compile_s']:.2f} s) vs {rname} "
            f"{ref_render_s:.2f} s at {rr.spp} spp: speed ratio {speed:.3g}")
        log(f"RMSE {m['rmse']:.4g} (noise floor {m.get('rmse_noise_floor', float('nan')):.4g}), "
            f"relMSE {m['relative_mse']:.4g}, ΔE2000 mean {m['deltaE2000_mean']:.3g} / p95 "
            f"{m['deltaE2000_p95']:.3g}" + (f", 4σ agreement {agree * 100:.1f}%" if agree is not None else ""))
        log(f"pictures: {files['compare_png']} (side by side), {files['test_png']}, {files['reference_png']}")
        log(f"data:     {files['compare_exr']}, {files['metrics']}")
    return summary


def _mi_variant() -> str:
    import mitsuba as mi

    return str(mi.variant())
