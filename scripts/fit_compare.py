#!/usr/bin/env python3
"""Inverse rendering with ``airlight`` (exact, noise-free gradients) vs ``prbvolpath`` (Mitsuba's
own differentiable volumetric path tracer, ``max_depth = 2``: noisy gradients, a few spp per
iteration): the same fit of sigma_t, albedo and g, the same start, target, loss and Adam schedule.

    python scripts/fit_compare.py [-o out/fit_compare] [--iters 300] [--prb-spp 4,16,64] [--force]

The target is rendered once by ``volpath`` (max_depth 2) at ``--target-spp`` (default 4096) on the
fit scene of :func:`mitsuba_airlight.tools.fit.demo_scene_xml` (32x32: fog in a box seen from just
outside it, since prbvolpath does not support a camera inside a medium; a point light; a floor).
Each method's wall time excludes its first (compiling) iteration, reported separately as
"warm-up". "Time to 1 %" is when the largest relative parameter error first drops to 1 %
("first") and when it drops there for good (stays <= 1 % until the end of the run).

Prints a markdown table (also written to DIR/fit_compare.md), and writes DIR/fit_compare.json and
DIR/fit_compare.png (max relative parameter error against wall time).
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

NAMES = ["sigma_t", "albedo", "g"]


def _fmt_t(t):
    return "not reached" if t is None else f"{t:.1f} s"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("-o", "--output", default="out/fit_compare", metavar="DIR")
    ap.add_argument("--force", action="store_true", help="overwrite existing outputs")
    ap.add_argument("--res", type=int, default=32, help="film resolution (square, default 32)")
    ap.add_argument("--iters", type=int, default=300, help="Adam iterations per method (default 300)")
    ap.add_argument("--lr", type=float, default=None, help="learning rate (default: fit's)")
    ap.add_argument("--decay", type=float, default=None, help="final lr fraction (default: fit's)")
    ap.add_argument("--airlight-spp", type=int, default=4,
                    help="airlight spp per iteration (stratified, non-jittered; default 4)")
    ap.add_argument("--prb-spp", default="4,16,64", help="prbvolpath spp per iteration, comma list")
    ap.add_argument("--target-spp", type=int, default=4096, help="volpath spp of the target (default 4096)")
    ap.add_argument("-q", "--quiet", action="store_true", help="no progress bars")
    args = ap.parse_args(argv)

    import mitsuba as mi
    from mitsuba_airlight.tools.render import ensure_variant
    ensure_variant("llvm_ad_rgb")
    from mitsuba_airlight.tools import fit
    from mitsuba_airlight.tools.io import check_writable, write_bytes, write_json

    out = Path(args.output)
    files = {k: out / f"fit_compare.{k}" for k in ("md", "json", "png")}
    for f in files.values():
        check_writable(f, force=args.force, create_dirs=True)
    lr = fit.DEFAULT_LR if args.lr is None else args.lr
    decay = fit.DEFAULT_DECAY if args.decay is None else args.decay
    prb_spp = [int(s) for s in args.prb_spp.split(",") if s.strip()]

    t0 = time.perf_counter()
    tgt = mi.load_string(fit.demo_scene_xml(res=args.res, spp=args.target_spp, integrator="volpath"))
    target = np.asarray(mi.render(tgt, spp=args.target_spp, seed=12345))
    t_target = time.perf_counter() - t0
    print(f"target: volpath max_depth=2, {args.res}x{args.res}, {args.target_spp} spp, {t_target:.1f} s",
          file=sys.stderr)

    runs = [("airlight", args.airlight_spp)] + [("prbvolpath", s) for s in prb_spp]
    results = []
    for integ, spp in runs:
        sampler = "stratified" if integ == "airlight" else "independent"
        scene = mi.load_string(fit.demo_scene_xml(res=args.res, spp=spp, integrator=integ, sampler=sampler))
        if not args.quiet:
            print(f"{integ}, {spp} spp/iteration:", file=sys.stderr)
        res = fit.fit(scene, target, NAMES, iters=args.iters, lr=lr, decay=decay, spp=spp,
                      vary_seed=(integ != "airlight"), progress=not args.quiet)
        results.append((integ, spp, res))

    head = ("| method | spp / iteration | s / iteration | warm-up (compile) | time to 1 % (first) "
            "| time to 1 % (for good) | final error σt / albedo / g | final max error |")
    lines = [head, "|" + "---|" * 8]
    for integ, spp, res in results:
        e = res.errors()
        per_it = res.times[-1] / max(res.iters, 1)
        lines.append(f"| {integ} | {spp} | {per_it:.3f} | {res.warmup_s:.1f} s | "
                     f"{_fmt_t(res.time_to(0.01, stay=False))} | {_fmt_t(res.time_to(0.01))} | "
                     f"{100 * e['sigma_t']:.2f} % / {100 * e['albedo']:.2f} % / {100 * e['g']:.2f} % | "
                     f"{100 * max(e.values()):.2f} % |")
    truth = results[0][2].truth
    note = (f"\n{args.iters} Adam iterations each (lr {lr}, decaying to {lr * decay:g}), start "
            + ", ".join(f"{k} {results[0][2].start[k][0]:.3g}" for k in NAMES)
            + "; truth " + ", ".join(f"{k} {truth[k][0]:.3g}" for k in NAMES)
            + f"; target: volpath (max_depth 2) {args.target_spp} spp, {args.res}x{args.res}; "
              "fit loss: relative squared error (fit.LOSSES['relative']); LLVM backend, "
              f"{__import__('os').cpu_count()} CPU threads.\n")
    table = "\n".join(lines) + "\n" + note
    print(table)
    write_bytes(files["md"], table.encode("utf-8"), force=args.force, create_dirs=True)
    write_json(files["json"], {
        "target": {"integrator": "volpath", "max_depth": 2, "spp": args.target_spp, "res": args.res,
                   "time_s": t_target},
        "runs": [{"integrator": integ, "spp": spp, **res.to_json()} for integ, spp, res in results],
    }, force=args.force, create_dirs=True)

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from mitsuba_airlight.tools.io import atomic_path
    fig, ax = plt.subplots(figsize=(6.5, 4))
    for integ, spp, res in results:
        ax.semilogy(res.times, np.maximum(res.error_history(), 1e-6), label=f"{integ} ({spp} spp/it)",
                    lw=2 if integ == "airlight" else 1)
    ax.axhline(0.01, color="grey", ls="--", lw=0.8)
    ax.set_xlabel("wall time (s, after warm-up)")
    ax.set_ylabel("max relative parameter error")
    ax.set_title("fit of σt, albedo, g: airlight vs prbvolpath gradients")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    with atomic_path(files["png"], force=args.force, create_dirs=True, suffix=".png") as tmp:
        fig.savefig(tmp, format="png", dpi=110)
    plt.close(fig)
    print(f"wrote {files['md']}, {files['json']}, {files['png']}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
