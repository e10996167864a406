"""Every scene in scenes/ respects the analytic model's constraints, loads, and renders at 16x16."""
from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest

from mitsuba_airlight.tools.render import ensure_variant, load_scene_info, render

ensure_variant("llvm_ad_rgb")  # sets the variant and registers the package's plugins

SCENES_DIR = Path(__file__).resolve().parent.parent / "scenes"
SCENES = sorted(SCENES_DIR.glob("*.xml"))
EXPECTED = {"lighthouse", "point_fog", "hg_halo", "spot_floor", "chromatic", "fog_box", "street", "thick", "thin",
            "shafts_lighthouse", "shafts_window", "shafts_street", "shafts_room"}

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
        expected = ("512", "288") if path.stem.endswith("lighthouse") else ("256", "256")
        assert (d["res_x"], d["res_y"]) == expected, path.name
