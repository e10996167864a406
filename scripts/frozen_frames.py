#!/usr/bin/env python3
"""What Python tracing costs per frame: ``mi.render`` against the same call under ``dr.freeze``.

    python scripts/frozen_frames.py [SCENE ...] [--res 256] [--frames 8]

Dr.Jit caches compiled kernels, but every ``mi.render`` traces the integrator's Python again; a frozen
function records the kernel launches once and replays them. Per scene (default: scenes/hg_halo.xml,
scenes/point_fog.xml) prints the median frame time of both (evaluated and synchronized, after the
first call) and whether the images agree. A measurement, not a rendering path: ``airlight`` reads
host values while it traces (parameter validation, spot angles, per-light occluder culling), which a
frozen recording does not allow, so scenes with spot lights or occluders fail to record and are
reported as such (README, Performance).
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
    ap.add_argument("scenes", nargs="*", default=["scenes/hg_halo.xml", "scenes/point_fog.xml"])
    ap.add_argument("--res", type=int, default=256)
    ap.add_argument("--frames", type=int, default=8)
    a = ap.parse_args(argv)

    import drjit as dr
    import mitsuba as mi
    from mitsuba_airlight.tools.render import ensure_variant
    ensure_variant("llvm_ad_rgb")

    for path in a.scenes:
        scene = mi.load_file(path, res_x=a.res, res_y=a.res, spp=1)
        integ = mi.load_dict({"type": "airlight"})

        def plain(scene, seed):
            return mi.render(scene, integrator=integ, spp=1, seed=seed)

        out = {}
        for label, fn in (("plain", plain), ("frozen", dr.freeze(plain))):
            ts = []
            try:
                for i in range(a.frames):
                    t = time.perf_counter()
                    img = fn(scene, mi.UInt32(i))
                    dr.eval(img)
                    dr.sync_thread()
                    ts.append(time.perf_counter() - t)
            except RuntimeError as e:
                print(f"{Path(path).stem}: {label} failed: {str(e).splitlines()[0][:160]}")
                break
            out[label] = (float(np.median(ts[1:])), np.array(fn(scene, mi.UInt32(0))))
        if len(out) == 2:
            (tp, ip), (tf, i_f) = out["plain"], out["frozen"]
            same = float(np.abs(ip - i_f).max())
            print(f"{Path(path).stem} {a.res}x{a.res}: plain {1e3 * tp:.1f} ms, frozen {1e3 * tf:.1f} ms "
                  f"({tp / tf:.2f}x), max |difference| {same:g}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
