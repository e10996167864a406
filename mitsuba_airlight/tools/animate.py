"""``airlight animate``: the lighthouse beam turning, as a long-run check of the integrator.

Renders ``N`` frames of a scene while every ``spot`` light of it turns about the vertical axis
through its own position, ``360°/N`` per frame (``mi.traverse`` + ``params.update()`` on
``NAME.to_world``; the new transform is computed on the host in float64 and made opaque, so it
is never baked into a kernel as a literal). Each frame is written atomically as
``DIR/frame_0000.png`` ... (one exposure for all frames, from frame 0, so the sequence does not
flicker), and a ``frames.json`` summary records per frame: the render time, how many JIT kernels
were launched and how many of them missed Dr.Jit's in-memory kernel cache (``dr.kernel_history()``
entries with ``cache_hit`` false: compiled, or at best reloaded from the on-disk cache), and the
process memory (RSS).

The property this checks (``tests/test_long_runs.py``): kernel compilation happens on the first
frame only (every later frame is a kernel-cache hit), and the memory stays flat.

Use: ``airlight animate SCENE --frames N [-o DIR] [--spp S] [--res WxH] [--force]``.
"""
from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mitsuba_airlight.tools import options
from mitsuba_airlight.tools.progress import bar as progress_bar, printer

#: the default rotation axis direction (scene "up" of the lighthouse scene: +y)
DEFAULT_AXIS = (0.0, 1.0, 0.0)


def rss_bytes() -> int:
    """Resident set size of this process now (bytes), from /proc (``resource`` max RSS elsewhere)."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):  # pragma: no cover - non-Linux
        import resource
        return int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss) * 1024


def rotation_about(axis, angle_deg: float, center) -> np.ndarray:
    """4x4 float64 matrix: rotation by ``angle_deg`` about the line through ``center`` along ``axis``."""
    a = np.asarray(axis, dtype=float)
    n = np.linalg.norm(a)
    if not n > 0:
        raise ValueError("rotation axis must be a nonzero vector")
    x, y, z = a / n
    th = math.radians(angle_deg)
    c, s, C = math.cos(th), math.sin(th), 1.0 - math.cos(th)
    R = np.array([[c + x * x * C, x * y * C - z * s, x * z * C + y * s],
                  [y * x * C + z * s, c + y * y * C, y * z * C - x * s],
                  [z * x * C - y * s, z * y * C + x * s, c + z * z * C]])
    M = np.eye(4)
    M[:3, :3] = R
    ctr = np.asarray(center, dtype=float)
    M[:3, 3] = ctr - R @ ctr
    return M


def _matrix_np(T) -> np.ndarray:
    """A Mitsuba (JIT) Transform4f -> 4x4 float64 numpy."""
    m = np.array(T.matrix, dtype=float)
    return m.reshape(4, 4) if m.size == 16 else m[..., 0].reshape(4, 4)


@dataclass
class FrameStats:
    frame: int
    angle_deg: float
    time_s: float
    kernels: int            #: JIT kernels launched while rendering the frame
    compiled: int           #: of them, not found in the in-memory kernel cache (compiled or loaded from disk)
    rss_mb: float           #: process RSS after the frame (MiB)
    png: str = ""

    def as_dict(self) -> dict:
        return dict(self.__dict__)


@dataclass
class AnimationResult:
    frames: list = field(default_factory=list)
    spots: list = field(default_factory=list)
    out_dir: str = ""
    resolution: tuple = ()
    spp: int = 0

    def summary(self) -> dict:
        f = self.frames
        later = f[1:]
        rss = [x.rss_mb for x in f]
        return {
            "frames": len(f), "spots": self.spots, "out_dir": self.out_dir,
            "resolution": list(self.resolution), "spp": self.spp,
            "first_frame_s": f[0].time_s if f else None,
            "later_frame_median_s": float(np.median([x.time_s for x in later])) if later else None,
            "kernels_compiled_first_frame": f[0].compiled if f else None,
            "kernels_compiled_later_frames": int(sum(x.compiled for x in later)),
            "rss_mb_after_first": rss[0] if rss else None,
            "rss_mb_last": rss[-1] if rss else None,
            "rss_growth_mb_after_frame_3": (rss[-1] - rss[min(2, len(rss) - 1)]) if rss else None,
            "per_frame": [x.as_dict() for x in f],
        }


def spot_names(scene, params) -> list:
    """Keys (``NAME``) of the scene's spot lights in ``mi.traverse`` (``NAME.to_world`` exists)."""
    names = []
    for e in scene.emitters():
        if e.class_name() == "SpotLight":
            key = e.id()
            if f"{key}.to_world" not in params:
                # an unnamed emitter: find its key by the object
                cands = [k[:-len(".to_world")] for k in params.keys() if k.endswith(".to_world")]
                key = next((c for c in cands if c.split(".")[-1] == e.id()), None)
            if key is not None:
                names.append(key)
    return names


def _jit_kernels(history) -> tuple[int, int]:
    import drjit as dr
    ks = [k for k in history if k.get("type") == dr.KernelType.JIT]
    return len(ks), sum(1 for k in ks if not k.get("cache_hit"))


def frame_paths(out_dir, frames: int) -> list:
    return [Path(out_dir) / f"frame_{i:04d}.png" for i in range(frames)]


def animate(scene_path, frames: int, out_dir=None, spp=None, res=None, force: bool = False,
            integrator=None, seed: int = 0, exposure=None, axis=DEFAULT_AXIS, params=None,
            write: bool = True, log=print, progress: bool = True) -> AnimationResult:
    """Render ``frames`` frames of ``scene_path`` with its spot lights turning (see the module
    docstring). Returns an :class:`AnimationResult` (per-frame time, kernels compiled, RSS).
    ``progress``: a bar over the frames (on a terminal only; ``log`` lines are printed above it)."""
    import drjit as dr
    import mitsuba as mi
    from mitsuba_airlight.tools import io
    from mitsuba_airlight.tools.render import SceneError, load_scene_info, _check_outputs, render_image

    try:
        frames = int(frames)
    except (TypeError, ValueError):
        raise SceneError(f"impossible frame count '{frames}': must be a positive integer") from None
    if frames < 1:
        raise SceneError(f"impossible frame count {frames}: must be a positive integer")
    out_dir = Path(out_dir) if out_dir is not None else Path("out") / f"{Path(scene_path).stem}_frames"
    if out_dir.exists() and not out_dir.is_dir():
        raise SceneError(f"output '{out_dir}' exists and is not a directory")
    pngs = frame_paths(out_dir, frames)
    summary_path = out_dir / "frames.json"
    if write:
        _check_outputs(pngs + [summary_path], force, True)
    scene, info = load_scene_info(scene_path, integrator=integrator, spp=spp, res=res, params=params)
    spp = info.spp
    tp = mi.traverse(scene)
    spots = spot_names(scene, tp)
    if not spots:
        raise SceneError(f"scene '{scene_path}' has no spot light to turn (animate rotates spot lights)")
    base = {k: _matrix_np(tp[f"{k}.to_world"]) for k in spots}
    if write:
        out_dir.mkdir(parents=True, exist_ok=True)

    result = AnimationResult(spots=spots, out_dir=str(out_dir), resolution=info.resolution, spp=spp)
    flag = dr.JitFlag.KernelHistory
    had_flag = dr.flag(flag)
    dr.set_flag(flag, True)
    bar = progress_bar(frames, "animate", progress, unit="frame")
    log = printer(log)
    try:
        dr.kernel_history()  # drop what came before
        for i in range(frames):
            angle = 360.0 * i / frames
            t0 = time.perf_counter()
            # every frame, the first included (rotation 0: the pose as loaded), takes the same path:
            # building a Transform4f evaluates its inverse in a kernel of its own, which frame 1
            # would otherwise compile
            for k in spots:
                M = rotation_about(axis, angle, base[k][:3, 3]) @ base[k]
                T = mi.Transform4f(mi.Matrix4f(M.astype(np.float32)))
                dr.make_opaque(T)      # never a literal in the kernel
                tp[f"{k}.to_world"] = T
            tp.update()
            img = render_image(scene, spp, seed)
            dt = time.perf_counter() - t0
            n_k, n_c = _jit_kernels(dr.kernel_history())
            png = ""
            if write:
                if exposure is None:
                    exposure = io.auto_exposure(img) if np.any(img > 0) else 1.0
                io.write_png(pngs[i], img, exposure=exposure, force=force, create_dirs=True)
                png = str(pngs[i])
            st = FrameStats(frame=i, angle_deg=angle, time_s=dt, kernels=n_k, compiled=n_c,
                            rss_mb=rss_bytes() / 2 ** 20, png=png)
            result.frames.append(st)
            if log:
                log(f"frame {i + 1}/{frames}: {angle:7.2f} deg  {dt * 1e3:8.1f} ms  kernels {n_k:3d} "
                    f"(compiled {n_c})  RSS {st.rss_mb:7.1f} MiB")
            bar.update(1)
    finally:
        bar.close()
        dr.kernel_history()
        dr.set_flag(flag, had_flag)
    s = result.summary()
    if write:
        io.write_json(summary_path, s, force=force, create_dirs=True)
    if log:
        later = s["later_frame_median_s"]
        log(f"{frames} frames ({info.resolution[0]}x{info.resolution[1]}, {spp} spp) in {out_dir}: first "
            f"{s['first_frame_s']:.2f} s, later median "
            + (f"{later * 1e3:.1f} ms" if later is not None else "-")
            + f"; kernels compiled after the first frame: {s['kernels_compiled_later_frames']}; RSS "
            f"{s['rss_mb_after_first']:.1f} -> {s['rss_mb_last']:.1f} MiB")
    return result


# ---------------------------------------------------------------------------------------------
# command line
# ---------------------------------------------------------------------------------------------
def _axis(s: str):
    try:
        v = tuple(float(x) for x in s.replace(",", " ").split())
    except ValueError:
        v = ()
    if len(v) != 3 or not all(math.isfinite(x) for x in v) or not any(v):
        raise options.CliError(f"impossible rotation axis '{s}': expected three numbers X,Y,Z, not all zero")
    return v


def cmd_animate(args) -> int:
    if args.frames < 1:
        raise options.CliError(f"impossible frame count --frames {args.frames}: must be positive")
    options.setup_variant(args)
    log = (lambda *a, **k: None) if args.quiet else print
    animate(args.scene, args.frames, out_dir=args.output, spp=args.spp, res=args.res, force=args.force,
            integrator=options.integrator_from(args), seed=args.seed, exposure=options.exposure_from(args),
            axis=_axis(args.axis), params=options.scene_params(args), log=log, progress=not args.quiet)
    return 0


def add_parser(subparsers):
    """Register the ``animate`` subcommand on ``subparsers`` (``argparse`` sub-parsers action)."""
    s = subparsers.add_parser(
        "animate", help="render N frames of the scene's spot lights turning (lighthouse beam)",
        description="Render N frames of SCENE while every spot light turns about the vertical axis "
                    "through its position by 360/N degrees per frame; write DIR/frame_NNNN.png and "
                    "DIR/frames.json (per-frame time, kernels compiled, memory).")
    options.add_scene_options(s, seed_help="sampler seed, the same for every frame (default 0)")
    s.add_argument("--frames", type=int, required=True, metavar="N", help="number of frames")
    options.add_film_options(s)
    s.add_argument("--axis", default="0,1,0", metavar="X,Y,Z", help="rotation axis direction (default 0,1,0)")
    options.add_exposure_option(s, help="PNG exposure in stops (default: automatic from frame 0, then fixed)")
    options.add_output_options(s, "DIR", "output directory (default out/SCENE_frames; created if missing)",
                               quiet_help="no per-frame lines")
    s.set_defaults(func=cmd_animate)
    return s
