#!/usr/bin/env python3
"""Fuzz the analytic core (float32) with random rays: finiteness and non-negativity on every ray,
agreement with the float64 reference (:mod:`mitsuba_airlight.reference`) on a random subsample.

    python scripts/fuzz.py [--rays 1000000] [--batch 131072] [--ref-per-batch 64] [--seed 0]

The rays are :func:`mitsuba_airlight.reference.rays.mixed_rays`, the classes the property tests
(``tests/test_properties.py``) draw too: camera near the origin or up to 1e5 away; light anywhere (in
front, behind the camera, on the ray line, 1e-8..1 of its distance off it, at the camera, up to 1e5
away); segments of length 0 … inf; σ_t 0 … 1e3, albedo 0 … 1. Case classes (one kernel each):
``isotropic``, ``hg`` (g from a fixed list, per batch), ``spot`` (cone and g from fixed lists).
Exclusions from the reference comparison and the bounds are the property tests'
(:func:`~mitsuba_airlight.reference.rays.excluded`: reference not a normal float32, light within 1e-6 ×
distance of the segment; :func:`~mitsuba_airlight.reference.rays.hg_bound`). Prints a summary per
class: rays, NaN/Inf, negative, zero-length not exactly 0, compared, max relative error, over the
documented bound.
"""
from __future__ import annotations

import argparse
import math
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from mitsuba_airlight.core import dual  # noqa: E402
from mitsuba_airlight.reference.rays import case_reference, excluded, hg_bound, mixed_rays  # noqa: E402

G_LIST = [0.3, -0.6, 0.9, -0.9, 0.99, -0.99]
SPOT_LIST = [((20.0, 12.0), 0.0), ((9.0, 6.0), 0.6), ((45.0, 45.0), 0.0), ((80.0, 30.0), -0.5)]


def case_of(cols, i):
    c = {k: (cols[k][i] if np.ndim(cols[k]) == 1 else cols[k][i]) for k in cols}
    for k in ("t_a", "t_b", "sigma_t", "sigma_s", "I"):
        c[k] = float(c[k])
    return c


class Stats:
    def __init__(self, bound):
        self.bound = bound
        self.rays = self.nonfinite = self.negative = self.zero_bad = self.compared = self.over = 0
        self.max_err = 0.0
        self.worst = None
        self.examples = {}   # first NaN/Inf, negative and zero-length example

    def line(self, name):
        b = "-" if self.bound is None else f"{self.bound:g}"
        return (f"{name:<26} rays {self.rays:>9}  NaN/Inf {self.nonfinite:>6}  negative {self.negative:>3}  "
                f"zero-length!=0 {self.zero_bad:>5}  compared {self.compared:>5}  max rel err {self.max_err:9.3g}  "
                f"over bound ({b}) {self.over:>4}")


def run(args):
    rng = np.random.default_rng(args.seed)
    classes = {}
    t0 = time.perf_counter()
    done, k = 0, 0
    while done < args.rays:
        n = min(args.batch, args.rays - done)
        kind = k % 3
        if kind == 0:
            name, g, cone = "isotropic", 0.0, None
        elif kind == 1:
            g = G_LIST[(k // 3) % len(G_LIST)]
            name, cone = f"hg g={g:+.2f}", None
        else:
            cone, g = SPOT_LIST[(k // 3) % len(SPOT_LIST)]
            name = f"spot {cone[0]:g}/{cone[1]:g} g={g:+.1f}"
        k += 1
        cols = mixed_rays(n, rng, spot=cone is not None)
        spot = None if cone is None else (cols["axis"], cone[0], cone[1])
        got = dual.evaluate_numpy(cols["o"], cols["d"], cols["t_a"], cols["t_b"], cols["p"], cols["sigma_t"],
                                  cols["sigma_s"], cols["I"], g=g, spot=spot)
        bound = hg_bound(g) if cone is None else max(1e-3, hg_bound(g))
        s = classes.setdefault(name, Stats(bound))
        s.rays += n
        s.nonfinite += int(np.sum(~np.isfinite(got)))
        s.negative += int(np.sum(got < 0))
        zl = cols["t_a"] == cols["t_b"]
        s.zero_bad += int(np.sum(zl & (got != 0)))
        for what, mask in (("NaN/Inf", ~np.isfinite(got)), ("negative", got < 0),
                           ("zero-length != 0", zl & (got != 0) & np.isfinite(got))):
            idx = np.flatnonzero(mask)
            if idx.size and what not in s.examples:
                s.examples[what] = (case_of(cols, idx[0]), float(got[idx[0]]), None)
        for i in rng.choice(n, size=min(args.ref_per_batch, n), replace=False):
            c = case_of(cols, i)
            ref = case_reference(c, g, cone)
            if excluded(c, ref) or not np.isfinite(got[i]):
                continue
            s.compared += 1
            err = abs(got[i] - ref) / ref if ref > 0 else (0.0 if got[i] <= 1e-30 else math.inf)
            if s.bound is not None and err > s.bound:
                s.over += 1
            if err > s.max_err:
                s.max_err, s.worst = err, (c, float(got[i]), ref)
        done += n
        if not args.quiet:
            print(f"  {done:>9}/{args.rays} rays, {time.perf_counter() - t0:6.1f} s", file=sys.stderr)
    wall = time.perf_counter() - t0
    print(f"fuzz: {done} rays in {len(classes)} classes, {wall:.1f} s (seed {args.seed}, reference on "
          f"{args.ref_per_batch} rays per batch of {args.batch})")
    tot = Stats(None)
    for name, s in classes.items():
        print(s.line(name))
        for a in ("rays", "nonfinite", "negative", "zero_bad", "compared", "over"):
            setattr(tot, a, getattr(tot, a) + getattr(s, a))
    print(f"{'total':<26} rays {tot.rays:>9}  NaN/Inf {tot.nonfinite:>6}  negative {tot.negative:>3}  "
          f"zero-length!=0 {tot.zero_bad:>5}  compared {tot.compared:>5}  over bound {tot.over:>4}")
    if args.verbose:
        for name, s in classes.items():
            for what, ex in [("worst", s.worst)] + sorted(s.examples.items()):
                if ex is None:
                    continue
                c, v, ref = ex
                print(f"{what} {name}: core {v!r} reference {ref!r}: "
                      + ", ".join(f"{k}={np.array2string(np.asarray(x), precision=9)}" for k, x in c.items()))
    return 0 if tot.nonfinite == 0 and tot.negative == 0 and tot.over == 0 else 1


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rays", type=int, default=1_000_000, help="rays in total (default 1e6)")
    ap.add_argument("--batch", type=int, default=1 << 17, help="rays per Dr.Jit call (default 131072)")
    ap.add_argument("--ref-per-batch", type=int, default=64, help="rays per batch checked against the reference")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("-v", "--verbose", action="store_true", help="print the worst ray of every class")
    ap.add_argument("-q", "--quiet", action="store_true")
    args = ap.parse_args(argv)
    from mitsuba_airlight.tools.render import ensure_variant
    ensure_variant("llvm_ad_rgb")
    return run(args)


if __name__ == "__main__":
    sys.exit(main())
