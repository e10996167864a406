#!/usr/bin/env python3
"""airlight against raymarch gauss at equal error, from a bench run's CSV.

    python scripts/equal_error.py [out/bench/bench.csv] [--f64]

For every airlight configuration (degree) of each scene: the cheapest measured raymarch gauss
configuration (node count) whose relative RMSE is at or below airlight's, and the ratio of their
times (airlight / gauss; below 1: airlight is faster at equal or lower error). Errors are against the
bench's reference (raymarch gauss at 2048 nodes), whose own error floors them (see bench.md); with
``--f64`` against the float64 quadrature on the bench's check rays instead (the scenes it checks,
point_fog and hg_halo: there gauss's systematic error, which its own reference shares, counts).
"""
from __future__ import annotations

import csv
import sys


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    f64 = "--f64" in argv
    argv = [a for a in argv if a != "--f64"]
    col = "rel_rmse_f64" if f64 else "rel_rmse"
    rows = [r for r in csv.DictReader(open(argv[0] if argv else "out/bench/bench.csv")) if r.get(col)]
    for scene in dict.fromkeys(r["scene"] for r in rows):
        rs = [r for r in rows if r["scene"] == scene]
        gauss = sorted((float(r["time_s"]), float(r[col]), r["param"]) for r in rs
                       if r["method"] == "raymarch_gauss")
        best = None
        for r in rs:
            if r["method"] != "airlight":
                continue
            t, e = float(r["time_s"]), float(r[col])
            ok = [g for g in gauss if g[1] <= e]
            if ok:
                ratio = t / ok[0][0]
                what = f"gauss {ok[0][2]} nodes {1e3 * ok[0][0]:.1f} ms ({ok[0][1]:.1e}): airlight / gauss {ratio:.2f}"
            else:
                ratio = 0.0       # no gauss configuration measured reaches it
                what = (f"gauss never as accurate (best {gauss[-1][1]:.1e} at {gauss[-1][2]} nodes, "
                        f"{1e3 * gauss[-1][0]:.0f} ms)")
            line = f"degree {r['param']:>2}: {1e3 * t:7.1f} ms, error {e:.1e}; {what}"
            print(f"{scene} {line}")
            if best is None or ratio < best[0]:
                best = (ratio, line)
        if best:
            print(f"{scene} best: {best[1]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
