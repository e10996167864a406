#!/usr/bin/env python3
"""The README's inverse-rendering demo, through the user-facing commands:

    python scripts/fit_demo.py [-o out/fit_demo] [--iters 150] [--target-spp 4096] [--force]

1. writes the fit scene (:func:`mitsuba_airlight.tools.fit.demo_scene_xml`: HG fog in a box, a point light,
   a floor; sigma_t 0.35, albedo 0.75, g 0.3) to ``DIR/scene.xml``;
2. ``airlight render DIR/scene.xml --integrator volpath --spp N -o DIR/target.exr`` (the target:
   Monte Carlo ground truth, noise in the target only);
3. ``airlight fit DIR/target.exr DIR/scene.xml --params sigma_t,albedo,g -o DIR/fit`` from the
   perturbed start (``--start perturb``): writes ``DIR/fit/fit.png`` (loss and parameter errors per
   iteration), ``fit.json`` and ``fitted.exr``.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("-o", "--output", default="out/fit_demo", metavar="DIR")
    ap.add_argument("--iters", type=int, default=150)
    ap.add_argument("--res", type=int, default=32)
    ap.add_argument("--target-spp", type=int, default=4096)
    ap.add_argument("--force", action="store_true")
    args = ap.parse_args(argv)

    from mitsuba_airlight.tools import cli, fit
    from mitsuba_airlight.tools.io import check_writable, write_bytes

    out = Path(args.output)
    scene = out / "scene.xml"
    check_writable(scene, force=args.force, create_dirs=True)
    xml = fit.demo_scene_xml(res=args.res, spp=4, sampler="stratified")
    write_bytes(scene, xml.encode("utf-8"), force=args.force, create_dirs=True)
    force = ["--force"] if args.force else []
    rc = cli.main(["render", str(scene), "--integrator", "volpath", "--spp", str(args.target_spp),
                   "-o", str(out / "target.exr"), *force])
    if rc:
        return rc
    return cli.main(["fit", str(out / "target.exr"), str(scene), "--params", "sigma_t,albedo,g",
                     "--iters", str(args.iters), "--lr", "0.1", "-o", str(out / "fit"), *force])


if __name__ == "__main__":
    sys.exit(main())
