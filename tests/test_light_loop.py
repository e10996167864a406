"""The light loop and per-light occluder culling (issue 15).

* The symbolic loop over a kind of lights (``AirlightIntegrator._light_loops``: stacked parameters,
  the cone interval, ``light_cutoff`` and closed-form shadow gaps decided per ray in one kernel) and
  the loop over lights of surface lighting give the image of one traced kernel per light, to float32
  rounding, on the shipped multi-light and shadow scenes.
* Kernel launches per frame do not grow with the number of lights.
* A spot only meets the occluders in its cone (``shadows.Occluders.for_light``): the cone test of
  covering balls against sampled ball surfaces, and renders with culling equal those without it for
  an occluder just outside and just inside the cone.
"""
from __future__ import annotations

import math
from pathlib import Path

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

import mitsuba_airlight
from mitsuba_airlight.model import shadows
from mitsuba_airlight.tools.bench import fog_lights_scene, kernel_launches

mitsuba_airlight.register("llvm_ad_rgb")

from mitsuba_airlight.integrators import common  # noqa: E402

SCENES = Path(__file__).resolve().parent.parent / "scenes"


def _per_light(integrator):
    """The integrator forced onto one traced kernel per light (the path gradients take)."""
    integrator._light_loops = lambda mm, wl: ([], list(mm.lights))
    integrator.loops_lights = lambda wl: False
    return integrator


def _render(scene, integrator, spp=1):
    return np.array(mi.render(scene, integrator=integrator, spp=spp, seed=0))


@pytest.mark.parametrize("name", ["street", "lighthouse", "shafts_window", "shafts_street", "chromatic"])
def test_light_loop_matches_one_kernel_per_light(name):
    scene = mi.load_file(str(SCENES / f"{name}.xml"), res_x=48, res_y=48, spp=1)
    looped = _render(scene, mi.load_dict({"type": "airlight"}))
    single = _render(scene, _per_light(mi.load_dict({"type": "airlight"})))
    assert np.all(np.isfinite(looped))
    assert np.linalg.norm(looped - single) <= 1e-6 * np.linalg.norm(single)
    assert np.abs(looped - single).max() <= 1e-5 * np.abs(single).max()


def test_light_loop_with_light_cutoff_matches_one_kernel_per_light():
    scene = mi.load_file(str(SCENES / "street.xml"), res_x=48, res_y=48, spp=1)
    props = {"type": "airlight", "light_cutoff": 0.5}
    looped = _render(scene, mi.load_dict(props))
    single = _render(scene, _per_light(mi.load_dict(props)))
    full = _render(scene, mi.load_dict({"type": "airlight"}))
    assert np.linalg.norm(looped - single) <= 1e-6 * np.linalg.norm(single)
    assert np.linalg.norm(looped - full) > 0        # the cutoff culled something


def test_launches_per_frame_do_not_grow_with_lights():
    counts = []
    for n in (2, 16):
        scene = fog_lights_scene(n, 32)
        integ = mi.load_dict({"type": "airlight"})
        mi.render(scene, integrator=integ, spp=1)
        counts.append(kernel_launches(lambda: mi.render(scene, integrator=integ, spp=1)))
    assert counts[1] == counts[0], counts
    assert counts[1] <= 8


def _spot_scene(centre_angle_deg):
    """A spot (cutoff 20 deg, pointing down -z) in fog and a box (half-size 0.15) whose centre lies 2
    units from it, ``centre_angle_deg`` off its axis, seen by a camera from the side."""
    a = math.radians(centre_angle_deg)
    c = [2.0 * math.sin(a), 0.0, -2.0 * math.cos(a)]
    return mi.load_dict({
        "type": "scene",
        "fog": {"type": "homogeneous", "id": "fog", "sigma_t": 0.3, "albedo": 0.9,
                "phase": {"type": "hg", "g": 0.3}},
        "sensor": {"type": "perspective", "fov": 50, "medium": {"type": "ref", "id": "fog"},
                   "to_world": mi.ScalarTransform4f().look_at(origin=[0, 5, -2], target=[0, 0, -2], up=[0, 0, 1]),
                   "film": {"type": "hdrfilm", "width": 32, "height": 32}},
        "spot": {"type": "spot", "cutoff_angle": 20.0, "beam_width": 15.0,
                 "to_world": mi.ScalarTransform4f().look_at(origin=[0, 0, 0], target=[0, 0, -1], up=[0, 1, 0]),
                 "intensity": {"type": "rgb", "value": [20.0, 20.0, 20.0]}},
        "box": {"type": "cube", "to_world": mi.ScalarTransform4f().translate(c).scale(0.15),
                "bsdf": {"type": "diffuse"}},
    })


#: centre angle of a box whose bounding ball stays 0.5 deg outside the 20 deg cone
OUTSIDE = 20.5 + math.degrees(math.asin(0.15 * math.sqrt(3.0) / 2.0))


@pytest.mark.parametrize("angle, kept", [(OUTSIDE, False), (20.0, True)])
def test_spot_culls_only_occluders_outside_its_cone(angle, kept):
    scene = _spot_scene(angle)
    integ = mi.load_dict({"type": "airlight"})
    img = _render(scene, integ)
    lm = integ.model(scene).lights[0]
    assert bool(integ.occluders_of(lm).any) == kept
    uncut = mi.load_dict({"type": "airlight"})
    uncut.occluders_of = lambda lm: uncut._occluders       # every occluder for every light
    ref = _render(scene, uncut)
    assert np.linalg.norm(img - ref) <= 1e-6 * np.linalg.norm(ref)
    if kept:       # the box (across the cone's edge) shadows part of the beam: culling it would show
        free = _render(scene, mi.load_dict({"type": "airlight", "shadows": False}))
        assert np.linalg.norm(free - ref) > 1e-3 * np.linalg.norm(ref)


def test_street_lamps_keep_only_the_road():
    scene = mi.load_file(str(SCENES / "street.xml"), res_x=8, res_y=8)
    integ = scene.integrator()
    mi.render(scene, spp=1)
    for lm in integ.model(scene).lights:
        occ = integ.occluders_of(lm)
        assert occ.sampled is None and len(occ.convex) == 1, lm.name   # the poles stand outside every cone


def test_cone_test_of_balls_against_sampled_surfaces():
    rng = np.random.default_rng(3)
    sphere = rng.normal(size=(4000, 3))
    sphere /= np.linalg.norm(sphere, axis=1, keepdims=True)
    for _ in range(300):
        p = rng.normal(size=3)
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        cutoff = rng.uniform(0.05, 1.5)
        c = rng.normal(size=3) * 2
        r = rng.uniform(0.01, 0.5)
        pts = c + r * sphere
        v = pts - p
        ang = np.arccos(np.clip(v @ axis / np.linalg.norm(v, axis=1), -1, 1))
        inside_sampled = bool(np.any(ang <= cutoff)) or np.linalg.norm(c - p) <= r
        meets = shadows.balls_meet_cone(c[None], np.array([r]), p, axis, cutoff)
        if inside_sampled:
            assert meets                                  # never culls a ball that reaches the cone
        elif not meets:
            continue
        else:                                             # kept: within the margin and sampling gap
            assert np.min(ang) <= cutoff + shadows.CONE_MARGIN + 0.05


def test_stacking_leaves_each_lights_parameters_alone():
    """``lanes.stacked`` widens copies: each light's own parameters (an emitter's intensity, a Color3f
    of literals) keep their width, so the parameters made once per render serve the volume and the
    surface loops alike (widened as ``x + zeros``, Dr.Jit 1.5 widened such an input in place), and the
    stack holds each light's values in its own entry."""
    from mitsuba_airlight.model.lanes import stacked
    scene = mi.load_file(str(SCENES / "lighthouse.xml"), res_x=8, res_y=8, spp=1)
    model = mi.load_dict({"type": "airlight"}).model(scene)
    spots = [lm for lm in model.lights if lm.is_spot]
    prms = [lm.light_params(mi.Color0f()) for lm in spots]
    before = [np.array(q.I0).ravel() for q in prms]
    out = np.array(stacked([q.I0 for q in prms]))
    assert [dr.width(q.I0) for q in prms] == [1] * len(prms)
    for j, b in enumerate(before):
        assert np.array_equal(np.array(prms[j].I0).ravel(), b) and np.array_equal(out[:, j], b)


def test_packed_stacks_read_back_what_plain_gathers_read():
    """``lanes.Packed`` (the light loops' packet gathers): for a tree of mixed leaves (Point3f, Color3f,
    Float, a mask, a double-precision value, None, 7 float32 values per entry: two packets, one padded)
    every lane reads the entry at its index, the same as a gather per value, from stacked arrays and
    from per-entry width-1 values; with a gradient tracked nothing is packed."""
    from mitsuba_airlight.model.lanes import Packed, gathered, stacked
    n = 5
    rng = np.random.default_rng(3)
    entries = [[mi.Point3f(*rng.normal(size=3).tolist()), mi.Color3f(*rng.random(3).tolist()), mi.Float(rng.normal()),
                mi.Bool(bool(j % 2)), mi.Float64(rng.normal()), None] for j in range(n)]
    tree = [stacked([e[k] for e in entries]) if k < 5 else None for k in range(6)]
    idx = mi.UInt32([4, 0, 3, 3, 1, 2, 0])
    want = gathered(tree, idx)
    for packed in (Packed.of(tree), Packed.of_entries(entries, tree)):
        assert packed.flat is not None and packed.per == 2
        got = packed.gather(idx)
        assert got[5] is None and type(got[0]) is mi.Point3f and type(got[1]) is mi.Color3f
        for a, b in zip(got[:5], want[:5]):
            assert np.array_equal(np.array(a), np.array(b)), (a, b)
    g = mi.Float(tree[2])
    dr.enable_grad(g)
    assert Packed.of([g]).flat is None


def test_light_stacks_and_occluders_kept_while_nothing_changes(monkeypatch):
    """Across renders the lights' stacks (``scene.stack_lights``), the occluders' setups and the
    occluders' refresh are made again only where a light's or an occluder's parameters changed
    (``params.kept_unchanged``): an unchanged second frame stacks nothing and keeps the occluders, and
    after a lamp's intensity and a pole's pose are changed through another traversal the image equals
    that of a freshly loaded scene given the same changes."""
    from mitsuba_airlight.model import scene as scene_model
    made = []
    real = scene_model._stacked_params
    monkeypatch.setattr(scene_model, "_stacked_params", lambda *a: made.append(1) or real(*a))

    def load():
        return mi.load_file(str(SCENES / "street.xml"), res_x=12, res_y=12)

    def change(scene):
        p = mi.traverse(scene)
        p["lamp_l3.intensity.value"] = p["lamp_l3.intensity.value"] * 3.0
        pole = next(k for k in p.keys() if k.endswith("to_world") and p.properties[k][2].class_name() == "Cylinder")
        p[pole] = mi.Transform4f().translate([0.4, 0.0, 0.0]) @ p[pole]
        p.update()

    scene = load()
    integ = scene.integrator()
    _render(scene, integ)
    occ, shares = integ._occluders, integ._light_occluders
    made.clear()
    first = _render(scene, integ)
    assert not made and integ._occluders is occ and integ._light_occluders is shares
    change(scene)
    got = _render(scene, integ)
    assert made and integ._light_occluders is not shares
    fresh = load()
    change(fresh)
    want = _render(fresh, fresh.integrator())
    assert not np.array_equal(got, first) and np.allclose(got, want, rtol=1e-6, atol=1e-7 * want.max())


@pytest.mark.parametrize("frozen", [True, False], ids=["replayed", "traced"])
@pytest.mark.parametrize("name", ["lighthouse", "street"])
def test_unchanged_frame_launches_what_the_floor_launches(name, frozen, monkeypatch):
    """An unchanged frame (the second render) of the shipped multi-light scenes with occluders
    launches as many kernels as the floor integrator's frame (the light stacks and the occluders'
    setups, a kernel each when made, are kept across renders: ``params.kept_unchanged``; the
    lighthouse launched 13 a frame, the street 9), and 2 more where its medium segment is replayed
    from a recording (``common.FREEZE_SEGMENTS``): the segment's inputs and its radiance, the kept
    stacks handed to the recording as inputs, not made again in it (6 more kernels on the lighthouse)."""
    monkeypatch.setattr(common, "FREEZE_SEGMENTS", frozen)
    scene = mi.load_file(str(SCENES / f"{name}.xml"), res_x=16, res_y=16)
    integ = scene.integrator()
    floor = mi.load_dict({"type": "floor"})
    # (first frames under the kernel history too: Dr.Jit's flags are part of a recording's key)
    kernel_launches(lambda: mi.render(scene, spp=1))
    kernel_launches(lambda: mi.render(scene, integrator=floor, spp=1))
    n = kernel_launches(lambda: mi.render(scene, integrator=integ, spp=1))
    n_floor = kernel_launches(lambda: mi.render(scene, integrator=floor, spp=1))
    assert n == n_floor + (2 if frozen else 0), (n, n_floor)
    assert integ.segment_recordings() == (1 if frozen else 0)
