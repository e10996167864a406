"""Tests of the baseline integrators ``equiangular``, ``raymarch`` and ``floor``.

Per-ray checks call ``segment_radiance`` on a batch of rays (the same code path ``mi.render`` takes
through the shared camera-ray walk) and compare with ``airlight`` and the float64 reference
``mitsuba_airlight.reference.inscatter``; image checks render 16×16 scenes with a spot light, a point
light, an HG medium and a floor.
"""
from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest

import mitsuba as mi  # noqa: E402
import drjit as dr  # noqa: E402

mi.set_variant("llvm_ad_rgb")
import mitsuba_airlight  # noqa: E402
from mitsuba_airlight import reference as ref  # noqa: E402
from mitsuba_airlight.model.scene import SceneError  # noqa: E402

mitsuba_airlight.register("llvm_ad_rgb")

# the medium and lights of the per-ray scenes
SIGMA_T, ALBEDO, G = 0.3, 0.8, 0.4
CAM = np.array([0.0, 1.0, 6.0])
LIGHT = np.array([0.3, 2.5, 0.0])
SPOT_TARGET = np.array([0.0, 0.0, 0.5])
SPOT_AXIS = (SPOT_TARGET - LIGHT) / np.linalg.norm(SPOT_TARGET - LIGHT)
INTENSITY = 30.0
CUTOFF, BEAM = 30.0, 20.0


def ray_scene(integrator: dict, spot: bool, sigma_t=SIGMA_T, light=LIGHT, g=G):
    """Camera inside fog (medium declared before the sensor), one point or spot light, no surfaces."""
    d = {"type": "scene", "integrator": integrator,
         "fog": {"type": "homogeneous", "id": "fog", "sigma_t": float(sigma_t), "albedo": ALBEDO,
                 "phase": {"type": "hg", "g": float(g)}},
         "sensor": {"type": "perspective", "medium": {"type": "ref", "id": "fog"},
                    "to_world": mi.ScalarTransform4f().look_at(origin=CAM.tolist(), target=[0, 1, 0],
                                                               up=[0, 1, 0]),
                    "film": {"type": "hdrfilm", "width": 8, "height": 8}}}
    if spot:
        d["light"] = {"type": "spot", "intensity": INTENSITY, "cutoff_angle": CUTOFF,
                      "beam_width": BEAM,
                      "to_world": mi.ScalarTransform4f().look_at(
                          origin=list(map(float, light)), target=list(map(float, light + SPOT_AXIS)),
                          up=[0, 0, 1])}
    else:
        d["light"] = {"type": "point", "intensity": INTENSITY, "position": list(map(float, light))}
    return mi.load_dict(d)


def ray_batch(spot: bool, K: int = 24, seed: int = 1):
    """K camera rays from CAM: aimed near the light (point) or into the spot's cone, half of them
    unbounded (t_b = inf), half ending at a finite t_b past the target point."""
    rng = np.random.default_rng(seed)
    if spot:
        dist = rng.uniform(0.4, 4.0, K)
        u = np.cross(SPOT_AXIS, [1.0, 0.0, 0.0]); u /= np.linalg.norm(u)
        v = np.cross(SPOT_AXIS, u)
        ang = rng.uniform(0, 2 * math.pi, K)
        rad = dist * math.tan(math.radians(0.9 * CUTOFF)) * np.sqrt(rng.uniform(0, 1, K))
        targets = (LIGHT + dist[:, None] * SPOT_AXIS
                   + rad[:, None] * (np.cos(ang)[:, None] * u + np.sin(ang)[:, None] * v))
    else:
        targets = LIGHT + rng.normal(size=(K, 3)) * 1.0
    dirs = targets - CAM
    dist = np.linalg.norm(dirs, axis=1)
    dirs /= dist[:, None]
    t_b = np.where(np.arange(K) % 2 == 0, np.inf, dist + rng.uniform(0.5, 4.0, K))
    return dirs, t_b


def segment(integrator: dict, spot: bool, dirs, t_b, M: int = 1, seed: int = 0, **scene_kw):
    """segment_radiance of every ray, M lanes each: returns (mean, standard error) per ray (float64,
    first channel)."""
    scene = ray_scene(integrator, spot, **scene_kw)
    integ = scene.integrator()
    mm = integ.model(scene).media[0]
    K = len(dirs)
    n = K * M
    o = mi.Point3f(*[mi.Float(np.full(n, c, dtype=np.float32)) for c in CAM])
    dd = np.repeat(dirs, M, axis=0).astype(np.float32)
    d = mi.Vector3f(mi.Float(dd[:, 0]), mi.Float(dd[:, 1]), mi.Float(dd[:, 2]))
    tb = mi.Float(np.repeat(t_b, M).astype(np.float32))
    sampler = mi.load_dict({"type": "independent"})
    sampler.seed(seed, n)
    L = integ.segment_radiance(mm, o, d, mi.Float(0.0), tb, mi.Ray3f(o, d).wavelengths,
                               mi.Bool(True), sampler)
    a = np.asarray(L, dtype=np.float64)
    assert a.shape == (3, n) and np.all(np.isfinite(a)), "non-finite segment radiance"
    a = a[0].reshape(K, M)
    se = a.std(axis=1, ddof=1) / math.sqrt(M) if M > 1 else np.zeros(K)
    return a.mean(axis=1), se


def reference(spot: bool, dirs, t_b, sigma_t=SIGMA_T, light=LIGHT, g=G):
    sp = {"axis": SPOT_AXIS.tolist(), "cutoff": CUTOFF, "beam": BEAM} if spot else None
    return np.array([ref.inscatter(CAM, dirs[k], 0.0, t_b[k], light, INTENSITY, sigma_t,
                                   ALBEDO * sigma_t, phase=g, spot=sp) for k in range(len(dirs))])


def rel_err(x, r):
    """Relative error, scaled by the largest value for rays barely lit (the spot's edge)."""
    return np.abs(x - r) / np.maximum(np.abs(r), 1e-3 * np.max(np.abs(r)))


@pytest.fixture(scope="module", params=[False, True], ids=["point", "spot"])
def rays(request):
    spot = request.param
    dirs, t_b = ray_batch(spot)
    r = reference(spot, dirs, t_b)
    assert np.all(r > 0), "test rays should all be lit"
    air, _ = segment({"type": "airlight"}, spot, dirs, t_b)
    # the analytic integrator the baselines are compared with agrees with float64 ground truth
    assert rel_err(air, r).max() < 1e-4
    return spot, dirs, t_b, r, air


# ---------------------------------------------------------------------------------------------
# equiangular: unbiased
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_equiangular_matches_airlight_per_ray(rays, seed):
    spot, dirs, t_b, r, air = rays
    m, se = segment({"type": "equiangular"}, spot, dirs, t_b, M=4096, seed=seed)
    assert np.all(se > 0)
    z_air = (m - air) / se
    z_ref = (m - r) / se
    assert np.abs(z_air).max() < 4.0, z_air
    assert np.abs(z_ref).max() < 4.0, z_ref
    assert np.mean(z_ref ** 2) < 2.0          # chi^2 per ray: standard errors are not underestimated
    assert np.median(se / r) < 0.05           # and it does converge (about 2% at 4096 samples)


def test_equiangular_samples_parameter(rays):
    """samples=4 averages 4 samples per lane: same mean, half the standard error."""
    spot, dirs, t_b, r, air = rays
    m1, se1 = segment({"type": "equiangular"}, spot, dirs, t_b, M=1024, seed=7)
    m4, se4 = segment({"type": "equiangular", "samples": 4}, spot, dirs, t_b, M=1024, seed=7)
    assert np.abs((m4 - r) / se4).max() < 4.0
    ratio = np.median(se4 / se1)
    assert 0.4 < ratio < 0.6, ratio


@pytest.mark.parametrize("case", ["behind", "thick", "thin", "near_line"])
def test_equiangular_hard_cases(case):
    """Lights behind the camera, thick and thin media, a light 1e-3 from the ray: unbiased."""
    dirs = np.array([[0.0, 0.0, -1.0], [0.05, -0.1, -1.0], [0.2, 0.1, -1.0]])
    dirs /= np.linalg.norm(dirs, axis=1)[:, None]
    t_b = np.array([np.inf, 9.0, np.inf])
    light, st = LIGHT, SIGMA_T
    if case == "behind":
        light = CAM + np.array([0.0, 0.5, 4.0])
        st = 0.5
    elif case == "thick":
        st = 4.0
        light = CAM + np.array([0.0, 0.4, -1.0])
    elif case == "thin":
        st = 1e-4
    else:
        light = CAM + 3.0 * dirs[0] + np.array([0.0, 1e-3, 0.0])
    r = reference(False, dirs, t_b, sigma_t=st, light=light)
    m, se = segment({"type": "equiangular"}, False, dirs, t_b, M=8192, seed=3, sigma_t=st,
                    light=light)
    assert np.all(se > 0)
    assert np.abs((m - r) / se).max() < 4.0, (m, r, se)


# ---------------------------------------------------------------------------------------------
# raymarch: deterministic, converges
# ---------------------------------------------------------------------------------------------
STEPS = [4, 16, 64, 256, 1024]


@pytest.mark.parametrize("rule", ["gauss", "midpoint"])
def test_raymarch_converges(rays, rule):
    spot, dirs, t_b, r, air = rays
    errs = []
    for N in STEPS:
        m, _ = segment({"type": "raymarch", "rule": rule, "steps": N}, spot, dirs, t_b)
        errs.append(rel_err(m, r).max())
    # error decreasing with the step count, down to the float32 floor
    for a, b in zip(errs[:-1], errs[1:]):
        assert b <= a * 1.05 or b < 5e-5, errs
    assert errs[0] > 10 * errs[-1], errs
    if rule == "gauss":
        assert errs[-1] < 1e-3, errs
        if not spot:              # smooth integrand: 16 nodes already near float32 rounding
            assert errs[1] < 1e-4, errs
    else:
        # infinite segments are truncated where e^{-sigma_t t} < 1e-4: a bias of that order remains
        assert errs[-1] < 5e-3, errs


def test_raymarch_gauss_many_nodes_light_behind_camera():
    """4096 Gauss nodes on unbounded rays with the light behind the camera: float32 puts the last
    nodes at theta = pi/2, t = inf; they must add their limit 0, not turn the ray into 0 (the
    bench's reference once returned 0 on such pixels)."""
    dirs = np.array([[0.0, 0.0, -1.0], [0.05, -0.1, -1.0], [0.2, 0.1, -1.0], [-0.3, 0.2, -1.0]])
    dirs /= np.linalg.norm(dirs, axis=1)[:, None]
    t_b = np.full(len(dirs), np.inf)
    light = CAM + np.array([0.0, 0.5, 4.0])
    r = reference(False, dirs, t_b, sigma_t=0.5, light=light)
    m, _ = segment({"type": "raymarch", "rule": "gauss", "steps": 4096}, False, dirs, t_b, sigma_t=0.5,
                   light=light)
    assert rel_err(m, r).max() < 1e-4, (m, r)


def test_raymarch_deterministic(rays):
    """No sampler use: the same rays give identical results with differently seeded samplers."""
    spot, dirs, t_b, r, air = rays
    for rule in ("midpoint", "gauss"):
        a, _ = segment({"type": "raymarch", "rule": rule, "steps": 16}, spot, dirs, t_b, M=2, seed=0)
        b, _ = segment({"type": "raymarch", "rule": rule, "steps": 16}, spot, dirs, t_b, M=2, seed=9)
        assert np.array_equal(a, b)


def test_raymarch_midpoint_truncation():
    """Midpoint marches an unbounded ray up to e^{-sigma_t t} = 1e-4 (t = ln(1e4)/sigma_t = 30.7):
    a light at t = 40 on the ray's side is missed, the Gauss rule in angle sees it."""
    dirs = np.array([[0.0, 0.0, -1.0]])
    t_b = np.array([np.inf])
    light = CAM + np.array([0.0, 1.0, -40.0])
    r = reference(False, dirs, t_b, light=light)
    mid, _ = segment({"type": "raymarch", "steps": 256}, False, dirs, t_b, light=light)
    gau, _ = segment({"type": "raymarch", "rule": "gauss", "steps": 256}, False, dirs, t_b,
                     light=light)
    assert rel_err(gau, r).max() < 1e-3
    assert mid[0] < 0.5 * r[0]
    # and a finite segment is marched whole
    t_b = np.array([45.0])
    r = reference(False, dirs, t_b, light=light)
    mid, _ = segment({"type": "raymarch", "steps": 1024}, False, dirs, t_b, light=light)
    assert rel_err(mid, r).max() < 1e-2


# ---------------------------------------------------------------------------------------------
# degenerate geometry: finite, never NaN
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("integ", [{"type": "equiangular"}, {"type": "raymarch"},
                                   {"type": "raymarch", "rule": "gauss"}],
                         ids=["equiangular", "midpoint", "gauss"])
@pytest.mark.parametrize("spot", [False, True], ids=["point", "spot"])
def test_degenerate_rays_finite(integ, spot):
    """Light exactly on the ray (on and beyond the segment), empty segment: finite, non-negative."""
    to_light = (LIGHT - CAM) / np.linalg.norm(LIGHT - CAM)
    dist = float(np.linalg.norm(LIGHT - CAM))
    dirs = np.array([to_light, to_light, to_light, -to_light])
    t_b = np.array([np.inf, 0.5 * dist, 0.0, np.inf])
    m, _ = segment(integ, spot, dirs, t_b, M=16)
    assert np.all(np.isfinite(m)) and np.all(m >= 0)
    assert m[2] == 0.0
    if not spot and integ.get("rule") != "midpoint":
        # light on the ray line but past the segment end: the exact value
        r = reference(False, dirs[1:2], t_b[1:2])
        assert rel_err(m[1:2], r).max() < 1e-3


# ---------------------------------------------------------------------------------------------
# image level: registration, spot + HG + floor, no NaN/Inf
# ---------------------------------------------------------------------------------------------
def fog_view(integrator: dict, sigma_t, g: float, res: int, spp: int) -> dict:
    """A scene dict: a camera at (0, 1, 6) looking at (0, 1, 0) inside HG fog (albedo 0.8), box
    filter."""
    return {"type": "scene", "integrator": integrator,
            "fog": {"type": "homogeneous", "id": "fog", "sigma_t": sigma_t, "albedo": 0.8,
                    "phase": {"type": "hg", "g": g}},
            "sensor": {"type": "perspective", "fov": 60, "medium": {"type": "ref", "id": "fog"},
                       "to_world": mi.ScalarTransform4f().look_at(origin=[0, 1, 6], target=[0, 1, 0],
                                                                  up=[0, 1, 0]),
                       "film": {"type": "hdrfilm", "width": res, "height": res,
                                "rfilter": {"type": "box"}},
                       "sampler": {"type": "independent", "sample_count": spp}}}


def image_scene(integrator: dict, res: int = 16, floor: bool = True, variant_float: bool = False):
    st = 0.2 if variant_float else {"type": "rgb", "value": [0.3, 0.2, 0.1]}
    d = fog_view(integrator, st, 0.4, res, 4)
    d |= {"spot": {"type": "spot", "intensity": 30.0, "cutoff_angle": 30, "beam_width": 20,
                   "to_world": mi.ScalarTransform4f().look_at(origin=[0, 3, 0], target=[0, 0, 0.5],
                                                              up=[0, 0, 1])},
          "pt": {"type": "point", "intensity": 5.0, "position": [1, 1, 2]}}
    if floor:
        d["floor"] = {"type": "rectangle", "bsdf": {"type": "diffuse"},
                      "to_world": mi.ScalarTransform4f().rotate([1, 0, 0], -90).scale(10)}
    return mi.load_dict(d)


@pytest.mark.parametrize("name,cls", [("equiangular", "EquiangularIntegrator"),
                                      ("raymarch", "RaymarchIntegrator"),
                                      ("floor", "FloorIntegrator")])
def test_registered(name, cls):
    assert mitsuba_airlight.PLUGINS[name] == (name, cls)
    integ = mi.load_dict({"type": name})
    assert type(integ).__name__ == cls
    assert isinstance(integ, mi.SamplingIntegrator)


@pytest.fixture(scope="module")
def airlight_image():
    return np.asarray(mi.render(image_scene({"type": "airlight"}), seed=0, spp=64))


@pytest.mark.parametrize("integ", [{"type": "equiangular"}, {"type": "raymarch"},
                                   {"type": "raymarch", "rule": "gauss"}],
                         ids=["equiangular", "midpoint", "gauss"])
def test_render_spot_hg(integ, airlight_image):
    spp = 256 if integ["type"] == "equiangular" else 64
    img = np.asarray(mi.render(image_scene(integ), seed=0, spp=spp))
    assert img.shape == (16, 16, 3)
    assert np.all(np.isfinite(img)) and np.all(img >= 0)
    rel = abs(img.mean() - airlight_image.mean()) / airlight_image.mean()
    # equiangular: image mean within ~5 sigma (0.8% per 256 spp render); midpoint (64 steps) is
    # biased by a few % here; gauss (64 nodes) agrees to float32 rounding (same pixel positions)
    tol = {"equiangular": 0.04, "raymarch": 0.1}.get(integ.get("rule", integ["type"]), 1e-4)
    assert rel < tol, rel


def test_floor_constant():
    # camera looking down at the floor: every sample hits -> exactly `hit`
    down = mi.load_dict({"type": "scene", "integrator": {"type": "floor", "hit": 2.0, "miss": 0.25},
                         "sensor": {"type": "perspective", "fov": 30,
                                    "to_world": mi.ScalarTransform4f().look_at(
                                        origin=[0, 5, 0], target=[0, 0, 0], up=[0, 0, 1]),
                                    "film": {"type": "hdrfilm", "width": 16, "height": 16,
                                             "rfilter": {"type": "box"}}},
                         "floor": {"type": "rectangle",
                                   "to_world": mi.ScalarTransform4f().rotate([1, 0, 0], -90).scale(10)}})
    assert np.all(np.asarray(mi.render(down, spp=2)) == 2.0)
    # no shapes: every sample misses -> exactly `miss` (default 0.5)
    empty = image_scene({"type": "floor"}, floor=False)
    assert np.all(np.asarray(mi.render(empty, spp=2)) == 0.5)
    # mixed: default constants only (box filter: pixel averages of 1 and 0.5)
    img = np.asarray(mi.render(image_scene({"type": "floor"}), spp=4))
    assert img.min() >= 0.5 and img.max() <= 1.0 and np.any(img == 1.0) and np.any(img == 0.5)


def test_parameter_validation():
    with pytest.raises(Exception, match="rule"):
        mi.load_dict({"type": "raymarch", "rule": "simpson"})
    with pytest.raises(Exception, match="steps"):
        mi.load_dict({"type": "raymarch", "steps": 0})
    with pytest.raises(Exception, match="samples"):
        mi.load_dict({"type": "equiangular", "samples": 0})
    assert issubclass(SceneError, ValueError)


def test_raymarch_gradient_matches_finite_difference():
    """The symbolic step loop is differentiable in reverse mode (sum-style max_iterations hint)."""
    scene = image_scene({"type": "raymarch", "rule": "gauss", "steps": 16}, res=8, floor=False,
                        variant_float=True)
    params = mi.traverse(scene)
    key = "fog.sigma_t.value.value"
    x0 = float(np.asarray(params[key]).ravel()[0])
    dr.enable_grad(params[key])
    params.update()
    # the gradient pass renders with seed_grad: the finite difference must use the same pixel jitter
    img = mi.render(scene, params, spp=1, seed=1, seed_grad=5)
    dr.backward(dr.mean(img, axis=None))
    g = float(np.asarray(dr.grad(params[key])).ravel()[0])
    vals = []
    for x in (x0 - 1e-3, x0 + 1e-3):
        params[key] = x
        params.update()
        vals.append(float(np.asarray(dr.mean(mi.render(scene, spp=1, seed=5), axis=None), dtype=np.float64)))
    fd = (vals[1] - vals[0]) / 2e-3
    assert np.isfinite(g) and abs(g - fd) < 0.02 * abs(fd) + 2e-5, (g, fd)


_VARIANT_SCRIPT = """
import sys
import numpy as np
import mitsuba as mi
mi.set_variant(sys.argv[1])
import mitsuba_airlight
mitsuba_airlight.register()
T = mi.ScalarTransform4f()
for integ in ({'type': 'equiangular'}, {'type': 'raymarch'}, {'type': 'raymarch', 'rule': 'gauss'},
              {'type': 'floor'}):
    scene = mi.load_dict({
        'type': 'scene', 'integrator': integ,
        'fog': {'type': 'homogeneous', 'id': 'fog', 'sigma_t': 0.2, 'albedo': 0.8,
                'phase': {'type': 'hg', 'g': 0.4}},
        'sensor': {'type': 'perspective', 'fov': 60, 'medium': {'type': 'ref', 'id': 'fog'},
                   'to_world': T.look_at(origin=[0, 1, 6], target=[0, 1, 0], up=[0, 1, 0]),
                   'film': {'type': 'hdrfilm', 'width': 8, 'height': 8}},
        'spot': {'type': 'spot', 'intensity': 30.0, 'cutoff_angle': 30, 'beam_width': 20,
                 'to_world': T.look_at(origin=[0, 3, 0], target=[0, 0, 0.5], up=[0, 0, 1])},
        'floor': {'type': 'rectangle', 'bsdf': {'type': 'diffuse'},
                  'to_world': T.rotate([1, 0, 0], -90).scale(10)}})
    img = np.asarray(mi.render(scene, spp=2))
    assert np.all(np.isfinite(img)) and np.all(img >= 0) and img.max() > 0, integ
print('ok')
"""


@pytest.mark.parametrize("variant", ["llvm_ad_mono", "llvm_ad_spectral"])
def test_other_variants_render(variant):
    """Each baseline renders a spot + HG + floor scene in the mono and spectral variants (in a
    subprocess, so that this session's variant stays llvm_ad_rgb)."""
    res = subprocess.run([sys.executable, "-c", _VARIANT_SCRIPT, variant], capture_output=True,
                         text=True, timeout=120)
    assert res.returncode == 0 and res.stdout.strip().endswith("ok"), res.stderr[-3000:]


# ---------------------------------------------------------------------------------------------
# volumetric shadows: one visibility query per node / sample (issue 14.6)
# ---------------------------------------------------------------------------------------------
#: the occluder of the shadowed scenes: a sphere 1.1 below and beside the light, shadowing the fog
#: under it (a cone of about 50 degrees seen across the view) and part of the floor
BALL_C, BALL_R = [0.3, 1.9, 0.2], 0.45
#: the shadowed-scene airlight reference: shadows placed far beyond what the bounds below resolve
AIR_SHADOWED = {"type": "airlight", "shadow_samples": 32, "shadow_refine": 12}


def shadow_scene(integrator: dict, spot: bool = False, res: int = 24, shapes: bool = True):
    """Camera in HG fog, a point light (or a spot pointing down) at (0, 3, 0), a diffuse sphere under
    the light and a diffuse floor; ``shapes=False``: the same fog and light alone."""
    d = fog_view(integrator, 0.25, 0.3, res, 1)
    if spot:
        d["light"] = {"type": "spot", "intensity": 30.0, "cutoff_angle": 40, "beam_width": 30,
                      "to_world": mi.ScalarTransform4f().look_at(origin=[0, 3, 0], target=[0, 0, 0.5],
                                                                 up=[0, 0, 1])}
    else:
        d["light"] = {"type": "point", "intensity": 20.0, "position": [0.0, 3.0, 0.0]}
    if shapes:
        d["ball"] = {"type": "sphere", "center": BALL_C, "radius": BALL_R, "bsdf": {"type": "diffuse"}}
        d["floor"] = {"type": "rectangle", "bsdf": {"type": "diffuse"},
                      "to_world": mi.ScalarTransform4f().rotate([1, 0, 0], -90).scale(10)}
    return mi.load_dict(d)


def centre_radiance(scene, M: int = 1, seed: int = 0):
    """The radiance of M camera rays through each pixel centre (the full camera-ray walk,
    ``integrator.sample``), float64 of shape (H, W, M) (first channel): every integrator sees the
    same rays, and the only randomness left is the integrator's own (``seed``)."""
    integ = scene.integrator()
    sensor = scene.sensors()[0]
    W, H = sensor.film().crop_size()
    n = W * H * M
    pix = dr.arange(mi.UInt32, n) // M
    pos = mi.Point2f((mi.Float(pix % W) + 0.5) / W, (mi.Float(pix // W) + 0.5) / H)
    ray, _ = sensor.sample_ray(0.0, 0.5, pos, mi.Point2f(0.5))
    sampler = mi.load_dict({"type": "independent"})
    sampler.seed(seed, n)
    integ.model(scene)
    L, _, _ = integ.sample(scene, sampler, ray, sensor.get_medium())
    a = np.asarray(L, dtype=np.float64)
    assert a.shape == (3, n) and np.all(np.isfinite(a)) and np.all(a >= 0)
    return a[0].reshape(H, W, M)


@pytest.fixture(scope="module", params=[False, True], ids=["point", "spot"])
def shadowed_airlight(request):
    """(spot, airlight's shadowed image, its unshadowed image) at the pixel centres; airlight's
    shadow jitter averaged over 4 lanes (its spread is ~1e-6 of the image maximum here)."""
    spot = request.param
    air = centre_radiance(shadow_scene(AIR_SHADOWED, spot), M=4, seed=1).mean(axis=2)
    unshadowed = centre_radiance(shadow_scene({"type": "airlight", "shadows": False}, spot))[..., 0]
    return spot, air, unshadowed


#: bound of max |raymarch gauss 2048 nodes - airlight| / max(airlight image) on the shadowed scenes
GAUSS_SHADOW_BOUND = {False: 2e-4, True: 1e-3}


def test_raymarch_gauss_shadowed_matches_airlight(shadowed_airlight):
    """Raymarch's Gauss rule, a visibility query per node, converges to airlight's shadowed image.

    Why the bound: without shadows 2048 nodes agree to float32 rounding (point light), but
    visibility is a step function along the ray, so on every ray crossing a shadow edge the rule
    integrates a discontinuous integrand and converges only like 1/nodes (one node's weight,
    ~pi/N of the angle, is misplaced per edge). Measured max |diff| / image max at 256 / 2048 nodes:
    3.7e-4 / 5.8e-5 (point), 1.9e-3 / 3.3e-4 (spot: the cone's edges add their own kinks); mean
    |diff| / mean 1.8e-5 (point), 2.0e-4 (spot). Bounds: 2e-4 (point) and 1e-3 (spot), 3x the
    measured value, still 100x (point) and 120x (spot) below what the shadow changes in the image
    (2.2 % and 12 % of the maximum). The error must also fall with the node count (256 -> 2048:
    measured 6.3x and 5.8x, 8x for 1/N), and the unshadowed image must fail the bound.
    """
    spot, air, unshadowed = shadowed_airlight
    scale = air.max()
    errs = {}
    for N in (256, 2048):
        g = centre_radiance(shadow_scene({"type": "raymarch", "rule": "gauss", "steps": N}, spot))
        errs[N] = np.abs(g[..., 0] - air).max() / scale
    bound = GAUSS_SHADOW_BOUND[spot]
    assert errs[2048] < bound, errs
    assert errs[256] > 4 * errs[2048], errs
    assert np.abs(unshadowed - air).max() / scale > 50 * bound


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_equiangular_shadowed_matches_airlight(shadowed_airlight, seed):
    """Equiangular with a shadow ray per sample stays unbiased: at 4096 samples per pixel centre,
    |z| < 4 against airlight's shadowed image on >= 99 % of the pixels (measured: all, max |z|
    3.0-3.9, chi^2 per pixel ~0.9), while the unshadowed estimate fails it (11 % of the pixels
    beyond 4 sigma). Pixels with no variance (outside the spot's cone) must agree exactly."""
    spot, air, _ = shadowed_airlight

    def z_scores(integ):
        a = centre_radiance(shadow_scene(integ, spot), M=4096, seed=seed)
        m, se = a.mean(axis=2), a.std(axis=2, ddof=1) / math.sqrt(a.shape[2])
        flat = se == 0
        assert np.all(np.abs(m - air)[flat] <= 1e-6 * air.max())
        return np.abs(m - air)[~flat] / se[~flat], se

    z, se = z_scores({"type": "equiangular"})
    assert np.mean(z < 4.0) >= 0.99, np.sort(z)[-10:]
    assert np.mean(z ** 2) < 2.0
    assert np.median(se[se > 0] / air[se > 0]) < 0.05
    z_off, _ = z_scores({"type": "equiangular", "shadows": False})
    assert np.mean(z_off < 4.0) < 0.95


BASELINES = [{"type": "equiangular"}, {"type": "raymarch"}, {"type": "raymarch", "rule": "gauss"}]
BASELINE_IDS = ["equiangular", "midpoint", "gauss"]


@pytest.mark.parametrize("integ", BASELINES, ids=BASELINE_IDS)
@pytest.mark.parametrize("spot", [False, True], ids=["point", "spot"])
def test_baseline_shadows_false_is_the_unshadowed_path(integ, spot):
    """shadows=false leaves the old kernels: on the shadowed scene, segment radiance equals, bit for
    bit, that of the same fog and light without any shape (a scene that never had visibility work),
    for the same rays and sampler seed; with shadows on it differs (the sphere's shadow). And the
    rendered image with shadows=false differs from the shadowed one (the parameter switches)."""
    rng = np.random.default_rng(5)
    K = 64
    o = np.array([0.0, 1.0, 6.0])
    targets = np.array(BALL_C) + np.array([0.0, -1.5, 0.0]) + rng.normal(size=(K, 3)) * [1.0, 0.6, 1.0]
    dirs = targets - o
    dirs /= np.linalg.norm(dirs, axis=1)[:, None]

    def seg(scene):
        it = scene.integrator()
        mm = it.model(scene).media[0]
        O = mi.Point3f(*[mi.Float(np.full(K, c, dtype=np.float32)) for c in o])
        D = mi.Vector3f(*[mi.Float(dirs[:, k].astype(np.float32)) for k in range(3)])
        sampler = mi.load_dict({"type": "independent"})
        sampler.seed(3, K)
        L = it.segment_radiance(mm, O, D, mi.Float(0.0), mi.Float(np.full(K, 7.0, dtype=np.float32)),
                                mi.Ray3f(O, D).wavelengths, mi.Bool(True), sampler)
        return np.asarray(L)

    off = seg(shadow_scene(dict(integ, shadows=False), spot))
    bare = seg(shadow_scene(integ, spot, shapes=False))
    on = seg(shadow_scene(integ, spot))
    assert np.array_equal(off, bare)
    assert np.abs(on - off).max() > 0.05 * np.abs(off).max()
    img_off = np.asarray(mi.render(shadow_scene(dict(integ, shadows=False), spot), seed=0, spp=2))
    img_on = np.asarray(mi.render(shadow_scene(integ, spot), seed=0, spp=2))
    assert np.all(np.isfinite(img_on)) and not np.array_equal(img_on, img_off)


def null_boundary_scene(integrator: dict):
    """A fog-filled cube (null BSDF, interior medium) seen from outside with a point light inside:
    medium boundaries only, nothing can shadow."""
    return mi.load_dict({
        "type": "scene", "integrator": integrator,
        "fog": {"type": "homogeneous", "id": "fog", "sigma_t": 0.3, "albedo": 0.8,
                "phase": {"type": "hg", "g": 0.3}},
        "box": {"type": "cube", "bsdf": {"type": "null"}, "interior": {"type": "ref", "id": "fog"},
                "to_world": mi.ScalarTransform4f().scale(1.5)},
        "inner": {"type": "sphere", "radius": 0.4, "center": [0.5, 0.8, 0.0], "bsdf": {"type": "null"},
                  "interior": {"type": "ref", "id": "fog"}, "exterior": {"type": "ref", "id": "fog"}},
        "light": {"type": "point", "intensity": 10.0, "position": [0.0, 0.4, 0.2]},
        "sensor": {"type": "perspective", "fov": 50,
                   "to_world": mi.ScalarTransform4f().look_at(origin=[0, 1, 6], target=[0, 0, 0],
                                                              up=[0, 1, 0]),
                   "film": {"type": "hdrfilm", "width": 16, "height": 16, "rfilter": {"type": "box"}},
                   "sampler": {"type": "independent", "sample_count": 2}}})


@pytest.mark.parametrize("integ", BASELINES, ids=BASELINE_IDS)
def test_baseline_null_boundaries_trace_no_visibility(integ):
    """Null-BSDF boundaries never shadow: with only such shapes, shadows on traces the very
    kernels of shadows off (same hashes and operation counts in dr.kernel_history, so no any-hit
    query; one scene, the parameter switched between the renders) and renders the same image bit
    for bit."""
    runs = {}
    scene = null_boundary_scene(integ)
    mi.render(scene, seed=0, spp=2)  # the scene's own setup kernels run with the first render
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    try:
        for sh in (True, False):
            scene.integrator().shadows = sh
            dr.kernel_history()
            img = np.asarray(mi.render(scene, seed=0, spp=2))
            hist = [k for k in dr.kernel_history() if k.get("type") == dr.KernelType.JIT]
            runs[sh] = (img, [(k["hash"], k["operation_count"]) for k in hist],
                        scene.integrator().shadowed())
    finally:
        dr.kernel_history()
        dr.set_flag(dr.JitFlag.KernelHistory, False)
    assert runs[True][2] is False and runs[False][2] is False
    assert runs[True][1] == runs[False][1] and runs[True][1]
    assert np.array_equal(runs[True][0], runs[False][0]) and runs[True][0].max() > 0
