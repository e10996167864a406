#!/usr/bin/env python3
"""Where an ``airlight`` frame's time goes, by disabling stages of the kernel one at a time.

    python scripts/kernel_profile.py [SCENE] [--res 512] [--rounds 5]

Renders SCENE (default scenes/hg_halo.xml) at 1 spp with ``mi.render``, evaluated and synchronized
(Dr.Jit launches LLVM kernels asynchronously), median of ``--rounds`` after a compiling call, and
prints for each variant its frame time and the difference to the full kernel:

* ``floor``: the ``floor`` integrator (camera rays and one intersection);
* ``full``: the kernel as shipped; ``degree 0``: one node per residual piece;
* ``no fallback``: without the short/aligned test and Gauss rule (``dual._fallback`` returns the closed
  form);
* ``no residuals``: the residual fits removed (``dual._residual_v``, ``_residual_w`` return 0);
* ``no E1``: the endpoint terms (3 complex and 2 real E1 per channel) replaced by zeros;
* ``no surface``: without the direct lighting of surfaces.

The variants compute wrong images: they only measure what each stage costs. Also prints, for the full
kernel, the share of the frame that is kernel execution (Dr.Jit's kernel history) against the Python
tracing of the frame, which Dr.Jit repeats at every ``mi.render`` even when the kernel is cached.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("scene", nargs="?", default="scenes/hg_halo.xml")
    ap.add_argument("--res", type=int, default=512)
    ap.add_argument("--rounds", type=int, default=5)
    a = ap.parse_args(argv)

    import drjit as dr
    import mitsuba as mi
    from mitsuba_airlight.tools.render import ensure_variant
    ensure_variant("llvm_ad_rgb")
    from mitsuba_airlight.core import dual
    from mitsuba_airlight.integrators import common

    scene = mi.load_file(a.scene, res_x=a.res, res_y=a.res, spp=1)

    def frame(integ):
        img = mi.render(scene, integrator=integ, spp=1)
        dr.eval(img)
        dr.sync_thread()

    def timed(props):
        integ = mi.load_dict(props)
        frame(integ)
        ts = []
        for _ in range(a.rounds):
            t = time.perf_counter()
            frame(integ)
            ts.append(time.perf_counter() - t)
        return float(np.median(ts))

    zeros = lambda geo, nc: [0.0 * geo.h for _ in range(nc)]  # noqa: E731
    variants = [
        ("floor", {"type": "floor"}, None),
        ("full", {"type": "airlight"}, None),
        ("degree 0", {"type": "airlight", "degree": 0}, None),
        ("no fallback", {"type": "airlight"}, [(dual, "_fallback", lambda closed, *r: tuple(closed))]),
        ("no residuals", {"type": "airlight"},
         [(dual, "_residual_v", lambda geo, st, H, f, K, lo, hi, bps, line, nc, ih=1.0: zeros(geo, nc)),
          (dual, "_residual_w", lambda geo, st, H, f, K, lo, hi, bps, line, R_b, T_b, s_b, nc, ih=1.0:
           zeros(geo, nc))]),
        ("no E1", {"type": "airlight"},
         [(dual, "_endpoint_terms", lambda geo, hv, st, ih, reduced: dual._Ends(*([0.0 * geo.h] * 6)))]),
        ("no surface", {"type": "airlight"}, [(common, "surface_direct", lambda *r, **k: mi.Spectrum(0.0))]),
    ]
    out = {}
    for name, props, patches in variants:
        saved = [(m, k, getattr(m, k)) for m, k, _ in patches or []]
        try:
            for m, k, f in patches or []:
                setattr(m, k, f)
            out[name] = timed(props)
        finally:
            for m, k, f in saved:
                setattr(m, k, f)
    full = out["full"]
    print(f"{Path(a.scene).stem} {a.res}x{a.res}, 1 spp, median of {a.rounds}")
    for name, t in out.items():
        extra = "" if name in ("floor", "full") else f"   stage cost {1e3 * (full - t):+.1f} ms"
        print(f"  {name:14s} {1e3 * t:8.1f} ms  {t / out['floor']:5.2f}x floor{extra}")
    integ = mi.load_dict({"type": "airlight"})
    frame(integ)
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    dr.kernel_history()
    t = time.perf_counter()
    frame(integ)
    wall = time.perf_counter() - t
    hist = [k for k in dr.kernel_history() if k.get("type") == dr.KernelType.JIT]
    dr.set_flag(dr.JitFlag.KernelHistory, False)
    exe = sum(k["execution_time"] for k in hist) / 1e3
    print(f"  full frame: {1e3 * wall:.1f} ms wall, {1e3 * exe:.1f} ms in {len(hist)} kernels, "
          f"{1e3 * (wall - exe):.1f} ms tracing and launching")
    return 0


if __name__ == "__main__":
    sys.exit(main())
