#!/usr/bin/env python3
"""What Python tracing costs per frame: ``mi.render`` against frozen frames (``tools.frames``).

    python scripts/frozen_frames.py [SCENE ...] [--res 512] [--rounds 5]

Dr.Jit caches compiled kernels, but every ``mi.render`` traces the integrator's Python again;
:class:`mitsuba_airlight.tools.frames.FrozenFrames` records a frame's kernel launches once
(``dr.freeze``) and replays them. Per scene (default: the bench's frame-time scenes), in a process of
its own (a frozen recording fails while other scenes are alive, see tools/frames.py), prints the
median frame time of the ``floor`` integrator, of ``airlight`` through ``mi.render`` and of the same
frames frozen (evaluated and synchronized, interleaved rounds after the first calls,
``bench.frame_times``), whether the frozen image equals the rendered one, and the median time of
``AnalyticBase.prepare_frame`` alone (a frozen frame's host work before its replay: the frame's
host values read and checked, the occluders' geometry read again).
"""
from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
DEFAULT = ["point_fog", "hg_halo", "lighthouse", "street", "shafts_window", "shafts_room"]


def one(path: str, res: int, rounds: int) -> None:
    import drjit as dr
    import mitsuba as mi
    from mitsuba_airlight.tools.render import ensure_variant
    ensure_variant("llvm_ad_rgb")
    from mitsuba_airlight.tools.bench import frame_times
    from mitsuba_airlight.tools.frames import FrozenFrames

    scene = mi.load_file(path, res_x=res, res_y=res, spp=1)
    integ = mi.load_dict({"type": "airlight"})
    frozen = FrozenFrames(scene, integ)
    ft = frame_times(scene, {"floor": mi.load_dict({"type": "floor"}), "airlight": integ, "frozen": frozen}, rounds)
    a = np.array(frozen(0))
    b = np.array(mi.render(scene, integrator=integ, spp=1, seed=0))
    dr.sync_thread()
    t = {k: v["median_s"] for k, v in ft.items()}
    prep = []                          # the host work of a frozen frame before its replay
    for _ in range(rounds):
        t0 = time.perf_counter()
        for _ in range(20):
            with integ.prepare_frame(scene):
                pass
        prep.append((time.perf_counter() - t0) / 20)
    how = "frozen" if frozen.frozen else f"not frozen ({frozen.unfrozen_because or 'per-light kernels'})"
    print(f"{Path(path).stem} {res}x{res}: floor {1e3 * t['floor']:.1f} ms, airlight {1e3 * t['airlight']:.1f} ms "
          f"({t['airlight'] / t['floor']:.2f}x floor), frames {1e3 * t['frozen']:.1f} ms "
          f"({t['frozen'] / t['floor']:.2f}x floor, {how}, {frozen.recordings} recordings); "
          f"max |frozen - rendered| {float(np.abs(a - b).max()):g} of {float(np.abs(b).max()):g}; "
          f"prepare_frame {1e3 * float(np.median(prep)):.2f} ms", flush=True)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("scenes", nargs="*", default=[str(ROOT / "scenes" / f"{n}.xml") for n in DEFAULT])
    ap.add_argument("--res", type=int, default=512)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--one", action="store_true", help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.one:
        one(a.scenes[0], a.res, a.rounds)
        return 0
    rc = 0
    for path in a.scenes:
        p = subprocess.run([sys.executable, __file__, path, "--one", "--res", str(a.res), "--rounds", str(a.rounds)])
        rc = rc or p.returncode
    return rc


if __name__ == "__main__":
    sys.exit(main())
