"""Volumetric shadows: airlight's error against an exact float64 truth, by visibility points N and spp
(sampled visibility, ``shadow_exact`` false) and for the closed form (the default for this sphere).

The scene (built here): fog, a point lamp (isotropic, or HG g = 0.6 with --g), a black sphere below it
casting a shadow shaft onto a black floor, the camera in the fog looking across the shaft. Only the
fog scatters light toward the camera (black surfaces), so each pixel-centre ray's truth is the
float64 quadrature ``mitsuba_airlight.reference.inscatter`` over the exactly known lit part of the ray:
[0, t_floor] minus the sphere's shadow interval (one interval: the shadow volume of a convex body
from a point light is convex), found here by dense float64 sampling of the exact segment-sphere test
and bisection (independent of ``model/shadows.py``). airlight renders the same pixel-centre rays,
``spp`` copies each with independent visibility jitter, averaged (``tools.bench.RayBatch``).

    .venv/bin/python scripts/shadow_table.py [--res 48] [--samples 2,4,8,16,32] [--spp 1,4,16,64] [--g 0]

Prints a Markdown table of the relative RMSE over the lit pixels (and the max relative error) per N and
spp, and the shadow width in theta against the spacing pi/N.
"""
from __future__ import annotations

import argparse
import math

import numpy as np

SPHERE_C, SPHERE_R = np.array([0.0, 1.2, 4.0]), 0.6
LAMP = np.array([0.3, 3.0, 4.2])
SIGMA_T, ALBEDO, INTENSITY = 0.15, 0.8, 10.0


def scene_dict(mi, res, g):
    phase = {"type": "hg", "g": g} if g else {"type": "isotropic"}
    black = {"type": "diffuse", "reflectance": 0.0}
    return {
        "type": "scene", "integrator": {"type": "airlight"},
        "fog": {"type": "homogeneous", "id": "fog", "sigma_t": SIGMA_T, "albedo": ALBEDO, "phase": phase},
        "sensor": {"type": "perspective", "fov": 50, "medium": {"type": "ref", "id": "fog"},
                   "to_world": mi.ScalarTransform4f().look_at([-3.0, 1.0, -1.0], [0.0, 0.8, 4.5], [0, 1, 0]),
                   "film": {"type": "hdrfilm", "width": res, "height": res, "rfilter": {"type": "box"}}},
        "lamp": {"type": "point", "position": LAMP.tolist(), "intensity": {"type": "rgb", "value": INTENSITY}},
        "floor": {"type": "rectangle", "bsdf": black,
                  "to_world": mi.ScalarTransform4f().rotate([1, 0, 0], -90).scale(30)},
        "ball": {"type": "sphere", "center": SPHERE_C.tolist(), "radius": SPHERE_R, "bsdf": black},
    }


def shadowed(x, p):
    """float64: does the segment x -> p meet the sphere (x: (m, 3))?"""
    v = p - x
    s = np.clip(((SPHERE_C - x) * v).sum(1) / (v * v).sum(1), 0.0, 1.0)
    return np.linalg.norm(x + s[:, None] * v - SPHERE_C, axis=1) <= SPHERE_R


def lit_parts(o, d, t_b, m=8001, steps=60):
    """float64: the lit intervals of [0, t_b] (dense samples uniform in the angle at the lamp, so a
    shadow is resolved however far along the ray; each change bisected to rounding)."""
    t_h = np.dot(LAMP - o, d)
    h = np.linalg.norm(LAMP - o - t_h * d)
    th = np.linspace(math.atan2(-t_h, h), math.atan2(t_b - t_h, h) if np.isfinite(t_b) else 0.5 * math.pi, m)
    t = np.clip(t_h + h * np.tan(th[:-1]), 0.0, t_b)
    t = np.append(t, t_b)
    sh = shadowed(o + np.outer(np.minimum(t, 1e9), d), LAMP)
    edges = []
    for i in np.nonzero(sh[1:] != sh[:-1])[0]:
        lo, hi, s_lo = t[i], t[i + 1], sh[i]
        for _ in range(steps):
            mid = 0.5 * (lo + hi)
            if shadowed((o + mid * d)[None], LAMP)[0] == s_lo:
                lo = mid
            else:
                hi = mid
        edges.append(0.5 * (lo + hi))
    cuts = [0.0, *edges, t_b]
    lit = [] if sh[0] else [(cuts[0], cuts[1])]
    state = not sh[0]
    for k in range(1, len(cuts) - 1):
        state = not state
        if state:
            lit.append((cuts[k], cuts[k + 1]))
    return lit


def truth(batch, g):
    from mitsuba_airlight import reference
    o, d = batch.pixel_rays_np(np.arange(batch.W * batch.H))
    t_floor = np.where(d[:, 1] < 0, -o[:, 1] / np.where(d[:, 1] < 0, d[:, 1], -1.0), np.inf)
    phase = ("hg", g) if g else None
    out = np.zeros(len(o))
    widths = []
    for i in range(len(o)):
        t_b = t_floor[i]
        # the sphere itself ends a ray that hits it: find its entry
        oc = o[i] - SPHERE_C
        b = np.dot(oc, d[i])
        disc = b * b - (np.dot(oc, oc) - SPHERE_R ** 2)
        if disc > 0 and -b - math.sqrt(disc) > 0:
            t_b = min(t_b, -b - math.sqrt(disc))
        parts = lit_parts(o[i], d[i], t_b)
        total = 0.0
        for a, b_ in parts:
            total += reference.inscatter(o[i], d[i], a, b_, LAMP, INTENSITY, SIGMA_T,
                                         SIGMA_T * ALBEDO, phase=phase)
        out[i] = total
        t_h = np.dot(LAMP - o[i], d[i])
        h = np.linalg.norm(LAMP - o[i] - t_h * d[i])
        th = lambda t: math.atan2(t - t_h, h)  # noqa: E731
        th_b = th(t_b) if np.isfinite(t_b) else 0.5 * math.pi
        lit_w = sum((th(b_) if np.isfinite(b_) else 0.5 * math.pi) - th(a) for a, b_ in parts)
        widths.append((th_b - th(0.0)) - lit_w)
    return out.reshape(batch.H, batch.W), np.array(widths)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--res", type=int, default=48)
    ap.add_argument("--samples", default="2,4,8,16,32")
    ap.add_argument("--spp", default="1,4,16,64")
    ap.add_argument("--g", type=float, default=0.0)
    args = ap.parse_args(argv)
    import mitsuba as mi
    mi.set_variant("llvm_ad_rgb")
    import mitsuba_airlight  # noqa: F401
    from mitsuba_airlight.tools.bench import RayBatch

    scene = mi.load_dict(scene_dict(mi, args.res, args.g))
    batch = RayBatch(scene)
    ref, widths = truth(batch, args.g)
    lit = ref > 1e-6 * ref.max()
    shadow = widths[widths > 1e-6]
    print(f"scene: {args.res}x{args.res} pixel-centre rays, sigma_t {SIGMA_T}, "
          f"{'HG g = ' + str(args.g) if args.g else 'isotropic'}; rays crossing the shadow: {len(shadow)}, "
          f"its width in theta: median {np.median(shadow):.3f} rad, min {shadow.min():.3f} rad\n")
    samples = [int(x) for x in args.samples.split(",")]
    spps = [int(x) for x in args.spp.split(",")]
    print("| N (spacing pi/N) | " + " | ".join(f"{s} spp" for s in spps) + " |")
    print("|---|" + "---|" * len(spps))
    rows = [(f"{n} ({math.pi / n:.2f} rad)", {"shadow_exact": False, "shadow_samples": n}) for n in samples]
    rows.append(("closed form (shadow_exact, default)", {}))
    for label, props in rows:
        integ = mi.load_dict({"type": "airlight", **props})
        cells = []
        for s in spps:
            img = batch.render(integ, spp=s, seed=1)[..., 0]
            rel = (img - ref)[lit] / ref[lit]
            cells.append(f"{math.sqrt(np.mean(rel ** 2)):.1e} (max {np.abs(rel).max():.0e})")
        print(f"| {label} | " + " | ".join(cells) + " |")
    off = mi.load_dict({"type": "airlight", "shadows": False})
    img = batch.render(off, spp=1)[..., 0]
    rel = (img - ref)[lit] / ref[lit]
    print(f"\nwithout shadows (shadows=false): relative RMSE {math.sqrt(np.mean(rel ** 2)):.1e}, "
          f"max {np.abs(rel).max():.1e}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
