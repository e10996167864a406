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
def image_scene(integrator: dict, res: int = 16, floor: bool = True, variant_float: bool = False):
    st = 0.2 if variant_float else {"type": "rgb", "value": [0.3, 0.2, 0.1]}
    d = {"type": "scene", "integrator": integrator,
         "fog": {"type": "homogeneous", "id": "fog", "sigma_t": st, "albedo": 0.8,
                 "phase": {"type": "hg", "g": 0.4}},
         "sensor": {"type": "perspective", "fov": 60, "medium": {"type": "ref", "id": "fog"},
                    "to_world": mi.ScalarTransform4f().look_at(origin=[0, 1, 6], target=[0, 1, 0],
                                                               up=[0, 1, 0]),
                    "film": {"type": "hdrfilm", "width": res, "height": res,
                             "rfilter": {"type": "box"}},
                    "sampler": {"type": "independent", "sample_count": 4}},
         "spot": {"type": "spot", "intensity": 30.0, "cutoff_angle": 30, "beam_width": 20,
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
