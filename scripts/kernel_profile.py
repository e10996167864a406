#!/usr/bin/env python3
"""Where an ``airlight`` frame's time goes, by disabling stages of the kernel one at a time.

    python scripts/kernel_profile.py [SCENE] [--res 512] [--rounds 5] [--only VARIANT,...] [--traced]

Renders SCENE (default scenes/hg_halo.xml) at 1 spp with ``mi.render``, evaluated and synchronized
(Dr.Jit launches LLVM kernels asynchronously), every variant once per round, ``--rounds`` interleaved
rounds after a compiling one (the machine is shared: interleaving keeps the comparison fair), and
prints for each variant the median frame time, its kernel execution time (Dr.Jit's kernel history) and
the difference to the full kernel:

* ``floor``: the ``floor`` integrator (camera rays and one intersection);
* ``full``: the kernel as shipped; ``degree 0``: one node per residual piece;
* ``no fallback``: without the short/aligned test and Gauss rule (``dual._fallback`` returns the closed
  form);
* ``no residuals``: the residual fits removed (``dual._residual_v``, ``_residual_w`` return 0);
* ``no Bessel weights``: the product rule's weights W_j(x) replaced by the plain Gauss weights (no
  Bessel moments: what the weights cost);
* ``Bessel by fractions``: the same image to float32 rounding, the ratio region of the weights' Bessel
  moments by the continued fraction (:func:`angular._ratio_fraction`, a division per step) instead of
  the division-free recurrence (:func:`angular._miller_unnormalized`);
* ``no E1``: the endpoint terms (3 complex and 2 real E1 per channel) replaced by zeros;
* ``no surface``: without the direct lighting of surfaces;
* ``select, no if``: the same image, every lane evaluating the cancellation test, the rule and a
  bounded segment's end terms and selecting (``dual._branches`` false: what derivative passes do);
* ``left half traced``: the same image, E1 tracing its left-half-plane regions as well;
* ``pieces not skipped``: the same image, every lane evaluating every residual piece, empty ones included
  (unrolled, ``dual._maybe_empty`` without its symbolic ``if``);
* ``pieces unrolled``: the same image, the residual pieces traced one by one, each under its ``if``
  (``dual.LOOP_PIECES`` false), not in one symbolic loop;
* ``rule not skipped``: the same image, every bounded segment evaluating the fallback's Gauss rule
  (not only SIMD packets with a lane where the closed form cancels);
* ``rule pieces unrolled``: the same image to float32 rounding, the fallback rule's pieces (a spot's
  3, between its beam edges) traced one by one, every lane evaluating each, instead of one symbolic
  loop that skips empty pieces;
* ``ladder from the peak``: an HG peak's residual breakpoints at fixed multiples of the lobe width
  (``k eps``, graded from the peak rather than from the segment's end, as before issue 15's last
  session); a slightly different image (the same fit error bound, README degree table);
* ``weights by Taylor``: the same image to float32 rounding, the series region's weights by their Taylor
  series truncated at 10 terms (:func:`angular.taylor_set`) instead of the degree-6 Chebyshev
  interpolants (:func:`angular.series_coefficients`);
* ``closest point by e1_scaled``: the same image to float32 rounding, S(H(1+i)) at the closest point
  by ``special.e1_scaled`` instead of ``special.e1_scaled_diagonal`` (region [A1]);
* ``weights by moments``: the same image to float32 rounding, the product weights by the Bessel moments
  at every x, not by their series where x <= ``angular.SERIES_X``;
* ``far Bessel piece``: a slightly different image (more accurate, the README's degree table), every
  far half with its Bessel piece in v, also where the w rule takes a narrow forward lobe's far half whole
  (``dual.W_ONLY``);
* ``far E1 again``: the same image to float32 rounding, the far w piece's exact end term evaluating a
  real E1 and an exponential at its low end where that is w_f, whose values J_e already has
  (``dual._low_end``);
* ``float gathers``: the same image, the light loops reading each light's parameters (and its
  occluders' setup) with a gather per float32 value instead of packet gathers (``lanes.PACKED``);
* ``ends traced``: the same image, a scene without shapes tracing its segments' end t as a value
  (``common.FOLD_UNBOUNDED`` false) instead of the literal inf the trace folds;
* ``no cone pre-test``: the same image, the light loop evaluating every spot's double-precision cone
  interval for every ray (``LightParams.may_reach`` always true);
* ``segments traced``: the same image to float32 rounding, the medium segments traced at every frame
  (``common.FREEZE_SEGMENTS`` off) instead of replayed from their ``dr.freeze`` recording.

The "no ..." variants compute wrong images: they only measure what each stage costs. Also prints, for
the full kernel, the share of the frame that is kernel execution against the host's (the Python
tracing and the launches). The medium segments are replayed from a recording (``common.FREEZE_SEGMENTS``,
each variant's own, made with its patches) as ``mi.render`` does under Dr.Jit's kernel history,
through which the kernels are timed (whole frames are not replayed under it: see
``scripts/frame_replay.py``); ``--traced`` traces them at every frame, so that the tracing shows, and
the traced frame is what a whole-frame recording holds.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def _ladder_from_peak(geo, hv, plan, g):
    """``dual._peak_breakpoints`` with the rungs at k eps (near) or 1/(k eps) (far), k in the plan's
    ladder, whatever the segment."""
    import drjit as dr
    from mitsuba_airlight.core import dual
    if not plan.ladder:
        return [], [], None, None
    F = type(geo.h)
    width = dual.hg_peak_width(F(dr.detach(g)) if dr.is_array_v(g) else F(float(g)))
    zero = 0.0 * geo.h
    if plan.forward:
        return [k * width + zero for k in plan.ladder], [], plan.ladder[-1] * width, None
    return [], [1.0 / (k * width) + zero for k in plan.ladder], None, 1.0 / (plan.ladder[-1] * width)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("scene", nargs="?", default="scenes/hg_halo.xml")
    ap.add_argument("--res", type=int, default=512)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--only", default="",
                    help="comma-separated variants to run (besides floor and full; default: all)")
    ap.add_argument("--traced", action="store_true",
                    help="trace every frame's medium segments (common.FREEZE_SEGMENTS off): the Python "
                         "tracing shows in the frame time, as before the segments were replayed")
    a = ap.parse_args(argv)

    import drjit as dr
    import mitsuba as mi
    from mitsuba_airlight.tools.render import ensure_variant
    ensure_variant("llvm_ad_rgb")
    from mitsuba_airlight.core import angular, dual, special
    from mitsuba_airlight.integrators import common
    from mitsuba_airlight.model import lanes, scene as scene_model

    scene = mi.load_file(a.scene, res_x=a.res, res_y=a.res, spp=1)
    # (each variant has an integrator of its own, so its recording is made with its patches applied)
    common.FREEZE_SEGMENTS = not a.traced

    def frame(integ):
        img = mi.render(scene, integrator=integ, spp=1)
        dr.eval(img)
        dr.sync_thread()

    zeros = lambda geo, nc: [0.0 * geo.h for _ in range(nc)]  # noqa: E731
    variants = [
        ("floor", {"type": "floor"}, None),
        ("full", {"type": "airlight"}, None),
        ("degree 0", {"type": "airlight", "degree": 0}, None),
        ("no fallback", {"type": "airlight"}, [(dual, "_fallback", lambda closed, *r, **k: tuple(closed))]),
        ("no residuals", {"type": "airlight"},
         [(dual, "_residual_v", lambda geo, st, H, f, K, lo, hi, bps, line, nc, *rest, **kw: zeros(geo, nc)),
          (dual, "_residual_w", lambda geo, st, H, f, K, lo, hi, bps, line, R_b, T_b, s_b, nc, *rest:
           zeros(geo, nc))]),
        ("no Bessel weights", {"type": "airlight"},
         [(angular, "product_weights", lambda x, K: [float(w) + 0.0 * x for w in angular.gauss_legendre(K + 1)[1]])]),
        # ... and the ratio region of the Bessel moments by the continued fraction (a division per step)
        ("Bessel by fractions", {"type": "airlight"}, [(angular, "MILLER_J_MAX_K", 0)]),
        ("no E1", {"type": "airlight"},
         [(dual, "_endpoint_terms", lambda geo, hv, st, ih, reduced: dual._Ends(*([0.0 * geo.h] * len(dual._Ends._fields))))]),
        ("no surface", {"type": "airlight"}, [(common, "surface_direct", lambda *r, **k: mi.Spectrum(0.0))]),
        # the same image, computed the way it was before the open-fog branches: every lane evaluates the
        # cancellation test, the rule and a bounded segment's end terms, and selects
        ("select, no if", {"type": "airlight"}, [(dual, "_branches", lambda *v: False)]),
        # ... and E1 traces its left half-plane regions (never reached by the dual formulation's arguments)
        ("left half traced", {"type": "airlight"},
         [(dual, "_S", lambda C, Hc, v: special.e1_scaled(C(Hc * v, Hc))),
          (dual, "_s1", lambda x: special.e1_scaled(dr.maximum(x, dual.H_VACUUM)))]),
        ("pieces not skipped", {"type": "airlight"},
         [(dual, "_maybe_empty", lambda piece, lo, hi, nc, skip: piece(lo, hi)), (dual, "LOOP_PIECES", False)]),
        ("pieces unrolled", {"type": "airlight"}, [(dual, "LOOP_PIECES", False)]),
        ("rule not skipped", {"type": "airlight"},
         [(dual, "_fallback", lambda *a, branch=False, _f=dual._fallback: _f(*a))]),
        ("rule pieces unrolled", {"type": "airlight"},
         [(dual, "_gauss_rule_v", lambda *a, loop=False, _f=dual._gauss_rule_v: _f(*a))]),
        ("ladder from the peak", {"type": "airlight"}, [(dual, "_peak_breakpoints", _ladder_from_peak)]),
        # ... and the series region's weights by their truncated Taylor series (10 terms) instead of
        # the degree-6 Chebyshev interpolants
        ("weights by Taylor", {"type": "airlight"},
         [(angular, "series_coefficients", angular.taylor_set)]),
        # ... and S(H(1+i)) at the closest point by the general complex E1 (region [A]'s arctangent
        # and complex Horner) instead of special.e1_scaled_diagonal's real polynomials
        ("closest point by e1_scaled", {"type": "airlight"},
         [(dual, "e1_scaled_diagonal",
           lambda H: special.e1_scaled(dual._types(type(H))[1](H, H), right_half=True))]),
        # ... and the product weights by the Bessel moments at every x (no series region)
        ("weights by moments", {"type": "airlight"},
         [(angular, "_plain_weights", lambda x, K: angular._weights(angular.scaled_sph_bessel_i(x, K), K))]),
        # ... and every far half with its Bessel piece in v, even where the w rule takes it whole
        ("far Bessel piece", {"type": "airlight"}, [(dual, "W_ONLY", -1.0)]),
        # ... and the far w piece's exact end term evaluating its own real E1 at w_f, not J_e's
        ("far E1 again", {"type": "airlight"},
         [(dual, "_low_end", lambda geo, st, Hc, lo, v_lo, start, skip:
           (dual._s1(Hc * v_lo), dual._T_v(geo, st, v_lo)))]),
        # ... and the light loops read each light's parameters with a gather per value, not packets
        ("float gathers", {"type": "airlight"}, [(lanes, "PACKED", False)]),
        # ... and a scene without shapes traces its segments' ends as values, not the literal inf
        ("ends traced", {"type": "airlight"}, [(common, "FOLD_UNBOUNDED", False)]),
        # ... and the light loop runs every spot's double-precision geometry for every ray
        ("no cone pre-test", {"type": "airlight"},
         [(scene_model.LightParams, "may_reach", lambda self, o, d, t_a, t_b: dr.full(mi.Bool, True, dr.width(o)))]),
        # ... and the medium segments traced at every frame, not replayed from their recording
        ("segments traced", {"type": "airlight"}, [(common, "FREEZE_SEGMENTS", False)]),
    ]
    if a.only:
        keep = {"floor", "full"} | {v.strip() for v in a.only.split(",")}
        unknown = keep - {name for name, _, _ in variants}
        if unknown:
            ap.error(f"--only: no variant {sorted(unknown)}")
        variants = [v for v in variants if v[0] in keep]
    integs = {name: mi.load_dict(props) for name, props, _ in variants}

    def timed(name, patches):
        """(wall, kernel execution) seconds of one frame of variant ``name``, its patches applied, and
        the operation count of its largest kernel (what the trace built: tracing costs ~1 us an
        operation)."""
        saved = [(m, k, getattr(m, k)) for m, k, _ in patches or []]
        try:
            for m, k, f in patches or []:
                setattr(m, k, f)
            dr.kernel_history()
            t = time.perf_counter()
            frame(integs[name])
            wall = time.perf_counter() - t
            hist = [k for k in dr.kernel_history() if k.get("type") == dr.KernelType.JIT]
            return wall, sum(k["execution_time"] for k in hist) / 1e3, max(k["operation_count"] for k in hist)
        finally:
            for m, k, f in saved:
                setattr(m, k, f)

    # interleaved rounds (the machine is shared): every variant once per round, after a compiling call
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    runs = {name: [] for name, _, _ in variants}
    for rnd in range(a.rounds + 1):
        # each round starts one variant later (no variant always runs right after another)
        shift = rnd % len(variants)
        for name, _, patches in variants[shift:] + variants[:shift]:
            t = timed(name, patches)
            if rnd:
                runs[name].append(t)
    dr.set_flag(dr.JitFlag.KernelHistory, False)
    out = {name: np.median(np.array(r), axis=0) for name, r in runs.items()}
    fastest = {name: np.min(np.array(r)[:, 1]) for name, r in runs.items()}
    full = out["full"][0]
    print(f"{Path(a.scene).stem} {a.res}x{a.res}, 1 spp, median of {a.rounds} interleaved rounds "
          f"(wall; kernel execution; the fastest round's kernel execution, which a shared machine's "
          f"load inflates least)")
    for name, (t, k, ops) in out.items():
        extra = "" if name in ("floor", "full") else f"   stage cost {1e3 * (full - t):+.1f} ms"
        print(f"  {name:20s} {1e3 * t:8.1f} ms  {t / out['floor'][0]:5.2f}x floor  kernels {1e3 * k:6.1f} ms"
              f" (fastest {1e3 * fastest[name]:6.1f} ms)  {int(ops):6d} ops{extra}")
    wall, exe, _ = out["full"]
    print(f"  full frame: {1e3 * wall:.1f} ms wall, {1e3 * exe:.1f} ms in kernels, "
          f"{1e3 * (wall - exe):.1f} ms on the host (tracing and launching; the medium segments "
          f"{'traced' if a.traced else 'replayed'})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
