"""Whole frames replayed from a ``dr.freeze`` recording inside ``mi.render``
(``AnalyticBase._render_replayed``, ``common.FREEZE_FRAMES``).

Checked: replayed frames equal frames traced without any recording; Dr.Jit values (a light's intensity
and pose, sigma_t, the camera's pose and field of view, the seed) replay without recording again;
what a trace takes as a literal records again and is right: a medium's ``scale`` and the camera's near
clip (Python floats of the traversal), the sample count, HG g across the peak split; frames under
Dr.Jit's kernel history, the derivative pass of a differentiated render (its primal is) and a scene
with a light path through another medium are not replayed whole; a frame Dr.Jit cannot record is
traced, and still right; a key that changes at every frame stops the replays, sensors rendered in
turn do not; a long run records in its first frames only; the film holds the replayed image.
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


def _frame(scene, integ, seed=0, spp=1, frozen=True, monkeypatch=None):
    monkeypatch.setattr(common, "FREEZE_FRAMES", frozen)
    monkeypatch.setattr(common, "FREEZE_SEGMENTS", frozen)
    return np.array(mi.render(scene, integrator=integ, spp=spp, seed=seed))


def _traced(scene, monkeypatch, spp=1, seed=0):
    return _frame(scene, mi.load_dict({"type": "airlight"}), seed=seed, spp=spp, frozen=False,
                  monkeypatch=monkeypatch)


def _close(a, b, tol=1e-6):
    return np.abs(a - b).max() <= tol * max(np.abs(b).max(), 1e-30)


@pytest.mark.parametrize("name", ["thin", "point_fog", "hg_halo", "spot_floor", "lighthouse", "street",
                                  "shafts_window"])
def test_replayed_frames_equal_traced_frames(name, monkeypatch):
    scene = mi.load_file(str(SCENES / f"{name}.xml"), res_x=24, res_y=16)
    integ = mi.load_dict({"type": "airlight"})
    for seed in range(4):
        got = _frame(scene, integ, seed, monkeypatch=monkeypatch)
        assert np.all(np.isfinite(got)) and _close(got, _traced(scene, monkeypatch, seed=seed)), seed
    # (Dr.Jit records a second time where a literal input of the first call changed: made opaque)
    assert 1 <= integ.frame_recordings() <= 2 and integ.frames_unfrozen_because is None
    assert integ.segment_recordings() == 0


def _spot_floor(monkeypatch, whole=True):
    """spot_floor after three frames, replayed whole (``whole``) or their segments replayed."""
    scene = mi.load_file(str(SCENES / "spot_floor.xml"), res_x=24, res_y=16)
    integ = mi.load_dict({"type": "airlight"})
    monkeypatch.setattr(common, "FREEZE_FRAMES", whole)
    monkeypatch.setattr(common, "FREEZE_SEGMENTS", True)
    for seed in range(3):
        mi.render(scene, integrator=integ, spp=1, seed=seed)
    return scene, integ, mi.traverse(scene)


def test_dr_jit_values_replay_without_recording_again(monkeypatch):
    scene, integ, params = _spot_floor(monkeypatch)
    n = integ.frame_recordings()
    before = _frame(scene, integ, monkeypatch=monkeypatch)
    params["spot.intensity.value"] = params["spot.intensity.value"] * 2.0
    params["fog.sigma_t.value.value"] = params["fog.sigma_t.value.value"] * 1.5
    params["spot.to_world"] = mi.Transform4f().translate([0.05, 0.0, 0.0]) @ mi.Transform4f(params["spot.to_world"])
    params["sensor.to_world"] = mi.Transform4f().translate([0.1, 0.0, 0.0]) @ mi.Transform4f(params["sensor.to_world"])
    params["sensor.x_fov"] = params["sensor.x_fov"] * 0.9
    params.update()
    after = _frame(scene, integ, seed=5, monkeypatch=monkeypatch)
    assert integ.frame_recordings() == n
    assert not _close(after, before, 1e-3)
    assert _close(after, _traced(scene, monkeypatch, seed=5))


@pytest.mark.parametrize("change", ["medium scale", "near clip", "spp", "HG g across the split"])
def test_literals_of_the_trace_record_again(change, monkeypatch):
    """A Python float of the scene's traversal is a literal of the traced kernels, not an input the
    replay reads: a medium's ``scale`` changed through ``params.update()`` replayed the old one. Each
    of these records again and is right, at the segment level as well (the frame key holds them)."""
    for whole in (True, False):
        scene, integ, params = _spot_floor(monkeypatch, whole)
        assert (integ.frame_recordings() if whole else integ.segment_recordings()) > 0
        spp = 1
        if change == "medium scale":
            params["fog.scale"] = 2.5
        elif change == "near clip":
            params["sensor.near_clip"] = 2.0
        elif change == "HG g across the split":
            g = float(params["fog.phase_function.g"][0])
            params["fog.phase_function.g"] = 0.9 if abs(g) < 0.5 else 0.1
        else:
            spp = 2
        params.update()
        before = integ.frame_recordings() + integ.segment_recordings()
        got = np.array(mi.render(scene, integrator=integ, spp=spp, seed=0))
        assert integ.frame_recordings() + integ.segment_recordings() > before, whole
        monkeypatch.setattr(common, "FREEZE_SEGMENTS", False)
        assert _close(got, _traced(scene, monkeypatch, spp=spp)), whole


def test_frames_under_the_kernel_history_are_not_replayed_whole(monkeypatch):
    """(Dr.Jit 1.5 aborts the process when a recording meets the kernel history's host callback.)"""
    scene, integ, _ = _spot_floor(monkeypatch)
    n = integ.frame_recordings()
    monkeypatch.setattr(common, "FREEZE_FRAMES", True)
    with dr.scoped_set_flag(dr.JitFlag.KernelHistory, True):
        got = np.array(mi.render(scene, integrator=integ, spp=1, seed=0))
        dr.kernel_history()
    assert integ.frame_recordings() == n and _close(got, _traced(scene, monkeypatch))


@pytest.mark.parametrize("level", ["frames", "segments", "neither"])
def test_a_differentiated_render_replays_only_its_primal(level, monkeypatch):
    """``mi.render(scene, params)`` with sigma_t differentiated: Mitsuba renders the primal image with
    gradients suspended, a frame that tracks none, replayed (whole, or its segments; recorded anew,
    the parameter's variable having changed), and the derivative pass is traced (it tracks one: its
    key is None); image and gradient equal those traced without any recording."""
    scene, integ, params = _spot_floor(monkeypatch, whole=level == "frames")
    monkeypatch.setattr(common, "FREEZE_SEGMENTS", level != "neither")
    n = integ.frame_recordings() + integ.segment_recordings()
    key = "fog.sigma_t.value.value"
    dr.enable_grad(params[key])
    params.update()
    img = mi.render(scene, params, integrator=integ, spp=1, seed=0)
    dr.backward(dr.sum(img, axis=None))
    grad = np.array(dr.grad(params[key]))
    scene2 = mi.load_file(str(SCENES / "spot_floor.xml"), res_x=24, res_y=16)
    p2 = mi.traverse(scene2)
    monkeypatch.setattr(common, "FREEZE_FRAMES", False)
    monkeypatch.setattr(common, "FREEZE_SEGMENTS", False)
    dr.enable_grad(p2[key])
    p2.update()
    img2 = mi.render(scene2, p2, integrator=mi.load_dict({"type": "airlight"}), spp=1, seed=0)
    dr.backward(dr.sum(img2, axis=None))
    assert integ.frame_recordings() + integ.segment_recordings() == n + (level != "neither")
    assert _close(np.array(img), np.array(img2))
    assert np.all(np.isfinite(grad)) and np.allclose(grad, np.array(dr.grad(p2[key])), rtol=1e-5)


def test_frames_with_host_reads_are_not_replayed_whole(monkeypatch):
    """A light path through another medium (per-light kernels that compact their rays)."""
    scene = mi.load_file(str(SCENES / "fog_tank.xml"), res_x=16, res_y=16)
    integ = mi.load_dict({"type": "airlight"})
    img = _frame(scene, integ, monkeypatch=monkeypatch)
    assert integ.frame_recordings() == 0 and _close(img, _traced(scene, monkeypatch))


def test_a_frame_that_cannot_be_recorded_is_traced(monkeypatch):
    """Where Dr.Jit refuses to record (here: the frame reads an evaluated array that is not among the
    recording's inputs), frames are traced from then on, right, and the reason is kept."""
    scene = mi.load_file(str(SCENES / "hg_halo.xml"), res_x=16, res_y=16)
    integ = mi.load_dict({"type": "airlight"})
    want = _traced(scene, monkeypatch)
    outside = dr.opaque(mi.Float, 1.0)
    radiance = type(integ).segment_radiance
    monkeypatch.setattr(type(integ), "segment_radiance", lambda self, *a: [x * outside for x in radiance(self, *a)])
    got = _frame(scene, integ, monkeypatch=monkeypatch)
    assert integ.frames_unfrozen_because and "record" in integ.frames_unfrozen_because
    assert _close(got, want) and _close(_frame(scene, integ, monkeypatch=monkeypatch), want)


def test_a_key_that_changes_at_every_frame_stops_the_replays(monkeypatch):
    """HG g animated frame by frame (a held host value, part of the key): after
    ``common.RECORDING_STREAK`` frames that recorded the frames are no longer replayed whole, and
    every frame equals the traced one."""
    scene = mi.load_file(str(SCENES / "hg_halo.xml"), res_x=16, res_y=16)
    integ = scene.integrator()
    params = mi.traverse(scene)
    for j, value in enumerate(np.linspace(0.6, 0.8, common.RECORDING_STREAK + 2)):
        params["fog.phase_function.g"] = float(value)
        params.update()
        img = _frame(scene, integ, monkeypatch=monkeypatch)
        assert _close(img, _traced(scene, monkeypatch)), j
    assert integ.frames_unfrozen_because and "in a row" in integ.frames_unfrozen_because
    assert integ.frame_recordings() == 0          # (cleared when the replays stopped)


def test_the_film_holds_the_replayed_image(monkeypatch):
    scene, integ, _ = _spot_floor(monkeypatch)
    img = _frame(scene, integ, seed=7, monkeypatch=monkeypatch)
    held = np.array(scene.sensors()[0].film().bitmap())[..., :3]
    assert _close(held, img[..., :3]) and _close(img, _traced(scene, monkeypatch, seed=7))


def test_sensors_rendered_in_turn_keep_replaying(monkeypatch):
    """Two sensors of one scene (films of different sizes) rendered in turn: each is recorded (Dr.Jit
    records a configuration's second frame again where a literal input of its first changed), then
    replayed, each frame equal to the traced one; recordings of keys seen before do not count toward
    ``common.RECORDING_STREAK``."""
    monkeypatch.setattr(common, "FREEZE_FRAMES", True)
    fog = {"type": "homogeneous", "sigma_t": 0.3, "albedo": 0.8, "phase": {"type": "hg", "g": 0.7}}

    def sensor(x, w, h):
        return {"type": "perspective", "medium": {"type": "ref", "id": "fog"},
                "to_world": mi.ScalarTransform4f().look_at([x, 0, 5], [0, 0, 0], [0, 1, 0]),
                "film": {"type": "hdrfilm", "width": w, "height": h}}

    scene = mi.load_dict({"type": "scene", "integrator": {"type": "airlight"}, "fog": fog,
                          "s0": sensor(0.0, 16, 12), "s1": sensor(1.0, 20, 10),
                          "lamp": {"type": "point", "position": [0, 0, 0], "intensity": 10.0}})
    integ = scene.integrator()
    for j in range(8):
        monkeypatch.setattr(common, "FREEZE_FRAMES", True)
        monkeypatch.setattr(common, "FREEZE_SEGMENTS", True)
        got = np.array(mi.render(scene, sensor=j % 2, spp=1, seed=j))
        monkeypatch.setattr(common, "FREEZE_FRAMES", False)
        monkeypatch.setattr(common, "FREEZE_SEGMENTS", False)
        want = np.array(mi.render(scene, integrator=mi.load_dict({"type": "airlight"}), sensor=j % 2, spp=1, seed=j))
        assert got.shape == want.shape and _close(got, want), j
    assert integ.frames_unfrozen_because is None and integ.frame_recordings() <= 4


def test_a_long_run_records_in_its_first_frames_only(monkeypatch):
    """The lighthouse with a beam's intensity changed at every frame (a Dr.Jit value): Dr.Jit records
    in the first four frames at most, then 36 frames replay; the last equals the traced frame."""
    monkeypatch.setattr(common, "FREEZE_FRAMES", True)
    monkeypatch.setattr(common, "FREEZE_SEGMENTS", True)
    scene = mi.load_file(str(SCENES / "lighthouse.xml"), res_x=24, res_y=16)
    integ = scene.integrator()
    params = mi.traverse(scene)
    counts = []
    for j in range(40):
        params["beam_a.intensity.value"] = params["beam_a.intensity.value"] * 1.01
        params.update()
        img = np.array(mi.render(scene, spp=1, seed=j))
        counts.append(integ.frame_recordings())
    assert counts[3] <= 3 and counts[-1] == counts[3] and integ.frames_unfrozen_because is None
    assert _close(img, _traced(scene, monkeypatch, seed=39))


def _counting_preparations(integ, monkeypatch):
    """A list that counts the full preparations of ``integ``'s frames (``AnalyticBase._prepare``)."""
    calls = []
    full = type(integ)._prepare

    def counted(self, *args):
        calls.append(1)
        return full(self, *args)
    monkeypatch.setattr(type(integ), "_prepare", counted)
    return calls


def test_an_unchanged_scene_reuses_its_preparation(monkeypatch):
    """Frames whose scene parameters are the variables of the last frame reuse its preparation
    (``common.REUSE_PREPARED``: no validation, no host values read again) and stay right."""
    scene = mi.load_file(str(SCENES / "hg_halo.xml"), res_x=24, res_y=16)
    integ = mi.load_dict({"type": "airlight"})
    calls = _counting_preparations(integ, monkeypatch)
    for seed in range(4):
        got = _frame(scene, integ, seed, monkeypatch=monkeypatch)
        assert _close(got, _traced(scene, monkeypatch, seed=seed)), seed
    assert len(calls) == 1


@pytest.mark.parametrize("change", ["albedo above 1", "HG g", "medium scale", "integrator degree"])
def test_a_change_prepares_again(change, monkeypatch):
    """A parameter set through ``params.update()`` (a new variable, or a new literal value) or an
    integrator parameter prepares the next frame in full: an albedo above 1 is rejected by name
    (not replayed from the last frame's validation), a new HG g or medium scale is rendered as a
    traced frame renders it."""
    scene = mi.load_file(str(SCENES / "hg_halo.xml"), res_x=24, res_y=16)
    integ = mi.load_dict({"type": "airlight"})
    for seed in range(2):
        _frame(scene, integ, seed, monkeypatch=monkeypatch)
    calls = _counting_preparations(integ, monkeypatch)
    params = mi.traverse(scene)
    if change == "albedo above 1":
        params["fog.albedo.value.value"] = mi.Float(1.5)
        params.update()
        with pytest.raises(RuntimeError) as ei:
            _frame(scene, integ, monkeypatch=monkeypatch)
        assert "albedo" in str(ei.value.__cause__ or ei.value.__context__)
        return
    if change == "HG g":
        params["fog.phase_function.g"] = 0.8
    elif change == "medium scale":
        params["fog.scale"] = 3.0
    else:
        integ.degree = 4
    params.update()
    got = _frame(scene, integ, monkeypatch=monkeypatch)
    assert len(calls) == 1
    traced = mi.load_dict({"type": "airlight", "degree": integ.degree})
    assert _close(got, _frame(scene, traced, frozen=False, monkeypatch=monkeypatch))


def test_a_differentiable_scene_prepares_every_frame(monkeypatch):
    """Where a parameter is an AD variable (gradients enabled, even while ``mi.render``'s primal pass
    suspends them), every frame prepares in full, as the passes of a differentiated render did."""
    scene = mi.load_file(str(SCENES / "hg_halo.xml"), res_x=24, res_y=16)
    integ = mi.load_dict({"type": "airlight"})
    params = mi.traverse(scene)
    dr.enable_grad(params["fog.albedo.value.value"])
    params.update()
    calls = _counting_preparations(integ, monkeypatch)
    for seed in range(3):
        _frame(scene, integ, seed, monkeypatch=monkeypatch)
    assert len(calls) == 3


def test_a_preparation_record_is_dropped_with_its_integrator(monkeypatch):
    """The record of an integrator's last preparation (``common._PREPARED``: it holds the scene's
    parameter arrays) goes when the integrator does. (Two frames: after the first, which records, the
    integrator is still referenced until the next render.)"""
    import gc
    scene = mi.load_file(str(SCENES / "hg_halo.xml"), res_x=24, res_y=16)
    integ = mi.load_dict({"type": "airlight"})
    for seed in range(2):
        _frame(scene, integ, seed, monkeypatch=monkeypatch)
    key = id(integ)
    assert common._PREPARED.get(key) is not None
    del integ
    gc.collect()
    assert key not in common._PREPARED


def test_a_gone_scene_leaves_the_next_scenes_replays():
    """Scenes the model refused by name or modelled with ``unsupported="ignore"`` (a fog box inside
    another: media with different outsides), then deleted, leave no traversal of their media behind
    (``params.fresh_traversals``): kept, they made Dr.Jit refuse every later recording of other
    scenes (a virtual call over media no recording's input holds), so spot_floor's frames were
    traced."""
    import gc
    from mitsuba_airlight.errors import SceneError
    from mitsuba_airlight.model.scene import SceneModel
    from test_light_paths import box_medium, cam, fog_box    # (the scene of its refusal test)
    for unsupported in ("error", "ignore"):
        gone = mi.load_dict({"type": "scene", "outer": box_medium("outer", 0.3), "inner_m": box_medium("inner_m", 1.0),
                             "box": fog_box("outer", (0, 0, 0), 2.0),
                             "inner": fog_box("inner_m", (-0.5, 0, 0), 0.5, exterior="outer"),
                             "lamp": {"type": "point", "position": [1.2, 0.0, 0.0], "intensity": 3.0},
                             "sensor": cam()})
        if unsupported == "error":
            with pytest.raises(SceneError, match="different media outside them"):
                SceneModel(gone)
        else:
            assert SceneModel(gone, unsupported="ignore").ignored
        del gone
        gc.collect()
        scene = mi.load_file(str(SCENES / "spot_floor.xml"), res_x=24, res_y=16)
        integ = scene.integrator()
        for i in range(3):
            mi.render(scene, spp=1, seed=i)
        assert integ.frames_unfrozen_because is None and integ.frame_recordings() >= 1, unsupported
