"""Inverse rendering (``airlight fit``, mitsuba_airlight/tools/fit.py): recover sigma_t, albedo and HG g.

The scene is :func:`mitsuba_airlight.tools.fit.demo_scene_xml` at 32x32: fog in a box seen from just
outside, a point light inside, a diffuse floor. The fit renders 4 stratum centres per pixel
(deterministic), starts from the scene's values perturbed in latent space (sigma_t x 1.49,
albedo 0.75 -> 0.62, g 0.3 -> -0.19) and runs Adam on log sigma_t, logit albedo, atanh g.
"""
import json
import subprocess
import sys
from pathlib import Path

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

import mitsuba_airlight
from mitsuba_airlight.tools import fit
from mitsuba_airlight.tools.io import write_exr

mi.set_variant("llvm_ad_rgb")
mitsuba_airlight.register()

REPO = Path(__file__).resolve().parent.parent
NAMES = ["sigma_t", "albedo", "g"]
TRUTH = {k: fit.DEMO[k] for k in NAMES}
RES = 32
#: Adam schedule of the recovery tests (the CLI default is 300 iterations at lr 0.05 -> 0.005)
ITERS, LR, DECAY = 150, 0.1, 0.05


def _fit_scene():
    return mi.load_string(fit.demo_scene_xml(res=RES, spp=4, sampler="stratified"))


def _errors(res):
    return {k: abs(res.values[k][0] - TRUTH[k]) / abs(TRUTH[k]) for k in NAMES}


# ---------------------------------------------------------------------------------------------
# reparameterization
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("kind,values", [("log", [1e-6, 0.35, 50.0]), ("logit", [1e-3, 0.5, 0.999]),
                                         ("tanh", [-0.99, 0.0, 0.3, 0.99])])
def test_latent_round_trip(kind, values):
    v = np.array(values)
    assert np.allclose(fit.from_latent_np(kind, fit.to_latent(kind, v)), v, rtol=1e-9)
    x = mi.Float(fit.to_latent(kind, v))
    assert np.allclose(np.asarray(fit.from_latent(kind, x)), v, rtol=1e-5)


def test_latent_ranges_are_kept():
    """Whatever Adam does to the latents, the values stay valid: sigma_t > 0, albedo in [0, 1],
    |g| <= 0.999 < 1 (float32: tanh(10) == 1 would be rejected by the scene validation)."""
    x = mi.Float([-1e4, -50.0, 0.0, 50.0, 1e4])
    g = np.asarray(fit.from_latent("tanh", fit.clamp_latent("tanh", x)))
    assert np.all(np.abs(g) <= 0.999 + 1e-6) and np.all(np.abs(g) < 1)
    a = np.asarray(fit.from_latent("logit", fit.clamp_latent("logit", x)))
    assert np.all((a >= 0) & (a <= 1))
    s = np.asarray(fit.from_latent("log", fit.clamp_latent("log", x)))
    assert np.all(s > 0) and np.all(np.isfinite(s))
    # starting values outside the range are clipped into it
    assert abs(fit.from_latent_np("tanh", fit.to_latent("tanh", 1.0))) < 1
    assert 0 < fit.from_latent_np("logit", fit.to_latent("logit", 1.0)) < 1


def test_resolve_params_errors():
    params = mi.traverse(_fit_scene())
    with pytest.raises(fit.FitError, match="not differentiable"):
        fit.resolve_params(params, ["scale"])
    with pytest.raises(fit.FitError, match="unknown parameter"):
        fit.resolve_params(params, ["density"])
    ps = fit.resolve_params(params, ["sigma_t", "fog.albedo.value.value", "g"])
    assert [p.key for p in ps] == ["fog.sigma_t.value.value", "fog.albedo.value.value", "fog.phase_function.g"]
    assert ps[0].tied and ps[0].channels == 3 and ps[2].channels == 1
    assert not fit.resolve_params(params, ["sigma_t"], per_channel=True)[0].tied


# ---------------------------------------------------------------------------------------------
# identifiability
# ---------------------------------------------------------------------------------------------
def _jacobian_condition(xml):
    """Condition number of the weighted residual Jacobian w.r.t. (log sigma_t, logit albedo,
    atanh g) at the truth, by central differences of the (deterministic) render."""
    scene = mi.load_string(xml)
    params = mi.traverse(scene)
    keys = ["fog.sigma_t.value.value", "fog.albedo.value.value", "fog.phase_function.g"]
    kinds = ["log", "logit", "tanh"]
    x0 = np.array([fit.to_latent(k, TRUTH[n]) for k, n in zip(kinds, NAMES)], dtype=float)

    def render(x):
        for key, kind, xi in zip(keys, kinds, x):
            v = float(fit.from_latent_np(kind, xi))
            val = type(params[key])(v, v, v) if key != keys[2] else type(params[key])(v)
            dr.make_opaque(val)
            params[key] = val
        params.update()
        return np.asarray(mi.render(scene, spp=4), dtype=np.float64)

    img = render(x0)
    sw = np.sqrt(fit.loss_weights(img))
    cols = []
    for i in range(3):
        e = np.zeros(3)
        e[i] = 1e-3
        cols.append((sw * (render(x0 + e) - render(x0 - e)) / 2e-3).ravel())
    s = np.linalg.svd(np.stack(cols, 1), compute_uv=False)
    return s[0] / s[-1]


def test_parameters_are_identifiable():
    """The floor makes sigma_t and albedo separable: without it the Jacobian is an order of
    magnitude closer to singular (the weak direction keeps sigma_s e^{-sigma_t |p - o|} fixed)."""
    xml = fit.demo_scene_xml(res=RES, spp=4, sampler="stratified")
    a = xml.index('<shape type="rectangle"')
    b = xml.index("</shape>", a) + len("</shape>")
    with_floor, no_floor = _jacobian_condition(xml), _jacobian_condition(xml[:a] + xml[b:])
    print("condition number: with floor", with_floor, "fog only", no_floor)
    assert with_floor < 15
    assert no_floor > 2 * with_floor


# ---------------------------------------------------------------------------------------------
# recovery
# ---------------------------------------------------------------------------------------------
def test_fit_recovers_parameters_from_airlight_target():
    target = np.asarray(mi.render(_fit_scene(), spp=4))
    res = fit.fit(_fit_scene(), target, NAMES, iters=ITERS, lr=LR, decay=DECAY, spp=4, progress=False)
    err = _errors(res)
    print("airlight target:", res.values, err, f"{res.times[-1]:.1f} s + {res.warmup_s:.1f} s warm-up")
    assert res.truth_source == "scene" and res.truth is not None
    assert max(err.values()) < 0.01, err
    # the start was far: every parameter moved by much more than the tolerance
    for k in NAMES:
        assert abs(res.start[k][0] - TRUTH[k]) > 0.15 * abs(TRUTH[k])
    assert res.loss[-1] < 1e-3 * res.loss[0]


def test_fit_recovers_parameters_from_volpath_target():
    """Target: Mitsuba's volpath (max_depth 2: single scattering + direct light on the floor) at
    4096 spp; its noise is the only difference from the model. Within 3 %."""
    tscene = mi.load_string(fit.demo_scene_xml(res=RES, spp=4096, integrator="volpath"))
    target = np.asarray(mi.render(tscene, spp=4096, seed=7))
    res = fit.fit(_fit_scene(), target, NAMES, iters=ITERS, lr=LR, decay=DECAY, spp=4, progress=False)
    err = _errors(res)
    print("volpath target:", res.values, err)
    assert max(err.values()) < 0.03, err


# ---------------------------------------------------------------------------------------------
# the command
# ---------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def cli_files(tmp_path_factory):
    d = tmp_path_factory.mktemp("fit_cli")
    scene = d / "scene.xml"
    scene.write_text(fit.demo_scene_xml(res=RES, spp=4, sampler="stratified"))
    target = d / "target.exr"
    write_exr(target, np.asarray(mi.render(mi.load_string(scene.read_text()), spp=4)))
    return d, scene, target


def _cli(*args):
    return subprocess.run([str(Path(sys.executable).with_name("airlight")), "fit", *map(str, args)],
                          capture_output=True, text=True, cwd=REPO, timeout=600)


def test_fit_command_writes_outputs(cli_files):
    d, scene, target = cli_files
    out = d / "out"
    r = _cli(target, scene, "--params", "sigma_t,albedo,g", "--iters", "20", "-o", out, "-q")
    assert r.returncode == 0, r.stderr
    doc = json.loads((out / "fit.json").read_text())
    assert set(doc["parameters"]) == set(NAMES)
    p = doc["parameters"]["g"]
    assert p["transform"] == "tanh" and p["truth"] == [pytest.approx(0.3)]
    assert len(doc["history"]["loss"]) == 20 and doc["history"]["loss"][-1] < doc["history"]["loss"][0]
    assert doc["settings"]["integrator"]["type"] == "airlight"
    assert doc["settings"]["integrator"].get("max_crossings") == 1   # the scene's own airlight kept
    assert doc["settings"]["spp"] == 4
    assert (out / "fit.png").stat().st_size > 1000 and (out / "fitted.exr").is_file()
    # existing outputs are kept without --force
    r2 = _cli(target, scene, "--iters", "2", "-o", out, "-q")
    assert r2.returncode == 2 and "--force" in r2.stderr
    r3 = _cli(target, scene, "--iters", "2", "-o", out, "-q", "--force")
    assert r3.returncode == 0, r3.stderr


@pytest.mark.parametrize("args,message", [
    (["--params", "scale"], "not differentiable"),
    (["--params", "sigma_t,sigma_t"], "twice"),
    (["--iters", "0"], "--iters"),
    (["--init", "g=1.5"], "g"),
])
def test_fit_command_bad_input(cli_files, args, message):
    d, scene, target = cli_files
    r = _cli(target, scene, "-o", d / "bad", "-q", *args)
    assert r.returncode == 2, (r.stdout, r.stderr)
    assert r.stderr.startswith("airlight: error:") and message in r.stderr, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


def test_fit_command_missing_target(cli_files, tmp_path):
    d, scene, _ = cli_files
    r = _cli(tmp_path / "missing.exr", scene, "-o", tmp_path / "o2", "-q")
    assert r.returncode == 2 and "missing.exr" in r.stderr and len(r.stderr.strip().splitlines()) == 1


def test_fit_is_an_airlight_subcommand(cli_files, tmp_path):
    """``python -m mitsuba_airlight fit`` is the same command as the ``airlight fit`` console script."""
    d, scene, target = cli_files
    r = subprocess.run([sys.executable, "-m", "mitsuba_airlight", "fit", str(target), str(scene),
                        "--iters", "3", "-o", str(tmp_path / "o3"), "-q"],
                       capture_output=True, text=True, cwd=REPO, timeout=600)
    assert r.returncode == 0, r.stderr
    assert len(json.loads((tmp_path / "o3" / "fit.json").read_text())["history"]["loss"]) == 3
