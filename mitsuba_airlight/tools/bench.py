"""``airlight bench``: speed vs error of ``airlight`` and the baselines, frame-time targets, scaling.

Method (issue 7)
----------------
* **Rays.** Every method renders the *same deterministic pixel-centre camera rays*: a batch of rays
  is generated from the scene's sensor (``sensor.sample_ray`` at film positions ``(x+½)/W, (y+½)/H``,
  aperture sample ½) and passed straight to ``integrator.sample(scene, sampler, rays, medium)``; Monte
  Carlo methods get ``spp`` copies of each ray (independent sampler streams) averaged on the device with
  ``dr.block_sum``. No pixel jitter, no reconstruction filter: the error is the integrator's only.
  Batches are capped at 2^24 samples (more spp = several launches, averaged).
* **Timing.** Each configuration is run once first (its "first call": kernel compilation + one run,
  reported separately as ``first_s``); then the configurations of a scene are re-run in interleaved
  rounds and the median of the repeats is ``time_s``. A Monte Carlo run whose kernel is already
  compiled (the sample count is an opaque variable) and that takes > 1 s is timed by that one call.
* **Error.** ``rel_rmse = ||img - ref||_2 / ||ref||_2`` over all pixels and channels.
* **Reference.** ``raymarch`` with ``rule = gauss`` at ``--ref-steps`` (default 2048) Gauss–Legendre
  nodes in the equiangular angle, per light (an independent deterministic quadrature; airlight itself is
  never the reference). For scenes with a single point light in unbounded fog (point_fog, hg_halo) it is
  checked against the float64 quadrature :func:`mitsuba_airlight.reference.inscatter` on
  ``--check-rays`` (100) pixel-centre rays; the agreement is reported in ``bench.md``.
* **Frame-time targets** (512×512, 1 spp, ``mi.render``, kernels cached; airlight's medium segments
  replayed from their recordings after the first frame, ``AnalyticBase._segment``): each integrator's
  frame time is the median of interleaved rounds, divided by the ``floor`` integrator's measured in the
  same rounds.
  The same frames frozen (:class:`~mitsuba_airlight.tools.frames.FrozenFrames`: ``dr.freeze`` replays
  the recorded kernel launches, no Python tracing), ``airlight``'s against the floor's, both frozen,
  are measured in a process of their own per scene (a recording fails while other scenes are alive,
  and Dr.Jit 1.5 once aborted a process recording after many scenes had been loaded).

Outputs in ``--out`` (default ``out/bench``): ``bench.csv``, ``bench.png``, ``bench.md`` (and with
``--scaling``: ``scaling.csv``, ``scaling.png``).
"""
from __future__ import annotations

import argparse
import csv
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mitsuba_airlight.tools import options

DEFAULT_SCENES = ("point_fog", "hg_halo", "lighthouse", "street", "shafts_window", "shafts_room")
DEFAULT_DEGREES = (2, 4, 6, 8, 12, 16)
SCENES_DIR = Path(__file__).resolve().parents[2] / "scenes"  # the repository's scenes/
MAX_LANES = 1 << 24
THRESHOLDS = (1e-2, 1e-3)
#: scenes whose reference can be checked against reference.inscatter (one point light, unbounded fog)
CHECKABLE = ("point_fog", "hg_halo")
#: airlight / floor frame-time targets (issue 15; street with all 16 lamps, light_cutoff 0)
TARGETS = {"point_fog": 1.5, "hg_halo": 2.0, "lighthouse": 4.0, "street": 6.0, "shafts_window": 8.0,
           "shafts_room": 8.0}
#: scenes with volumetric shadows: their frame time is also reported without shadows (shadows=false)
SHADOW_SCENES = ("shafts_window", "shafts_room", "shafts_street", "shafts_lighthouse")


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


# ---------------------------------------------------------------------------------------------
# deterministic ray batches
# ---------------------------------------------------------------------------------------------
class RayBatch:
    """Pixel-centre camera rays of a scene's first sensor, rendered with any integrator."""

    def __init__(self, scene):
        self.scene = scene
        self.sensor = scene.sensors()[0]
        self.W, self.H = (int(x) for x in self.sensor.film().size())

    def _rays(self, spp: int, pixels=None):
        import drjit as dr
        import mitsuba as mi

        if pixels is None:
            n = self.W * self.H * spp
            idx = dr.arange(mi.UInt32, n)
            pix = idx // dr.opaque(mi.UInt32, spp)  # opaque: one kernel for every spp
        else:
            pix = mi.UInt32(np.asarray(pixels, dtype=np.uint32))
        Wo = dr.opaque(mi.UInt32, self.W)
        x = mi.Float(pix % Wo)
        y = mi.Float(pix // Wo)
        pos = mi.Point2f((x + 0.5) / dr.opaque(mi.Float, self.W), (y + 0.5) / dr.opaque(mi.Float, self.H))
        ray, weight = self.sensor.sample_ray(0.0, 0.5, pos, mi.Point2f(0.5))
        return ray, weight

    def _launch(self, integrator, spp: int, seed: int):
        import drjit as dr
        import mitsuba as mi

        ray, weight = self._rays(spp)
        n = self.W * self.H * spp
        sampler = mi.load_dict({"type": "independent"})
        sampler.seed(seed, n)
        L, _, _ = integrator.sample(self.scene, sampler, ray, self.sensor.get_medium(), mi.Bool(True))
        L = mi.Color3f(L) * mi.Color3f(weight)
        if spp > 1:
            L = dr.block_sum(L, spp) / spp
        dr.eval(L)
        return np.array(L, dtype=np.float64)  # (N, 3)

    def render(self, integrator, spp: int = 1, seed: int = 0) -> np.ndarray:
        """(H, W, 3) float64 image: the mean of ``spp`` samples of each pixel-centre ray."""
        npix = self.W * self.H
        per = max(1, min(spp, MAX_LANES // max(npix, 1)))
        if spp > per:  # powers of two divide evenly; otherwise round the chunk down to a divisor
            while spp % per:
                per -= 1
        chunks = spp // per
        acc = None
        for k in range(chunks):
            a = self._launch(integrator, per, seed * 7919 + k)
            acc = a if acc is None else acc + a
        img = acc / chunks
        if img.ndim == 1:
            img = np.repeat(img[:, None], 3, axis=1)
        elif img.shape[0] == 3 and img.shape[1] != 3:
            img = img.T
        return img.reshape(self.H, self.W, 3)

    def pixel_rays_np(self, pixels):
        """float64 (o, d) of the pixel-centre rays of flat pixel indices ``pixels``."""
        ray, _ = self._rays(1, pixels)
        o = np.array(ray.o, dtype=np.float64)
        d = np.array(ray.d, dtype=np.float64)
        if o.shape[0] == 3 and o.shape[-1] != 3:
            o, d = o.T, d.T
        return o.reshape(-1, 3), d.reshape(-1, 3)


def rel_rmse(img: np.ndarray, ref: np.ndarray) -> float:
    num = float(np.sqrt(np.mean((img - ref) ** 2)))
    den = float(np.sqrt(np.mean(ref ** 2)))
    return num / den if den > 0 else (0.0 if num == 0 else math.inf)


# ---------------------------------------------------------------------------------------------
# configurations
# ---------------------------------------------------------------------------------------------
@dataclass
class Config:
    method: str          #: curve name (airlight, airlight_unreduced, volpath, equiangular, raymarch_midpoint, ...)
    param: int           #: degree / spp / steps
    spec: dict
    spp: int = 1
    kernel: str = ""     #: configs sharing a compiled kernel share this key
    first_s: float = math.nan
    times: list = field(default_factory=list)
    err: float = math.nan
    #: relative RMSE against the float64 quadrature on the check rays (scenes in CHECKABLE; NaN elsewhere)
    err_f64: float = math.nan
    mc: bool = False

    @property
    def time_s(self) -> float:
        return float(np.median(self.times)) if self.times else self.first_s

    @property
    def compile_s(self) -> float:
        return max(0.0, self.first_s - self.time_s) if self.times else math.nan


#: raymarch gauss node counts run over the powers of this from 4 (midpoint: of 4)
GAUSS_STEP = 2


def _powers(lo: int, hi: int, step: int = 4) -> list[int]:
    out, v = [], lo
    while v <= hi:
        out.append(v)
        v *= step
    return out


def _load(name_or_path: str, res, integrator="floor"):
    from mitsuba_airlight.tools.render import load_scene

    p = Path(name_or_path)
    if not p.suffix:
        p = SCENES_DIR / f"{name_or_path}.xml"
    return load_scene(p, integrator=integrator, spp=1, res=res)


def scene_res(name: str, width: int, height: int | None):
    """(w, h): ``height`` given -> as is; else the scene's aspect ratio at ``width``."""
    if height is not None:
        return width, height
    from mitsuba_airlight.tools.render import load_scene_info

    p = Path(name)
    if not p.suffix:
        p = SCENES_DIR / f"{name}.xml"
    _, info = load_scene_info(p, integrator="floor", spp=1)
    w0, h0 = info.resolution
    return width, max(1, int(round(width * h0 / w0)))


def scene_name(s: str) -> str:
    return Path(s).stem


# ---------------------------------------------------------------------------------------------
# speed vs error, one scene
# ---------------------------------------------------------------------------------------------
def check_reference(batch: RayBatch, ref_img: np.ndarray, others: dict, n_rays: int, seed: int = 1):
    """Compare the reference (and ``others``: name -> image) with float64 reference.inscatter on
    ``n_rays`` pixel-centre rays. Returns a dict of relative RMSE / max relative error per image."""
    import mitsuba as mi
    from mitsuba_airlight import reference

    p = mi.traverse(batch.scene)
    keys = list(p.keys())

    def get(suffix):
        k = next((k for k in keys if k.endswith(suffix)), None)
        return None if k is None else np.array(p[k], dtype=np.float64).ravel()

    scale = float(get("fog.scale")[0]) if get("fog.scale") is not None else 1.0
    st = get("sigma_t.value.value") * scale
    ss = st * get("albedo.value.value")
    g = get("phase_function.g")
    pos = get("lamp.position")
    inten = get("lamp.intensity.value")
    rng = np.random.default_rng(seed)
    npix = batch.W * batch.H
    pix = np.sort(rng.choice(npix, size=min(n_rays, npix), replace=False))
    o, d = batch.pixel_rays_np(pix)
    t0 = time.perf_counter()
    vals = reference.inscatter_batch(o, d, 0.0, np.inf, pos, inten, st, ss,
                                     phase=None if g is None else float(g[0]))
    t_q = time.perf_counter() - t0
    out = {"rays": len(pix), "quad_s": t_q, "ms_per_ray": 1e3 * t_q / len(pix)}
    for name, img in {"reference": ref_img, **others}.items():
        v = img.reshape(-1, 3)[pix]
        rel = np.abs(v - vals) / np.maximum(np.abs(vals), 1e-30)
        out[name] = {"rel_rmse": rel_rmse(v, vals), "max_rel": float(rel.max())}
    return out


def bench_scene(name: str, res, args) -> dict:
    import mitsuba as mi

    log(f"[bench] {name} at {res[0]}x{res[1]}")
    scene = _load(name, res)
    batch = RayBatch(scene)
    seed = args.seed

    # reference
    t0 = time.perf_counter()
    ref_integ = mi.load_dict({"type": "raymarch", "rule": "gauss", "steps": int(args.ref_steps)})
    ref = batch.render(ref_integ)
    ref_s = time.perf_counter() - t0
    log(f"  reference raymarch-gauss {args.ref_steps}: {ref_s:.1f} s")

    cfgs: list[Config] = []
    for red in (True, False):
        for k in args.degrees:
            spec = {"type": "airlight", "degree": int(k), "reduced": red}
            if name == "street" and args.light_cutoff:
                spec["light_cutoff"] = float(args.light_cutoff)
            cfgs.append(Config("airlight" if red else "airlight_unreduced", int(k), spec,
                               kernel=f"air{red}{k}"))
    for rule in ("midpoint", "gauss"):
        # gauss on powers of 2: the deterministic rival is given a fine choice of node counts (the
        # equal-error comparison takes its cheapest one at least as accurate as airlight)
        for n in _powers(4, args.max_steps, GAUSS_STEP if rule == "gauss" else 4):
            cfgs.append(Config(f"raymarch_{rule}", n, {"type": "raymarch", "rule": rule, "steps": n},
                               kernel=f"rm{rule}{n}"))
    mc_list = []
    for m, spec in (("volpath", {"type": "volpath", "max_depth": 2}), ("equiangular", {"type": "equiangular"})):
        mc_list.append((m, spec))

    integ_cache = {}

    def integ_of(c):
        key = repr(sorted(c.spec.items()))
        if key not in integ_cache:
            integ_cache[key] = mi.load_dict(c.spec)
        return integ_cache[key]

    def first_call(c):
        t = time.perf_counter()
        img = batch.render(integ_of(c), spp=c.spp, seed=seed)
        c.first_s = time.perf_counter() - t
        c.err = rel_rmse(img, ref)
        return img

    images, deterministic = {}, []
    for c in cfgs:
        img = first_call(c)
        deterministic.append((c, img))
        if c.method == "airlight" and c.param == (6 if 6 in args.degrees else args.degrees[0]):
            images["airlight"] = img
        if c.method == "raymarch_gauss" and c.param == max(_powers(4, args.max_steps, GAUSS_STEP)):
            images[f"raymarch_gauss_{c.param}"] = img
    # Monte Carlo: powers of 4 of spp until the budget is spent
    for m, spec in mc_list:
        spent = 0.0
        last_t = None
        for spp in _powers(1, args.max_spp):
            if last_t is not None and spent + 4.2 * last_t > args.mc_budget:
                log(f"  {m}: stop before {spp} spp (budget {args.mc_budget:.0f} s)")
                break
            c = Config(m, spp, dict(spec), spp=spp, kernel=m, mc=True)
            first_call(c)
            spent += c.first_s
            if spp <= 4:  # the kernel compiles here: time a second call for the budget forecast
                t = time.perf_counter()
                batch.render(integ_of(c), spp=spp, seed=seed + 1)
                c.times.append(time.perf_counter() - t)
                spent += c.times[-1]
            cfgs.append(c)
            last_t = c.time_s
        images[m] = None

    # interleaved timing rounds
    for c in cfgs:
        if c.mc and not c.times and c.first_s > 1.0:
            c.times = [c.first_s]  # its kernel was compiled at a lower spp: the first call is a timed run
    t_rounds = time.perf_counter()
    for r in range(args.repeats):
        for c in cfgs:
            if len(c.times) > r or (c.first_s > args.max_repeat_s and c.times):
                continue
            t = time.perf_counter()
            batch.render(integ_of(c), spp=c.spp, seed=seed + 1 + r)
            c.times.append(time.perf_counter() - t)
    log(f"  timing rounds: {time.perf_counter() - t_rounds:.1f} s")

    check = None
    if scene_name(name) in CHECKABLE and args.check_rays > 0:
        others = {k: v for k, v in images.items() if v is not None}
        # every deterministic configuration against the float64 quadrature too: the reference's own
        # error (raymarch gauss shares its systematic part) floors what is measured against it
        others.update({f"cfg{j}": img for j, (c, img) in enumerate(deterministic)})
        try:
            check = check_reference(batch, ref, others, args.check_rays)
            for j, (c, _) in enumerate(deterministic):
                c.err_f64 = check.pop(f"cfg{j}")["rel_rmse"]
        except Exception as e:  # a scene whose parameters are not where expected
            log(f"  reference check skipped: {type(e).__name__}: {e}")
    return {"scene": scene_name(name), "res": res, "configs": cfgs, "ref_s": ref_s, "check": check}


# ---------------------------------------------------------------------------------------------
# curves -> time to reach an error
# ---------------------------------------------------------------------------------------------
def pareto(points):
    """(time, err) sorted by time keeping only points that improve the error."""
    out, best = [], math.inf
    for t, e in sorted(points):
        if e < best and t > 0 and e > 0 and math.isfinite(e):
            out.append((t, e))
            best = e
    return out


def time_to(points, thr: float, extrapolate: bool):
    """Time to reach rel. error ``thr`` on the log-log curve: (time, note) with note '' (interpolated),
    '<=' (the cheapest point already meets it), 'extrapolated', or (None, 'not reached')."""
    pts = pareto(points)
    if not pts:
        return None, "not reached"
    if pts[0][1] <= thr:
        return pts[0][0], "<="
    for (t1, e1), (t2, e2) in zip(pts[:-1], pts[1:]):
        if e1 > thr >= e2:
            a = (math.log(thr) - math.log(e1)) / (math.log(e2) - math.log(e1))
            return math.exp(math.log(t1) + a * (math.log(t2) - math.log(t1))), ""
    if extrapolate and len(pts) >= 2:
        tail = pts[-3:]
        lt = np.log([p[0] for p in tail])
        le = np.log([p[1] for p in tail])
        slope = np.polyfit(lt, le, 1)[0] if len(tail) > 2 else (le[-1] - le[0]) / (lt[-1] - lt[0])
        if slope < -0.25:  # flatter than that is noise, not a convergence rate
            t_end, e_end = pts[-1]
            return math.exp(math.log(t_end) + (math.log(thr) - math.log(e_end)) / slope), \
                f"extrapolated (slope {slope:.2f})"
    return None, "not reached"


def curves(res: dict) -> dict:
    out = {}
    for c in res["configs"]:
        out.setdefault(c.method, []).append((c.time_s, c.err))
    return out


def fmt_t(t) -> str:
    if t is None or not math.isfinite(t):
        return "—"
    if t >= 100:
        return f"{t:.0f} s"
    if t >= 1:
        return f"{t:.2f} s"
    if t >= 1e-3:
        return f"{t * 1e3:.2f} ms"
    return f"{t * 1e6:.0f} µs"


# ---------------------------------------------------------------------------------------------
# frame-time targets
# ---------------------------------------------------------------------------------------------
def frame_times(scene, integrators: dict, rounds: int, seed: int = 0, count_launches: bool = True) -> dict:
    """name -> {median_s, first_s, launches} for ``mi.render(scene, integrator, spp=1)`` (or a
    :class:`FrozenFrames`' frame), interleaved rounds; ``launches``: the kernels one frame launches
    (Dr.Jit's kernel history, after the first call: compiled kernels are cached; None with
    ``count_launches=False``: a frozen replay does not report to the history)."""
    import drjit as dr
    import mitsuba as mi
    from mitsuba_airlight.tools.frames import FrozenFrames

    def frame(integ):
        # evaluated and waited for: Dr.Jit launches LLVM kernels asynchronously, and an unsynchronized
        # frame time measured the previous frame's kernels (the floor then came out slower than
        # airlight on the street)
        if isinstance(integ, FrozenFrames):
            img = integ(seed)
        else:
            img = mi.render(scene, integrator=integ, spp=1, seed=seed)
        dr.eval(img)
        dr.sync_thread()
        return img

    first, times, launches = {}, {k: [] for k in integrators}, {}
    dr.sync_thread()
    for k, integ in integrators.items():
        t = time.perf_counter()
        frame(integ)
        first[k] = time.perf_counter() - t
    for k, integ in integrators.items():
        launches[k] = frame_launches(lambda: frame(integ), integ) if count_launches else None
    for r in range(rounds):
        for k, integ in integrators.items():
            t = time.perf_counter()
            frame(integ)
            times[k].append(time.perf_counter() - t)
    return {k: {"median_s": float(np.median(times[k])), "first_s": first[k], "times": times[k],
                "launches": launches[k]} for k in integrators}


def frozen_frame_times(name_or_path: str, res: int, rounds: int, variant: str, timeout_s: float = 600) -> dict:
    """Frame times of ``floor`` and ``airlight`` rendered through :class:`FrozenFrames`, measured by
    :func:`_frozen_child` in a fresh process (see the module docstring): ``{"floor": s, "airlight": s,
    "frozen": bool, "why": str | None}``, or ``{"error": message}`` if the child failed."""
    import json
    import subprocess

    code = ("import json; from mitsuba_airlight.tools.bench import _frozen_child; "
            f"print('FROZEN ' + json.dumps(_frozen_child({str(name_or_path)!r}, {int(res)}, {int(rounds)}, "
            f"{variant!r})))")
    try:
        p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=timeout_s)
    except subprocess.TimeoutExpired:
        return {"error": f"no result within {timeout_s:.0f} s"}
    for line in p.stdout.splitlines():
        if line.startswith("FROZEN "):
            return json.loads(line[len("FROZEN "):])
    tail = (p.stderr or p.stdout).strip().splitlines()[-1:] or [f"exit status {p.returncode}"]
    return {"error": tail[0]}


def _frozen_child(name_or_path: str, res: int, rounds: int, variant: str) -> dict:
    """:func:`frozen_frame_times`' measurement, in the child process."""
    import mitsuba as mi
    from mitsuba_airlight.tools.frames import FrozenFrames
    from mitsuba_airlight.tools.render import ensure_variant

    ensure_variant(variant)
    scene = _load(name_or_path, (res, res))
    frames = {k: FrozenFrames(scene, mi.load_dict({"type": k})) for k in ("floor", "airlight")}
    ft = frame_times(scene, frames, rounds, count_launches=False)
    why = [f"{k}: {f.unfrozen_because or 'renders plainly'}" for k, f in frames.items() if not f.frozen]
    return {"floor": ft["floor"]["median_s"], "airlight": ft["airlight"]["median_s"],
            "frozen": not why, "why": "; ".join(why) or None}


def frame_launches(frame, integ) -> int:
    """The JIT kernels one ``frame()`` of ``integ`` launches. Under the kernel history (a recording
    that meets its host callback aborts the process) airlight does not replay whole frames: for one
    that does (:meth:`~mitsuba_airlight.integrators.common.AnalyticBase.frame_recordings`), the
    kernels of its frame traced with its segments traced, which is what its recording holds. Counted
    at the second call: Dr.Jit's flags are part of a segment recording's key, so the first frame under
    the history records its segments again, and renders twice."""
    from mitsuba_airlight.integrators import common

    whole = getattr(integ, "frame_recordings", lambda: 0)() > 0
    saved = common.FREEZE_SEGMENTS
    common.FREEZE_SEGMENTS = saved and not whole
    try:
        return [kernel_launches(frame) for _ in range(2)][1]
    finally:
        common.FREEZE_SEGMENTS = saved


def kernel_launches(fn) -> int:
    """JIT kernels launched while ``fn()`` runs and its result is evaluated (Dr.Jit's kernel history)."""
    import drjit as dr

    dr.eval()
    dr.sync_thread()
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    try:
        dr.kernel_history()
        dr.eval(fn())
        dr.sync_thread()
        return sum(1 for k in dr.kernel_history() if k.get("type") == dr.KernelType.JIT)
    finally:
        dr.set_flag(dr.JitFlag.KernelHistory, False)


def choose_cutoff(scene_path, args) -> tuple[float, list]:
    """Largest light_cutoff among candidates whose image stays within ``args.cutoff_tol`` relative
    RMSE of the uncut one (pixel-centre rays at 128x~), relative to the image's RMS radiance."""
    import mitsuba as mi

    scene = _load(scene_path, (128, 128))
    batch = RayBatch(scene)
    base = batch.render(mi.load_dict({"type": "airlight"}))
    rms = float(np.sqrt(np.mean(base ** 2)))
    tried, best = [], 0.0
    for f in (1e-3, 1e-2, 3e-2, 0.1, 0.3, 1.0, 3.0):
        cut = float(f"{rms * f:.3g}")
        img = batch.render(mi.load_dict({"type": "airlight", "light_cutoff": cut}))
        e = rel_rmse(img, base)
        tried.append((cut, e))
        if e <= args.cutoff_tol:
            best = cut
    return best, tried


def _frozen_row(name: str, target: float, R: int, rounds: int) -> dict:
    """The targets table's row of a scene's frozen frames (:func:`frozen_frame_times`)."""
    import mitsuba as mi

    log(f"[targets] {name} {R}x{R}, frozen frames (own process)")
    fz = frozen_frame_times(name, R, rounds, mi.variant())
    what = f"{name}: frozen frames, airlight / floor"
    if "error" in fz:
        return {"what": what, "target": f"≤ {target:g}×", "measured": "—", "met": False,
                "note": f"not measured: {fz['error']}"}
    ratio = fz["airlight"] / fz["floor"]
    how = "both frozen" if fz["frozen"] else f"not all frozen ({fz['why']})"
    return {"what": what, "target": f"≤ {target:g}×", "measured": f"{ratio:.2f}×", "met": ratio <= target,
            "note": (f"`FrozenFrames` ({how}): floor {fmt_t(fz['floor'])}, airlight {fmt_t(fz['airlight'])}; "
                     f"no Python tracing per frame")}


def run_targets(args, results: dict) -> list[dict]:
    import mitsuba as mi

    R = args.target_res
    rows = []
    rounds = args.target_rounds
    for name, target in TARGETS.items():
        if args.target_scenes and name not in args.target_scenes:
            continue
        integs = {"floor": mi.load_dict({"type": "floor"})}
        note = ""
        if name == "street":
            if args.light_cutoff is None:
                cut, tried = choose_cutoff(name, args)
                note = (f"light_cutoff = {cut:g} (largest of {', '.join(f'{c:g}' for c, _ in tried)} "
                        f"with rel. RMSE ≤ {args.cutoff_tol:g} vs no culling; errors "
                        f"{', '.join(f'{e:.1e}' for _, e in tried)})")
            else:
                cut = float(args.light_cutoff)
                note = f"light_cutoff = {cut:g} (given)"
            integs["airlight"] = mi.load_dict({"type": "airlight"})
            integs["airlight_cut"] = mi.load_dict({"type": "airlight", "light_cutoff": cut})
        else:
            integs["airlight"] = mi.load_dict({"type": "airlight"})
        if name in SHADOW_SCENES:
            integs["airlight_noshadow"] = mi.load_dict({"type": "airlight", "shadows": False})
        log(f"[targets] {name} {R}x{R}")
        scene = _load(name, (R, R))
        ft = frame_times(scene, integs, rounds)
        ratio = ft["airlight"]["median_s"] / ft["floor"]["median_s"]
        extra = ""
        if "airlight_cut" in ft:
            extra = f"; with culling {ft['airlight_cut']['median_s'] / ft['floor']['median_s']:.2f}×"
        if "airlight_noshadow" in ft:
            extra = (f"; without shadows (wrong here) "
                     f"{ft['airlight_noshadow']['median_s'] / ft['floor']['median_s']:.1f}×")
        al = integs["airlight"]
        how = ("replayed whole; first call, recording it:" if al.frame_recordings() else
               "its medium segments replayed; first call, recording them:" if al.segment_recordings()
               else "traced; first call")
        rows.append({"what": f"{name}: airlight / floor frame time", "target": f"≤ {target:g}×",
                     "measured": f"{ratio:.2f}×", "met": ratio <= target,
                     "note": (f"floor {fmt_t(ft['floor']['median_s'])} ({ft['floor']['launches']} launches), "
                              f"airlight {fmt_t(ft['airlight']['median_s'])} ({ft['airlight']['launches']} "
                              f"launches per frame, {how} {fmt_t(ft['airlight']['first_s'])}){extra}"
                              + (f"; {note}" if note else ""))})
        if args.frozen:
            rows.append(_frozen_row(name, target, R, rounds))
    if not args.target_scenes or "hg_halo" in args.target_scenes:
        log(f"[targets] hg_halo reduced vs unreduced {R}x{R}")
        scene = _load("hg_halo", (R, R))
        ft = frame_times(scene, {"floor": mi.load_dict({"type": "floor"}),
                                 "reduced": mi.load_dict({"type": "airlight", "reduced": True}),
                                 "unreduced": mi.load_dict({"type": "airlight", "reduced": False})}, rounds)
        sp = ft["unreduced"]["median_s"] / ft["reduced"]["median_s"]
        rows.append({"what": "hg_halo: unreduced / reduced frame time", "target": "≥ 1.2×",
                     "measured": f"{sp:.2f}×", "met": sp >= 1.2,
                     "note": (f"reduced {fmt_t(ft['reduced']['median_s'])} "
                              f"({ft['reduced']['median_s'] / ft['floor']['median_s']:.2f}× floor), unreduced "
                              f"{fmt_t(ft['unreduced']['median_s'])} "
                              f"({ft['unreduced']['median_s'] / ft['floor']['median_s']:.2f}× floor)")})
    # equal-error ratio volpath / airlight (from the speed-vs-error curves). airlight's own error is at
    # float32 rounding level (1e-7..1e-4), so the exact equal-error ratio is an extreme extrapolation; the
    # 'measured' value is the conservative ratio at 1 % rel. RMSE (airlight is below it), and the ratios at
    # 0.1 % and at airlight's own error are given in the notes.
    for name in ("point_fog", "lighthouse"):
        res = results.get(name)
        if res is None:
            continue
        cv = curves(res)
        air = [c for c in res["configs"] if c.method == "airlight"]
        dflt = next((c for c in air if c.param == 6), air[len(air) // 2])
        e_air = dflt.err
        vp = [c for c in res["configs"] if c.method == "volpath"]
        parts = {}
        for lbl, thr in (("1%", 1e-2), ("0.1%", 1e-3), ("own", e_air)):
            t, how = time_to(cv.get("volpath", []), max(thr, e_air), extrapolate=True)
            parts[lbl] = (None if t is None else t / dflt.time_s, how)
        r1, how1 = parts["1%"]

        def fmt(v):
            r, how = v
            if r is None:
                return "not reached"
            return f"{r:.3g}× ({'interpolated' if how in ('', '<=') else how})"
        rows.append({"what": f"{name}: equal-error volpath / airlight time", "target": "≥ 1000×",
                     "measured": "n/a" if r1 is None else f"{r1:.3g}× at 1%", "met": bool(r1 and r1 >= 1000),
                     "note": (f"airlight degree {dflt.param}: {fmt_t(dflt.time_s)}, error {e_air:.1e}; volpath "
                              f"measured up to {max(c.spp for c in vp)} spp ({fmt_t(max(c.time_s for c in vp))}), "
                              f"{res['res'][0]}x{res['res'][1]} pixel-centre rays; at 1%: {fmt(parts['1%'])}; "
                              f"at 0.1%: {fmt(parts['0.1%'])}; at airlight's own error: "
                              f"{fmt(parts['own'])}")})
    return rows


# ---------------------------------------------------------------------------------------------
# scaling
# ---------------------------------------------------------------------------------------------
def fog_lights_scene(n: int, res: int, seed: int = 0):
    import mitsuba as mi

    rng = np.random.default_rng(seed)
    d = {"type": "scene",
         "fog": {"type": "homogeneous", "id": "fog", "sigma_t": 0.2, "albedo": 0.8,
                 "phase": {"type": "isotropic"}},
         "sensor": {"type": "perspective", "fov": 60, "medium": {"type": "ref", "id": "fog"},
                    "to_world": mi.ScalarTransform4f().look_at(origin=[0, 0, 5], target=[0, 0, 0], up=[0, 1, 0]),
                    "sampler": {"type": "independent", "sample_count": 1},
                    "film": {"type": "hdrfilm", "width": res, "height": res}}}
    for i in range(n):
        p = rng.uniform([-3, -3, -3], [3, 3, 1])
        d[f"lamp{i}"] = {"type": "point", "position": [float(x) for x in p],
                         "intensity": {"type": "rgb", "value": [50.0 / n] * 3}}
    return mi.load_dict(d)


def run_scaling(args, out: Path) -> list[dict]:
    import mitsuba as mi

    rows = []
    rounds = max(2, args.target_rounds)
    for R in args.scaling_res:
        log(f"[scaling] resolution {R}")
        ft = frame_times(_load("point_fog", (R, R)), {"floor": mi.load_dict({"type": "floor"}),
                                                      "airlight": mi.load_dict({"type": "airlight"})}, rounds)
        for k, v in ft.items():
            rows.append({"axis": "resolution", "x": R, "integrator": k, "median_s": v["median_s"],
                         "first_s": v["first_s"]})
    for n in args.scaling_lights:
        log(f"[scaling] {n} lights")
        ft = frame_times(fog_lights_scene(n, 256), {"floor": mi.load_dict({"type": "floor"}),
                                                    "airlight": mi.load_dict({"type": "airlight"})}, rounds)
        for k, v in ft.items():
            rows.append({"axis": "lights", "x": n, "integrator": k, "median_s": v["median_s"],
                         "first_s": v["first_s"]})
    log("[scaling] degree (hg_halo)")
    integs = {"floor": mi.load_dict({"type": "floor"})}
    for k in args.scaling_degrees:
        integs[f"degree {k}"] = mi.load_dict({"type": "airlight", "degree": int(k)})
    ft = frame_times(_load("hg_halo", (256, 256)), integs, rounds)
    for k, v in ft.items():
        x = 0 if k == "floor" else int(k.split()[1])
        rows.append({"axis": "degree", "x": x, "integrator": "floor" if k == "floor" else "airlight",
                     "median_s": v["median_s"], "first_s": v["first_s"]})
    with open(out / "scaling.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, axs = plt.subplots(1, 3, figsize=(14, 4))
        for ax, axis, xl in zip(axs, ("resolution", "lights", "degree"),
                                ("resolution (N×N), point_fog", "point lights (256², point_fog-like fog)",
                                 "degree (hg_halo, 256²)")):
            for integ, st in (("airlight", "o-"), ("floor", "s--")):
                pts = sorted((r["x"], r["median_s"]) for r in rows if r["axis"] == axis and r["integrator"] == integ)
                if axis == "degree" and integ == "floor":
                    xs = [p[0] for p in sorted((r["x"], 0) for r in rows if r["axis"] == "degree" and r["integrator"] == "airlight")]
                    pts = [(x, pts[0][1]) for x in xs]
                if pts:
                    ax.plot([p[0] for p in pts], [p[1] * 1e3 for p in pts], st, label=integ)
            if axis != "degree":
                ax.set_xscale("log", base=2)
            ax.set_yscale("log")
            ax.set_xlabel(xl)
            ax.set_ylabel("frame time (ms, 1 spp)")
            ax.grid(True, which="both", alpha=0.3)
            ax.legend()
        fig.tight_layout()
        fig.savefig(out / "scaling.png", dpi=110)
        plt.close(fig)
    except ImportError:
        log("matplotlib not installed: no scaling.png")
    return rows


# ---------------------------------------------------------------------------------------------
# outputs
# ---------------------------------------------------------------------------------------------
STYLE = {"airlight": ("C0", "o-"), "airlight_unreduced": ("C9", "o--"), "volpath": ("C3", "s-"),
         "equiangular": ("C1", "^-"), "raymarch_midpoint": ("C2", "v-"), "raymarch_gauss": ("C4", "d-")}


def write_csv(path: Path, results: list[dict]) -> None:
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["scene", "width", "height", "method", "param", "spp", "time_s", "first_s", "compile_s",
                    "repeats", "rel_rmse", "reference", "rel_rmse_f64"])
        for r in results:
            for c in r["configs"]:
                w.writerow([r["scene"], r["res"][0], r["res"][1], c.method, c.param, c.spp,
                            f"{c.time_s:.6g}", f"{c.first_s:.6g}", f"{c.compile_s:.6g}", len(c.times),
                            f"{c.err:.6g}", f"raymarch_gauss_{r['ref_steps']}",
                            "" if math.isnan(c.err_f64) else f"{c.err_f64:.6g}"])


def plot(path: Path, results: list[dict]) -> None:
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        log("matplotlib not installed: no plot")
        return
    n = len(results)
    if n == 0:
        return
    cols = min(n, 2)
    rows = math.ceil(n / cols)
    fig, axs = plt.subplots(rows, cols, figsize=(6.5 * cols, 4.8 * rows), squeeze=False)
    for ax, r in zip(axs.ravel(), results):
        cv = curves(r)
        for m, pts in cv.items():
            pts = sorted(pts)
            col, st = STYLE.get(m, (None, "x-"))
            ax.plot([p[0] for p in pts], [max(p[1], 1e-9) for p in pts], st, color=col, label=m, ms=4)
        for thr in THRESHOLDS:
            ax.axhline(thr, color="grey", lw=0.6, ls=":")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("time (s), pixel-centre rays")
        ax.set_ylabel("relative RMSE")
        ax.set_title(f"{r['scene']} ({r['res'][0]}×{r['res'][1]})")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7)
    for ax in axs.ravel()[n:]:
        ax.axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def markdown(results: list[dict], targets: list[dict], args, runtime_s: float) -> str:
    import drjit as dr
    import mitsuba as mi

    L = ["# airlight bench", "",
         f"Mitsuba {mi.__version__}, Dr.Jit {dr.__version__}, variant `{mi.variant()}`, "
         f"{dr.thread_count()} threads. Pixel-centre rays (one deterministic ray per pixel, `integrator.sample` "
         f"on an explicit batch; Monte Carlo methods average spp copies). Time = median of {args.repeats} "
         f"interleaved repeats after a first (compiling) call. Error = ‖img − ref‖₂ / ‖ref‖₂ over all pixels "
         f"and channels; reference = `raymarch` rule gauss, {args.ref_steps} nodes. "
         f"Runtime {runtime_s:.0f} s.", ""]
    L += ["## Time to reach a relative RMSE", "",
          "Interpolated in log-log on the measured (time, error) Pareto front; `≤` = already met by the "
          "cheapest measured point; MC methods are extrapolated from their measured convergence rate (fit of "
          "the last 3 points) where not reached, and say so. Ratio = method time / airlight (reduced) time.",
          ""]
    L += ["| scene | method | measured range (time → error) | t(1%) | ×airlight | t(0.1%) | ×airlight | first call |",
          "|---|---|---|---|---|---|---|---|"]
    for r in results:
        cv = curves(r)
        base = {thr: time_to(cv.get("airlight", []), thr, False)[0] for thr in THRESHOLDS}
        for m, pts in cv.items():
            cfg = [c for c in r["configs"] if c.method == m]
            ps = sorted(pts)
            rng = f"{fmt_t(ps[0][0])} → {ps[0][1]:.1e} … {fmt_t(ps[-1][0])} → {ps[-1][1]:.1e}"
            cells = []
            for thr in THRESHOLDS:
                t, how = time_to(pts, thr, extrapolate=m in ("volpath", "equiangular"))
                if t is None:
                    cells += ["not reached", "—"]
                    continue
                s = {"": fmt_t(t), "<=": "≤ " + fmt_t(t)}.get(how, f"{fmt_t(t)} ({how})")
                b = base[thr]
                cells += [s, f"{t / b:.3g}×" if b else "—"]
            first = max(c.first_s for c in cfg[:1]) if cfg else math.nan
            L.append(f"| {r['scene']} | {m} | {rng} | " + " | ".join(cells) + f" | {fmt_t(first)} |")
    L += ["", "Per-configuration errors (rel. RMSE):", ""]
    for r in results:
        L.append(f"* **{r['scene']}** ({r['res'][0]}×{r['res'][1]}; reference {fmt_t(r['ref_s'])}): " + "; ".join(
            f"{m}: " + ", ".join(f"{c.param}→{c.err:.1e}" for c in r["configs"] if c.method == m)
            for m in curves(r)))
        if any(not math.isnan(c.err_f64) for c in r["configs"]):
            L.append(f"  against float64 `reference.inscatter` ({r['check']['rays']} pixel-centre rays): " + "; ".join(
                f"{m}: " + ", ".join(f"{c.param}→{c.err_f64:.1e}" for c in r["configs"]
                                     if c.method == m and not math.isnan(c.err_f64))
                for m in curves(r) if any(c.method == m and not math.isnan(c.err_f64) for c in r["configs"])))
    checks = [r for r in results if r.get("check")]
    if checks:
        L += ["", "## Reference check against float64 `reference.inscatter`", "",
              "| scene | rays | image | rel. RMSE vs float64 | max rel. error |", "|---|---|---|---|---|"]
        for r in checks:
            ch = r["check"]
            for k, v in ch.items():
                if isinstance(v, dict):
                    L.append(f"| {r['scene']} | {ch['rays']} | {k} | {v['rel_rmse']:.2e} | {v['max_rel']:.2e} |")
            L.append(f"| {r['scene']} | | (quadrature cost {ch['ms_per_ray']:.2f} ms/ray, all channels) | | |")
    if targets:
        L += ["", f"## Frame-time targets ({args.target_res}×{args.target_res}, 1 spp, `mi.render`, "
                  f"kernels cached, median of {args.target_rounds} interleaved rounds)", "",
              "| what | target | measured | met | notes |", "|---|---|---|---|---|"]
        for t in targets:
            L.append(f"| {t['what']} | {t['target']} | {t['measured']} | {'yes' if t['met'] else 'no'} | {t['note']} |")
    return "\n".join(L) + "\n"


# ---------------------------------------------------------------------------------------------
# command line
# ---------------------------------------------------------------------------------------------
def _int_list(s: str) -> list[int]:
    return [int(x) for x in s.replace(" ", "").split(",") if x]


def _res(s: str):
    s = s.lower().strip()
    if "x" in s:
        w, h = s.split("x")
        return int(w), int(h)
    return int(s), None


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Register ``airlight bench`` on the CLI's subparsers."""
    p = subparsers.add_parser("bench", help="speed vs error of airlight and the baselines, frame-time targets",
                              description=__doc__.split("\n\n")[0],
                              formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    options.add_variant_option(p)
    p.add_argument("--scenes", default=",".join(DEFAULT_SCENES),
                   help=f"comma-separated scene names (scenes/NAME.xml) or paths (default: {','.join(DEFAULT_SCENES)})")
    p.add_argument("--res", type=_res, default=None, metavar="W|WxH",
                   help="speed-vs-error resolution: a width (scene aspect kept) or WxH (default 128; --quick 64)")
    p.add_argument("--quick", action="store_true",
                   help="smaller run: 64 px wide, degrees 2,6,16, ≤ 256 spp / steps, 2 repeats, 256² targets")
    p.add_argument("--degrees", type=_int_list, default=None, help="airlight degrees (default 2,4,6,8,12,16)")
    p.add_argument("--max-spp", type=int, default=None, help="largest MC spp (powers of 4 from 1; default 4096)")
    p.add_argument("--max-steps", type=int, default=None, help="largest raymarch steps (from 4: powers of 4 for midpoint, of 2 for gauss; default 1024)")
    p.add_argument("--mc-budget", type=float, default=None, metavar="S",
                   help="seconds per MC method per scene: stop raising spp beyond it (default 20)")
    p.add_argument("--ref-steps", type=int, default=2048,
                   help="reference raymarch-gauss nodes (default 2048)")
    p.add_argument("--check-rays", type=int, default=100,
                   help="pixel-centre rays checked against reference.inscatter (default 100; 0 = none)")
    p.add_argument("--repeats", type=int, default=None, help="timed repeats per configuration (default 3)")
    p.add_argument("--max-repeat-s", type=float, default=2.0,
                   help="configurations slower than this get a single timed repeat (default 2)")
    p.add_argument("--no-targets", dest="targets", action="store_false", help="skip the frame-time targets")
    p.add_argument("--target-res", type=int, default=None, help="frame-time target resolution (default 512)")
    p.add_argument("--target-rounds", type=int, default=None, help="interleaved rounds for frame times (default 7)")
    p.add_argument("--no-frozen", dest="frozen", action="store_false",
                   help="skip the frozen-frame rows of the targets (FrozenFrames, a process per scene)")
    p.add_argument("--target-scenes", default=None,
                   help="restrict the frame-time targets to these scenes (comma-separated)")
    p.add_argument("--light-cutoff", type=float, default=None,
                   help="airlight light_cutoff for street (default: chosen automatically, stated in bench.md)")
    p.add_argument("--cutoff-tol", type=float, default=1e-3,
                   help="automatic light_cutoff: largest candidate within this rel. RMSE of no culling (1e-3)")
    p.add_argument("--scaling", action="store_true", help="also measure frame time vs resolution, lights, degree")
    p.add_argument("--scaling-res", type=_int_list, default=[128, 256, 512, 1024])
    p.add_argument("--scaling-lights", type=_int_list, default=[1, 2, 4, 8, 16, 32, 64])
    p.add_argument("--scaling-degrees", type=_int_list, default=[0, 2, 4, 6, 8, 12, 16, 24, 32])
    options.add_seed_option(p, help="sampler seed")
    p.add_argument("--out", default="out/bench", metavar="DIR", help="output directory (default out/bench)")
    p.set_defaults(func=run_bench)
    return p


def _finish_args(a) -> None:
    q = a.quick
    width, height = a.res if a.res else ((64 if q else 128), None)
    a.width, a.height = width, height
    a.degrees = a.degrees or ([2, 6, 16] if q else list(DEFAULT_DEGREES))
    a.max_spp = a.max_spp or (256 if q else 4096)
    a.max_steps = a.max_steps or (256 if q else 1024)
    a.mc_budget = a.mc_budget if a.mc_budget is not None else (3.0 if q else 20.0)
    a.repeats = a.repeats or (2 if q else 3)
    a.target_res = a.target_res or (256 if q else 512)
    a.target_rounds = a.target_rounds or (3 if q else 7)
    a.scene_list = [s for s in a.scenes.split(",") if s]
    a.target_scenes = [s for s in a.target_scenes.split(",") if s] if a.target_scenes else None


def run_bench(args) -> int:
    """``airlight bench`` with the parsed options ``args``."""
    options.setup_variant(args)
    _finish_args(args)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    results = []
    for s in args.scene_list:
        res = scene_res(s, args.width, args.height)
        r = bench_scene(s, res, args)
        r["ref_steps"] = args.ref_steps
        results.append(r)
        write_csv(out / "bench.csv", results)
    by_name = {r["scene"]: r for r in results}
    targets = run_targets(args, by_name) if args.targets else []
    if args.scaling:
        run_scaling(args, out)
    plot(out / "bench.png", results)
    runtime = time.perf_counter() - t0
    md = markdown(results, targets, args, runtime)
    (out / "bench.md").write_text(md, encoding="utf-8")
    print(md)
    if not results:
        write_csv(out / "bench.csv", results)
    files = ["bench.csv", "bench.png", "bench.md"] + (["scaling.csv", "scaling.png"] if args.scaling else [])
    print(f"bench: {runtime:.0f} s; outputs: " + ", ".join(str(out / f) for f in files if (out / f).exists()))
    return 0
