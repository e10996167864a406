#!/usr/bin/env python
"""Benchmark of mitsuba_airlight.core.special (not a test): throughput and accuracy of e1_scaled & co.

For each case, ~16M points are sampled over the domain (complex: |z| log-uniform in [1e-8, 1e5],
arg z uniform in [0, pi/2] with 1/16 of the points on each axis; real: x log-uniform in
[1e-8, 1e5]), in random order (adjacent SIMD lanes fall into different regions: the worst case for
the branch-free kernels) or sorted by |z| (``--order sorted``, coherent like neighbouring pixels).

Timing: the first call (tracing + LLVM compilation, or a kernel-cache hit if this kernel was
compiled by an earlier run) is reported separately; then the median over ``--repeats`` calls of
the evaluation itself, ``dr.eval(result); dr.sync_thread()`` (the Python tracing of the expression,
~1 ms, is excluded and printed separately).  Besides wall-clock throughput the table gives the
throughput per CPU time of the process, scaled to all cores (``cpu x``): on a machine shared with
other jobs this is the better estimate of what the cores can do (the load average is printed).

Accuracy: relative error of the complex value vs mpmath (30 digits) on a random subsample.

    .venv/bin/python scripts/bench_special.py [--n 16777216] [--repeats 7] [--ref 2000]
"""
from __future__ import annotations

import argparse
import math
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import drjit as dr  # noqa: E402
from drjit.llvm.ad import Complex2f, Complex2f64, Float, Float64  # noqa: E402

from mitsuba_airlight.core import special as sp  # noqa: E402


def sample(n, order, rng):
    r = np.exp(rng.uniform(math.log(1e-8), math.log(1e5), n))
    t = rng.uniform(0.0, np.pi / 2, n)
    k = n // 16
    t[:k] = 0.0
    t[k:2 * k] = np.pi / 2
    p = rng.permutation(n)
    r, t = r[p], t[p]
    if order == "sorted":
        o = np.argsort(r, kind="stable")
        r, t = r[o], t[o]
    x = np.where(t == np.pi / 2, 0.0, r * np.cos(t))
    y = np.where(t == 0.0, 0.0, r * np.sin(t))
    return r, x, y


def reference(fn, z, is_complex):
    import mpmath as mp
    mp.mp.dps = 30
    out = []
    for v in z:
        a = mp.mpc(v.real, v.imag) if is_complex else mp.mpf(float(v))
        if fn == "ei":
            out.append(mp.ei(a))
        else:
            e = mp.e1(a)
            if not is_complex:
                e = mp.re(e)
            out.append(mp.exp(a) * e if fn == "e1_scaled" else e)
    return out


def accuracy(fn, is_complex, dbl, xs, ys, n_ref, rng):
    import mpmath as mp
    idx = rng.choice(len(xs), size=min(n_ref, len(xs)), replace=False)
    R = Float64 if dbl else Float
    dt = np.float64 if dbl else np.float32
    xq, yq = xs[idx].astype(dt), ys[idx].astype(dt)
    if is_complex:
        w = getattr(sp, fn)((Complex2f64 if dbl else Complex2f)(R(xq), R(yq)))
        got = np.empty(len(xq), np.complex128)
        got.real, got.imag = w.real.numpy(), w.imag.numpy()
        zq = xq.astype(np.float64) + 1j * yq.astype(np.float64)
    else:
        got = getattr(sp, fn)(R(xq)).numpy().astype(np.float64)
        zq = xq.astype(np.float64)
    ref = reference(fn, zq, is_complex)
    lo, hi = (2.3e-308, 1.7e308) if dbl else (1.2e-38, 3.4e38)
    err = []
    for g, r in zip(got, ref):
        # representable results only: |f| in the normal range and no subnormal component
        # (Dr.Jit's kernels flush subnormals to zero; only unscaled e1 at Re z > ~70 gets there)
        parts = (abs(mp.re(r)), abs(mp.im(r)))
        if lo < abs(r) < hi and all(p == 0 or p > lo for p in parts):
            err.append(float(abs(mp.mpc(complex(g)) - r) / abs(r)))
    err = np.array(err)
    return err.max(), np.median(err), len(err)


def timing(fn, arg, repeats):
    f = getattr(sp, fn)
    t0 = time.perf_counter()
    w = f(arg)
    dr.eval(w)
    dr.sync_thread()
    first = time.perf_counter() - t0
    walls, cpus, traces = [], [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        w = f(arg)
        t1 = time.perf_counter()
        c1 = time.process_time()
        dr.eval(w)
        dr.sync_thread()
        walls.append(time.perf_counter() - t1)
        cpus.append(time.process_time() - c1)
        traces.append(t1 - t0)
        del w
    return first, float(np.median(walls)), float(np.median(cpus)), float(np.median(traces))


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=1 << 24, help="points per case (default 16M)")
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--ref", type=int, default=2000, help="points of the mpmath accuracy subsample")
    ap.add_argument("--order", choices=["random", "sorted"], default="random")
    ap.add_argument("--cases", default="all", help="comma list: e1_scaled,e1,ei or 'all'")
    args = ap.parse_args()

    rng = np.random.default_rng(2024)
    r, x, y = sample(args.n, args.order, rng)
    cores = dr.thread_count()
    cases = [("e1_scaled", True, False), ("e1_scaled", True, True), ("e1_scaled", False, False),
             ("e1_scaled", False, True), ("e1", True, False), ("e1", True, True), ("e1", False, False),
             ("ei", True, False), ("ei", False, False)]
    if args.cases != "all":
        keep = args.cases.split(",")
        cases = [c for c in cases if c[0] in keep]

    print(f"# mitsuba_airlight.core.special benchmark: N = {args.n:,} points per case, {args.order} order, "
          f"Dr.Jit {dr.__version__} LLVM backend, {cores} threads, load average "
          f"{', '.join(f'{v:.1f}' for v in os.getloadavg())}\n")
    print("| function | input | domain | max rel err | median rel err | first call [ms] "
          "| eval [ms] | M evals/s (wall) | M evals/s (cpu x cores) |")
    print("|---|---|---|---|---|---|---|---|---|")
    for fn, is_complex, dbl in cases:
        dt = np.float64 if dbl else np.float32
        R = Float64 if dbl else Float
        if is_complex:
            arg = (Complex2f64 if dbl else Complex2f)(R(x.astype(dt)), R(y.astype(dt)))
            dom = "Re, Im >= 0, \\|z\\| in [1e-8, 1e5]"
            if fn == "ei":
                dom += " (left half-plane loops)"
        else:
            arg = R(r.astype(dt))
            dom = "x in [1e-8, 1e5]"
        dr.eval(arg)
        dr.sync_thread()
        first, wall, cpu, trace = timing(fn, arg, args.repeats)
        del arg
        emax, emed, nref = accuracy(fn, is_complex, dbl, x if is_complex else r, y, args.ref, rng)
        tname = ("Complex2f64" if dbl else "Complex2f") if is_complex else ("Float64" if dbl else "Float")
        print(f"| {fn} | {tname} | {dom} | {emax:.2e} | {emed:.2e} | {first * 1e3:.0f} | {wall * 1e3:.1f} "
              f"| {args.n / wall / 1e6:.1f} | {args.n / max(cpu, 1e-9) * cores / 1e6:.1f} |", flush=True)
    print(f"\n(tracing the expression in Python takes ~{trace * 1e3:.1f} ms per call and is not included; "
          f"load average now {', '.join(f'{v:.1f}' for v in os.getloadavg())})")


if __name__ == "__main__":
    main()
