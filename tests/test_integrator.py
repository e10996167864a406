"""The airlight integrator against Mitsuba's volpath (max_depth=2) and the golden rays.

Statistical agreement: volpath renders in 16 independent passes give a per-pixel standard error
(a t-statistic with 15 degrees of freedom: P(|t| > 4) ≈ 0.1 %); airlight's own pixel-jitter noise is
estimated the same way and added in quadrature. Each scene must agree to 4σ on ≥ 99 % of pixels and in
the image mean within 0.5 % (checked against the mean's own standard error).
"""
import math

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

import mitsuba_airlight
from mitsuba_airlight.tools.render import render

import golden

mi.set_variant("llvm_ad_rgb")
mitsuba_airlight.register()

T = mi.ScalarTransform4f


def fog(sigma_t=0.3, albedo=0.8, g=0.0):
    st = sigma_t if isinstance(sigma_t, (list, tuple)) else [sigma_t] * 3
    return {"type": "homogeneous", "sigma_t": {"type": "rgb", "value": st}, "albedo": albedo,
            "phase": {"type": "hg", "g": g} if g else {"type": "isotropic"}}


def camera(res=24, medium=True, origin=(0, 0.3, 5), target=(0, 0, 0), fov=55):
    cam = {"type": "perspective", "fov": fov, "to_world": T().look_at(origin, target, [0, 1, 0]),
           "film": {"type": "hdrfilm", "width": res, "height": res, "rfilter": {"type": "box"}},
           "sampler": {"type": "independent", "sample_count": 16}}
    if medium:
        cam["medium"] = {"type": "ref", "id": "fog"}
    return cam


def floor(y=-1.0):
    return {"type": "rectangle", "to_world": T().translate([0, y, 0]).rotate([1, 0, 0], -90).scale(6),
            "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.6, 0.6, 0.6]}}}


SCENES = {
    "camera_in_fog": lambda: {"fog": fog(0.3), "sensor": camera(),
                              "light": {"type": "point", "position": [0.4, 0.2, 0], "intensity": 3.0}},
    "hg_0.7": lambda: {"fog": fog(0.25, g=0.7), "sensor": camera(),
                       "light": {"type": "point", "position": [0.3, 0.1, -0.5], "intensity": 3.0}},
    "spot_floor": lambda: {
        "fog": fog(0.2, g=0.3), "sensor": camera(), "floor": floor(),
        "spot": {"type": "spot", "to_world": T().look_at([0, 1.5, 0], [0.3, -1, 0], [0, 0, 1]),
                 "intensity": 8.0, "cutoff_angle": 30, "beam_width": 20}},
    "chromatic": lambda: {
        "fog": fog([0.15, 0.3, 0.5], albedo=0.9), "sensor": camera(), "floor": floor(),
        "a": {"type": "point", "position": [-0.8, 0.2, 0], "intensity": {"type": "rgb", "value": [3, 1.5, 0.5]}},
        "b": {"type": "point", "position": [0.8, 0.0, 0.5], "intensity": {"type": "rgb", "value": [0.5, 1.5, 3]}}},
    "fog_box_null_boundary": lambda: {
        "fog": fog(0.8), "sensor": camera(medium=False, origin=(0, 1.5, 5)),
        "box": {"type": "cube", "bsdf": {"type": "null"}, "interior": {"type": "ref", "id": "fog"}},
        "light": {"type": "point", "position": [0.2, 0.1, 0.1], "intensity": 2.0}},
}


def load(name, integrator):
    d = {"type": "scene", **SCENES[name](), "integrator": integrator}
    return mi.load_dict(d)


def assert_agrees(name, a, v):
    A, V = a.image, v.image
    assert np.all(np.isfinite(A)) and np.all(A >= 0)
    sigma = np.sqrt(v.stderr ** 2 + a.stderr ** 2)
    floor_ = 1e-6 * V.max()
    ok = np.all(np.abs(A - V) <= 4 * sigma + floor_, axis=-1)
    assert ok.mean() >= 0.99, (name, ok.mean())
    se_mean = math.sqrt(float(np.sum(sigma ** 2))) / sigma.size
    diff = abs(A.mean() - V.mean())
    assert diff <= 0.005 * V.mean() or diff <= 4 * se_mean, (name, A.mean(), V.mean(), se_mean)


@pytest.mark.parametrize("name", list(SCENES))
def test_agrees_with_volpath(name):
    a = render(load(name, {"type": "airlight"}), spp=64, passes=8, progress=False)
    v = render(load(name, {"type": "volpath", "max_depth": 2}), spp=16 * 256, passes=16,
               progress=False)
    assert_agrees(name, a, v)


def test_golden_rays_through_integrator_sample():
    """integrator.sample on the golden rays (camera in unbounded fog, no surfaces)."""
    cases = [c for c in golden.load_cases() if c["t_max"] is None]
    errs = []
    for c in cases:
        light = {"type": "point", "position": c["light"]["pos"], "intensity": c["light"]["intensity"]}
        if "axis" in c["light"]:
            p = np.array(c["light"]["pos"])
            light = {"type": "spot", "intensity": c["light"]["intensity"],
                     "cutoff_angle": c["light"]["cutoff"], "beam_width": c["light"]["beam"],
                     "to_world": T().look_at(p, p + np.array(c["light"]["axis"]), [0.3, 0.7, 0.1])}
        albedo = c["sigma_s"] / c["sigma_t"]
        scene = mi.load_dict({"type": "scene", "fog": fog(1.0, albedo=albedo, g=c["g"]),
                              "sensor": camera(res=4), "light": light})
        # sigma_t above 1 is not accepted by an rgb spectrum: use scale
        params = mi.traverse(scene)
        params["fog.scale"] = c["sigma_t"]
        params.update()
        integ = mi.load_dict({"type": "airlight"})
        ray = mi.Ray3f(mi.Point3f(*c["o"]), dr.normalize(mi.Vector3f(*c["d"])))
        sampler = mi.load_dict({"type": "independent"})
        sampler.seed(0, 1)
        L, valid, _ = integ.sample(scene, sampler, ray, scene.sensors()[0].get_medium(), True)
        got = float(L[0][0])
        from test_dual import ref_f32
        ref = ref_f32(c)
        errs.append((c["kind"], c["g"], abs(got - ref) / ref))
    for kind, g, e in errs:
        bound = 1e-4 if (g == 0 and kind != "spot") else (1e-3 if abs(g) <= 0.9 else 1e-2)
        assert e <= bound, (kind, g, e)


def agrees_in_variant(variant, extra=None):
    """airlight (64 spp, 8 passes) against volpath (4096 spp, 16 passes) by :func:`assert_agrees` in
    another variant, on fog with HG g = 0.5 and a point light (plus the shapes ``extra``)."""
    prev = mi.variant()
    try:
        mi.set_variant(variant)
        mitsuba_airlight.register()
        d = {"type": "scene", "fog": {"type": "homogeneous", "sigma_t": 0.3, "albedo": 0.8,
                                      "phase": {"type": "hg", "g": 0.5}},
             "sensor": camera(res=24), "integrator": {"type": "airlight"},
             "light": {"type": "point", "position": [0.4, 0.2, 0], "intensity": 3.0}, **(extra or {})}
        a = render(mi.load_dict(d), spp=64, passes=8, progress=False)
        d["integrator"] = {"type": "volpath", "max_depth": 2}
        v = render(mi.load_dict(d), spp=16 * 256, passes=16, progress=False)
        assert_agrees(variant, a, v)
    finally:
        mi.set_variant(prev)
        mitsuba_airlight.register()


@pytest.mark.parametrize("variant", ["llvm_ad_mono", "llvm_ad_spectral"])
def test_other_variants_render(variant):
    agrees_in_variant(variant)


def test_reads_parameters_at_render_time():
    scene = load("camera_in_fog", {"type": "airlight"})
    a = np.array(mi.render(scene, spp=4))
    params = mi.traverse(scene)
    params["fog.albedo.value.value"] = 0.4
    params.update()
    b = np.array(mi.render(scene, spp=4))
    assert np.allclose(b, 0.5 * a, rtol=1e-5)


def test_traversals_kept_across_renders_read_current_values():
    """The model's traversals of C++ plugins are kept across renders (``params.traverse``): a second
    render traverses none of the spot, the medium or its phase function, and yet renders what a
    scene loaded with the changed values renders, for changes made through another traversal (the
    spot's intensity and pose, sigma_t, HG g). A Python plugin's traversal, whose parameters are
    held by value, is not kept."""
    from mitsuba_airlight.model import params as model_params
    scene = load("spot_floor", {"type": "airlight"})
    mi.render(scene, spp=1, seed=0)
    real, seen = model_params.mi.traverse, []
    model_params.mi.traverse = lambda plugin: seen.append(plugin.class_name()) or real(plugin)
    try:
        mi.render(scene, spp=1, seed=0)
    finally:
        model_params.mi.traverse = real
    assert not {"SpotLight", "HomogeneousMedium", "HGPhaseFunction"} & set(seen), seen
    moved = T().look_at([0.2, 1.4, 0.1], [-0.2, -1, 0], [0, 0, 1])
    p = mi.traverse(scene)
    p["spot.intensity.value"] = 5.0
    p["spot.to_world"] = mi.Transform4f(moved)
    p["fog.sigma_t.value.value"] = mi.Color3f(0.3, 0.35, 0.4)
    p["fog.phase_function.g"] = -0.4
    p.update()
    got = np.asarray(mi.render(scene, spp=1, seed=0))
    d = SCENES["spot_floor"]()
    d["spot"].update(intensity=5.0, to_world=moved)
    d["fog"].update(sigma_t={"type": "rgb", "value": [0.3, 0.35, 0.4]}, phase={"type": "hg", "g": -0.4})
    want = np.asarray(mi.render(mi.load_dict({"type": "scene", **d, "integrator": {"type": "airlight"}}),
                                spp=1, seed=0))
    assert want.max() > 0 and np.allclose(got, want, rtol=1e-5, atol=1e-7 * want.max())

    class ByValue(mi.BSDF):
        def __init__(self, props):
            mi.BSDF.__init__(self, props)
            self.k = mi.Float(0.5)

        def traverse(self, callback):
            callback.put("k", self.k, mi.ParamFlags.Differentiable)

    mi.register_bsdf("airlight_test_by_value", lambda props: ByValue(props))
    plugin = mi.load_dict({"type": "airlight_test_by_value"})
    assert model_params.traverse(plugin) is not model_params.traverse(plugin)
    assert model_params.traverse(scene.emitters()[0]) is model_params.traverse(scene.emitters()[0])


@pytest.mark.parametrize("name, reverse", [("hg_0.7", True), ("spot_floor", False)])
def test_unchanged_frame_reads_nothing_back(name, reverse, monkeypatch):
    """A frame whose parameters are the Dr.Jit variables of the last frame reads nothing back to the
    host (``params.host``: the model's validation, host values, light cones and occluders read each
    variable once), in the primal and (``reverse``) in the reverse pass of ``mi.render(scene,
    params)``: the integrator's own steps run with Dr.Jit's synchronization forbidden, which raises
    at any read. (Mitsuba's render itself may synchronize where the scene has shapes, and a spot's
    derivative pass compacts its rays per light, reading their count: by design.)"""
    from mitsuba_airlight.integrators.common import AnalyticBase
    scene = load(name, {"type": "airlight"})
    params = mi.traverse(scene)
    key = "fog.albedo.value.value"
    dr.enable_grad(params[key])
    params.update()
    forbid = [False]

    def forbidding(step):
        def run(*args, **kwargs):
            with dr.scoped_set_flag(dr.JitFlag.ForbidSynchronization, forbid[0]):
                return step(*args, **kwargs)
        return run
    for step in ("model", "_refresh_occluders", "sample") + (("render_backward",) if reverse else ()):
        monkeypatch.setattr(AnalyticBase, step, forbidding(getattr(AnalyticBase, step)))
    for forbid[0] in (False, True):
        img = mi.render(scene, params, spp=1, seed=0)
        forbid[0] = forbid[0] and reverse
        dr.backward(dr.mean(img))
        grad = dr.grad(params[key])
        dr.eval(img, grad)
        assert np.all(np.isfinite(np.asarray(img))) and np.all(np.asarray(grad) > 0)   # brighter with albedo
        dr.clear_grad(params[key])


@pytest.mark.parametrize("name, key", [("spot_floor", "spot.intensity.value"), ("hg_0.7", "light.position")])
def test_repeated_derivative_passes_of_the_same_parameters_agree(name, key):
    """Two reverse passes of ``mi.render(scene, params)`` with the same differentiated parameters
    give the same gradient: values the model keeps across renders (``params.kept_unchanged``) are
    not kept where a parameter is differentiated (their AD graph, consumed by the first backward
    pass, would give the second none)."""
    scene = load(name, {"type": "airlight"})
    params = mi.traverse(scene)
    dr.enable_grad(params[key])
    params.update()
    grads = []
    for _ in range(3):
        img = mi.render(scene, params, spp=1, seed=0)
        dr.backward(dr.mean(img))
        grads.append(np.asarray(dr.grad(params[key])).ravel().copy())
        dr.clear_grad(params[key])
    assert np.any(grads[0] != 0) and all(np.allclose(g, grads[0], rtol=1e-5) for g in grads[1:]), grads


def test_derivative_pass_after_a_change_of_parameters_traces_what_the_next_one_does():
    """After the differentiated parameters change (a spot's pose, then σ_t alone), the first reverse
    pass launches the kernels the passes after it launch (no kernel first met at the second pass: it
    would be compiled there). The model keeps a light's parameters across renders only at width 1:
    kept at a derivative pass's ray count, they were evaluated mid-trace, with what that trace had
    scheduled, and the second pass traced another radiance kernel."""
    scene = load("spot_floor", {"type": "airlight"})
    params = mi.traverse(scene)
    st = "fog.sigma_t.value.value"

    def kernels(keys):
        for k in keys:
            dr.enable_grad(params[k])
        params.update()
        dr.kernel_history()
        dr.set_flag(dr.JitFlag.KernelHistory, True)
        try:
            img = mi.render(scene, params, spp=1, seed=0)
            dr.backward(dr.mean(img))
            dr.eval([dr.grad(params[k]) for k in keys])
            dr.sync_thread()
            return [k["hash"] for k in dr.kernel_history() if k["type"] == dr.KernelType.JIT]
        finally:
            dr.set_flag(dr.JitFlag.KernelHistory, False)
            for k in keys:
                dr.disable_grad(params[k])
            params.update()

    kernels([st, "spot.to_world"])
    first, second, third = (kernels([st]) for _ in range(3))
    assert set(second) <= set(first) and set(third) == set(second), (first, second)


def test_host_reads_follow_writes_in_place():
    """A value read back once per variable (``scene._values``) is not stale after the array is written
    in place: the read holds the variable, so Dr.Jit copies before the write."""
    from mitsuba_airlight.model.scene import _values
    x = mi.Float([0.2, 0.4, 0.6])
    dr.eval(x)
    assert list(_values(x)) == pytest.approx([0.2, 0.4, 0.6])
    x[1] = 0.9
    dr.scatter(x, mi.Float(0.7), mi.UInt32(2))
    assert list(_values(x)) == pytest.approx([0.2, 0.9, 0.7])
    lit = mi.Float(0.25)
    assert _values(lit)[0] == 0.25 and _values(mi.Float(0.5))[0] == 0.5


@pytest.mark.parametrize("integrator, words", [
    ({"type": "airlight", "degree": 4}, ("AirlightIntegrator[", "degree = 4", "reduced = True", "unsupported = 'error'")),
    ({"type": "raymarch", "steps": 7}, ("RaymarchIntegrator[", "steps = 7", "rule = 'midpoint'")),
    ({"type": "equiangular", "samples": 3}, ("EquiangularIntegrator[", "samples = 3", "shadows = True")),
    ({"type": "floor", "miss": 0.25}, ("FloorIntegrator[", "miss = 0.25"))])
def test_scene_prints_with_each_integrator(integrator, words):
    """``str(scene)`` (Mitsuba asks every plugin for ``to_string()``) names the integrator and its
    parameters."""
    text = str(load("hg_0.7", integrator))
    for w in words:
        assert w in text, (w, text)


@pytest.mark.parametrize("g", [0.0, -0.0])
def test_hg_with_g_zero_takes_the_exact_isotropic_path(g):
    """HG at g = 0 is the isotropic phase: same image as the isotropic plugin, bit for bit (the exact
    closed form), also far from the origin with the light behind the camera in a thick medium (a
    property-test example on which the HG residual fit is off by 5e-4)."""
    far = (5000.0, 20.0, -3000.0)
    for origin, light, st in (((0, 0.3, 5), [0.4, 0.2, 0], 0.3),
                              (far, [far[0], far[1] + 0.03, far[2] + 4.2], 2.13)):
        imgs = []
        for phase in ({"type": "hg", "g": g}, {"type": "isotropic"}):
            med = {**fog(st / 3), "scale": 3.0, "phase": phase}   # rgb sigma_t must be <= 1
            scene = mi.load_dict({"type": "scene", "fog": med, "integrator": {"type": "airlight"},
                                  "sensor": camera(res=8, origin=origin, target=(origin[0], origin[1], origin[2] - 5)),
                                  "light": {"type": "point", "position": light, "intensity": 3.0}})
            imgs.append(np.asarray(mi.render(scene, spp=1, seed=0)))
        assert np.all(np.isfinite(imgs[0])) and imgs[1].max() > 0
        assert np.array_equal(imgs[0], imgs[1])


@pytest.mark.parametrize("name", ["camera_in_fog", "hg_0.7"])
def test_scene_without_shapes_folds_the_bounded_ends(name, monkeypatch):
    """A scene without shapes: every camera segment is unbounded, and ``sample`` passes t = inf as a
    literal, so the trace folds what only bounded segments need (their end terms, the cancellation
    test and its rule). The same image to 2e-6 as with t traced as a value, and at least 800
    operations fewer in the frame's kernel (measured: 892 of 1630 for the isotropic path, 1142 of
    6093 for HG 0.7, whose near half traces one- and two-piece rules beside the ladder's)."""
    from mitsuba_airlight.integrators import common
    scene = load(name, {"type": "airlight"})

    def frame():
        dr.set_flag(dr.JitFlag.KernelHistory, True)
        try:
            dr.kernel_history()
            img = np.asarray(mi.render(scene, spp=1, seed=0))
            ops = max(k.get("operation_count", 0) for k in dr.kernel_history()
                      if k.get("type") == dr.KernelType.JIT)
        finally:
            dr.set_flag(dr.JitFlag.KernelHistory, False)
        return img, ops

    folded, ops_folded = frame()
    monkeypatch.setattr(common, "FOLD_UNBOUNDED", False)
    traced, ops_traced = frame()
    assert np.all(np.isfinite(folded)) and folded.max() > 0
    assert np.abs(folded - traced).max() <= 2e-6 * traced.max()
    assert ops_traced - ops_folded >= 800, (ops_folded, ops_traced)


def test_parameter_state_keys_every_component():
    """``params.state`` tells a colour whose second component alone changed from the old one (it
    keyed a colour by the first component of the array's ``matrix``), a film's new size (a scalar
    array of the traversal, whose index is 0 whatever its value) from the old one, and an AD variable
    from a plain one under ``dr.suspend_grad``."""
    from mitsuba_airlight.model import params as model_params
    scene = load("hg_0.7", {"type": "airlight"})
    params = mi.traverse(scene)
    before = model_params.state([scene], fresh=True)
    colour = next(k for k in params.keys() if dr.is_jit_v(params[k]) and dr.size_v(params[k]) == 3
                  and dr.width(params[k]) == 1)
    value = type(params[colour])(params[colour])
    value[1] = 0.5
    params[colour] = value
    params.update()
    assert model_params.state([scene], fresh=True)[0] != before[0]
    before = model_params.state([scene], fresh=True)
    size = scene.sensors()[0].film().size()
    params["sensor.film.size"] = mi.ScalarVector2u(size[0] + 8, size[1])
    params.update()
    assert model_params.state([scene], fresh=True)[0] != before[0]
    assert not model_params.differentiable(before)
    dr.enable_grad(params[colour])
    with dr.suspend_grad():
        assert model_params.differentiable(model_params.state([scene], fresh=True))
