#!/usr/bin/env python3
"""The light loop against one traced kernel per light: frame time, kernel launches, same image.

    python scripts/light_loop.py [SCENE ...] [--res 512] [--rounds 3]

``airlight`` integrates the lights of a kind in one symbolic loop when no gradient is tracked
(``AirlightIntegrator._light_loops``); the derivative passes keep one kernel per light, on the rays it
reaches (compacted). Per scene (default: street, lighthouse, spot_floor, shafts_window) prints both
paths' median frame times (``mi.render``, evaluated and synchronized, after a compiling call), their
kernel launches per frame, and the relative difference of the images (float32 rounding).
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("scenes", nargs="*",
                    default=[str(ROOT / "scenes" / f"{n}.xml") for n in ("street", "lighthouse", "spot_floor",
                                                                         "shafts_window")])
    ap.add_argument("--res", type=int, default=512)
    ap.add_argument("--rounds", type=int, default=3)
    a = ap.parse_args(argv)

    import drjit as dr
    import mitsuba as mi
    from mitsuba_airlight.tools.render import ensure_variant
    ensure_variant("llvm_ad_rgb")
    from mitsuba_airlight.tools.bench import kernel_launches

    for path in a.scenes:
        scene = mi.load_file(path, res_x=a.res, res_y=a.res, spp=1)
        out = {}
        for label in ("loop", "per light"):
            integ = mi.load_dict({"type": "airlight"})
            if label == "per light":
                integ._light_loops = lambda mm, wl: ([], list(mm.lights))
                integ.loops_lights = lambda wl: False

            def frame():
                img = mi.render(scene, integrator=integ, spp=1)
                dr.eval(img)
                dr.sync_thread()
                return img

            frame()
            n = kernel_launches(frame)
            ts = []
            for _ in range(a.rounds):
                t = time.perf_counter()
                img = frame()
                ts.append(time.perf_counter() - t)
            out[label] = (float(np.median(ts)), n, np.array(img))
        (tl, nl, il), (tp, n_p, ip) = out["loop"], out["per light"]
        rel = float(np.linalg.norm(il - ip) / max(np.linalg.norm(ip), 1e-30))
        print(f"{Path(path).stem} {a.res}x{a.res}: loop {1e3 * tl:.1f} ms ({nl} launches), one kernel per light "
              f"{1e3 * tp:.1f} ms ({n_p} launches): {tp / tl:.2f}x; images differ by {rel:.1e} (relative)",
              flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
