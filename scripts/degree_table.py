"""Error of the analytic core against the float64 reference, by fit degree K and HG asymmetry g.

For each g, a fixed set of random rays (seeded: :func:`mitsuba_airlight.reference.rays.near_light_rays`)
through an HG medium, passing both close to the light and far from it, finite and infinite, camera
before and behind the light; max and median relative error of the float32 kernel (and the float64 run
of the same code, which isolates the formula error).
Prints a markdown table (the README embeds it) and optionally writes CSV.

    .venv/bin/python scripts/degree_table.py [--rays 200] [--csv out/degree_table.csv]
"""
from __future__ import annotations

import argparse
import csv
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from mitsuba_airlight.core import dual  # noqa: E402
from mitsuba_airlight import reference  # noqa: E402
from mitsuba_airlight.reference.rays import f32, near_light_rays  # noqa: E402


def table(n_rays=200, degrees=range(0, 17), gs=(0.3, 0.6, 0.9, 0.99), seed=1):
    rows = []
    for g in gs:
        o, d, p, tb, st = near_light_rays(n_rays, seed)
        ref = np.array([reference.inscatter(o[i], d[i], 0.0, tb[i], p, 1.0, st[i], 0.8 * f32(st[i]),
                                            phase=g) for i in range(n_rays)])
        for K in degrees:
            out = {}
            for double in (False, True):
                got = dual.evaluate_numpy(o, d, 0.0, tb, p, st, 0.8 * st, 1.0, g=g, degree=K,
                                          double=double)
                err = np.abs(got - ref) / ref
                out["f64" if double else "f32"] = (float(err.max()), float(np.median(err)))
            rows.append(dict(g=g, K=K, max32=out["f32"][0], med32=out["f32"][1],
                             max64=out["f64"][0], med64=out["f64"][1]))
    return rows


def markdown(rows, gs):
    Ks = sorted({r["K"] for r in rows})
    lines = ["| K | " + " | ".join(f"g = {g}" for g in gs) + " |",
             "|---|" + "---|" * len(gs)]
    for K in Ks:
        cells = []
        for g in gs:
            r = next(r for r in rows if r["K"] == K and r["g"] == g)
            cells.append(f"{r['max32']:.1e} ({r['max64']:.0e})")
        lines.append(f"| {K} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rays", type=int, default=200)
    ap.add_argument("--max-degree", type=int, default=16)
    ap.add_argument("--csv", default=None)
    a = ap.parse_args(argv)
    gs = (0.3, 0.6, 0.9, 0.99)
    t0 = time.perf_counter()
    rows = table(a.rays, range(0, a.max_degree + 1), gs)
    print(f"max relative error, float32 kernel (float64 run of the same code in parentheses), "
          f"{a.rays} rays per g, {time.perf_counter() - t0:.0f} s\n")
    print(markdown(rows, gs))
    if a.csv:
        os.makedirs(os.path.dirname(a.csv) or ".", exist_ok=True)
        with open(a.csv, "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=list(rows[0]))
            w.writeheader()
            w.writerows(rows)


if __name__ == "__main__":
    main()
