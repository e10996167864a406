"""Lights outside the fog they light (issue 17): light paths that cross media, vacuum and boundaries.

A light reaches a point of medium B through whatever lies on the straight path between them; the model
writes that path's transmittance as e^{-sigma_B r} G (model/scene.py: ``light_path_excess``) and the
residual fit carries G with the phase and intensity. Checked here:

* per ray, against a float64 reference that integrates the piecewise transmittance directly (the light
  path clipped against the boxes in numpy, the integrand summed by adaptive Gauss-Kronrod): a box lit
  from outside, a lamp in vacuum, a lamp inside another box, nested boxes;
* images against volpath (max_depth 2) with test_integrator's criteria (4 sigma on >= 99 % of the
  pixels, means within 4 standard errors): a fog box lit by an outside spot (camera outside; rgb
  sigma_t), two boxes lit by a lamp inside one of them, a point lamp in vacuum between two fog boxes,
  nested media (a denser box inside fog), and one of these with an occluder;
* the coupling: which (light, medium) pairs are traced, and that a fog box with its lamp inside keeps
  the direct path (no G).
"""
from __future__ import annotations

import numpy as np
import pytest

import drjit as dr
import mitsuba as mi

from mitsuba_airlight.tools.render import ensure_variant, render

ensure_variant("llvm_ad_rgb")

import mitsuba_airlight  # noqa: E402,F401
from test_integrator import assert_agrees  # noqa: E402

T = mi.ScalarTransform4f


def box_medium(mid, sigma_t, albedo=0.8, g=0.0):
    m = {"type": "homogeneous", "sigma_t": sigma_t, "albedo": albedo}
    if g:
        m["phase"] = {"type": "hg", "g": g}
    m["id"] = mid
    return m


def fog_box(mid, centre, half, exterior=None):
    """A null-BSDF cube of medium ``mid`` (interior), [centre - half, centre + half]."""
    shape = {"type": "cube", "bsdf": {"type": "null"},
             "to_world": T().translate(list(centre)).scale(list(np.broadcast_to(half, 3).astype(float))),
             "interior": {"type": "ref", "id": mid}}
    if exterior:
        shape["exterior"] = {"type": "ref", "id": exterior}
    return shape


def cam(res=24, origin=(0.0, 0.5, 6.0), target=(0.0, 0.0, 0.0), fov=50, medium=None):
    s = {"type": "perspective", "fov": fov, "to_world": T().look_at(list(origin), list(target), [0, 1, 0]),
         "film": {"type": "hdrfilm", "width": res, "height": res, "rfilter": {"type": "box"}},
         "sampler": {"type": "independent"}}
    if medium:
        s["medium"] = {"type": "ref", "id": medium}
    return s


SCENES = {
    # a fog box (rgb sigma_t, HG 0.4) lit by a spot outside it; camera outside
    "box_outside_spot": lambda: {
        "fog": box_medium("fog", {"type": "rgb", "value": [0.9, 0.6, 0.35]}, g=0.4),
        "box": fog_box("fog", (0, 0, 0), 1.0),
        "lamp": {"type": "spot", "intensity": 60.0, "cutoff_angle": 30.0, "beam_width": 20.0,
                 "to_world": T().look_at([-2.5, 2.2, 0.5], [0.0, 0.0, 0.0], [0, 1, 0])},
        "sensor": cam()},
    # two boxes of different sigma_t, the only lamp inside box A
    "two_boxes_lamp_in_a": lambda: {
        "a": box_medium("a", 0.8), "b": box_medium("b", 0.3, albedo=0.9),
        "box_a": fog_box("a", (-1.1, 0, 0), 0.9), "box_b": fog_box("b", (1.3, 0, 0), (0.9, 1.0, 0.9)),
        "lamp": {"type": "point", "position": [-1.2, 0.2, 0.1], "intensity": 8.0},
        "sensor": cam(origin=(0.3, 0.8, 6.5))},
    # a point lamp in vacuum between two fog boxes
    "lamp_between_boxes": lambda: {
        "a": box_medium("a", 0.6, g=0.3), "b": box_medium("b", 1.2),
        "box_a": fog_box("a", (-1.5, 0, 0), 0.8), "box_b": fog_box("b", (1.5, 0, 0), 0.8),
        "lamp": {"type": "point", "position": [0.0, 0.3, 0.2], "intensity": 6.0},
        "sensor": cam(origin=(0.0, 1.0, 6.5))},
    # nested media: a denser box inside fog, the camera and the lamp in the fog
    "nested_box": lambda: {
        "fog": box_medium("fog", 0.25, g=0.5), "dense": box_medium("dense", 2.0, albedo=0.9),
        "inner": fog_box("dense", (0.3, -0.1, -0.4), 0.6, exterior="fog"),
        "lamp": {"type": "point", "position": [-1.2, 0.9, -0.6], "intensity": 6.0},
        "sensor": cam(origin=(0.5, 0.4, 4.5), medium="fog")},
}
OCCLUDED = ("lamp_between_boxes", {"ball": {"type": "sphere", "center": [0.9, 0.3, 0.2], "radius": 0.25,
                                            "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.0, 0.0, 0.0]}}}})


#: the per-ray scenes as the float64 reference sees them: boxes (to_world, sigma_t, sigma_s, g), the
#: ambient (sigma_t, sigma_s, g), the lamp (position, intensity), the camera origin and its medium
def _box(centre, half):
    return np.array(T().translate(list(centre)).scale(list(np.broadcast_to(half, 3).astype(float))).matrix,
                    float).reshape(4, 4)


RAY_SCENES = {
    "two_boxes_lamp_in_a": dict(boxes=[(_box((-1.1, 0, 0), 0.9), 0.8, 0.64, 0.0),
                                       (_box((1.3, 0, 0), (0.9, 1.0, 0.9)), 0.3, 0.27, 0.0)],
                                ambient=(0.0, 0.0, 0.0), lamp=([-1.2, 0.2, 0.1], 8.0), origin=(0.3, 0.8, 6.5)),
    "lamp_between_boxes": dict(boxes=[(_box((-1.5, 0, 0), 0.8), 0.6, 0.48, 0.3), (_box((1.5, 0, 0), 0.8), 1.2, 0.96, 0.0)],
                               ambient=(0.0, 0.0, 0.0), lamp=([0.0, 0.3, 0.2], 6.0), origin=(0.0, 1.0, 6.5)),
    "nested_box": dict(boxes=[(_box((0.3, -0.1, -0.4), 0.6), 2.0, 1.8, 0.0)], ambient=(0.25, 0.2, 0.5),
                       lamp=([-1.2, 0.9, -0.6], 6.0), origin=(0.5, 0.4, 4.5)),
}
#: per-ray bound against the float64 reference, relative to the ray's value: the kinks of G where the
#: face a light path enters a box by changes are not split (measured worst: 3.7e-4, 5.0e-4, 4.8e-5;
#: medians 5.7e-5, 5.5e-5, 7.1e-6)
RAY_RTOL = 2e-3


def scene_of(name, integrator, extra=None):
    return mi.load_dict({"type": "scene", **SCENES[name](), **(extra or {}), "integrator": integrator})


@pytest.mark.parametrize("name", list(SCENES) + ["occluded"])
def test_agrees_with_volpath(name):
    extra = None
    if name == "occluded":
        name, extra = OCCLUDED
    # airlight at 256 spp: its noise here is the pixel footprint over the boxes' sharp bright edges
    a = render(scene_of(name, {"type": "airlight"}, extra), spp=256, passes=16, progress=False)
    v = render(scene_of(name, {"type": "volpath", "max_depth": 2}, extra), spp=16 * 256, passes=16, progress=False)
    print(name, "airlight mean", a.image.mean(), "volpath", v.image.mean())
    assert a.image.mean() > 0
    assert_agrees(name, a, v)


def _trace(scene, o, d):
    n = len(d)
    ray = mi.Ray3f(mi.Point3f(*np.tile(np.asarray(o, np.float32), (n, 1)).T), mi.Vector3f(*np.asarray(d, np.float32).T))
    sampler = mi.load_dict({"type": "independent"})
    sampler.seed(0, n)
    L, _, _ = scene.integrator().sample(scene, sampler, ray, scene.sensors()[0].get_medium(), True)
    return np.asarray(L[0], dtype=np.float64)


@pytest.mark.parametrize("name", list(RAY_SCENES))
def test_rays_against_float64_piecewise_transmittance(name):
    """Camera rays through the boxes (and past them), integrator.sample against reference.media (the
    light path's and the camera path's optical depths summed over the media they cross, in numpy):
    every ray within RAY_RTOL of its float64 value; rays that miss every box exactly 0."""
    from mitsuba_airlight.reference.media import Box, inscatter_boxes
    spec = RAY_SCENES[name]
    boxes = [Box(m, st, ss, g) for m, st, ss, g in spec["boxes"]]
    scene = scene_of(name, {"type": "airlight"})
    rng = np.random.default_rng(11)
    lo = np.min([b.m[:3, 3] - np.abs(b.m[:3, :3]).sum(1) for b in boxes], axis=0)
    hi = np.max([b.m[:3, 3] + np.abs(b.m[:3, :3]).sum(1) for b in boxes], axis=0)
    o = np.asarray(np.asarray(spec["origin"], np.float32), float)
    targets = rng.uniform(lo, hi, (48, 3))
    d = targets - o
    d = np.asarray((d / np.linalg.norm(d, axis=1)[:, None]).astype(np.float32), float)
    d /= np.linalg.norm(d, axis=1)[:, None]
    got = _trace(scene, o, d)
    p, I = spec["lamp"]
    t_max = 40.0 if spec["ambient"][0] == 0 else 200.0
    ref = np.array([inscatter_boxes(o, di, t_max, p, I, boxes, spec["ambient"]) for di in d])
    lit = ref > 0
    assert np.all(got[~lit] == 0.0) and lit.sum() >= 24      # rays that miss every box see nothing
    rel = np.abs(got[lit] - ref[lit]) / ref[lit]
    print(name, "rays", lit.sum(), "worst rel. error", rel.max(), "median", np.median(rel))
    assert rel.max() <= RAY_RTOL


def _sigma_t_gradient_against_fd(name, key, scene_camera=False):
    """(forward-mode d image / d sigma_t of medium ``key``, its Richardson-extrapolated central
    differences at steps 1 % and 2 % of the value), 16x16, fixed pixel positions; the default
    camera, or the scene's pose and medium (``scene_camera``)."""
    cam_ = cam(res=16)
    d = SCENES[name]()
    cam_["sampler"] = {"type": "stratified", "sample_count": 1, "jitter": False}
    if scene_camera:
        cam_["to_world"] = d["sensor"]["to_world"]
        if "medium" in d["sensor"]:
            cam_["medium"] = d["sensor"]["medium"]
    d["sensor"] = cam_
    scene = mi.load_dict({"type": "scene", **d, "integrator": {"type": "airlight"}})
    params = mi.traverse(scene)
    key = f"{key}.sigma_t.value.value"
    base = float(np.asarray(params[key]).ravel()[0])

    def put(v, grad=False):
        x = mi.Float(v)
        dr.make_opaque(x)
        params[key] = x
        if grad:
            dr.enable_grad(params[key])
        params.update()
    try:
        put(base, True)
        dr.set_grad(params[key], 1.0)
        img = mi.render(scene, params, spp=1)
        dr.forward_to(img)
        g = np.asarray(dr.grad(img), float)
        dr.disable_grad(params[key])
        diff = {}
        for h in (0.01, 0.02):
            put(base * (1 + h))
            up = np.asarray(mi.render(scene, spp=1), float)
            put(base * (1 - h))
            diff[h] = (up - np.asarray(mi.render(scene, spp=1), float)) / (2 * h * base)
    finally:
        put(base)
    return g, (4 * diff[0.01] - diff[0.02]) / 3


@pytest.mark.parametrize("medium", ["a", "b"])
def test_sigma_t_gradient_of_every_medium_on_the_light_path(medium):
    """d image / d sigma_t of box A (the lamp's; it enters box B's pixels only through G) and of box B,
    forward mode against Richardson-extrapolated central differences (steps 1 % and 2 % of the value):
    every pixel within 1e-3 of the largest derivative (measured: 1.6e-5 for A), and A's derivative on
    the right half of the image (box B) is not zero: it comes through the light path."""
    g, fd = _sigma_t_gradient_against_fd("two_boxes_lamp_in_a", medium)
    err = float(np.abs(g - fd).max() / np.abs(fd).max())
    print(medium, "sigma_t: worst pixel error / largest", err, "box B half", g[:, 8:].sum(), fd[:, 8:].sum())
    assert np.all(np.isfinite(g)) and err <= 1e-3
    if medium == "a":
        assert abs(fd[:, 8:].sum()) > 0.01 * np.abs(fd).sum() and np.sign(g[:, 8:].sum()) == np.sign(fd[:, 8:].sum())


def test_sigma_t_gradient_through_the_camera_transmittance():
    """nested_box, d image / d sigma_t of the fog the camera sits in: the dense box's stretch is seen
    through the fog's transmittance T_cam, and its radiance (lit through the fog: compacted lanes,
    scattered back) times dT_cam is part of the derivative, so that stretch's scatter must carry the
    radiance's value in the derivative pass (``AnalyticBase._derivatives_only``). Forward mode
    against central differences as above: every pixel within 1e-3 of the largest derivative."""
    g, fd = _sigma_t_gradient_against_fd("nested_box", "fog", scene_camera=True)
    err = float(np.abs(g - fd).max() / np.abs(fd).max())
    print("fog sigma_t: worst pixel error / largest", err)
    assert np.all(np.isfinite(g)) and err <= 1e-3


def test_coupling_of_lights_and_media():
    """Which (light, medium) pairs are traced: a fog box with its lamp inside and no other boundary keeps
    the direct path (G = 1: the exact isotropic kernel); with a second box, a lamp in box A lights both
    boxes through G (a path inside A is not known to stay clear of B without looking); a lamp in vacuum
    lights both boxes through G."""
    from mitsuba_airlight.model.scene import SceneModel
    single = SceneModel(mi.load_dict({"type": "scene", "fog": box_medium("fog", 0.5), "box": fog_box("fog", (0, 0, 0), 1.0),
                                      "lamp": {"type": "point", "position": [0.1, 0.2, 0.0], "intensity": 1.0},
                                      "sensor": cam()}))
    (mm,) = single.media
    assert [lm.name for lm in mm.lights] == ["'lamp' (PointLight)"] and not mm.lit_through(mm.lights[0])
    for name, lit_through in (("two_boxes_lamp_in_a", {"a": True, "b": True}),
                              ("lamp_between_boxes", {"a": True, "b": True})):
        model = SceneModel(scene_of(name, {"type": "airlight"}))
        for mm in model.media:
            assert len(mm.lights) == 1, (name, mm.name)
            assert mm.lit_through(mm.lights[0]) == lit_through[mm.medium.id()], (name, mm.name)


@pytest.mark.parametrize("case", ["nested", "not_convex"])
def test_boundaries_outside_the_model_are_refused_by_name(case):
    """Light paths through boundaries the model does not follow (a box inside another box: media with
    different outsides; a boundary that is not a closed convex shape) raise a SceneError naming the
    shape and the reason, and with unsupported="ignore" render each light's own medium only, listed."""
    from mitsuba_airlight.errors import SceneError
    from mitsuba_airlight.model.scene import SceneModel
    d = {"outer": box_medium("outer", 0.3), "inner_m": box_medium("inner_m", 1.0),
         "lamp": {"type": "point", "position": [1.2, 0.0, 0.0], "intensity": 3.0}, "sensor": cam()}
    if case == "nested":
        d["box"] = fog_box("outer", (0, 0, 0), 2.0)
        d["inner"] = fog_box("inner_m", (-0.5, 0, 0), 0.5, exterior="outer")
        words = "different media outside them"
    else:
        d["box"] = fog_box("outer", (0, 0, 0), 2.0)
        d["disk"] = {"type": "disk", "bsdf": {"type": "null"}, "interior": {"type": "ref", "id": "inner_m"},
                     "to_world": T().translate([3.0, 0, 0])}
        words = "is not a closed convex shape"
    scene = mi.load_dict({"type": "scene", **d})
    with pytest.raises(SceneError, match=words):
        SceneModel(scene)
    model = SceneModel(scene, unsupported="ignore")
    assert model.ignored and words in model.ignored[0]
