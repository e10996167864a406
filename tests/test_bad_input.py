"""Bad input: every invalid scene, parameter or environment gives a clear error naming the offender.

Where Mitsuba itself rejects the input at load time (|g| >= 1, an RGB albedo outside [0, 1]) its
message is checked; where Mitsuba accepts it, the ``airlight`` integrator must raise
:class:`mitsuba_airlight.SceneError` (the package's one error type) naming the plugin and the parameter,
from :func:`mitsuba_airlight.validate` and at the first render (``integrator.render``; ``mi.render`` wraps
it in a ``RuntimeError`` whose ``__cause__`` it is, and calls nothing of the integrator before) and after
``params.update()``. The command line is run as a real subprocess (``python -m mitsuba_airlight``):
exit code 2 and one ``airlight: error: ...`` line, no traceback.
"""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import mitsuba as mi

from mitsuba_airlight.tools.render import ensure_variant

ensure_variant("llvm_ad_rgb")

import mitsuba_airlight  # noqa: E402
from mitsuba_airlight import AirlightEnvironmentError, check_llvm_version  # noqa: E402
from mitsuba_airlight import SceneError  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
POINT = ROOT / "scenes" / "point_fog.xml"


def scene_dict(medium=None, emitter=None, phase=None, extra=None, integrator=None):
    med = dict(medium or {"type": "homogeneous", "sigma_t": 0.5, "albedo": 0.8})
    med.setdefault("id", "fog")
    if phase is not None:
        med["phase"] = phase
    d = {"type": "scene", "integrator": integrator or {"type": "airlight"},
         "sensor": {"type": "perspective", "medium": med,
                    "to_world": mi.ScalarTransform4f().look_at([0, 0, -4], [0, 0, 0], [0, 1, 0]),
                    "film": {"type": "hdrfilm", "width": 4, "height": 4},
                    "sampler": {"type": "independent", "sample_count": 1}},
         "light": emitter or {"type": "point", "position": [0, 0, 1], "intensity": {"type": "rgb", "value": 1.0}}}
    d.update(extra or {})
    return d


def spot(cutoff=20.0, beam=10.0):
    return {"type": "spot", "cutoff_angle": cutoff, "beam_width": beam,
            "to_world": mi.ScalarTransform4f().look_at([0, 0, 1], [0, 0, -1], [0, 1, 0])}


def render_error(scene) -> SceneError:
    """The SceneError of the first render (integrator.render, as mi.render calls it)."""
    with pytest.raises(SceneError) as ei:
        scene.integrator().render(scene, scene.sensors()[0])
    return ei.value


def refused(d):
    """``mi.load_dict(d)``, expected to raise, without parallel loading: Mitsuba's parallel loader
    can report a dependent object's "Child object at index 1 has not been instantiated yet" instead
    of the error that failed the child (once in CI, for the airlight integrator's 'degree')."""
    return mi.load_dict(d, parallel=False)


def assert_same_image(a, b):
    """``a`` and ``b`` equal bit for bit (saying where they are not: how many pixels, by how much)."""
    if not np.array_equal(a, b):
        diff = np.abs(a.astype(np.float64) - b)
        raise AssertionError(f"images differ in {int(np.sum(a != b))} of {a.size} values (NaN: "
                             f"{int(np.isnan(a).sum())}, {int(np.isnan(b).sum())}); largest difference "
                             f"{np.nanmax(diff):.3g}, relative {np.nanmax(diff / np.maximum(np.abs(b), 1e-30)):.3g}")


def assert_names(err, *words):
    msg = str(err)
    assert "\n" not in msg.strip(), f"not one line: {msg!r}"
    for w in words:
        assert w in msg, f"{w!r} not in {msg!r}"


# ---------------------------------------------------------------------------------------------
# media
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("medium, words", [
    ({"type": "homogeneous", "sigma_t": -0.5, "albedo": 0.8}, ("sigma_t", ">= 0", "-0.5")),
    ({"type": "homogeneous", "sigma_t": float("nan"), "albedo": 0.8}, ("sigma_t", "finite")),
    ({"type": "homogeneous", "sigma_t": 0.5, "albedo": 0.8, "scale": -1.0}, ("scale", ">= 0", "-1")),
    ({"type": "homogeneous", "sigma_t": 0.5, "albedo": 1.5}, ("albedo", "[0, 1]", "1.5")),
    ({"type": "homogeneous", "sigma_t": 0.5, "albedo": -0.1}, ("albedo", "[0, 1]", "-0.1")),
], ids=["negative_sigma_t", "nan_sigma_t", "negative_scale", "albedo_above_1", "albedo_below_0"])
def test_invalid_medium_parameter_names_medium_and_parameter(medium, words):
    scene = mi.load_dict(scene_dict(medium))   # Mitsuba accepts these
    assert_names(render_error(scene), "airlight", "medium 'fog'", "HomogeneousMedium", *words)


def test_mi_render_chains_the_scene_error():
    """mi.render (a dr.custom op) re-raises as RuntimeError; the SceneError is its __cause__."""
    scene = mi.load_dict(scene_dict({"type": "homogeneous", "sigma_t": -0.5, "albedo": 0.8}))
    with pytest.raises(RuntimeError) as ei:
        mi.render(scene)
    cause = ei.value.__cause__ or ei.value.__context__
    assert isinstance(cause, SceneError) and "sigma_t" in str(cause)


def test_one_public_error_type():
    from mitsuba_airlight import errors
    from mitsuba_airlight.tools import render
    from mitsuba_airlight.model import scene
    assert scene.SceneError is render.SceneError is errors.SceneError is SceneError
    assert issubclass(SceneError, ValueError)


class _Spy(mitsuba_airlight.integrators.airlight.AirlightIntegrator):
    """airlight, recording which of its methods mi.render calls and from which Python function."""
    calls: list = []

    def __getattribute__(self, name):
        if not name.startswith("__"):
            import inspect
            type(self).calls.append((name, inspect.stack()[1].function))
        return super().__getattribute__(name)


def test_mi_render_calls_the_integrator_only_inside_its_custom_op():
    """Why validation cannot happen inside mi.render before Dr.Jit's custom operation: the first
    integrator method mi.render calls is ``render``, from ``_RenderOp.eval`` (inside ``dr.custom``,
    which turns every exception into a RuntimeError). Hence :func:`mitsuba_airlight.validate`."""
    mi.register_integrator("airlight_spy", lambda props: _Spy(props))
    scene = mi.load_dict(scene_dict({"type": "homogeneous", "sigma_t": 0.5, "albedo": 1.5},
                                    integrator={"type": "airlight_spy"}))
    _Spy.calls.clear()
    with pytest.raises(RuntimeError) as ei:
        mi.render(scene)
    assert _Spy.calls and _Spy.calls[0] == ("render", "eval"), _Spy.calls[:3]
    assert "custom differentiable operation" in str(ei.value)
    assert isinstance(ei.value.__cause__, SceneError) and "albedo" in str(ei.value.__cause__)


@pytest.mark.parametrize("extra, medium, words", [
    (None, {"type": "homogeneous", "sigma_t": 0.5, "albedo": 1.5}, ("medium 'fog'", "albedo", "[0, 1]")),
    ({"shape": {"type": "sphere", "emitter": {"type": "area"}}}, None, ("AreaLight", "not supported")),
], ids=["albedo_1.5", "area_light"])
def test_validate_raises_the_scene_error_before_rendering(extra, medium, words):
    scene = mi.load_dict(scene_dict(medium, extra=extra))
    with pytest.raises(SceneError) as ei:
        mitsuba_airlight.validate(scene)
    assert_names(ei.value, "airlight", *words)


def test_validate_accepts_valid_scenes_and_honours_unsupported_ignore():
    mitsuba_airlight.validate(mi.load_file(str(POINT)))
    area = {"shape": {"type": "sphere", "emitter": {"type": "area"}}}
    mitsuba_airlight.validate(mi.load_dict(scene_dict(extra=area, integrator={"type": "airlight",
                                                                              "unsupported": "ignore"})))


def _fog_in_glass(bsdf, integrator=None):
    """Camera in vacuum, a sphere of fog behind a ``bsdf`` boundary, the lamp inside it."""
    return mi.load_dict({
        "type": "scene", "integrator": integrator or {"type": "airlight"},
        "sensor": {"type": "perspective", "film": {"type": "hdrfilm", "width": 4, "height": 4},
                   "to_world": mi.ScalarTransform4f().look_at([0, 0, -5], [0, 0, 0], [0, 1, 0])},
        "inside": {"type": "homogeneous", "id": "inside", "sigma_t": 0.5, "albedo": 0.9},
        "ball": {"type": "sphere", "radius": 1.5, "bsdf": bsdf, "interior": {"type": "ref", "id": "inside"}},
        "light": {"type": "point", "position": [0, 0, 0], "intensity": 5.0}})


@pytest.mark.parametrize("bsdf", [{"type": "dielectric"}, {"type": "roughdielectric"},
                                  {"type": "thindielectric"}], ids=lambda b: b["type"])
def test_medium_behind_a_refracting_boundary_is_named(bsdf):
    """volpath refracts at a dielectric medium boundary; the model follows null boundaries only, so
    the fog inside would render black: refused, naming the shape, the BSDF and the way out."""
    assert_names(render_error(_fog_in_glass(bsdf)), "airlight", "Sphere", "non-null BSDF", "Dielectric",
                 "null", 'unsupported="ignore"')


def test_medium_behind_a_refracting_boundary_ignored_on_request():
    """With unsupported="ignore" the scene is accepted and the boundary listed as rendered opaque."""
    from mitsuba_airlight.model.scene import SceneModel
    scene = _fog_in_glass({"type": "dielectric"}, {"type": "airlight", "unsupported": "ignore"})
    mitsuba_airlight.validate(scene)
    ignored = SceneModel(scene, unsupported="ignore").ignored
    assert len(ignored) == 1 and "Sphere" in ignored[0] and "opaque" in ignored[0], ignored


@pytest.mark.parametrize("bsdf, null", [({"type": "null"}, True), ({"type": "diffuse"}, False),
                                         ({"type": "dielectric"}, False),
                                         ({"type": "mask", "opacity": 0.5, "bsdf": {"type": "diffuse"}}, False)],
                         ids=["null", "diffuse", "dielectric", "mask"])
def test_null_boundaries_are_recognised(bsdf, null):
    """Only Mitsuba's null BSDF is a pure pass-through boundary (a mask has a null lobe but is partly opaque)."""
    from mitsuba_airlight.model.scene import _is_null_bsdf
    assert _is_null_bsdf(mi.load_dict(bsdf)) is null


def test_opaque_shapes_in_fog_are_fine():
    """A diffuse shape whose exterior is the fog (as Mitsuba scenes declare objects in a medium) is
    not a boundary the model cannot follow (nor a boundary light paths cross: it stops light, a
    shadow): accepted, and it renders finite values. The render runs in a fresh process: with spheres
    of earlier tests' scenes still alive in this one, Dr.Jit 1.5 emitted the sphere's
    compute_surface_interaction callable twice into one kernel ("jit_llvm_compile(): invalid
    redefinition of function", a fatal abort; upstream, depending on which scenes are alive)."""
    scene = mi.load_dict(scene_dict(extra=BALL_IN_FOG))
    mitsuba_airlight.validate(scene)
    code = ("import numpy as np, mitsuba as mi\n"
            "mi.set_variant('llvm_ad_rgb')\n"
            "import mitsuba_airlight, test_bad_input as t\n"
            "img = np.array(mi.render(mi.load_dict(t.scene_dict(extra=t.BALL_IN_FOG)), spp=4))\n"
            "assert np.all(np.isfinite(img)) and img.max() > 0, img\n")
    out = subprocess.run([sys.executable, "-c", code], cwd=Path(__file__).parent, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr[-2000:]


BALL_IN_FOG = {"ball": {"type": "sphere", "radius": 0.3, "center": [0, 0, 2], "bsdf": {"type": "diffuse"},
                        "exterior": {"type": "ref", "id": "fog"}}}


def test_rgb_albedo_above_one_rejected_by_mitsuba():
    with pytest.raises(RuntimeError) as ei:
        refused(scene_dict({"type": "homogeneous", "sigma_t": 0.5,
                            "albedo": {"type": "rgb", "value": [0.5, 1.2, 0.3]}}))
    msg = str(ei.value)
    assert "homogeneous" in msg and "1.2" in msg and "[0, 1]" in msg, msg


def test_albedo_updated_out_of_range_is_caught():
    scene = mi.load_dict(scene_dict())
    scene.integrator().render(scene, scene.sensors()[0])
    p = mi.traverse(scene)
    p["sensor.medium.albedo.value.value"] = mi.Float(1.5)
    p.update()
    assert_names(render_error(scene), "medium 'fog'", "albedo", "1.5")


@pytest.mark.parametrize("g", [1.0, -1.0, 1.2])
def test_hg_g_out_of_range_rejected_by_mitsuba(g):
    with pytest.raises(RuntimeError) as ei:
        refused(scene_dict(phase={"type": "hg", "g": g}))
    msg = str(ei.value)
    assert "HGPhaseFunction" in msg and "asymmetry parameter" in msg and "(-1, 1)" in msg, msg


@pytest.mark.parametrize("g", [1.0, -1.0])
def test_hg_g_updated_to_one_names_g(g):
    scene = mi.load_dict(scene_dict(phase={"type": "hg", "g": 0.5}))
    scene.integrator().render(scene, scene.sensors()[0])
    p = mi.traverse(scene)
    p["sensor.medium.phase_function.g"] = g
    p.update()
    assert_names(render_error(scene), "medium 'fog'", "'g'", "|g| < 1")


def _grid(value=0.5):
    return {"type": "gridvolume", "grid": mi.VolumeGrid(np.full((2, 2, 2, 1), value, np.float32))}


def test_heterogeneous_medium_rejected():
    scene = mi.load_dict(scene_dict({"type": "heterogeneous", "sigma_t": _grid(), "albedo": 0.8}))
    assert_names(render_error(scene), "medium 'fog'", "HeterogeneousMedium", "not homogeneous", "volpath")


def test_homogeneous_medium_with_grid_albedo_rejected():
    scene = mi.load_dict(scene_dict({"type": "homogeneous", "sigma_t": 0.5, "albedo": _grid()}))
    assert_names(render_error(scene), "medium 'fog'", "'sigma_t' and 'albedo'", "volume grids")


# ---------------------------------------------------------------------------------------------
# lights
# ---------------------------------------------------------------------------------------------
def test_spot_beam_wider_than_cutoff_rejected():
    scene = mi.load_dict(scene_dict(emitter=spot(20.0, 30.0)))
    assert_names(render_error(scene), "spot light 'light'", "beam_width", "cutoff_angle", "30", "20")


def test_spot_beam_updated_wider_than_cutoff_before_first_render():
    scene = mi.load_dict(scene_dict(emitter=spot(20.0, 10.0)))
    p = mi.traverse(scene)
    p["light.beam_width"] = 25.0
    p.update()
    assert_names(render_error(scene), "spot light 'light'", "beam_width", "25")


def test_spot_beam_updated_wider_than_cutoff_after_first_render():
    scene = mi.load_dict(scene_dict(emitter=spot(20.0, 10.0)))
    scene.integrator().render(scene, scene.sensors()[0])
    p = mi.traverse(scene)
    p["light.beam_width"] = 25.0
    p.update()
    assert_names(render_error(scene), "spot light 'light'", "beam_width", "25")


UNSUPPORTED = {
    "area": ({"shape": {"type": "sphere", "emitter": {"type": "area"}}}, "AreaLight"),
    "constant": ({"env": {"type": "constant"}}, "ConstantBackgroundEmitter"),
    "envmap": ({"env": {"type": "envmap", "bitmap": mi.Bitmap(np.ones((4, 8, 3), np.float32))}},
               "EnvironmentMapEmitter"),
    "directional": ({"sun": {"type": "directional", "direction": [0, 0, 1]}}, "DirectionalEmitter"),
}


@pytest.mark.parametrize("kind", sorted(UNSUPPORTED))
def test_unsupported_emitter_named(kind):
    extra, cls = UNSUPPORTED[kind]
    scene = mi.load_dict(scene_dict(extra=extra))
    assert_names(render_error(scene), "airlight", "emitter", cls, "not supported", "'point' and 'spot'",
                 'unsupported="ignore"')


@pytest.mark.parametrize("kind", ["directional", "constant"])
def test_unsupported_emitter_ignored_on_request(kind):
    extra, _ = UNSUPPORTED[kind]
    scene = mi.load_dict(scene_dict(extra=extra, integrator={"type": "airlight", "unsupported": "ignore"}))
    img = np.asarray(scene.integrator().render(scene, scene.sensors()[0]))
    assert np.all(np.isfinite(img)) and img.max() > 0


# ---------------------------------------------------------------------------------------------
# integrator parameters, variant, libLLVM
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("spec, words", [
    ({"type": "airlight", "degree": 40}, ("degree", "[0, 32]", "40")),
    ({"type": "airlight", "unsupported": "maybe"}, ("unsupported", "'error' or 'ignore'", "maybe")),
])
def test_bad_integrator_parameter(spec, words):
    with pytest.raises(Exception) as ei:
        refused(scene_dict(integrator=spec))
    for w in words:
        assert w in str(ei.value), str(ei.value)


@pytest.mark.parametrize("kind", ["airlight", "raymarch", "equiangular"])
def test_volpath_depth_parameters(kind):
    """A volpath scene's max_depth / rr_depth (Mitsuba's own scenes pass them to $integrator):
    max_depth 2 and rr_depth are accepted and change nothing; a deeper path names max_depth and the
    way out, and renders single scattering with unsupported="ignore"; 0 and 1 are refused."""
    # One scene, each integrator passed to mi.render (the claim is about the integrator's
    # parameters), and a box filter: a pixel then takes one sample at 1 spp. With the default
    # Gaussian each pixel sums the samples of both of the film's 8-lane SIMD packets into per-thread
    # copies (Dr.Jit's scatter-add on LLVM) added at the end, so its last bit depends on whether one
    # thread or two ran the packets (CI at 11265d8 once found the two renders unequal).
    d = scene_dict(integrator={"type": kind})
    d["sensor"]["film"]["rfilter"] = {"type": "box"}
    scene = mi.load_dict(d)
    base = np.asarray(mi.render(scene, spp=1))
    same = mi.load_dict({"type": kind, "max_depth": 2, "rr_depth": 3})
    assert_same_image(np.asarray(mi.render(scene, integrator=same, spp=1)), base)
    for depth, words in ((-1, ("max_depth", "-1", "multiple scattering", "unsupported")),
                         (8, ("max_depth", "8", "max_depth=2")), (1, ("max_depth", "= 1", "volpath"))):
        with pytest.raises(Exception) as ei:
            refused(scene_dict(integrator={"type": kind, "max_depth": depth}))
        for w in words:
            assert w in str(ei.value), (depth, str(ei.value))
    ignored = mi.load_dict({"type": kind, "max_depth": -1, "unsupported": "ignore"})
    assert_same_image(np.asarray(mi.render(scene, integrator=ignored, spp=1)), base)
    with pytest.raises(Exception):
        refused(scene_dict(integrator={"type": kind, "max_depth": 1, "unsupported": "ignore"}))


def test_variant_without_llvm_rejected():
    try:
        with pytest.raises(AirlightEnvironmentError) as ei:
            mitsuba_airlight.register("scalar_rgb")
        msg = str(ei.value)
        assert "scalar_rgb" in msg and "not supported" in msg and "llvm_ad_rgb" in msg, msg
    finally:
        mi.set_variant("llvm_ad_rgb")   # register() switched the variant before refusing it
        mitsuba_airlight.register()


@pytest.mark.parametrize("version", [(15, 0, 7), (14, 0, 6), (17, 0, 6)])
def test_old_libllvm_rejected(version):
    with pytest.raises(AirlightEnvironmentError) as ei:
        check_llvm_version(version)
    msg = str(ei.value)
    assert ".".join(map(str, version)) in msg and "libllvm19" in msg and "DRJIT_LIBLLVM_PATH" in msg, msg


def test_missing_libllvm_rejected():
    with pytest.raises(AirlightEnvironmentError, match="no libLLVM"):
        check_llvm_version(None)


@pytest.mark.parametrize("version", [(18, 1, 8), (19, 1, 7)])
def test_recent_libllvm_accepted(version):
    check_llvm_version(version)


# ---------------------------------------------------------------------------------------------
# the command line, as a subprocess: exit code 2 and one error line
# ---------------------------------------------------------------------------------------------
def cli(*args, cwd=None):
    p = subprocess.run([sys.executable, "-m", "mitsuba_airlight", *map(str, args)], capture_output=True,
                       text=True, timeout=300, cwd=cwd)
    errs = [ln for ln in p.stderr.splitlines() if ln.startswith("airlight: error:")]
    return p.returncode, p.stderr, errs


def assert_cli_error(rc, stderr, errs, *words):
    assert rc == 2, f"exit code {rc}: {stderr}"
    assert len(errs) == 1, stderr
    assert "Traceback" not in stderr, stderr
    for w in words:
        assert w in errs[0], (w, errs[0])


TINY = ["--res", "4x4", "--spp", "1", "-q"]


def test_cli_malformed_xml(tmp_path):
    bad = tmp_path / "bad.xml"
    bad.write_text('<scene version="3.0.0">\n  <emitter type="point">\n</scene>\n')
    assert_cli_error(*cli("render", bad, "-o", tmp_path / "o.exr", *TINY), "malformed XML", "bad.xml", "line 3")


def test_cli_unreadable_xml(tmp_path):
    bad = tmp_path / "binary.xml"
    bad.write_bytes(b"\xff\xfe\x00<scene>\x80\x81")
    assert_cli_error(*cli("render", bad, "-o", tmp_path / "o.exr", *TINY), "cannot read scene file", "binary.xml")


def test_cli_scene_is_a_directory(tmp_path):
    d = tmp_path / "scene.xml"
    d.mkdir()
    assert_cli_error(*cli("render", d, "-o", tmp_path / "o.exr", *TINY), "is a directory")


def test_cli_missing_output_directory(tmp_path):
    out = tmp_path / "nope" / "deeper" / "o.exr"
    assert_cli_error(*cli("render", POINT, "-o", out, *TINY), "does not exist", "nope")
    assert not (tmp_path / "nope").exists()


def test_cli_existing_output_needs_force(tmp_path):
    out = tmp_path / "o.exr"
    out.write_bytes(b"old")
    assert_cli_error(*cli("render", POINT, "-o", out, "--integrator", "volpath", *TINY),
                     "already exists", "--force")
    assert out.read_bytes() == b"old"


def test_cli_invalid_medium_is_one_line(tmp_path):
    """Mitsuba rejects a negative rgb sigma_t at load and names the plugin and the value, not the
    parameter: the CLI adds it (render._offending_parameter), also through a $name default."""
    text = POINT.read_text()
    import re
    bad = tmp_path / "neg.xml"
    bad.write_text(re.sub(r'(<\w+ name="sigma_t" value=")[^"]*"', r'\g<1>-1"', text, count=1))
    assert_cli_error(*cli("render", bad, "-o", tmp_path / "o.exr", *TINY), "parameter 'sigma_t' = -1", "medium")
    via_default = tmp_path / "neg_default.xml"
    via_default.write_text(re.sub(r'(<default name="albedo" value=")[^"]*"', r'\g<1>1.5"', text, count=1))
    assert_cli_error(*cli("render", via_default, "-o", tmp_path / "o.exr", *TINY), "parameter 'albedo' = 1.5")
