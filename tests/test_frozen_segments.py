"""Medium segments replayed from a ``dr.freeze`` recording inside ``mi.render``
(``AnalyticBase._segment``, ``common.FREEZE_SEGMENTS``).

Checked: replayed frames equal the frames traced without a recording (the same scenes with the switch
off), one recording per configuration; parameters that are Dr.Jit values (a light's intensity and
pose, the medium's sigma_t) change the replayed image as they change a traced one without a new
recording; a change the trace decides in Python (HG g across the peak split, a spot's cutoff angle)
and a change of the ray count record again, and are right; frames that cannot be traced without host
reads (a light path through another medium) and the exact path of a point light in isotropic fog are not
replayed (a differentiated render: ``tests/test_frozen_frames.py``); a configuration Dr.Jit cannot
record is traced, and still right.
"""
from __future__ import annotations

from pathlib import Path

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

import mitsuba_airlight

mitsuba_airlight.register("llvm_ad_rgb")

from mitsuba_airlight.integrators import common  # noqa: E402

SCENES = Path(__file__).resolve().parent.parent / "scenes"


@pytest.fixture(autouse=True)
def _segments_alone(monkeypatch):
    """Frames not replayed whole (``common.FREEZE_FRAMES``, ``tests/test_frozen_frames.py``): here
    the segments replay inside traced frames."""
    monkeypatch.setattr(common, "FREEZE_FRAMES", False)


def _frame(scene, integ, seed=0, spp=1, frozen=True, monkeypatch=None):
    monkeypatch.setattr(common, "FREEZE_SEGMENTS", frozen)
    return np.array(mi.render(scene, integrator=integ, spp=spp, seed=seed))


def _close(a, b, tol=1e-6):
    return np.abs(a - b).max() <= tol * max(np.abs(b).max(), 1e-30)


def _recordings(integ) -> int:
    return integ.segment_recordings()


@pytest.mark.parametrize("name", ["thin", "hg_halo", "spot_floor", "lighthouse", "street", "shafts_window"])
def test_replayed_segments_equal_traced_frames(name, monkeypatch):
    scene = mi.load_file(str(SCENES / f"{name}.xml"), res_x=24, res_y=16)
    integ = mi.load_dict({"type": "airlight"})
    plain = mi.load_dict({"type": "airlight"})
    for seed in range(3):
        got = _frame(scene, integ, seed, monkeypatch=monkeypatch)
        want = _frame(scene, plain, seed, frozen=False, monkeypatch=monkeypatch)
        assert np.all(np.isfinite(got)) and _close(got, want), seed
    assert _recordings(integ) == 1 and getattr(integ, "unfrozen_because", None) is None
    assert _recordings(plain) == 0


def _spot_floor(monkeypatch):
    scene = mi.load_file(str(SCENES / "spot_floor.xml"), res_x=24, res_y=16)
    integ = mi.load_dict({"type": "airlight"})
    _frame(scene, integ, monkeypatch=monkeypatch)
    return scene, integ, mi.traverse(scene)


def _traced(scene, monkeypatch, spp=1):
    return _frame(scene, mi.load_dict({"type": "airlight"}), spp=spp, frozen=False, monkeypatch=monkeypatch)


def test_parameter_values_replay_without_recording_again(monkeypatch):
    scene, integ, params = _spot_floor(monkeypatch)
    before = _frame(scene, integ, monkeypatch=monkeypatch)
    light = [k for k in params.keys() if k.endswith("intensity.value")][0]
    medium = [k for k in params.keys() if k.endswith("sigma_t.value.value")][0]
    pose = [k for k in params.keys() if k.endswith(".to_world") and k.split(".")[0] == light.split(".")[0]][0]
    params[light] = params[light] * 2.0
    params[medium] = params[medium] * 1.5
    params[pose] = mi.Transform4f().translate([0.05, 0.0, 0.0]) @ mi.Transform4f(params[pose])
    params.update()
    after = _frame(scene, integ, monkeypatch=monkeypatch)
    assert _recordings(integ) == 1
    assert not _close(after, before, 1e-3)
    assert _close(after, _traced(scene, monkeypatch))


def test_python_level_changes_record_again(monkeypatch):
    scene, integ, params = _spot_floor(monkeypatch)
    g = [k for k in params.keys() if k.endswith("phase_function.g")][0]
    params[g] = 0.9 if abs(float(params[g][0])) < 0.5 else 0.1      # across G_SPLIT: another fit plan
    angle = [k for k in params.keys() if k.endswith("cutoff_angle")][0]
    params[angle] = params[angle] * 0.9
    params.update()
    img = _frame(scene, integ, monkeypatch=monkeypatch)
    assert _recordings(integ) == 2
    assert _close(img, _traced(scene, monkeypatch))


def test_a_new_ray_count_records_again(monkeypatch):
    """A traced width is a literal of the recording (``dr.width``), so the ray count is part of its key."""
    scene, integ, _ = _spot_floor(monkeypatch)
    img = _frame(scene, integ, spp=2, monkeypatch=monkeypatch)
    assert _recordings(integ) == 2
    assert _close(img, _traced(scene, monkeypatch, spp=2))


@pytest.mark.parametrize("name", ["fog_tank", "point_fog"])
def test_frames_with_host_reads_or_a_short_trace_are_traced(name, monkeypatch):
    """A light path through another medium (per-light kernels that compact their rays) and the exact
    path of one point light in isotropic fog (a trace cheaper than a replay's evaluated inputs) trace
    their segments (no recording), as they did."""
    scene = mi.load_file(str(SCENES / f"{name}.xml"), res_x=16, res_y=16)
    integ = mi.load_dict({"type": "airlight"})
    img = _frame(scene, integ, monkeypatch=monkeypatch)
    assert _recordings(integ) == 0 and _close(img, _traced(scene, monkeypatch))


def test_a_configuration_that_cannot_be_recorded_is_traced(monkeypatch):
    """Where Dr.Jit refuses to record (here: the segment reads an evaluated array that is not among the
    recording's inputs), the frame is traced instead, from then on, and the reason is kept."""
    scene = mi.load_file(str(SCENES / "hg_halo.xml"), res_x=16, res_y=16)
    integ = mi.load_dict({"type": "airlight"})
    want = _frame(scene, integ, frozen=False, monkeypatch=monkeypatch)
    outside = dr.opaque(mi.Float, 1.0)
    radiance = type(integ).segment_radiance
    monkeypatch.setattr(type(integ), "segment_radiance", lambda self, *a: [x * outside for x in radiance(self, *a)])
    got = _frame(scene, integ, monkeypatch=monkeypatch)
    assert integ.unfrozen_because and "record" in integ.unfrozen_because
    assert _close(got, want)
    assert _close(_frame(scene, integ, seed=0, monkeypatch=monkeypatch), want)


def test_a_key_that_changes_at_every_frame_stops_the_replays(monkeypatch):
    """HG g animated frame by frame (a held host value, part of the key): each frame would record anew
    and render twice; after ``common.RECORDING_STREAK`` such frames the segments are traced, and every
    frame equals the traced one."""
    scene = mi.load_file(str(SCENES / "hg_halo.xml"), res_x=16, res_y=16)
    integ = scene.integrator()
    params = mi.traverse(scene)
    g = [k for k in params.keys() if k.endswith("phase_function.g")][0]
    for j, value in enumerate(np.linspace(0.6, 0.8, common.RECORDING_STREAK + 2)):
        params[g] = float(value)
        params.update()
        img = _frame(scene, integ, monkeypatch=monkeypatch)
        assert _close(img, _traced(scene, monkeypatch)), j
    assert integ.unfrozen_because and "in a row" in integ.unfrozen_because
    assert _recordings(integ) == 0          # (cleared when the replays stopped)


def test_frames_whose_segments_are_traced_launch_what_the_floor_launches(monkeypatch):
    """Once the replays stopped (spot_floor, HG g animated frame by frame), the intersection is not
    evaluated apart either: a frame launches as many kernels as the floor's."""
    from mitsuba_airlight.tools.bench import kernel_launches
    scene, integ, params = _spot_floor(monkeypatch)
    g = [k for k in params.keys() if k.endswith("phase_function.g")][0]
    for value in np.linspace(0.6, 0.8, common.RECORDING_STREAK + 1):
        params[g] = float(value)
        params.update()
        _frame(scene, integ, monkeypatch=monkeypatch)
    assert integ.unfrozen_because
    floor = mi.load_dict({"type": "floor"})
    kernel_launches(lambda: mi.render(scene, integrator=floor, spp=1))
    kernel_launches(lambda: mi.render(scene, integrator=integ, spp=1))
    n = kernel_launches(lambda: mi.render(scene, integrator=integ, spp=1))
    assert n == kernel_launches(lambda: mi.render(scene, integrator=floor, spp=1))
