"""``airlight bench`` at a tiny size: proves the pipeline runs end to end and writes its outputs
(timings at this size mean nothing). Also unit checks of the curve interpolation."""
from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np
import pytest

import mitsuba as mi  # noqa: E402

from mitsuba_airlight.tools import bench, cli  # noqa: E402
from mitsuba_airlight.tools.render import ensure_variant  # noqa: E402

ensure_variant("llvm_ad_rgb")


def test_time_to_interpolates_in_log_log():
    pts = [(1.0, 1e-1), (100.0, 1e-3)]
    t, how = bench.time_to(pts, 1e-2, extrapolate=False)
    assert how == "" and t == pytest.approx(10.0)
    t, how = bench.time_to(pts, 1e-4, extrapolate=False)
    assert t is None and how == "not reached"
    t, how = bench.time_to(pts, 1e-4, extrapolate=True)
    assert how.startswith("extrapolated") and t == pytest.approx(1e3)
    t, how = bench.time_to(pts, 0.5, extrapolate=False)
    assert how == "<=" and t == 1.0
    # a flat (noise) tail is not extrapolated
    assert bench.time_to([(1.0, 1e-1), (2.0, 0.099)], 1e-3, extrapolate=True) == (None, "not reached")


def test_rel_rmse():
    ref = np.ones((2, 2, 3))
    assert bench.rel_rmse(ref, ref) == 0.0
    assert bench.rel_rmse(1.01 * ref, ref) == pytest.approx(0.01)


def test_pixel_centre_rays_are_deterministic():
    scene = bench._load("point_fog", (8, 6))
    b = bench.RayBatch(scene)
    integ = mi.load_dict({"type": "airlight"})
    a1, a2 = b.render(integ), b.render(integ, seed=5)
    assert a1.shape == (6, 8, 3) and np.array_equal(a1, a2)
    # MC: spp copies of the same rays, averaged
    eq = b.render(mi.load_dict({"type": "equiangular"}), spp=64)
    assert bench.rel_rmse(eq, a1) < 0.2


def test_bench_tiny_end_to_end(tmp_path: Path, capsys):
    out = tmp_path / "bench"
    rc = cli.main(["bench", "--scenes", "point_fog,lighthouse", "--res", "12", "--degrees", "2",
                     "--max-spp", "4", "--max-steps", "4", "--ref-steps", "64", "--repeats", "1",
                     "--check-rays", "5", "--target-res", "16", "--target-rounds", "1",
                     "--target-scenes", "point_fog", "--out", str(out)])
    assert rc == 0
    for f in ("bench.csv", "bench.md", "bench.png"):
        assert (out / f).is_file(), f
    rows = list(csv.DictReader(open(out / "bench.csv")))
    methods = {(r["scene"], r["method"]) for r in rows}
    for s in ("point_fog", "lighthouse"):
        for m in ("airlight", "airlight_unreduced", "volpath", "equiangular", "raymarch_midpoint",
                  "raymarch_gauss"):
            assert (s, m) in methods
    for r in rows:
        assert float(r["time_s"]) > 0 and math.isfinite(float(r["rel_rmse"]))
    air = [float(r["rel_rmse"]) for r in rows if r["scene"] == "point_fog" and r["method"] == "airlight"]
    assert max(air) < 1e-3  # isotropic point light: exact, vs a 64-node Gauss reference
    md = (out / "bench.md").read_text()
    assert "Frame-time targets" in md and "point_fog: airlight / floor" in md
    # the frozen frames, measured in a process of their own: both integrators' frames recorded
    row = next(line for line in md.splitlines() if "point_fog: frozen frames, airlight / floor" in line)
    assert "both frozen" in row and "not measured" not in row, row
    assert "reference.inscatter" in md
    assert "outputs:" in capsys.readouterr().out


@pytest.mark.parametrize("argv, words", [
    (["--scenes", "nosuch"], ("scene file", "nosuch.xml", "not found")),
    (["--scenes", "point_fog", "--out", "FILE"], ("File exists",)),
])
def test_bench_errors_are_one_line(tmp_path: Path, capsys, argv, words):
    """``airlight bench`` goes through cli.main: a user error is one ``airlight: error:`` line, exit 2."""
    (tmp_path / "FILE").write_text("not a directory")
    argv = [str(tmp_path / a) if a == "FILE" else a for a in argv]
    if "--out" not in argv:
        argv += ["--out", str(tmp_path / "bench")]
    rc = cli.main(["bench", *argv])
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.startswith("airlight: error:")]
    assert rc == 2 and len(lines) == 1 and "Traceback" not in err, err
    for w in words:
        assert w in lines[0], lines[0]
