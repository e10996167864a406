"""``airlight dataset``: N images of one scene with parameters drawn from ranges, for training sets;
rendered in this process or as Ray tasks on a cluster.

Use: ``airlight dataset SCENE --count N --vary NAME=LO:HI[:log][,NAME=...] [--res WxH] [--spp S]
[--seed K] [-I KEY=VALUE] [--png] -o DIR [--ray [ADDRESS]]``.

Parameters (:func:`parse_vary`, :func:`resolve_vary`; checked on the loaded scene before anything
renders, each bad input a one-line :class:`SceneError`):

* ``NAME`` is a ``mi.traverse`` key (``fog.sigma_t.value.value``) or an alias: ``sigma_t``,
  ``albedo``, ``g``, ``scale`` (of the medium), ``intensity``, ``position`` (of a light: a point
  light's ``position``, a spot light's translation); ``ID.alias`` (``lamp.intensity``) picks one
  of several. An alias must match exactly one key.
* ``LO:HI`` uniform, ``LO:HI:log`` log-uniform (``0 < LO``); ``LO <= HI``; an RGB quantity with
  scalar bounds gets one grey value, bounds ``a/b/c:d/e/f`` draw per component (a position needs
  them). Physical ranges are enforced (albedo in [0, 1], |g| < 1, sigma_t, scale, intensity >= 0).
* A plain (non-JIT) value would be baked into the kernels and recompile them every image: it is
  refused, except the medium's ``scale``, which is applied as a factor on its ``sigma_t`` (the
  image depends on ``scale × sigma_t`` only).

Draws (:func:`draw`): image ``i`` gets its parameters and its sampler seed from
``numpy.random.SeedSequence([seed, i])`` alone, so it is the same image whatever the order, the
chunking or the number of workers.

Output in ``DIR``: ``images/NNNNNN.exr`` (float32, the settings and the drawn parameters in the
header), ``previews/NNNNNN.png`` with ``--png``, ``dataset.json`` (the settings) and
``manifest.jsonl``: one JSON line per finished image (index, params, file, seed, spp, resolution,
integrator, versions, and under ``run`` what differs between runs: render time, kernels compiled,
worker). An image is written atomically (temporary file + rename) before its manifest line, which
is appended with one ``write`` and ``fsync``; at the start of a run the manifest is cleaned (a torn
last line, a line whose file is missing are dropped; temporary files of a killed write removed) and
rewritten atomically; at the end it is rewritten sorted by index. Re-running the same command
resumes: an image counts as done only when its line and its file are there. Other settings in the
same DIR are refused (``--force`` starts anew).

Each worker process loads the scene once and sets the drawn values through ``mi.traverse`` /
``params.update()`` as opaque JIT variables, so its kernels compile on its first image only
(counted with Dr.Jit's kernel history and reported).

Ray (``--ray``: a local cluster; ``--ray ADDRESS``: join one; needs ``pip install
mitsuba-airlight[cluster]``): the images go out as Ray tasks in chunks, each task asking for the
CPUs of the smallest node (one Dr.Jit process per node with that many threads). The workers return
the images; only this process writes (no shared file system needed; the scene's XML travels with
the task, files it references must exist at the same path on the nodes). A task that raises or
whose worker dies is retried (``max_retries``); a chunk that still fails is left for the resume.
"""
from __future__ import annotations

import copy
import json
import math
import os
import socket
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mitsuba_airlight.errors import SceneError
from mitsuba_airlight.tools import options
from mitsuba_airlight.tools.progress import bar as progress_bar, printer

#: alias -> the mi.traverse key suffix it stands for
ALIASES = {
    "sigma_t": "sigma_t.value.value",
    "albedo": "albedo.value.value",
    "g": "phase_function.g",
    "scale": "scale",
    "intensity": "intensity.value",
    "position": "position",
}
#: key suffix -> (lowest, highest, closed at the top?) physical range of its values
RANGES = {
    "sigma_t.value.value": (0.0, math.inf, True),
    "albedo.value.value": (0.0, 1.0, True),
    "phase_function.g": (-1.0, 1.0, False),
    "scale": (0.0, math.inf, True),
    "intensity.value": (0.0, math.inf, True),
}
#: Ray: retries of a chunk that raised or whose worker died
MAX_RETRIES = 3
MANIFEST = "manifest.jsonl"
SETTINGS = "dataset.json"


class DatasetError(RuntimeError):
    """Images that could not be rendered (after Ray's retries): left for the resume."""


# ---------------------------------------------------------------------------------------------
# --vary: text -> ranges -> scene keys
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Vary:
    """One ``NAME=LO:HI[:log]``: bounds per component (1 or 3)."""
    name: str
    lo: tuple
    hi: tuple
    log: bool = False

    def text(self) -> str:
        f = lambda v: "/".join(repr(x) for x in v)  # noqa: E731
        return f"{self.name}={f(self.lo)}:{f(self.hi)}" + (":log" if self.log else "")


def _bound(s: str, item: str) -> tuple:
    try:
        v = tuple(float(x) for x in s.split("/"))
    except ValueError:
        v = ()
    if len(v) not in (1, 3) or not all(math.isfinite(x) for x in v):
        raise SceneError(f"--vary {item}: bound '{s}' is not a number (or X/Y/Z)")
    return v


def parse_vary(texts) -> list[Vary]:
    """``["sigma_t=0.1:0.5:log,albedo=0.6:0.9", ...]`` -> :class:`Vary` list. Checks the form, the
    numbers, ``LO <= HI``, ``0 < LO`` for ``log``, matching component counts and no name twice."""
    out = []
    for text in texts or []:
        for item in (x.strip() for x in str(text).split(",")):
            if not item:
                continue
            name, sep, rng = item.partition("=")
            name = name.strip()
            parts = rng.split(":")
            log = len(parts) == 3 and parts[2].strip().lower() == "log"
            if not sep or not name or len(parts) not in (2, 3) or (len(parts) == 3 and not log):
                raise SceneError(f"--vary '{item}' is not of the form NAME=LO:HI or NAME=LO:HI:log")
            lo, hi = _bound(parts[0].strip(), item), _bound(parts[1].strip(), item)
            if len(lo) != len(hi):
                raise SceneError(f"--vary {item}: LO and HI have {len(lo)} and {len(hi)} components")
            if any(a > b for a, b in zip(lo, hi)):
                raise SceneError(f"--vary {item}: LO > HI")
            if log and min(lo) <= 0:
                raise SceneError(f"--vary {item}: a log range needs 0 < LO")
            if any(v.name == name for v in out):
                raise SceneError(f"--vary {name} is given twice")
            out.append(Vary(name, lo, hi, log))
    if not out:
        raise SceneError("--vary names no parameter (NAME=LO:HI)")
    return out


@dataclass
class Param:
    """A :class:`Vary` resolved on a scene: how a drawn value reaches ``mi.traverse``."""
    vary: Vary
    key: str           #: the mi.traverse key written
    kind: str          #: value | scale (factor on a medium's sigma_t) | translation (of a to_world)
    base: object = None  #: scale: (sigma_t key, scene sigma_t, scene scale); translation: 4x4 matrix


def _emitter_ids(scene) -> set:
    return {e.id() for e in scene.emitters()}


def _match(name: str, keys, scene) -> tuple[str, str]:
    """An alias (or ``ID.alias``) -> ``(key, suffix)``; a full key -> ``(key, '')``."""
    if name in keys:
        return name, ""
    prefix, _, alias = name.rpartition(".")
    if alias not in ALIASES:
        raise SceneError(f"--vary: unknown parameter '{name}': use {', '.join(ALIASES)} (or ID.alias) "
                         f"or a mi.traverse key of the scene")
    suffix = ALIASES[alias]
    cands = [k for k in keys if (k == suffix or k.endswith("." + suffix))
             and (not prefix or k.startswith(prefix + "."))]
    if alias == "position":
        lights = _emitter_ids(scene)
        cands = [k for k in cands if k.rsplit(".", 1)[0] in lights]
        if not cands:  # spot lights: the translation of their to_world
            cands = [k for k in keys if k.endswith(".to_world") and k.rsplit(".", 1)[0] in lights
                     and (not prefix or k.startswith(prefix + "."))]
    if not cands:
        raise SceneError(f"--vary: the scene has no parameter '{name}' (no mi.traverse key ending in "
                         f"'{suffix}'{' of a light' if alias == 'position' else ''})")
    if len(cands) > 1:
        raise SceneError(f"--vary: parameter '{name}' is ambiguous: {', '.join(cands)}; give ID.{alias} "
                         f"or the full key")
    return cands[0], suffix


def resolve_vary(scene, params, varies) -> list[Param]:
    """Map each :class:`Vary` to a :class:`Param` of ``scene`` (``params = mi.traverse(scene)``);
    :class:`SceneError` for an unknown, ambiguous or plain (non-JIT) key, a wrong component count,
    or a range outside the physical one (see the module docstring)."""
    from mitsuba_airlight.tools.animate import _matrix_np

    keys = list(params.keys())
    out = []
    for v in varies:
        key, suffix = _match(v.name, keys, scene)
        if not suffix:
            suffix = next((s for s in RANGES if key.endswith("." + s)), "")
        value = params[key]
        tname = type(value).__name__
        n = len(v.lo)
        if key.endswith(".scale") and isinstance(value, float):
            sig = key[:-len("scale")] + ALIASES["sigma_t"]
            if sig not in params:
                raise SceneError(f"--vary {v.name}: '{key}' has no '{sig}' to apply the factor to")
            if n != 1:
                raise SceneError(f"--vary {v.name}: a scale takes scalar bounds")
            base = (sig, np.array(params[sig], dtype=np.float64).ravel(), float(value))
            p = Param(v, sig, "scale", base)
        elif key.endswith(".to_world") and tname.endswith("Transform4f"):
            if n != 3:
                raise SceneError(f"--vary {v.name}: a position needs X/Y/Z bounds, e.g. -1/0/-4:1/1/-2")
            p = Param(v, key, "translation", _matrix_np(value))
        elif tname in ("Float", "Color3f", "Point3f"):
            if tname == "Float" and n != 1:
                raise SceneError(f"--vary {v.name}: '{key}' is a scalar: give scalar bounds")
            if tname == "Point3f" and n != 3:
                raise SceneError(f"--vary {v.name}: a position needs X/Y/Z bounds, e.g. -1/0/-4:1/1/-2")
            p = Param(v, key, "value")
        elif isinstance(value, (bool, int, float)):
            raise SceneError(f"--vary {v.name}: '{key}' is a plain {tname}, baked into the kernels "
                             f"(every image would recompile them); vary a JIT parameter")
        else:
            raise SceneError(f"--vary {v.name}: cannot draw '{key}' of type {tname} (Float, Color3f, "
                             f"Point3f, a light's position or a medium's scale)")
        if suffix in RANGES:
            lo, hi, closed = RANGES[suffix]
            if min(v.lo) < lo or max(v.hi) > hi or (not closed and max(v.hi) >= hi) or (
                    suffix == "phase_function.g" and min(v.lo) <= -1):
                top = "]" if closed else ")"
                left = "(" if suffix == "phase_function.g" else "["
                raise SceneError(f"--vary {v.text()}: {suffix.split('.')[0]} must be in "
                                 f"{left}{lo:g}, {hi:g}{top}")
        if any(q.key == p.key and q.kind == p.kind for q in out):
            raise SceneError(f"--vary {v.name}: '{p.key}' is varied twice")
        out.append(p)
    return out


# ---------------------------------------------------------------------------------------------
# draws and their application
# ---------------------------------------------------------------------------------------------
def draw(varies, seed: int, index: int) -> tuple[dict, int]:
    """The parameters of image ``index`` (``{name: float or [x, y, z]}``) and its sampler seed,
    from ``SeedSequence([seed, index])`` only (see the module docstring)."""
    ss = np.random.SeedSequence([int(seed) % (1 << 64), int(index)])
    ss_params, ss_sampler = ss.spawn(2)
    rng = np.random.default_rng(ss_params)
    values = {}
    for v in varies:
        u = rng.random(len(v.lo))
        lo, hi = np.asarray(v.lo), np.asarray(v.hi)
        x = np.exp(np.log(lo) + u * (np.log(hi) - np.log(lo))) if v.log else lo + u * (hi - lo)
        x = np.clip(x, lo, hi)
        values[v.name] = float(x[0]) if x.size == 1 else [float(c) for c in x]
    return values, int(ss_sampler.generate_state(1, np.uint32)[0])


def apply(params, resolved, values: dict) -> None:
    """Write drawn ``values`` into ``params`` as opaque JIT values (never kernel literals) and
    ``params.update()``. Every varied key is set every image: nothing depends on the previous one."""
    import drjit as dr
    import mitsuba as mi

    sigma_set = {}
    for p in resolved:
        x = values[p.vary.name]
        if p.kind == "value":
            T = type(params[p.key])
            val = T(*x) if isinstance(x, list) else T(x)
            if p.key.endswith(ALIASES["sigma_t"]):
                sigma_set[p.key] = np.broadcast_to(np.asarray(x, dtype=np.float64), (3,))
        elif p.kind == "translation":
            M = p.base.copy()
            M[:3, 3] = x
            val = mi.Transform4f(mi.Matrix4f(M.astype(np.float32)))
        else:
            continue
        dr.make_opaque(val)
        params[p.key] = val
    for p in resolved:  # scale: sigma_t (drawn or the scene's) x drawn scale / the scene's scale
        if p.kind == "scale":
            sig, base, s0 = p.base
            sigma = sigma_set.get(sig, np.broadcast_to(base, (3,)))
            val = mi.Color3f(*[float(c) for c in sigma * values[p.vary.name] / s0])
            dr.make_opaque(val)
            params[sig] = val
    params.update()


# ---------------------------------------------------------------------------------------------
# rendering a chunk (in this process or in a Ray worker)
# ---------------------------------------------------------------------------------------------
#: the scene loaded in this process: (job key, scene, params, resolved, info)
_LOADED: list = []


def _job_key(job: dict) -> str:
    return json.dumps(job, sort_keys=True, default=str)


def loaded(job: dict):
    """``(scene, params, resolved, info)`` for ``job``, loaded once per process (a new job
    replaces the old one)."""
    import mitsuba as mi
    from mitsuba_airlight.tools.render import SceneInfo, ensure_variant, load_prepared

    key = _job_key(job)
    if _LOADED and _LOADED[0][0] == key:
        return _LOADED[0][1:]
    ensure_variant(job["variant"])
    info = SceneInfo(path=Path(job["scene"]), integrator=dict(job["integrator"]),
                     params=dict(job["scene_params"]), xml=job["xml"])
    scene, info = load_prepared(info)
    params = mi.traverse(scene)
    resolved = resolve_vary(scene, params, [Vary(v["name"], tuple(v["lo"]), tuple(v["hi"]), v["log"])
                                            for v in job["vary"]])
    _LOADED[:] = [(key, scene, params, resolved, info)]
    return scene, params, resolved, info


def image_file(index: int) -> str:
    return f"images/{int(index):06d}.exr"


def render_chunk(job: dict, indices):
    """Render the images ``indices`` of ``job`` with the scene of this process; yields
    ``(record, image)`` per image (the manifest line without ``versions``, an (H, W, C) float32 array)."""
    import drjit as dr
    from mitsuba_airlight.tools.render import render_image

    scene, params, resolved, info = loaded(job)
    varies = [p.vary for p in resolved]
    worker = f"{socket.gethostname()}:{os.getpid()}"
    flag = dr.JitFlag.KernelHistory
    had = dr.flag(flag)
    dr.set_flag(flag, True)
    try:
        for i in indices:
            values, seed = draw(varies, job["seed"], i)
            dr.kernel_history()  # drop what came before
            t0 = time.perf_counter()
            apply(params, resolved, values)
            img = render_image(scene, info.spp, seed)
            dt = time.perf_counter() - t0
            ks = [k for k in dr.kernel_history() if k.get("type") == dr.KernelType.JIT]
            record = {"index": int(i), "file": image_file(i), "params": values, "seed": seed,
                      "spp": int(info.spp), "resolution": list(info.resolution),
                      "integrator": job["integrator"],
                      "run": {"render_time_s": dt, "kernels": len(ks),
                              "kernels_compiled": sum(1 for k in ks if not k.get("cache_hit")),
                              "worker": worker}}
            yield record, img
    finally:
        dr.kernel_history()
        dr.set_flag(flag, had)


def _ray_chunk(job: dict, indices, fail_once=None):
    """The Ray task: set the variant and import this package in the worker, use the CPUs Ray gave
    the task as Dr.Jit threads, render the chunk. ``fail_once`` (tests): the path of a marker file;
    the first attempt that finds it missing creates it and raises, or, for ``exit:PATH``, kills its
    worker process (``os._exit``); ``always:I``: every attempt of the chunk holding image I raises."""
    import drjit as dr
    import mitsuba as mi
    import ray

    mi.set_variant(job["variant"])
    import mitsuba_airlight  # noqa: F401  (registers the plugins, with ensure_variant in loaded())

    cpus = int(ray.get_runtime_context().get_assigned_resources().get("CPU", 0))
    if cpus > 0 and dr.thread_count() != cpus:
        dr.set_thread_count(cpus)
    if fail_once and fail_once.startswith("always:"):
        if int(fail_once[7:]) in indices:
            raise RuntimeError(f"injected failure of the chunk {list(indices)} (test)")
    elif fail_once:
        die = fail_once.startswith("exit:")
        try:
            os.close(os.open(fail_once[5:] if die else fail_once, os.O_CREAT | os.O_EXCL | os.O_WRONLY))
        except FileExistsError:
            pass
        else:
            if die:
                os._exit(1)
            raise RuntimeError(f"injected failure of the chunk {list(indices)} (test)")
    return list(render_chunk(job, indices))


# ---------------------------------------------------------------------------------------------
# the output directory: settings, manifest, resume
# ---------------------------------------------------------------------------------------------
def read_manifest(out_dir) -> dict[int, dict]:
    """The finished images of ``out_dir``: ``{index: record}`` for the manifest lines that parse and
    whose file exists (a torn line or a missing file does not count; a later line wins)."""
    out_dir = Path(out_dir)
    done = {}
    try:
        text = (out_dir / MANIFEST).read_text(encoding="utf-8", errors="replace")
    except FileNotFoundError:
        return done
    for line in text.splitlines():
        try:
            rec = json.loads(line)
            i = int(rec["index"])
        except (ValueError, KeyError, TypeError):
            continue
        if (out_dir / str(rec.get("file", ""))).is_file():
            done[i] = rec
    return done


def write_manifest(out_dir, records: dict) -> None:
    """Rewrite the manifest atomically, one line per record, sorted by index."""
    from mitsuba_airlight.tools import io

    text = "".join(json.dumps(records[i], sort_keys=True) + "\n" for i in sorted(records))
    io.write_bytes(Path(out_dir) / MANIFEST, text.encode("utf-8"), force=True, create_dirs=True)


def _clean_temporaries(out_dir: Path) -> None:
    for d in (out_dir, out_dir / "images", out_dir / "previews"):
        if d.is_dir():
            for f in d.iterdir():
                if f.name.startswith(".") and f.name.endswith(".tmp"):
                    f.unlink(missing_ok=True)


class _Appender:
    """Appends one manifest line per finished image: a single ``write`` on an ``O_APPEND``
    descriptor, then ``fsync`` (the image file is already in place)."""

    def __init__(self, path: Path):
        self.fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o666)

    def append(self, record: dict) -> None:
        os.write(self.fd, (json.dumps(record, sort_keys=True) + "\n").encode("utf-8"))
        os.fsync(self.fd)

    def close(self) -> None:
        os.close(self.fd)


# ---------------------------------------------------------------------------------------------
# the command
# ---------------------------------------------------------------------------------------------
@dataclass
class DatasetResult:
    out_dir: str
    count: int
    rendered: list = field(default_factory=list)   #: indices rendered by this run
    skipped: int = 0                               #: finished before this run (resume)
    failed: list = field(default_factory=list)     #: indices left for the resume
    workers: dict = field(default_factory=dict)    #: worker -> {"images", "first_compiled", "later_compiled"}
    wall_s: float = 0.0                            #: rendering phase (loading and start-up included)

    @property
    def images_per_s(self) -> float:
        return len(self.rendered) / self.wall_s if self.wall_s > 0 else 0.0


def _settings(info, job, resolved, count) -> dict:
    return {"scene": job["scene"], "integrator": job["integrator"], "spp": int(info.spp),
            "resolution": list(info.resolution), "seed": job["seed"], "variant": job["variant"],
            "scene_params": job["scene_params"], "vary": [p.vary.text() for p in resolved],
            "keys": {p.vary.name: p.key for p in resolved}, "count": int(count)}


def _check_settings(out_dir: Path, new: dict, force: bool) -> None:
    from mitsuba_airlight.tools import io

    path = out_dir / SETTINGS
    if path.is_file() and not force:
        try:
            old = json.loads(path.read_text(encoding="utf-8"))
        except ValueError:
            old = {}
        for k in new:
            if k != "count" and old.get(k) != new[k]:
                raise SceneError(f"'{out_dir}' holds a dataset made with other settings ({k}: "
                                 f"{json.dumps(old.get(k))} there, {json.dumps(new[k])} now); use another "
                                 f"-o DIR, or --force to start it anew")
    io.write_json(path, new, force=True, create_dirs=True)


def _chunks(todo: list, chunk: int | None, workers: int) -> list:
    if chunk is None:
        chunk = max(1, min(64, math.ceil(len(todo) / (4 * max(workers, 1)))))
    return [todo[k:k + chunk] for k in range(0, len(todo), chunk)]


def make_dataset(scene_path, count: int, vary, out_dir=None, *, res=None, spp=None, seed: int = 0,
                 integrator="airlight", params=None, png: bool = False, exposure=None, force: bool = False,
                 ray=None, ray_cpus: int | None = None, chunk: int | None = None, progress: bool = True,
                 log=print, on_image=None, fail_once=None) -> DatasetResult:
    """Render the dataset (see the module docstring). ``vary``: ``--vary`` texts or :class:`Vary`
    list; ``ray``: None (this process), ``"local"`` (start a local cluster of ``ray_cpus`` CPUs,
    default all) or a cluster address; ``on_image(record)`` is called after each image is recorded
    (tests interrupt a run with it); ``fail_once``: see :func:`_ray_chunk`. Raises
    :class:`SceneError` (bad input, before anything renders) or :class:`DatasetError` (images left
    for the resume)."""
    import mitsuba as mi
    from mitsuba_airlight.tools import io
    from mitsuba_airlight.tools.render import exr_header, integrator_spec, prepare_scene_xml, _versions

    try:
        count = int(count)
    except (TypeError, ValueError):
        raise SceneError(f"impossible image count '{count}': must be a positive integer") from None
    if count < 1:
        raise SceneError(f"impossible image count {count}: must be a positive integer")
    if chunk is not None and int(chunk) < 1:
        raise SceneError(f"impossible chunk size {chunk}: must be a positive integer")
    varies = vary if vary and isinstance(vary[0], Vary) else parse_vary(vary)
    out_dir = Path(out_dir) if out_dir is not None else Path("out") / f"{Path(scene_path).stem}_dataset"
    if out_dir.exists() and not out_dir.is_dir():
        raise SceneError(f"output '{out_dir}' exists and is not a directory")
    log = printer(log) if log else (lambda *a, **k: None)
    if ray is not None:
        _import_ray()

    info0 = prepare_scene_xml(scene_path, integrator=integrator_spec(integrator or "airlight"), spp=spp,
                              res=res, params=params)
    job = {"scene": str(info0.path.resolve()), "xml": info0.xml, "variant": mi.variant(),
           "integrator": info0.integrator, "scene_params": info0.params, "seed": int(seed),
           "vary": [{"name": v.name, "lo": list(v.lo), "hi": list(v.hi), "log": v.log} for v in varies]}
    _, _, resolved, info = loaded(job)   # validates everything on the scene (this process renders with it)
    info = copy.copy(info)
    info.path = Path(scene_path)         # as given, for the EXR headers

    settings = _settings(info, job, resolved, count)
    _check_settings(out_dir, settings, force)
    (out_dir / "images").mkdir(parents=True, exist_ok=True)
    if png:
        (out_dir / "previews").mkdir(parents=True, exist_ok=True)
    _clean_temporaries(out_dir)
    done = {} if force else read_manifest(out_dir)
    write_manifest(out_dir, done)   # the torn/orphan lines dropped
    todo = [i for i in range(count) if i not in done]
    result = DatasetResult(out_dir=str(out_dir), count=count, skipped=count - len(todo))
    versions = _versions()
    appender = _Appender(out_dir / MANIFEST)
    bar = progress_bar(len(todo), "dataset", progress, unit="img")

    def record(rec: dict, img: np.ndarray) -> None:
        rec = dict(rec, versions=versions)
        i = rec["index"]
        hdr = exr_header(info, None, spp=rec["spp"], seed=rec["seed"], render_time_s=f"{rec['run']['render_time_s']:.6g}",
                         dataset_index=i, dataset_params=json.dumps(rec["params"], sort_keys=True),
                         dataset_seed=job["seed"])
        io.write_exr(out_dir / rec["file"], img, hdr, force=True, create_dirs=True)
        if png:
            rec["png"] = f"previews/{i:06d}.png"
            io.write_png(out_dir / rec["png"], img, exposure=exposure, force=True, create_dirs=True)
        appender.append(rec)
        done[i] = rec
        result.rendered.append(i)
        w = result.workers.setdefault(rec["run"]["worker"], {"images": 0, "first_compiled": None,
                                                            "later_compiled": 0})
        if w["first_compiled"] is None:
            w["first_compiled"] = rec["run"]["kernels_compiled"]
        else:
            w["later_compiled"] += rec["run"]["kernels_compiled"]
        w["images"] += 1
        bar.update(1)
        if on_image is not None:
            on_image(rec)

    t0 = time.perf_counter()
    try:
        if ray is None:
            for rec, img in render_chunk(job, todo):
                record(rec, img)
        else:
            _run_ray(job, todo, chunk, ray, ray_cpus, record, result, fail_once, log)
    finally:
        result.wall_s = time.perf_counter() - t0
        bar.close()
        appender.close()
        write_manifest(out_dir, done)
    first = sorted({w["first_compiled"] for w in result.workers.values()})
    later = sum(w["later_compiled"] for w in result.workers.values())
    log(f"dataset {out_dir}: {len(result.rendered)} images rendered ({info.resolution[0]}x{info.resolution[1]}, "
        f"{info.spp} spp, {result.images_per_s:.3g} images/s), {result.skipped} already there"
        + (f", {len(result.failed)} failed" if result.failed else "")
        + (f"; {len(result.workers)} worker(s), kernels compiled on a worker's first image: "
           f"{'/'.join(map(str, first))}, on the {len(result.rendered) - len(result.workers)} others: {later}"
           if result.workers else ""))
    if result.failed:
        raise DatasetError(f"{len(result.failed)} image(s) failed ({', '.join(map(str, result.failed[:5]))}"
                           f"{', ...' if len(result.failed) > 5 else ''}); re-run the same command to "
                           f"render them")
    return result


def _import_ray():
    try:
        import ray
    except ImportError:
        raise SceneError("--ray needs Ray, which is not installed: pip install mitsuba-airlight[cluster]") from None
    return ray


def _run_ray(job, todo, chunk, address, ray_cpus, record, result, fail_once, log) -> None:
    """Distribute ``todo`` as Ray tasks (see the module docstring); ``record(rec, img)`` per image."""
    ray = _import_ray()
    started = False
    if not ray.is_initialized():
        if address in (None, "local"):
            ray.init(num_cpus=ray_cpus or os.cpu_count(), include_dashboard=False,
                     _node_ip_address="127.0.0.1", logging_level="WARNING", log_to_driver=False)
        else:
            try:
                ray.init(address=address, include_dashboard=False, logging_level="WARNING",
                         log_to_driver=False)
            except (ConnectionError, ValueError, RuntimeError) as e:
                raise SceneError(f"--ray {address}: cannot join the cluster: "
                                 f"{' '.join(str(e).split())[:200]}") from None
        started = True
    try:
        cpus = [n["Resources"].get("CPU", 0) for n in ray.nodes() if n.get("Alive")]
        cpus = [c for c in cpus if c > 0]
        if not cpus:
            raise SceneError("--ray: the cluster has no node with CPUs")
        task = ray.remote(_ray_chunk).options(num_cpus=min(cpus), max_retries=MAX_RETRIES,
                                              retry_exceptions=True)
        chunks = _chunks(todo, chunk, len(cpus))
        pending = {task.remote(job, c, fail_once): c for c in chunks}
        log(f"ray: {len(cpus)} node(s), {len(chunks)} chunk(s) of <= {max(map(len, chunks), default=0)} "
            f"images, {min(cpus):g} CPUs per task")
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            for ref in ready:
                c = pending.pop(ref)
                try:
                    out = ray.get(ref)
                except Exception as e:  # the task's exception after the retries, or a lost worker
                    result.failed.extend(c)
                    log(f"ray: chunk {c[0]}..{c[-1]} failed after {MAX_RETRIES} retries: "
                        f"{' '.join(str(e).split())[:200]}")
                    continue
                for rec, img in out:
                    record(rec, img)
    finally:
        if started:
            ray.shutdown()


# ---------------------------------------------------------------------------------------------
# command line
# ---------------------------------------------------------------------------------------------
def cmd_dataset(args) -> int:
    if args.count < 1:
        raise options.CliError(f"impossible image count --count {args.count}: must be positive")
    if args.ray_cpus is not None and args.ray_cpus < 1:
        raise options.CliError(f"impossible --ray-cpus {args.ray_cpus}: must be positive")
    varies = parse_vary(args.vary)   # before the variant is set: a typo costs nothing
    options.setup_variant(args)
    try:
        make_dataset(args.scene, args.count, varies, out_dir=args.output, res=args.res, spp=args.spp,
                     seed=args.seed, integrator=options.integrator_from(args),
                     params=options.scene_params(args), png=args.png, exposure=options.exposure_from(args),
                     force=args.force, ray=args.ray, ray_cpus=args.ray_cpus, chunk=args.chunk,
                     progress=not args.quiet, log=None if args.quiet else print)
    except DatasetError as e:
        raise options.CliError(str(e)) from None
    return 0


def add_parser(subparsers):
    """Register the ``dataset`` subcommand on ``subparsers`` (an ``argparse`` sub-parsers action)."""
    s = subparsers.add_parser(
        "dataset", help="render N images with parameters drawn from ranges (training sets; Ray optional)",
        description="Render COUNT images of SCENE, each with parameters drawn (seeded per image) from the "
                    "--vary ranges; write DIR/images/NNNNNN.exr and DIR/manifest.jsonl (one line per "
                    "finished image). Re-running resumes. --ray distributes the images over a Ray cluster.")
    options.add_scene_options(s, integrator_default="airlight",
                              seed_help="seed of the parameter draws and sampler seeds (default 0)")
    s.add_argument("--count", type=int, required=True, metavar="N", help="number of images")
    s.add_argument("--vary", action="append", required=True, metavar="NAME=LO:HI[:log][,...]",
                   help="parameter ranges: sigma_t, albedo, scale, g, intensity, position (ID.alias "
                        "or a mi.traverse key); bounds X/Y/Z per component; repeatable")
    options.add_film_options(s)
    options.add_exposure_option(s, help="PNG exposure in stops (default: automatic per image)")
    s.add_argument("--png", action="store_true", help="also write previews/NNNNNN.png")
    s.add_argument("--ray", nargs="?", const="local", default=None, metavar="ADDRESS",
                   help="render as Ray tasks: on a local cluster, or on the cluster at ADDRESS "
                        "(needs pip install mitsuba-airlight[cluster])")
    s.add_argument("--ray-cpus", type=int, default=None, metavar="N",
                   help="CPUs of the local cluster started by --ray (default: all)")
    s.add_argument("--chunk", type=int, default=None, metavar="K",
                   help="images per Ray task (default: about a quarter of a node's share, <= 64)")
    options.add_output_options(s, "DIR", "output directory (default out/SCENE_dataset; created; "
                                          "re-running resumes it)")
    s.set_defaults(func=cmd_dataset)
    return s
