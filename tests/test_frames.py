"""Frozen frames (mitsuba_airlight/tools/frames.py): ``dr.freeze`` replays of an airlight frame.

Checked: a replayed frame equals ``mi.render`` of the same scene (point light, spot with an occluder,
many spots, tubes in closed form); parameters that are Dr.Jit values (a light's intensity and
position, the medium's sigma_t) change the replayed image as they change the rendered one without a
new recording; a change the traced kernel depends on in Python (a spot turned so that an occluder
enters its cone, HG g across a peak-split rung) records again and is still right; scenes the
integrator cannot trace without host reads (a light path through another medium: per-light kernels
with compaction) fall back to ``mi.render``.

Each test runs in a fresh process (:func:`fresh`): Dr.Jit records a frame only when the instances its
virtual calls may reach are all inputs of the frozen function, which other scenes alive in the
process break (the recording then fails, and FrozenFrames renders plainly), and Dr.Jit 1.5 was seen
to abort the process while recording after many scenes had been loaded in it.
"""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

import mitsuba_airlight

mitsuba_airlight.register("llvm_ad_rgb")

from mitsuba_airlight.tools.frames import FrozenFrames  # noqa: E402

SCENES = Path(__file__).resolve().parent.parent / "scenes"


def fresh(body: str, *args):
    """Run ``body(*args)`` (a function of this module) in a new Python process; fail with its output."""
    code = f"import test_frames as t; t.{body}(*{args!r})"
    out = subprocess.run([sys.executable, "-c", code], cwd=Path(__file__).parent, capture_output=True, text=True)
    assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-4000:]


def _plain(scene, integ, seed):
    return np.array(mi.render(scene, integrator=integ, spp=1, seed=seed))


def _close(a, b):
    return np.abs(a - b).max() <= 1e-5 * max(np.abs(b).max(), 1e-30)


@pytest.mark.parametrize("name", ["hg_halo", "spot_floor", "street", "shafts_street"])
def test_replayed_frames_equal_rendered_frames(name):
    fresh("replayed_frames_equal_rendered_frames", name)


@pytest.mark.parametrize("name", ["point_fog", "shafts_window"])
def test_frames_of_the_scenes_own_integrator(name):
    """``FrozenFrames(scene)`` with the integrator the scene file names (the README's example): the
    scene holds that integrator, and dr.freeze traverses a Python plugin's attributes, so an
    integrator holding its scene recursed without end; the frames are recorded and equal
    ``mi.render``."""
    fresh("frames_of_the_scenes_own_integrator", name)


def frames_of_the_scenes_own_integrator(name):
    scene = mi.load_file(str(SCENES / f"{name}.xml"), res_x=32, res_y=32, spp=1)
    frames = FrozenFrames(scene)
    imgs = [np.array(frames(seed)) for seed in range(3)]
    assert frames.frozen and frames.unfrozen_because is None and frames.recordings <= 2
    for seed, img in enumerate(imgs):
        assert _close(img, np.array(mi.render(scene, spp=1, seed=seed)))


def test_floor_frames_freeze():
    """The floor integrator's frames are recorded and replayed too (the bench compares frozen frames
    of airlight with frozen frames of the floor)."""
    fresh("floor_frames_freeze")


def floor_frames_freeze():
    scene = mi.load_file(str(SCENES / "spot_floor.xml"), res_x=32, res_y=32, spp=1)
    floor = mi.load_dict({"type": "floor"})
    frames = FrozenFrames(scene, floor)
    imgs = [np.array(frames(seed)) for seed in range(3)]
    assert frames.frozen and frames.recordings <= 2
    for seed, img in enumerate(imgs):
        assert _close(img, _plain(scene, floor, seed))


def replayed_frames_equal_rendered_frames(name):
    scene = mi.load_file(str(SCENES / f"{name}.xml"), res_x=32, res_y=32, spp=1)
    integ = mi.load_dict({"type": "airlight"})
    frames = FrozenFrames(scene, integ)
    imgs = [np.array(frames(seed)) for seed in range(4)]
    assert frames.frozen == (name != "shafts_street")     # its lamps sit inside hoods: sampled
    # (the first two frames record: the first render allocates the film's arrays; a plain render
    # in between would do so again)
    assert frames.recordings <= 2
    for seed, img in enumerate(imgs):
        assert np.all(np.isfinite(img)) and _close(img, _plain(scene, integ, seed))


def _recorded_spot_scene():
    """spot_floor with its frames recorded: (scene, integrator, frames, recordings, parameters)."""
    scene = mi.load_file(str(SCENES / "spot_floor.xml"), res_x=32, res_y=32, spp=1)
    integ = mi.load_dict({"type": "airlight"})
    frames = FrozenFrames(scene, integ)
    frames(0), frames(1)
    return scene, integ, frames, frames.recordings, mi.traverse(scene)


def test_parameter_values_replay_without_recording_again():
    fresh("parameter_values_replay_without_recording_again")


def parameter_values_replay_without_recording_again():
    scene, integ, frames, n, params = _recorded_spot_scene()
    light = [k for k in params.keys() if k.endswith("intensity.value")][0]
    medium = [k for k in params.keys() if k.endswith("sigma_t.value.value")][0]
    pose = [k for k in params.keys() if k.endswith(".to_world") and k.split(".")[0] == light.split(".")[0]][0]
    before = np.array(frames(2))
    params[light] = params[light] * 2.0
    params[medium] = params[medium] * 1.5
    T = mi.Transform4f(params[pose])
    params[pose] = mi.Transform4f().translate([0.05, 0.0, 0.0]) @ T
    params.update()
    after = np.array(frames(2))
    assert frames.frozen and frames.recordings == n
    assert not _close(after, before)
    assert _close(after, _plain(scene, integ, 2))


def test_python_level_changes_record_again():
    fresh("python_level_changes_record_again")


def python_level_changes_record_again():
    scene, integ, frames, n, params = _recorded_spot_scene()
    g = [k for k in params.keys() if k.endswith("phase_function.g")]
    if g:
        params[g[0]] = 0.9 if abs(float(params[g[0]][0])) < 0.5 else 0.1   # across G_SPLIT: a new plan
    angle = [k for k in params.keys() if k.endswith("cutoff_angle")][0]
    params[angle] = float(params[angle]) * 0.9 if not dr.is_array_v(params[angle]) else params[angle] * 0.9
    params.update()
    img = np.array(frames(2))
    assert frames.frozen and frames.recordings > n
    assert _close(img, _plain(scene, integ, 2))


def test_scenes_traced_with_host_reads_fall_back_to_render():
    fresh("scenes_traced_with_host_reads_fall_back_to_render")


def scenes_traced_with_host_reads_fall_back_to_render():
    scene = mi.load_file(str(SCENES / "fog_tank.xml"), res_x=24, res_y=24, spp=1)
    integ = mi.load_dict({"type": "airlight"})
    frames = FrozenFrames(scene, integ)
    img = np.array(frames(0))
    assert not frames.frozen and frames.recordings == 0
    assert _close(img, _plain(scene, integ, 0))


def test_prepare_frame_traverses_each_plugin_once():
    """``AnalyticBase.prepare_frame`` (a frozen frame's host work) traverses each plugin at most once
    (the street's 16 spots were traversed up to four times a frame: validation, the held reads, the
    cones, the occluders' share), and the traversals it shares are not kept past it: an unchanged
    scene gives the same recording key, a spot's cutoff angle changed between two frames (a held
    host value) a new one."""
    fresh("prepare_frame_traverses_each_plugin_once")


def prepare_frame_traverses_each_plugin_once():
    from collections import Counter
    from mitsuba_airlight.model import params as model_params
    scene = mi.load_file(str(SCENES / "street.xml"), res_x=16, res_y=16, spp=1)
    integ = scene.integrator()
    mi.render(scene, spp=1)
    real, seen = model_params.mi.traverse, Counter()

    def counting(plugin):
        seen[id(plugin)] += 1
        return real(plugin)
    model_params._LIVE.clear()          # (the render above kept its traversals: count them afresh)
    model_params.mi.traverse = counting
    try:
        with integ.prepare_frame(scene) as key:
            assert key is not None
    finally:
        model_params.mi.traverse = real
    assert seen and max(seen.values()) == 1, sorted(seen.values())[-5:]
    with integ.prepare_frame(scene) as again:
        assert again == key                       # nothing changed: the same recording key
    p = mi.traverse(scene)
    p["lamp_l0.cutoff_angle"] = p["lamp_l0.cutoff_angle"] * 0.9
    p.update()
    with integ.prepare_frame(scene) as changed:
        assert changed is not None and changed != key     # the held spot angles read afresh
