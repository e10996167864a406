"""Long runs: the lighthouse beam turning (``airlight animate``) compiles its kernels on the first frame
only, and the process memory stays flat.

``mitsuba_airlight.tools.animate`` rotates every spot light of the scene about the vertical axis through its
position (``mi.traverse`` + ``params.update()`` on ``to_world``, opaque values) and records, per frame,
Dr.Jit's kernel history: ``cache_hit`` false means the kernel was not in the in-memory cache (compiled,
or at best reloaded from the disk cache): a changed parameter baked into the kernel as a literal would
show up here on every frame. Memory: the RSS after each frame (/proc/self/statm).
"""
from __future__ import annotations

from pathlib import Path

import mitsuba as mi
import numpy as np
import pytest

from mitsuba_airlight.tools import animate, cli, io
from mitsuba_airlight.tools.render import ensure_variant

ensure_variant("llvm_ad_rgb")

ROOT = Path(__file__).resolve().parent.parent
LIGHTHOUSE = ROOT / "scenes" / "lighthouse.xml"
SPOT_FLOOR = ROOT / "scenes" / "spot_floor.xml"
POINT = ROOT / "scenes" / "point_fog.xml"

FRAMES = 20
#: RSS growth allowed from the 3rd frame to the last (Dr.Jit's allocator and caches settle in the first)
RSS_GROWTH_MB = 4.0


@pytest.fixture(scope="module")
def lighthouse_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("lighthouse_frames")
    res = animate.animate(LIGHTHOUSE, FRAMES, out_dir=out, res=(32, 32), spp=1, log=None)
    return out, res


def test_every_frame_after_the_first_is_a_kernel_cache_hit(lighthouse_run):
    _, res = lighthouse_run
    assert len(res.frames) == FRAMES and res.spots == ["beam_a", "beam_b"]
    assert all(f.kernels > 0 for f in res.frames)
    compiled = [(f.frame, f.compiled) for f in res.frames[1:] if f.compiled]
    assert not compiled, f"kernels compiled after the first frame (frame, count): {compiled}"


def test_memory_stays_flat(lighthouse_run):
    _, res = lighthouse_run
    rss = [f.rss_mb for f in res.frames]
    growth = rss[-1] - rss[2]
    assert growth < RSS_GROWTH_MB, f"RSS grew by {growth:.1f} MiB over frames 3..{FRAMES}: {rss}"
    assert max(rss[2:]) - rss[2] < RSS_GROWTH_MB, rss


def test_frames_written_and_the_beam_turns(lighthouse_run):
    out, res = lighthouse_run
    pngs = sorted(out.glob("frame_*.png"))
    assert [p.name for p in pngs] == [f"frame_{i:04d}.png" for i in range(FRAMES)]
    assert not list(out.glob(".*.tmp")), "temporary files left behind"
    imgs = [io.read_png(p) for p in pngs]
    assert all(im.shape[:2] == (32, 32) and im.max() > 0 for im in imgs)
    # the beam moves: frames a quarter turn apart differ, a full turn is periodic by construction
    assert np.abs(imgs[0].astype(int) - imgs[FRAMES // 4].astype(int)).max() > 0
    summary = (out / "frames.json").read_text()
    assert '"kernels_compiled_later_frames": 0' in summary


def test_rotation_about_vertical_axis_through_the_light():
    M = animate.rotation_about((0, 1, 0), 90.0, (1.0, 5.0, 0.0))
    np.testing.assert_allclose(M @ [1.0, 5.0, 0.0, 1.0], [1.0, 5.0, 0.0, 1.0], atol=1e-12)  # fixed point
    np.testing.assert_allclose(M @ [2.0, 5.0, 0.0, 1.0], [1.0, 5.0, -1.0, 1.0], atol=1e-12)
    np.testing.assert_allclose(M[:3, :3] @ M[:3, :3].T, np.eye(3), atol=1e-12)
    full = np.linalg.matrix_power(animate.rotation_about((0, 1, 0), 360.0 / 7, (3, 0, 1)), 7)
    np.testing.assert_allclose(full, np.eye(4), atol=1e-12)


# ---------------------------------------------------------------------------------------------
# the command (`airlight animate`, through cli.main)
# ---------------------------------------------------------------------------------------------
def test_animate_command_writes_frames(tmp_path, capsys):
    out = tmp_path / "f"
    rc = cli.main(["animate", str(SPOT_FLOOR), "--frames", "3", "--res", "8x8", "--spp", "1", "-o", str(out)])
    assert rc == 0, capsys.readouterr().err
    assert sorted(p.name for p in out.glob("*.png")) == ["frame_0000.png", "frame_0001.png", "frame_0002.png"]
    text = capsys.readouterr().out
    assert "frame 3/3" in text and "compiled" in text and "RSS" in text


def test_animate_refuses_existing_frames_without_force(tmp_path, capsys):
    out = tmp_path / "f"
    out.mkdir()
    (out / "frame_0001.png").write_bytes(b"old")
    rc = cli.main(["animate", str(SPOT_FLOOR), "--frames", "2", "--res", "8x8", "--spp", "1", "-o", str(out)])
    err = capsys.readouterr().err
    assert rc == 2 and "already exists" in err and "--force" in err, err
    assert (out / "frame_0001.png").read_bytes() == b"old"
    assert not (out / "frame_0000.png").exists()   # nothing rendered before the check
    rc = cli.main(["animate", str(SPOT_FLOOR), "--frames", "2", "--res", "8x8", "--spp", "1", "-o", str(out), "--force"])
    assert rc == 0


@pytest.mark.parametrize("argv, words", [
    ([str(POINT), "--frames", "2"], ("no spot light",)),
    ([str(SPOT_FLOOR), "--frames", "0"], ("frame count", "positive")),
    ([str(SPOT_FLOOR), "--frames", "2", "--axis", "0,0,0"], ("rotation axis",)),
])
def test_animate_errors_are_one_line(tmp_path, capsys, argv, words):
    rc = cli.main(["animate", *argv, "-o", str(tmp_path / "f"), "--res", "8x8", "--spp", "1"])
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.startswith("airlight: error:")]
    assert rc == 2 and len(lines) == 1, err
    for w in words:
        assert w in lines[0], lines[0]


# ---------------------------------------------------------------------------------------------
# a light whose ray set is empty, or one ray, in the first frame
# ---------------------------------------------------------------------------------------------
def _spot_pose(origin, axis):
    up = [0.0, 1.0, 0.0] if abs(axis[1]) < 0.9 else [1.0, 0.0, 0.0]
    return mi.Transform4f(mi.ScalarTransform4f().look_at(origin, np.add(origin, axis).tolist(), up).matrix)


def test_a_light_reaching_no_ray_or_one_ray_compiles_nothing_later():
    """A 2x2 film of pixel-centre rays and one narrow spot posed so that it lights none of them, then
    exactly one, then all four, then none again: every kernel is compiled in the first frame (the
    per-light kernel is traced even for an empty or one-ray set). ``degree`` 11 keeps the kernels
    apart from those of every other test in the process."""
    import drjit as dr
    scene = mi.load_dict({
        "type": "scene", "integrator": {"type": "airlight", "degree": 11},
        "fog": {"type": "homogeneous", "id": "fog", "sigma_t": 0.2, "albedo": 0.8},
        "sensor": {"type": "perspective", "fov": 40, "medium": {"type": "ref", "id": "fog"},
                   "film": {"type": "hdrfilm", "width": 2, "height": 2, "rfilter": {"type": "box"}},
                   "sampler": {"type": "stratified", "sample_count": 1, "jitter": False}},
        "beam": {"type": "spot", "cutoff_angle": 5.0, "beam_width": 3.0, "intensity": 100.0}})
    sensor = scene.sensors()[0]

    def pixel_ray(x, y):
        ray, _ = sensor.sample_ray(0.0, 0.0, mi.Point2f(x, y), mi.Point2f(0.5, 0.5))
        return np.array(ray.o, dtype=float).ravel(), np.array(ray.d, dtype=float).ravel()

    o, d0 = pixel_ray(0.25, 0.25)
    _, dc = pixel_ray(0.5, 0.5)
    q = o + 5.0 * d0                       # a point of pixel (0, 0)'s ray
    e = (o + 5.0 * dc) - q
    e -= np.dot(e, d0) * d0
    e /= np.linalg.norm(e)                 # toward the other rays, across this one
    poses = {"none": _spot_pose((o - 100.0 * dc).tolist(), (-dc).tolist()),           # behind the camera
             "one": _spot_pose((q + 0.15 * e).tolist(), (-e).tolist()),              # across ray (0, 0) only
             "all": _spot_pose((o - 1.0 * dc).tolist(), dc.tolist())}                 # all along the view
    lit = {"none": 0, "one": 1, "all": 4}
    params = mi.traverse(scene)
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    try:
        dr.kernel_history()
        compiled = []
        for frame, name in enumerate(["none", "one", "all", "none", "one"]):
            T = poses[name]
            dr.make_opaque(T)
            params["beam.to_world"] = T
            params.update()
            img = np.array(mi.render(scene, spp=1), dtype=float)
            hist = [k for k in dr.kernel_history() if k.get("type") == dr.KernelType.JIT]
            if frame:
                compiled += [(frame, name) for k in hist if not k["cache_hit"]]
            assert np.all(np.isfinite(img))
            assert int((img.sum(axis=-1) > 0).sum()) == lit[name], (name, img.sum(axis=-1))
    finally:
        dr.kernel_history()
        dr.set_flag(dr.JitFlag.KernelHistory, False)
    assert not compiled, f"kernels compiled after the first frame (frame, pose): {compiled}"
