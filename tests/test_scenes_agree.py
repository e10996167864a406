"""Every scene in scenes/ rendered by airlight and by volpath (max_depth = 2) at low resolution (24x24;
the wide lighthouse 32x18) must agree.

The criteria are those of ``test_integrator.py`` (whose ``assert_agrees`` is applied as is), on the
pixels where the Monte Carlo standard error means something, plus stricter ones:

* 16 independent volpath passes give a per-pixel standard error (a t statistic with 15 degrees of
  freedom: P(|t| > 4) ~ 0.1 %); airlight's own pixel-jitter noise, estimated the same way (16 passes,
  256 rays per pixel: at the edge of a beam or a lit patch fewer rays leave too few hits for a
  meaningful error), is added in quadrature;
* >= 99 % of the non-black pixels agree to 4 sigma (pixels black in both images with zero error pass
  trivially and are not counted here; ``assert_agrees`` counts them, as in test_integrator);
* the image means agree within 4 standard errors of their difference, that error computed with the
  colour channels of a pixel taken as fully correlated (they come from the same paths; test_integrator's
  ``se_mean`` treats them as independent, which underestimates it by up to sqrt(3)), and with no fixed
  tolerance besides; 4 se <= ``MEAN_RESOLUTION`` of the mean keeps that check from becoming vacuous.

Pixels where the standard error is NOT meaningful, excluded a priori from geometry alone: the pixels
within one pixel of the image of a light (point light or spot apex, on the film or just off it). There
the single-scattering integral along a ray passing the light at distance h grows like 1/h (infinite at
the light), so the variance of volpath's estimate (free-flight distances ~ sigma_t e^{-sigma_t t}: a
sample lands within h of the light with probability ~ 2 sigma_t h) and of airlight's pixel jitter is
infinite over the light's pixel: a 16-pass standard error there is a number without meaning. Outside,
every ray misses every light by at least one pixel footprint.

Film: the scenes' own film with a box reconstruction filter (the default Gaussian spreads a sample over
neighbouring pixels, which spreads the light's pixel over its neighbours and correlates the pixels'
errors, so neither the per-pixel t statistic nor the independence of pixels behind the mean's standard
error would hold). The filter is the same for both integrators: it changes nothing that is compared.

Every random choice is seeded (airlight seed 0, volpath seed 1): the test is deterministic.
The ``shafts_*`` scenes have geometry shadowing the fog the camera sees (volumetric shadows: the lit
intervals of ``mitsuba_airlight.model.shadows``); the others have none in view.

Run as a script (``python tests/test_scenes_agree.py [--seed=N] [scene ...]``) to print the numbers.
"""
from __future__ import annotations

import math
import sys
import time
import xml.etree.ElementTree as ET
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from mitsuba_airlight.tools.render import ensure_variant, prepare_scene_xml, render

ensure_variant("llvm_ad_rgb")  # sets the variant and registers the package's plugins

import drjit as dr  # noqa: E402
import mitsuba as mi  # noqa: E402

from test_integrator import assert_agrees  # noqa: E402

SCENES_DIR = Path(__file__).resolve().parent.parent / "scenes"
SCENES = sorted(SCENES_DIR.glob("*.xml"))

RES = 24
#: airlight: 256 jittered rays per pixel in 16 passes
AIR_SPP, AIR_PASSES = 256, 16
#: volpath: 16 passes of VOL_SPP_PER_PASS[scene] (default 1024) samples per pixel; more where volpath
#: converges slowly: thin (1 % of its samples scatter near the lamp), thick (shadow rays get through with
#: probability ~e^-5), the street and the lighthouse (rays passing near distant lamps in thin fog; the
#: lighthouse's mean is dominated by the pixels next to its narrow beams' apex, heavy-tailed at fewer)
VOL_PASSES = 16
VOL_SPP_PER_PASS = {"thin": 2048, "thick": 2048, "lighthouse": 4096, "street": 2048}
#: the mean check must resolve a difference of this fraction of the mean (4 se <= it): a guard against
#: it becoming vacuous (fewer samples, a noisier scene). Achieved 4 se: 0.4-2 % on most scenes, ~3 % on
#: the lighthouse and ~4.5 % on the street, whose means' variance comes mostly from pixels next to lamps.
MEAN_RESOLUTION = 0.05


def load(path, integrator, res=RES, **params):
    """The scene with about ``res`` x ``res`` pixels (its aspect ratio kept: 24x24, lighthouse 32x18) and a
    box filter."""
    path = Path(path)
    defaults = ET.parse(path).getroot()
    w, h = (int(defaults.find(f".//default[@name='{n}']").get("value")) for n in ("res_x", "res_y"))
    size = (max(1, round(res * math.sqrt(w / h))), max(1, round(res * math.sqrt(h / w))))
    info = prepare_scene_xml(path, integrator=integrator, res=size, params=params)
    start = len(info.xml) - len(info.xml.lstrip("\n"))
    root = ET.fromstring(info.xml[start:])
    for film in root.iter("film"):
        for old in film.findall("rfilter"):
            film.remove(old)
        ET.SubElement(film, "rfilter", {"type": "box"})
    return mi.load_string(info.xml[:start] + ET.tostring(root, encoding="unicode"))


def light_images(scene):
    """Continuous film coordinates (pixels) of every light in front of the camera, on the film or off it."""
    sensor = scene.sensors()[0]
    m = np.array(sensor.world_transform().matrix).reshape(4, 4)
    origin, forward = m[:3, 3], m[:3, 2]
    it = dr.zeros(mi.Interaction3f)
    out = []
    for e in scene.emitters():
        ds, _ = e.sample_direction(it, mi.Point2f(0.5, 0.5))  # delta lights: ds.p is the light
        if float(np.dot(np.array(ds.p).ravel() - origin, forward)) <= 0:
            continue
        cam = dr.zeros(mi.Interaction3f)
        cam.p = ds.p
        dsc, _ = sensor.sample_direction(cam, mi.Point2f(0.5, 0.5))  # uv is set off the film too
        out.append(np.array(dsc.uv).ravel()[:2])
    return out


def meaningful_mask(scene):
    """False on the pixels within one pixel of a light's image (see the module docstring)."""
    w, h = (int(x) for x in scene.sensors()[0].film().size())
    cx = np.arange(w) + 0.5
    cy = np.arange(h) + 0.5
    keep = np.ones((h, w), bool)
    for u, v in light_images(scene):
        keep &= ~((np.abs(cy - v)[:, None] < 1.5) & (np.abs(cx - u)[None, :] < 1.5))
    return keep


def agreement(a, v, keep):
    """Statistics of airlight (``a``) against volpath (``v``) on the pixels ``keep``."""
    A, V = a.image[keep].astype(np.float64), v.image[keep].astype(np.float64)  # (N, C)
    sigma = np.sqrt(v.stderr[keep].astype(np.float64) ** 2 + a.stderr[keep].astype(np.float64) ** 2)
    floor_ = 1e-6 * float(V.max())
    ok = np.all(np.abs(A - V) <= 4 * sigma + floor_, axis=-1)
    lit = np.any(sigma > 0, axis=-1) | np.any(np.abs(A - V) > floor_, axis=-1)
    mA, mV = float(A.mean()), float(V.mean())
    se = math.sqrt(float(np.sum(sigma.mean(axis=-1) ** 2))) / len(A)  # channels fully correlated
    return SimpleNamespace(rate=float(ok[lit].mean()) if lit.any() else 1.0, n_lit=int(lit.sum()),
                           n_kept=int(keep.sum()), n=int(keep.size), mean_a=mA, mean_v=mV, se=se,
                           ratio=mA / mV if mV > 0 else math.inf, ratio_se=se / mV if mV > 0 else math.inf,
                           z=(mA - mV) / se if se > 0 else math.inf)


def run(path, vol_spp_per_pass=None, seed=0):
    path = Path(path)
    vol_spp_per_pass = vol_spp_per_pass or VOL_SPP_PER_PASS.get(path.stem, 1024)
    t0 = time.perf_counter()
    sa = load(path, {"type": "airlight"})
    a = render(sa, spp=AIR_SPP, passes=AIR_PASSES, seed=seed, progress=False)
    t1 = time.perf_counter()
    sv = load(path, {"type": "volpath", "max_depth": 2})
    v = render(sv, spp=VOL_PASSES * vol_spp_per_pass, passes=VOL_PASSES, seed=seed + 1, progress=False)
    t2 = time.perf_counter()
    keep = meaningful_mask(sa)
    st = agreement(a, v, keep)
    st.t_air, st.t_vol = t1 - t0, t2 - t1
    return a, v, keep, st


@pytest.mark.parametrize("path", SCENES, ids=lambda p: p.stem)
def test_scene_agrees_with_volpath(path):
    a, v, keep, st = run(path)
    assert np.all(np.isfinite(a.image)) and np.all(a.image >= 0)
    assert st.n_kept >= 0.85 * st.n, (path.stem, "too few pixels left", st.n_kept)
    assert st.n_lit >= 100, (path.stem, "mostly black", st.n_lit)
    # test_integrator's criteria, on the pixels whose standard error means something
    kept = lambda r: SimpleNamespace(image=r.image[keep][:, None], stderr=r.stderr[keep][:, None])  # noqa: E731
    assert_agrees(path.stem, kept(a), kept(v))
    # stricter: 4 sigma on >= 99 % of the non-black pixels; means within 4 (correlated) standard errors
    assert st.rate >= 0.99, (path.stem, st.rate)
    assert abs(st.mean_a - st.mean_v) <= 4 * st.se, (path.stem, st.ratio, st.ratio_se, st.z)
    assert 4 * st.se <= MEAN_RESOLUTION * st.mean_v, (path.stem, "mean check too loose", st.ratio_se)


def test_thin_limit_against_float64_reference():
    """thin.xml at sigma_t = 1e-4 /m (optical depth 1e-3 to the lamp: the H -> 0 limit):
    volpath would need ~10x the samples of the default thin.xml for the same error, so airlight is
    checked there on pixel-centre rays against ``mitsuba_airlight.reference`` (float64 adaptive
    quadrature, independent of the analytic method) with the golden-ray bound for HG (1e-3)."""
    from mitsuba_airlight import reference

    scene = load(SCENES_DIR / "thin.xml", {"type": "airlight"}, sigma_t="1e-4")
    sensor = scene.sensors()[0]
    medium = sensor.get_medium()
    mp = mi.traverse(medium)
    sigma_t = float(np.array(mp["sigma_t.value.value"]).ravel()[0]) * float(np.array(mp["scale"]).ravel()[0])
    albedo = float(np.array(mp["albedo.value.value"]).ravel()[0])
    g = float(np.array(mi.traverse(medium.phase_function())["g"]).ravel()[0])
    (light,) = scene.emitters()
    lp = mi.traverse(light)
    pos = np.array(lp["position"], dtype=np.float64).ravel()
    intensity = float(np.array(lp["intensity.value"]).ravel()[0])
    cam = np.array(sensor.world_transform().matrix).reshape(4, 4)[:3, 3]
    assert math.isclose(sigma_t * np.linalg.norm(pos - cam), 1e-3, rel_tol=1e-3) and albedo == 1.0 and g == 0.5
    w, h = (int(x) for x in sensor.film().size())
    keep = meaningful_mask(scene)
    r, c = np.nonzero(keep)
    ray, _ = sensor.sample_ray(0, 0, mi.Point2f(mi.Float((c + 0.5) / w), mi.Float((r + 0.5) / h)),
                               mi.Point2f(0.5, 0.5))
    sampler = mi.load_dict({"type": "independent"})
    sampler.seed(0, len(r))
    L, _, _ = scene.integrator().sample(scene, sampler, ray, medium, True)
    got = np.array(L[0], dtype=np.float64)
    o = np.array(ray.o, dtype=np.float64).reshape(3, -1).T
    d = np.array(ray.d, dtype=np.float64).reshape(3, -1).T
    ref = np.array([reference.inscatter(o[i], d[i], 0.0, np.inf, pos, intensity, sigma_t, albedo * sigma_t,
                                        phase=g, rtol=1e-10) for i in range(len(r))])
    rel = np.abs(got / ref - 1)
    assert rel.max() <= 1e-3, (rel.max(), int(np.argmax(rel)))


if __name__ == "__main__":
    seed = int(sys.argv.pop(1)[7:]) if len(sys.argv) > 1 and sys.argv[1].startswith("--seed=") else 0
    names = sys.argv[1:] or [p.stem for p in SCENES]
    T = time.perf_counter()
    for name in names:
        _, _, _, st = run(SCENES_DIR / f"{name}.xml", seed=seed)
        print(f"{name:11s} 4sigma {st.rate * 100:6.2f} % of {st.n_lit:3d} lit (kept {st.n_kept}/{st.n})  "
              f"mean ratio {st.ratio:.4f} +- {st.ratio_se:.4f} (z {st.z:+.2f})  "
              f"airlight {st.t_air:.1f} s, volpath {st.t_vol:.1f} s", flush=True)
    print(f"total {time.perf_counter() - T:.1f} s")
