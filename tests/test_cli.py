"""The ``airlight`` command line, the atomic writers and the comparison metrics.

Renders are tiny (16x16, a few spp). The CLI is called in-process (``cli.main``) except for the
``--help`` checks, which run the real entry points.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import mitsuba as mi

from mitsuba_airlight.tools import io, metrics
from mitsuba_airlight.tools.cli import main
from mitsuba_airlight.tools.render import SceneError, ensure_variant, load_scene_info, parse_resolution

# sets the variant, then registers this package's plugins (a warning, not an error, if one of them is
# half-written: these tests need only Mitsuba's own integrators)
ensure_variant("llvm_ad_rgb")

ROOT = Path(__file__).resolve().parent.parent
SCENES = ROOT / "scenes"
POINT = SCENES / "point_fog.xml"

# Integrators the scenes/commands are exercised with: the ground truth and ours.
INTEGRATORS = ["volpath", "airlight"]

TINY = ["--res", "16x16", "--spp", "4", "-q"]


def run_cli(capsys, *argv):
    rc = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return rc, out, err


def error_line(err: str) -> str:
    """The CLI's error line (a registration warning from a half-written plugin may precede it)."""
    lines = [ln for ln in err.splitlines() if ln.startswith("airlight: error:")]
    assert len(lines) == 1, f"expected exactly one error line, got: {err!r}"
    return lines[0]


# ---------------------------------------------------------------------------------------------
# entry points
# ---------------------------------------------------------------------------------------------
def test_help_module():
    p = subprocess.run([sys.executable, "-m", "mitsuba_airlight", "--help"], capture_output=True, text=True,
                       timeout=60)
    assert p.returncode == 0, p.stderr
    for word in ("render", "compare", "info"):
        assert word in p.stdout


def test_help_console_script():
    exe = Path(sys.executable).with_name("airlight")
    assert exe.exists(), f"console script {exe} missing: pip install -e . (make setup)"
    p = subprocess.run([str(exe), "render", "--help"], capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    for opt in ("--spp", "--res", "--variant", "--integrator", "--force", "-o"):
        assert opt in p.stdout


SCENE_COMMANDS = {"render": ["s.xml"], "compare": ["s.xml"], "animate": ["s.xml", "--frames", "2"],
                  "fit": ["t.exr", "s.xml"], "dataset": ["s.xml", "--count", "2", "--vary", "g=0:0.5"]}


def test_shared_options_are_declared_once(monkeypatch):
    """Every scene subcommand gets SCENE, --variant, --integrator, -I, -D, --seed from the one
    options.add_scene_options; bench and info get --variant (and bench --seed) from the same
    functions; all of them parse the same way."""
    from mitsuba_airlight.tools import cli, options
    calls = {}
    for name in ("add_scene_options", "add_variant_option", "add_seed_option"):
        def spy(p, *a, _real=getattr(options, name), _name=name, **k):
            calls.setdefault(_name, []).append(p.prog.split()[-1])
            return _real(p, *a, **k)
        monkeypatch.setattr(options, name, spy)
    parser = cli.build_parser()
    assert sorted(calls["add_scene_options"]) == sorted(SCENE_COMMANDS)
    assert sorted(calls["add_variant_option"]) == sorted(["airlight", "info", "bench", *SCENE_COMMANDS])
    assert sorted(calls["add_seed_option"]) == sorted(["bench", *SCENE_COMMANDS])
    shared = ["-D", "x=1", "-D", "y=b", "-I", "degree=4", "--integrator", "airlight", "--variant", "scalar_rgb",
              "--seed", "3"]
    for command, positional in SCENE_COMMANDS.items():
        args = parser.parse_args([command, *positional, *shared])
        assert options.scene_params(args) == {"x": "1", "y": "b"}, command
        assert options.integrator_from(args) == {"type": "airlight", "degree": 4}, command
        assert (args.variant, args.seed, args.scene) == ("scalar_rgb", 3, "s.xml"), command
        assert parser.parse_args([command, *positional]).variant == "llvm_ad_rgb", command
    args = parser.parse_args(["bench", "--variant", "scalar_rgb", "--seed", "5"])
    assert (args.variant, args.seed) == ("scalar_rgb", 5)


def test_info(capsys):
    rc, out, _ = run_cli(capsys, "info")
    assert rc == 0
    assert "mitsuba" in out and "libLLVM" in out


# ---------------------------------------------------------------------------------------------
# render
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("integrator", INTEGRATORS)
def test_render_writes_exr_and_png(tmp_path, capsys, integrator):
    exr = tmp_path / "img.exr"
    rc, out, err = run_cli(capsys, "render", POINT, "-o", exr, "--integrator", integrator, *TINY)
    assert rc == 0, err
    png = tmp_path / "img.png"
    assert exr.is_file() and png.is_file()
    assert str(exr) in out
    img, hdr = io.read_exr(exr)
    assert img.shape == (16, 16, 3) and img.dtype == np.float32
    assert np.all(np.isfinite(img)) and np.all(img >= 0) and img.max() > 0
    for key in ("integrator", "integrator_settings", "spp", "render_time_s", "variant", "scene", "resolution"):
        assert key in hdr, key
    assert hdr["integrator"] == integrator
    assert json.loads(hdr["integrator_settings"])["type"] == integrator
    assert hdr["spp"] == "4" and hdr["resolution"] == "16x16" and hdr["variant"] == "llvm_ad_rgb"
    assert float(hdr["render_time_s"]) > 0
    px = io.read_png(png)
    assert px.shape[:2] == (16, 16) and px.dtype == np.uint8 and px.max() > 0
    assert not list(tmp_path.glob(".*.tmp")), "temporary files left behind"


def test_render_passes_add_stderr_layer(tmp_path, capsys):
    exr = tmp_path / "p.exr"
    rc, _, err = run_cli(capsys, "render", POINT, "-o", exr, "--integrator", "volpath", "--res", "16x16",
                         "--spp", "8", "--passes", "4", "-q")
    assert rc == 0, err
    layers, hdr = io.read_exr_layers(exr)
    assert set(layers) == {"", "stderr"} and hdr["passes"] == "4" and hdr["spp_per_pass"] == "2"
    assert np.all(layers["stderr"] >= 0) and layers["stderr"].max() > 0


def test_refuses_overwrite_without_force(tmp_path, capsys):
    exr = tmp_path / "a.exr"
    args = ["render", POINT, "-o", exr, "--integrator", "volpath", *TINY]
    assert run_cli(capsys, *args)[0] == 0
    before = exr.read_bytes()
    rc, _, err = run_cli(capsys, *args, "--seed", "7")
    assert rc == 2
    line = error_line(err)
    assert "already exists" in line and "--force" in line and str(exr) in line
    assert "Traceback" not in err
    assert exr.read_bytes() == before
    rc, _, err = run_cli(capsys, *args, "--seed", "7", "--force")
    assert rc == 0, err
    assert exr.read_bytes() != before  # another seed: other noise
    assert not list(tmp_path.glob(".*.tmp"))


def test_existing_png_also_blocks_render(tmp_path, capsys):
    (tmp_path / "b.png").write_bytes(b"not mine")
    rc, _, err = run_cli(capsys, "render", POINT, "-o", tmp_path / "b.exr", "--integrator", "volpath", *TINY)
    assert rc == 2 and "b.png" in error_line(err)
    assert not (tmp_path / "b.exr").exists(), "nothing may be written when an output is refused"


def test_default_output_directory_is_created(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    rc, out, err = run_cli(capsys, "render", POINT, "--integrator", "volpath", *TINY)
    assert rc == 0, err
    assert (tmp_path / "out" / "point_fog.exr").is_file() and (tmp_path / "out" / "point_fog.png").is_file()


# ---------------------------------------------------------------------------------------------
# bad input: exit code 2, one line on stderr naming the problem, no traceback
# ---------------------------------------------------------------------------------------------
def _bad(capsys, *argv):
    rc, _, err = run_cli(capsys, *argv)
    assert rc == 2, err
    assert "Traceback" not in err
    return error_line(err)


def test_error_missing_scene(tmp_path, capsys):
    line = _bad(capsys, "render", tmp_path / "nope.xml", "-o", tmp_path / "x.exr", *TINY)
    assert "not found" in line and "nope.xml" in line


def test_error_malformed_xml(tmp_path, capsys):
    bad = tmp_path / "bad.xml"
    bad.write_text('<scene version="3.0.0">\n  <integrator type="volpath">\n</scene>\n')
    line = _bad(capsys, "render", bad, "-o", tmp_path / "x.exr", *TINY)
    assert "malformed XML" in line and "bad.xml" in line and "line 3" in line


def test_error_unsupported_plugin(tmp_path, capsys):
    s = tmp_path / "plugin.xml"
    s.write_text(POINT.read_text().replace('<phase type="isotropic"/>', '<phase type="nosuchphase"/>'))
    line = _bad(capsys, "render", s, "-o", tmp_path / "x.exr", "--integrator", "volpath", *TINY)
    assert "unsupported" in line and "nosuchphase" in line and "plugin.xml" in line
    line = _bad(capsys, "render", POINT, "-o", tmp_path / "x.exr", "--integrator", "nosuchintegrator", *TINY)
    assert "unsupported integrator plugin 'nosuchintegrator'" in line


@pytest.mark.parametrize("res", ["0x16", "16x0", "-4x16", "16.5x16", "abcx16", "16", "20000x16", "16x16385"])
def test_error_impossible_resolution(tmp_path, capsys, res):
    line = _bad(capsys, "render", POINT, "-o", tmp_path / "x.exr", "--integrator", "volpath", f"--res={res}",
                "--spp", "1", "-q")
    assert "impossible resolution" in line
    assert not (tmp_path / "x.exr").exists()


def test_error_resolution_in_user_xml(tmp_path, capsys):
    s = tmp_path / "zero.xml"
    s.write_text(POINT.read_text().replace('<default name="res_x" value="256"/>', '<default name="res_x" value="0"/>'))
    line = _bad(capsys, "render", s, "-o", tmp_path / "x.exr", "--integrator", "volpath", "--spp", "1", "-q")
    assert "impossible resolution" in line and "0x256" in line


def test_error_missing_output_directory(tmp_path, capsys):
    target = tmp_path / "no" / "such" / "dir" / "x.exr"
    line = _bad(capsys, "render", POINT, "-o", target, "--integrator", "volpath", *TINY)
    assert "does not exist" in line and str(target.parent) in line
    assert not (tmp_path / "no").exists()


def test_error_unknown_scene_parameter(tmp_path, capsys):
    line = _bad(capsys, "render", POINT, "-o", tmp_path / "x.exr", "--integrator", "volpath", "-D", "nosuch=1",
                *TINY)
    assert "$nosuch" in line


def test_scene_parameter_override(tmp_path, capsys):
    outs = []
    for albedo in ("0.8", "0.4"):
        exr = tmp_path / f"a{albedo}.exr"
        rc, _, err = run_cli(capsys, "render", POINT, "-o", exr, "--integrator", "volpath", "-D",
                             f"albedo={albedo}", *TINY)
        assert rc == 0, err
        outs.append(io.read_exr(exr)[0])
    # same seed, same paths: radiance is linear in the albedo
    np.testing.assert_allclose(outs[1], 0.5 * outs[0], rtol=1e-4, atol=1e-6)


#: a scene written as Mitsuba's own test scenes are: its resolution is the parameter ``res`` (which
#: is also a keyword of ours), the integrator ``$integrator``, plus parameters named like the keywords
#: of ``mi.load_string`` (``parallel``) and of our loaders (``spp``, ``integrator``, ``params``)
MITSUBA_STYLE = """<scene version="3.0.0">
  <default name="res" value="12"/>
  <default name="spp" value="2"/>
  <default name="integrator" value="airlight"/>
  <default name="parallel" value="0.3"/>
  <default name="params" value="0.8"/>
  <integrator type="$integrator"/>
  <sensor type="perspective">
    <ref id="fog"/>
    <transform name="to_world"><lookat origin="0,0,-4" target="0,0,0" up="0,1,0"/></transform>
    <sampler type="independent"><integer name="sample_count" value="$spp"/></sampler>
    <film type="hdrfilm"><integer name="width" value="$res"/><integer name="height" value="$res"/></film>
  </sensor>
  <medium type="homogeneous" id="fog"><float name="sigma_t" value="$parallel"/><float name="albedo" value="$params"/></medium>
  <emitter type="point"><point name="position" x="0" y="0" z="1"/><rgb name="intensity" value="5"/></emitter>
</scene>"""


@pytest.mark.parametrize("command", ["render", "compare"])
def test_scene_parameters_never_collide_with_our_keywords(tmp_path, capsys, command):
    scene = tmp_path / "mts.xml"
    scene.write_text(MITSUBA_STYLE)
    out = tmp_path / ("r.exr" if command == "render" else "cmp")
    rc, text, err = run_cli(capsys, command, scene, "-o", out, "-q", "-D", "res=8", "-D", "spp=3",
                            "-D", "integrator=airlight", "-D", "parallel=0.6", "-D", "params=0.5",
                            *(["--seconds", "0.5"] if command == "compare" else []))
    assert rc == 0, err
    img, hdr = io.read_exr(out) if command == "render" else io.read_exr(out / "compare.exr", "airlight")
    assert img.shape[:2] == (8, 8), img.shape
    if command == "render":
        assert json.loads(hdr["scene_params"]) == {"res": "8", "spp": "3", "integrator": "airlight",
                                                   "parallel": "0.6", "params": "0.5"}
        assert "3 spp" in text


def test_scene_parameters_reach_the_scene(tmp_path):
    """-D values replace the scene's <default>s (sigma_t through a parameter named like a keyword of
    mi.load_string) and a defaults-only load keeps the file's values."""
    scene = tmp_path / "mts.xml"
    scene.write_text(MITSUBA_STYLE)
    def sigma_t(s):
        p = mi.traverse(s)
        return float(np.ravel(p[next(k for k in p.keys() if k.endswith("sigma_t.value.value"))])[0])

    s, info = load_scene_info(scene, params={"parallel": "0.6", "res": "5"})
    assert abs(sigma_t(s) - 0.6) < 1e-7 and info.resolution == (5, 5) and info.spp == 2
    s, info = load_scene_info(scene)
    assert abs(sigma_t(s) - 0.3) < 1e-7 and info.resolution == (12, 12)


def test_messages_print_the_resolved_integrator(tmp_path, capsys):
    scene = tmp_path / "mts.xml"
    scene.write_text(MITSUBA_STYLE)
    rc, text, err = run_cli(capsys, "render", scene, "-o", tmp_path / "a.exr", "-q")
    assert rc == 0, err
    assert "$" not in text and "2 spp, airlight" in text, text
    assert io.read_exr(tmp_path / "a.exr")[1]["integrator"] == "airlight"
    rc, text, err = run_cli(capsys, "render", scene, "-o", tmp_path / "v.exr", "-q", "-D", "integrator=volpath")
    assert rc == 0, err
    assert "2 spp, volpath" in text, text


# ---------------------------------------------------------------------------------------------
# load_scene on arbitrary user XML
# ---------------------------------------------------------------------------------------------
def test_load_scene_overrides_any_xml(tmp_path, monkeypatch):
    """No sampler/film/integrator in the file, a crop window, and a texture by relative path: the
    overrides are inserted and the path resolves against the scene's directory, not the cwd."""
    sub = tmp_path / "scn"
    sub.mkdir()
    io.write_png(sub / "tex.png", np.full((4, 4, 3), 0.5, np.float32), exposure=1.0)
    (sub / "user.xml").write_text("""<scene version="3.0.0">
  <sensor type="perspective">
    <transform name="to_world"><lookat origin="0,0,3" target="0,0,0" up="0,1,0"/></transform>
    <film type="hdrfilm"><integer name="width" value="64"/><integer name="height" value="64"/>
      <integer name="crop_width" value="40"/><integer name="crop_height" value="40"/></film>
  </sensor>
  <emitter type="point"><point name="position" x="0" y="0" z="2"/><rgb name="intensity" value="5"/></emitter>
  <shape type="rectangle">
    <bsdf type="diffuse"><texture type="bitmap" name="reflectance"><string name="filename" value="tex.png"/></texture></bsdf>
  </shape>
</scene>""")
    monkeypatch.chdir(tmp_path)  # not the scene's directory
    scene, info = load_scene_info(sub / "user.xml", integrator={"type": "volpath", "max_depth": 3}, spp=3,
                                  res=(20, 10))
    assert info.resolution == (20, 10) and info.spp == 3
    assert info.integrator == {"type": "volpath", "max_depth": 3}
    assert scene.integrator().class_name() == "VolumetricPathIntegrator"
    img = np.array(mi.render(scene))
    assert img.shape == (10, 20, 3) and img.max() > 0
    # without overrides the file's own settings stay
    _, info = load_scene_info(sub / "user.xml")
    assert info.resolution == (64, 64) and info.integrator == {"type": "path"}


def test_load_scene_errors_are_scene_errors(tmp_path):
    with pytest.raises(SceneError, match="not found"):
        load_scene_info(tmp_path / "missing.xml")
    with pytest.raises(SceneError, match="impossible resolution"):
        parse_resolution("0x5")
    assert parse_resolution("32x16") == (32, 16) and parse_resolution((8, 4)) == (8, 4)
    (tmp_path / "root.xml").write_text("<notascene/>")
    with pytest.raises(SceneError, match="not a Mitsuba scene"):
        load_scene_info(tmp_path / "root.xml")


# ---------------------------------------------------------------------------------------------
# compare (the analytic integrator stands in as volpath until it is registered)
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("integrator", INTEGRATORS)
def test_compare_writes_everything(tmp_path, capsys, integrator):
    out = tmp_path / "cmp"  # created by compare
    rc, stdout, err = run_cli(capsys, "compare", POINT, "--integrator", integrator, "--res", "16x16", "--spp", "16",
                              "--repeats", "1", "-o", out, "-q")
    assert rc == 0, err
    ref = "volpath_reference" if integrator == "volpath" else "volpath"
    for name in ("compare.png", "compare.exr", f"{integrator}.png", f"{ref}.png", "metrics.json"):
        assert (out / name).is_file(), name
    assert str(out / "compare.png") in stdout
    m = json.loads((out / "metrics.json").read_text())
    for key in ("rmse", "relative_mse", "deltaE2000_mean", "deltaE2000_p95", "agreement_4sigma"):
        assert np.isfinite(m["metrics"][key]), key
    assert 0 <= m["metrics"]["agreement_4sigma"] <= 1
    assert m["timing"]["reference"]["passes"] == 16 and m["speed_ratio"] > 0
    assert m["timing"]["test"]["median_s"] > 0
    layers, hdr = io.read_exr_layers(out / "compare.exr")
    assert {integrator, ref, f"{ref}_stderr", "relerr", "deltaE"} <= set(layers)
    assert layers["deltaE"].shape == (16, 16, 1)
    # refuses to overwrite
    rc, _, err = run_cli(capsys, "compare", POINT, "--integrator", integrator, "--res", "16x16", "--spp", "16",
                         "-o", out, "-q")
    assert rc == 2 and "--force" in error_line(err)


# ---------------------------------------------------------------------------------------------
# io
# ---------------------------------------------------------------------------------------------
def test_exr_roundtrip_layers_and_mono(tmp_path):
    rng = np.random.default_rng(1)
    rgb = rng.random((5, 7, 3), dtype=np.float32)
    mono = rng.random((5, 7), dtype=np.float32)
    io.write_exr(tmp_path / "m.exr", {"a": rgb, "b": mono, "": rgb * 2}, {"note": "hello", "n": 3})
    layers, hdr = io.read_exr_layers(tmp_path / "m.exr")
    np.testing.assert_array_equal(layers["a"], rgb)
    np.testing.assert_array_equal(layers["b"][..., 0], mono)
    np.testing.assert_array_equal(io.read_exr(tmp_path / "m.exr")[0], rgb * 2)
    assert hdr["note"] == "hello" and hdr["n"] == "3"
    io.write_exr(tmp_path / "y.exr", mono)
    img, _ = io.read_exr(tmp_path / "y.exr")
    assert img.shape == (5, 7, 1)
    with pytest.raises(KeyError):
        io.read_exr(tmp_path / "m.exr", layer="zzz")


def test_atomic_write_keeps_old_file_on_failure(tmp_path):
    p = tmp_path / "f.json"
    io.write_json(p, {"v": 1})
    with pytest.raises(FileExistsError, match="already exists") as e:   # the CLI adds the --force hint
        io.write_json(p, {"v": 2})
    assert "--force" not in str(e.value)
    with pytest.raises(RuntimeError):
        with io.atomic_path(p, force=True) as tmp:
            Path(tmp).write_text("partial")
            raise RuntimeError("crash while writing")
    assert json.loads(p.read_text()) == {"v": 1}
    io.write_json(p, {"v": np.float32(2.5), "a": np.arange(2)}, force=True)
    assert json.loads(p.read_text()) == {"v": 2.5, "a": [0, 1]}
    assert sorted(os.listdir(tmp_path)) == ["f.json"]
    with pytest.raises(FileNotFoundError, match="does not exist"):
        io.write_json(tmp_path / "missing" / "g.json", {})
    io.write_json(tmp_path / "made" / "g.json", {}, create_dirs=True)
    assert (tmp_path / "made" / "g.json").is_file()


def test_png_tonemap(tmp_path):
    img = np.zeros((4, 4, 3), np.float32)
    img[0, 0] = 1000.0
    img[1, 1] = 0.25
    px = io.to_srgb8(img, exposure=1.0)
    assert px[0, 0].tolist() == [255, 255, 255] and px[3, 3].tolist() == [0, 0, 0]
    assert 0 < px[1, 1, 0] < 255
    # sRGB encoding of the Reinhard value
    x = 0.25 * (1 + 0.25 / 16) / 1.25
    assert abs(int(px[1, 1, 0]) - round(255 * (1.055 * x ** (1 / 2.4) - 0.055))) <= 1
    io.write_png(tmp_path / "t.png", img)
    assert io.read_png(tmp_path / "t.png").shape[:2] == (4, 4)


# ---------------------------------------------------------------------------------------------
# metrics
# ---------------------------------------------------------------------------------------------
def test_metrics_basics():
    rng = np.random.default_rng(0)
    b = rng.random((8, 8, 3)) + 0.1
    assert metrics.rmse(b, b) == 0 and metrics.relative_mse(b, b) == 0
    assert metrics.rmse(b + 0.5, b) == pytest.approx(0.5)
    assert metrics.relative_mse(2 * b, b, eps=0) == pytest.approx(1.0)
    assert metrics.relative_rmse(3 * b, b, eps=0) == pytest.approx(2.0)
    de = metrics.delta_e2000_map(b, b)
    assert de.shape == (8, 8) and np.allclose(de, 0)
    assert metrics.delta_e2000_stats(b * 1.5, b)["mean"] > 1
    se = np.full_like(b, 0.01)
    assert metrics.agreement_rate(b, b, se) == 1.0
    assert metrics.agreement_rate(b + 0.039, b, se) == 1.0
    assert metrics.agreement_rate(b + 0.041, b, se) == 0.0
    bad = b.copy()
    bad[0, 0, 1] += 1
    assert metrics.agreement_rate(bad, b, se) == pytest.approx(63 / 64)
    rel = metrics.signed_relative_error(1.1 * b, b, eps=0)
    assert rel.shape == (8, 8) and np.allclose(rel, 0.1)
    assert np.all(metrics.signed_relative_error(0.5 * b, b, eps=0) < 0)
    m = metrics.compare_images(b, b, se)
    assert m["agreement_4sigma"] == 1 and m["rmse"] == 0


def test_agreement_rate_calibrated():
    """Independent Gaussian noise of the stated standard error: ~99.99 % within 4 sigma."""
    rng = np.random.default_rng(3)
    truth = np.ones((200, 200, 1))
    se = np.full_like(truth, 0.05)
    noisy = truth + rng.normal(0, 0.05, truth.shape)
    assert metrics.agreement_rate(truth, noisy, se) > 0.999
    assert metrics.agreement_rate(truth + 0.5, noisy, se) < 0.001  # a 10-sigma bias


def test_bench_errors_against_float64(tmp_path, capsys):
    """``airlight bench`` on a checkable scene gives every deterministic configuration its error against
    the float64 quadrature (CSV column ``rel_rmse_f64``; Monte Carlo rows leave it empty), gauss on
    powers of 2, and airlight at its default degree below a 4-node gauss rule there."""
    import csv
    rc, _, _ = run_cli(capsys, "bench", "--quick", "--scenes", "hg_halo", "--no-targets", "--res", "16",
                       "--max-spp", "4", "--out", tmp_path)
    assert rc == 0
    rows = list(csv.DictReader(open(tmp_path / "bench.csv")))
    det = [r for r in rows if r["method"].startswith(("airlight", "raymarch"))]
    assert det and all(float(r["rel_rmse_f64"]) >= 0 for r in det)
    assert all(r["rel_rmse_f64"] == "" for r in rows if r["method"] in ("volpath", "equiangular"))
    gauss = {int(r["param"]): float(r["rel_rmse_f64"]) for r in rows if r["method"] == "raymarch_gauss"}
    assert sorted(gauss) == [4, 8, 16, 32, 64, 128, 256]
    air6 = next(float(r["rel_rmse_f64"]) for r in rows if r["method"] == "airlight" and r["param"] == "6")
    assert air6 < 1e-4 < gauss[4]
