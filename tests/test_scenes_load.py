"""Every scene in scenes/ respects the analytic model's constraints, loads, and renders at 16x16."""
from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest

from mitsuba_airlight.tools.render import ensure_variant, load_scene_info, render

ensure_variant("llvm_ad_rgb")  # sets the variant and registers the package's plugins

SCENES_DIR = Path(__file__).resolve().parent.parent / "scenes"
SCENES = sorted(SCENES_DIR.glob("*.xml"))
EXPECTED = {"lighthouse", "point_fog", "hg_halo", "spot_floor", "chromatic", "fog_box", "street", "thick", "thin"}

# Integrators the scenes/commands are exercised with: the ground truth and ours.
INTEGRATORS = ["volpath", "airlight"]


def test_all_expected_scenes_present():
    assert {p.stem for p in SCENES} >= EXPECTED


def test_readme_lists_every_scene():
    text = (SCENES_DIR / "README.md").read_text()
    for p in SCENES:
        assert f"`{p.name}`" in text, p.name


@pytest.mark.parametrize("path", SCENES, ids=lambda p: p.stem)
def test_scene_follows_model_constraints(path):
    root = ET.parse(path).getroot()
    assert root.tag == "scene" and root.get("version") == "3.0.0"
    defaults = {d.get("name"): d.get("value") for d in root.iter("default")}
    for name in ("spp", "res_x", "res_y"):
        assert name in defaults, f"missing <default name='{name}'>"
    integrators = root.findall("integrator")
    assert len(integrators) == 1 and integrators[0].get("type") == "airlight"
    # point / spot lights only: no area lights, no environment
    assert {e.get("type") for e in root.iter("emitter")} <= {"point", "spot"}
    assert root.findall(".//emitter") and not root.findall(".//shape/emitter")
    # homogeneous media with isotropic / HG phase
    media = root.findall("medium")
    assert media and all(m.get("type") == "homogeneous" for m in media)
    for m in media:
        assert {p.get("type") for p in m.iter("phase")} <= {"isotropic", "hg"}
    # a sensor inside a medium refers to a medium declared before it
    order = list(root)
    for sensor in root.findall("sensor"):
        for ref in sensor.findall("ref"):
            if ref.get("name") == "medium":
                decl = [m for m in media if m.get("id") == ref.get("id")]
                assert decl and order.index(decl[0]) < order.index(sensor)
    # simple surfaces only
    bsdfs = {b.get("type") for b in root.iter("bsdf")}
    assert bsdfs <= {"diffuse", "null"}, bsdfs


@pytest.mark.parametrize("integrator", INTEGRATORS)
@pytest.mark.parametrize("path", SCENES, ids=lambda p: p.stem)
def test_scene_renders_16x16(path, integrator):
    scene, info = load_scene_info(path, integrator=integrator, spp=4, res=(16, 16))
    assert info.resolution == (16, 16) and info.spp == 4
    res = render(scene, 4, progress=False)
    img = res.image
    assert img.shape == (16, 16, 3)
    assert np.all(np.isfinite(img)) and np.all(img >= 0)
    assert img.max() > 0, "black image"


def test_default_resolutions():
    """256x256 by default; the lighthouse is wide."""
    for path in SCENES:
        d = {x.get("name"): x.get("value") for x in ET.parse(path).getroot().iter("default")}
        expected = ("512", "288") if path.stem == "lighthouse" else ("256", "256")
        assert (d["res_x"], d["res_y"]) == expected, path.name


# ---------------------------------------------------------------------------------------------
# no volumetric shadow in view: airlight does not model geometry shadowing the fog (its surfaces get
# shadow rays, its fog does not), so no fog point the camera sees may be shadowed from a light
# ---------------------------------------------------------------------------------------------
def _np3(x):
    return np.array(x, dtype=np.float64).reshape(3, -1).T


def _mi3(cls, a):
    import mitsuba as mi

    return cls(*[mi.Float(np.ascontiguousarray(a[:, k], dtype=np.float32)) for k in range(3)])


def _walk(scene, o, d, dist=None):
    """Follow ``o + t d`` through null-BSDF medium boundaries (at most 8): the distance to the first
    other surface (inf if none) and the number of null boundaries crossed before ``dist``."""
    import mitsuba as mi

    n = len(d)
    o = np.broadcast_to(o, d.shape).copy()
    dist = np.full(n, np.inf) if dist is None else dist
    t_hit, t_acc, count = np.full(n, np.inf), np.zeros(n), np.zeros(n, int)
    alive = np.ones(n, bool)
    for _ in range(8):
        idx = np.nonzero(alive)[0]
        if not len(idx):
            break
        si = scene.ray_intersect(mi.Ray3f(_mi3(mi.Point3f, o[idx]), _mi3(mi.Vector3f, d[idx])))
        t, valid = np.array(si.t, dtype=np.float64), np.array(si.is_valid())
        null = np.array(mi.has_flag(si.bsdf().flags(), mi.BSDFFlags.Null)) & valid
        hit = valid & ~null
        t_hit[idx[hit]] = t_acc[idx[hit]] + t[hit]
        count[idx[null & (t_acc[idx] + t < dist[idx])]] += 1
        alive[:] = False
        alive[idx[null]] = True
        step = t[null] + 1e-4
        o[idx[null]] += d[idx[null]] * step[:, None]
        t_acc[idx[null]] += step
    return t_hit, count


def _cone_directions(axis, cutoff_deg, n, rng):
    """``n`` directions uniform in solid angle within ``cutoff_deg`` of ``axis`` (180: the sphere)."""
    c = rng.uniform(math.cos(math.radians(cutoff_deg)), 1.0, n)
    phi = rng.uniform(0, 2 * math.pi, n)
    s = np.sqrt(np.maximum(0.0, 1 - c * c))
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    u = np.cross(a, [1.0, 0, 0] if abs(a[0]) < 0.9 else [0, 1.0, 0])
    u /= np.linalg.norm(u)
    v = np.cross(a, u)
    return (c[:, None] * a + (s * np.cos(phi))[:, None] * u + (s * np.sin(phi))[:, None] * v)


def visible_shadowed_fog(scene, n=4000, seed=1):
    """Fog points in the camera's view that geometry shadows from a light: for each light, rays in its
    cone (a sphere for a point light) up to their first opaque hit, then points 1 cm .. 1 km beyond it
    (shadowed from that light); one counts if the camera sees it (inside the film, nothing opaque in
    between) and it lies in a medium. Returns ``[(light id, number of points, an example)]``."""
    import drjit as dr
    import mitsuba as mi

    rng = np.random.default_rng(seed)
    sensor = scene.sensors()[0]
    w, h = (int(x) for x in sensor.film().size())
    cam = np.array(sensor.world_transform().matrix).reshape(4, 4)[:3, 3].astype(np.float64)
    cam_in_fog = sensor.get_medium() is not None
    out = []
    for e in scene.emitters():
        ds, _ = e.sample_direction(dr.zeros(mi.Interaction3f), mi.Point2f(0.5, 0.5))
        p = _np3(ds.p)[0]
        if e.class_name() == "SpotLight":
            axis = np.array(e.world_transform().matrix).reshape(4, 4)[:3, 2]
            cutoff = float(np.array(mi.traverse(e)["cutoff_angle"]).ravel()[0])
        else:
            axis, cutoff = (0.0, 0.0, 1.0), 180.0
        d = _cone_directions(axis, cutoff, n, rng)
        t = _walk(scene, p, d)[0]
        blocked = np.isfinite(t)
        count, example = 0, None
        for s in (0.01, 0.1, 0.5, 2.0, 10.0, 50.0, 200.0, 1000.0):
            P = p + d[blocked] * (t[blocked] + s)[:, None]
            if not len(P):
                break
            it = dr.zeros(mi.Interaction3f, len(P))
            it.p = _mi3(mi.Point3f, P)
            dsc, _ = sensor.sample_direction(it, mi.Point2f(0.5, 0.5))
            uv = np.array(dsc.uv, dtype=np.float64).reshape(2, -1).T
            in_view = (np.array(dsc.pdf).ravel() > 0) & (uv[:, 0] >= 0) & (uv[:, 0] <= w) & \
                      (uv[:, 1] >= 0) & (uv[:, 1] <= h)
            dist = np.linalg.norm(P - cam, axis=1)
            dc = (P - cam) / dist[:, None]
            t_hit, crossed = _walk(scene, cam, dc, dist)
            seen = in_view & (t_hit > dist - 1e-3)
            # in a medium: the camera's, unless an odd number of null boundaries lies in between
            in_fog = cam_in_fog ^ (crossed % 2 == 1)
            bad = seen & in_fog
            count += int(bad.sum())
            if bad.any() and example is None:
                example = P[bad][0].round(3).tolist()
        if count:
            out.append((e.id(), count, example))
    return out


@pytest.mark.parametrize("path", SCENES, ids=lambda p: p.stem)
def test_no_fog_in_view_is_shadowed(path):
    """The model's no-volumetric-shadow assumption holds for what the camera sees (at 64x64). Planes a
    light shines on shadow only the fog behind them, which the camera (on the lit side) cannot see; the
    lighthouse's tower is lit from behind the camera so that its shadows hide behind it."""
    scene = load_scene_info(path, integrator="airlight", spp=1, res=(64, 64))[0]
    assert visible_shadowed_fog(scene) == []
