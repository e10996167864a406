#!/usr/bin/env python3
"""What replaying a frame saves: ``mi.render`` frames of ``airlight`` replayed whole, with only their
medium segments replayed, and traced, against the ``floor`` integrator's, in one process.

    python scripts/frame_replay.py [SCENE ...] [--res 512] [--rounds 15] [--also ladder,full-prepare]

Each SCENE (default: scenes/hg_halo.xml) is rendered at 1 spp by four integrators, every one once per
round in interleaved rounds after three warm-up frames (the first records or compiles):

* ``floor``: the floor integrator (camera rays and one intersection);
* ``whole frame``: ``airlight`` as shipped (``common.FREEZE_FRAMES``: the whole frame replayed from its
  ``dr.freeze`` recording);
* ``segments``: ``airlight`` with ``common.FREEZE_FRAMES`` off (the frame traced, its medium segments
  replayed: ``common.FREEZE_SEGMENTS``);
* ``traced``: both off (everything traced at every frame);

and with ``--also``: ``ladder``, the whole frame with the near half always integrated on the HG
ladder's pieces (``dual.ONE_PIECE_EXTRA = ()`` while it records), and ``full prepare``, the whole
frame prepared in full at every frame (``common.REUSE_PREPARED`` off).

Prints per integrator the median frame time (evaluated and waited for), its ratio to the floor's (the
median of the ratios within each round: the machine's load moves both), and the median host time of
the ``mi.render`` call alone (before its kernels are waited for). Dr.Jit's kernel history is off
throughout (frames under it are not replayed whole).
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
    ap.add_argument("scenes", nargs="*", default=["scenes/hg_halo.xml"])
    ap.add_argument("--res", type=int, default=512)
    ap.add_argument("--rounds", type=int, default=15)
    ap.add_argument("--also", default="", help="comma-separated extra modes: ladder, full-prepare")
    a = ap.parse_args(argv)

    import drjit as dr
    import mitsuba as mi
    from mitsuba_airlight.tools.render import ensure_variant
    ensure_variant("llvm_ad_rgb")
    from mitsuba_airlight.core import dual
    from mitsuba_airlight.integrators import common

    # (FREEZE_FRAMES, FREEZE_SEGMENTS, ONE_PIECE_EXTRA, REUSE_PREPARED) of each mode
    shipped = (True, True, dual.ONE_PIECE_EXTRA, common.REUSE_PREPARED)
    modes = {"floor": shipped, "whole frame": shipped, "segments": (False, True) + shipped[2:],
             "traced": (False, False) + shipped[2:]}
    also = {m.strip() for m in a.also.split(",") if m.strip()}
    if also - {"ladder", "full-prepare"}:
        ap.error(f"--also: unknown {sorted(also - {'ladder', 'full-prepare'})}")
    if "ladder" in also:
        modes["ladder"] = (True, True, (), shipped[3])
    if "full-prepare" in also:
        modes["full prepare"] = shipped[:3] + (False,)
    for path in a.scenes:
        scene = mi.load_file(path, res_x=a.res, res_y=a.res, spp=1)
        integs = {k: mi.load_dict({"type": "floor" if k == "floor" else "airlight"}) for k in modes}

        def frame(k, seed):
            common.FREEZE_FRAMES, common.FREEZE_SEGMENTS, dual.ONE_PIECE_EXTRA, common.REUSE_PREPARED = modes[k]
            dr.sync_thread()
            t = time.perf_counter()
            img = mi.render(scene, integrator=integs[k], spp=1, seed=seed)
            host = time.perf_counter() - t
            dr.eval(img)
            dr.sync_thread()
            return time.perf_counter() - t, host

        try:
            for seed in range(3):
                for k in modes:
                    frame(k, seed)
            runs = {k: [] for k in modes}
            for rnd in range(a.rounds):
                order = list(modes)[rnd % len(modes):] + list(modes)[:rnd % len(modes)]
                for k in order:
                    runs[k].append(frame(k, rnd))
        finally:
            common.FREEZE_FRAMES, common.FREEZE_SEGMENTS, dual.ONE_PIECE_EXTRA, common.REUSE_PREPARED = shipped
        med = {k: np.median(np.array(v), axis=0) for k, v in runs.items()}
        floor = np.array(runs["floor"])[:, 0]
        ratio = {k: np.median(np.array(v)[:, 0] / floor) for k, v in runs.items()}
        al = integs["whole frame"]
        print(f"{Path(path).stem} {a.res}x{a.res}, 1 spp, median of {a.rounds} interleaved rounds "
              f"(whole-frame recordings {al.frame_recordings()}"
              f"{', not replayed: ' + al.frames_unfrozen_because if al.frames_unfrozen_because else ''})")
        for k, (wall, host) in med.items():
            print(f"  {k:12s} {1e3 * wall:7.2f} ms  {ratio[k]:5.3f}x floor  host {1e3 * host:6.2f} ms")
    return 0


if __name__ == "__main__":
    sys.exit(main())
