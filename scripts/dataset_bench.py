"""The numbers of the README's "Datasets" section: ``airlight dataset`` throughput in-process vs a
local Ray cluster, and the #634 workload (50k images at 512²) with airlight vs volpath at equal error.

Usage: ``.venv/bin/python scripts/dataset_bench.py [--spp 4] [--n256 12] [--n512 6] [--cpus N]``
(about 2 minutes on 2 cores). Prints a markdown table; every other number is derived from it.

* Throughput: ``make_dataset`` on scenes/point_fog.xml with four parameters drawn per image, the
  whole per-image cost (draw, ``params.update``, render, EXR + manifest write). "steady" counts the
  images after the first one (in-process) or after the first chunk (Ray: chunks of 2): kernels are
  compiled then; "end to end" is the whole call, the Ray cluster's start-up not included (it is
  timed separately).
* Equal error (512², the scene's default parameters): the error is the relative RMSE against airlight
  at 256 spp (airlight agrees with volpath max_depth=2 within its noise: tests/test_integrator.py;
  at 4 spp its only error left is the pixel-footprint noise). volpath's error is measured at 16, 64
  and 256 spp; its spp at airlight's error is extrapolated from 256 spp twice: with the ideal
  1/√spp (a lower bound) and with the exponent measured between 64 and 256 spp (the light's
  singular halo makes volpath's error fall more slowly). Its time per spp comes from a timed 16-spp
  render. The 50k totals are these measured rates multiplied out: extrapolations, labelled so.
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from mitsuba_airlight.tools import dataset  # noqa: E402
from mitsuba_airlight.tools.bench import rel_rmse  # noqa: E402
from mitsuba_airlight.tools.render import ensure_variant, load_scene, render, render_image  # noqa: E402

SCENE = ROOT / "scenes" / "point_fog.xml"
VARY = ["sigma_t=0.1:0.4:log,albedo=0.5:0.9,intensity=10:80,position=-1/-0.5/-1:1/0.5/0"]
WORKLOAD = 50_000


def throughput(res: int, n: int, spp: int, ray: bool, tmp: Path) -> dict:
    stamps = []
    t0 = time.perf_counter()
    dataset.make_dataset(SCENE, n, VARY, tmp / f"{res}_{'ray' if ray else 'local'}", res=(res, res), spp=spp,
                         ray="local" if ray else None, chunk=2 if ray else None, progress=False, log=None,
                         force=True, on_image=lambda rec: stamps.append(time.perf_counter()))
    total = time.perf_counter() - t0
    k = 2 if ray else 1
    return {"end_to_end": n / total, "steady": (n - k) / max(stamps[-1] - stamps[k - 1], 1e-9)}


def equal_error(spp: int) -> dict:
    res = (512, 512)
    air = load_scene(SCENE, integrator="airlight", spp=spp, res=res)
    vol = load_scene(SCENE, integrator="volpath", spp=16, res=res)
    ref = render(air, 256, passes=8, progress=False).image
    e_air = rel_rmse(render_image(air, spp, 1), ref)
    render_image(vol, 16, 0)  # compile
    t = time.perf_counter()
    v16 = render_image(vol, 16, 2)
    t_spp = (time.perf_counter() - t) / 16
    v64 = render(vol, 64, seed=3, passes=4, progress=False).image
    v256 = render(vol, 256, seed=4, passes=16, progress=False).image
    e16, e64, e256 = rel_rmse(v16, ref), rel_rmse(v64, ref), rel_rmse(v256, ref)
    slope = np.log(e64 / e256) / np.log(4.0)  # error ~ spp^-slope
    return {"e_air": e_air, "e16": e16, "e64": e64, "e256": e256, "t_spp": t_spp, "slope": slope,
            "spp_sqrt": 256 * (e256 / e_air) ** 2, "spp_meas": 256 * (e256 / e_air) ** (1.0 / slope)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--spp", type=int, default=4)
    ap.add_argument("--n256", type=int, default=12)
    ap.add_argument("--n512", type=int, default=6)
    ap.add_argument("--cpus", type=int, default=os.cpu_count())
    a = ap.parse_args()
    ensure_variant("llvm_ad_rgb")
    import ray

    rows = {}
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        for res, n in ((256, a.n256), (512, a.n512)):
            rows[res, "in-process"] = throughput(res, n, a.spp, False, tmp)
        t = time.perf_counter()
        ray.init(num_cpus=a.cpus, include_dashboard=False, _node_ip_address="127.0.0.1", logging_level="WARNING",
                 log_to_driver=False)
        start = time.perf_counter() - t
        try:
            for res, n in ((256, a.n256), (512, a.n512)):
                rows[res, "ray"] = throughput(res, n, a.spp, True, tmp)
        finally:
            ray.shutdown()
    eq = equal_error(a.spp)

    print(f"machine: {os.cpu_count()} cores; scene point_fog, {a.spp} spp, 4 parameters drawn per image; "
          f"local Ray cluster: {a.cpus} CPUs, start-up {start:.1f} s\n")
    print("| resolution | in-process, steady | in-process, end to end | Ray local, steady | Ray local, end to end |")
    print("| --- | --- | --- | --- | --- |")
    for res in (256, 512):
        p, r = rows[res, "in-process"], rows[res, "ray"]
        print(f"| {res}² | {p['steady']:.2f} img/s | {p['end_to_end']:.2f} img/s | {r['steady']:.2f} img/s "
              f"| {r['end_to_end']:.2f} img/s |")
    rate = rows[512, "in-process"]["steady"]
    t_air = WORKLOAD / rate
    t_vol = WORKLOAD * eq["spp_sqrt"] * eq["t_spp"]
    t_vol_meas = WORKLOAD * eq["spp_meas"] * eq["t_spp"]
    print(f"\nequal error at 512² (relative RMSE vs airlight 256 spp): airlight {a.spp} spp {eq['e_air']:.3g} "
          f"({1 / rate:.3f} s per image); volpath 16 / 64 / 256 spp {eq['e16']:.3g} / {eq['e64']:.3g} / "
          f"{eq['e256']:.3g} (error ~ spp^-{eq['slope']:.2f}), {eq['t_spp'] * 1e3:.1f} ms per spp; volpath at "
          f"airlight's error (extrapolated): >= {eq['spp_sqrt']:.0f} spp (1/sqrt), {eq['spp_meas']:.3g} spp "
          f"(measured exponent)")
    print(f"#634 workload, {WORKLOAD} images at 512² on this machine (extrapolated from the measured rates): "
          f"airlight {t_air / 3600:.2f} h; volpath at equal error >= {t_vol / 3600:.0f} h ({t_vol / t_air:.0f}x, "
          f"1/sqrt), {t_vol_meas / 3600:.3g} h ({t_vol_meas / t_air:.3g}x, measured exponent); on paper over M "
          f"such machines: airlight {t_air / 3600:.2f} h / M (M = 10: {t_air / 36000 * 60:.1f} min, "
          f"M = 100: {t_air / 360000 * 60:.1f} min), volpath >= {t_vol / 3600:.0f} h / M")
    return 0


if __name__ == "__main__":
    sys.exit(main())
