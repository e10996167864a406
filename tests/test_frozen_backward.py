"""Reverse-mode passes replayed from a ``dr.freeze`` recording inside ``dr.backward`` of
``mi.render(scene, params)`` (``AnalyticBase._backward_replayed``, ``common.FREEZE_BACKWARD``).

Checked: the gradients of every parameter (sigma_t, albedo, HG g, the light's intensity and
position) from replayed passes equal those of passes traced without any recording, for new parameter
values, image adjoints and seeds, without recording again; HG g, which Dr.Jit's traversal of the
scene misses in Mitsuba 3.9.1, is handed in and differentiated in replays too; a spot light's
compacted rays, deferred to a pass of their own, replay too as its cone moves; a pass that reads the
host (sampled visibility) is traced; a key that changes at every call (HG g in an
optimization) stops the replays, and the gradients stay right.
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
from mitsuba_airlight.model.lanes import compacted  # noqa: E402
from mitsuba_airlight.model.params import matrix_of  # noqa: E402

SCENES = Path(__file__).resolve().parent.parent / "scenes"
HALO = {"sigma_t": "fog.sigma_t.value.value", "albedo": "fog.albedo.value.value", "g": "fog.phase_function.g",
        "intensity": "lamp.intensity.value", "position": "lamp.position"}


def _gradients(scene, integ, keys, frozen, monkeypatch, seed=0, weight=1.0, values=None, seed_grad=0):
    """d loss / d parameter for ``keys`` through ``mi.render(scene, params)`` and ``dr.backward``,
    loss = mean(weight_pixel * image) with a fixed pattern of pixel weights (so that the image's
    adjoint is not uniform), after setting ``values`` (key -> value)."""
    monkeypatch.setattr(common, "FREEZE_BACKWARD", frozen)
    params = mi.traverse(scene)
    for k, v in (values or {}).items():
        params[k] = v
    params.update()
    for k in keys:
        dr.enable_grad(params[k])
    params.update()
    img = mi.render(scene, params, integrator=integ, spp=1, seed=seed, seed_grad=seed_grad)
    h, w = img.shape[:2]
    pattern = np.sin(np.arange(h * w * 3, dtype=np.float32) * 0.37).reshape(h, w, 3) * weight + 1.0
    dr.backward(dr.mean(img * mi.TensorXf(pattern), axis=None))
    # (a transform's gradient is a transform: its matrix)
    out = {k: np.array(matrix_of(dr.grad(params[k]))).ravel().copy() for k in keys}
    for k in keys:
        dr.disable_grad(params[k])
    params.update()
    return out


def _halo():
    return mi.load_file(str(SCENES / "hg_halo.xml"), res_x=24, res_y=16)


def _agree(a, b, rtol=2e-5):
    return all(np.all(np.isfinite(a[k])) and np.any(a[k] != 0) and
               np.abs(a[k] - b[k]).max() <= rtol * np.abs(b[k]).max() for k in b)


def test_replayed_reverse_passes_equal_traced_ones(monkeypatch):
    """Four passes of one integrator with new sigma_t and intensity values, image adjoints and
    seeds: one recording (two where Dr.Jit makes a changed literal opaque), and every gradient as a
    traced pass's."""
    scene, integ = _halo(), mi.load_dict({"type": "airlight"})
    keys = list(HALO.values())
    for i in range(4):
        values = {HALO["sigma_t"]: 0.1 + 0.02 * i, HALO["intensity"]: [100.0 - 5 * i, 90.0, 75.0]}
        got = _gradients(scene, integ, keys, True, monkeypatch, seed=i, weight=0.5 + 0.1 * i, values=values)
        want = _gradients(scene, mi.load_dict({"type": "airlight"}), keys, False, monkeypatch, seed=i,
                          weight=0.5 + 0.1 * i, values=values)
        assert _agree(got, want), (i, {k: (got[k], want[k]) for k in keys})
    assert 1 <= integ.backward_recordings() <= 2 and integ.backward_unfrozen_because is None


def test_mitsubas_hg_g_is_not_traversed_by_dr_freeze():
    """Why ``params.UNTRAVERSED`` lists HG's g: a frozen function replays the g of its recording.
    When Mitsuba's HG phase function registers g for traversal this fails, and the stand-in can go."""
    phase = mi.load_dict({"type": "hg", "g": 0.5})
    params = mi.traverse(phase)

    @dr.freeze
    def scaled(ph, x):
        return mi.traverse(ph)["g"] * x

    x = dr.arange(mi.Float, 3)
    scaled(phase, x)
    params["g"] = 0.25
    params.update()
    assert np.allclose(np.array(scaled(phase, x)), [0.0, 0.5, 1.0])


def test_replayed_reverse_pass_differentiates_hg_g(monkeypatch):
    """HG g alone differentiated, in replays: its gradient is a traced pass's (without the stand-in
    input, ``params.standing_in``, replays gave 0)."""
    scene, integ = _halo(), mi.load_dict({"type": "airlight"})
    key = [HALO["g"]]
    want = _gradients(scene, mi.load_dict({"type": "airlight"}), key, False, monkeypatch)
    for _ in range(3):
        got = _gradients(scene, integ, key, True, monkeypatch)
        assert _agree(got, want), (got, want)
    assert integ.backward_recordings() <= 2


def test_a_reverse_pass_with_host_reads_is_traced(monkeypatch):
    """A light with sampled visibility (the floor found by visibility queries, ``shadow_exact``
    off) integrates the rays it reaches, compacted, inside the pass (the count is read back, its
    jitter drawn from the pass's sampler): not recorded, and its gradients are a traced pass's."""
    scene = mi.load_file(str(SCENES / "spot_floor.xml"), res_x=24, res_y=16)
    integ = mi.load_dict({"type": "airlight", "shadow_exact": False})
    keys = ["fog.sigma_t.value.value", "spot.intensity.value"]
    for _ in range(2):
        got = _gradients(scene, integ, keys, True, monkeypatch)
    assert integ.backward_recordings() == 0
    assert _agree(got, _gradients(scene, mi.load_dict({"type": "airlight", "shadow_exact": False}), keys, False,
                                  monkeypatch))


SPOT = ["fog.sigma_t.value.value", "fog.albedo.value.value", "fog.phase_function.g", "spot.intensity.value",
        "spot.to_world"]


def _turned(scene, degrees):
    """spot_floor's spot pose turned by ``degrees`` about the world's vertical through the spot."""
    base = mi.ScalarTransform4f().look_at(origin=[-1.5, 4.5, -1], target=[0.8, 0, 0.5], up=[0, 1, 0])
    to = mi.ScalarTransform4f().translate([-1.5, 4.5, -1]) @ mi.ScalarTransform4f().rotate([0, 1, 0], degrees) @ \
        mi.ScalarTransform4f().translate([1.5, -4.5, 1])
    return {"spot.to_world": mi.Transform4f(to @ base)}


def _lit_counts(monkeypatch):
    """The lit-lane counts of the deferred lights' compactions (``common.compacted``), as they come."""
    counts = []

    def counted(mask):
        out = compacted(mask)
        counts.append(out[2])
        return out
    monkeypatch.setattr(common, "compacted", counted)
    return counts


def test_a_spot_lights_reverse_pass_is_replayed_as_its_cone_moves(monkeypatch):
    """A spot light on compacted rays (spot_floor, the floor a closed-form occluder): the reverse pass
    defers the light (``common.DEFER_LIGHTS``) and both recordings replay. Its gradients, the pose's
    included, equal those of traced passes (which keep the light inside them) while the cone turns (the lit count
    changes at every call) and while it lights no ray at all (turned under the floor: no derivative
    of the fog's light; the floor's own light is unaffected)."""
    scene = mi.load_file(str(SCENES / "spot_floor.xml"), res_x=24, res_y=16)
    integ = mi.load_dict({"type": "airlight"})
    counts = _lit_counts(monkeypatch)
    for i, degrees in enumerate([0, 0, 25, -30, 0]):
        values = _turned(scene, degrees)
        got = _gradients(scene, integ, SPOT, True, monkeypatch, values=values, seed=i)
        assert len(counts) == i + 1
        want = _gradients(scene, mi.load_dict({"type": "airlight"}), SPOT, False, monkeypatch, values=values, seed=i)
        assert _agree(got, want), (degrees, got, want)
    assert integ.backward_unfrozen_because is None
    assert integ.backward_recordings() <= 2 and integ._recordings("_frozen_lights") <= 2
    assert len(set(counts[1:4])) == 3 and min(counts) > 20, counts


def test_a_spot_that_lights_one_ray_is_padded(monkeypatch):
    """spot_floor at 2x1 pixels: the spot lights one lane of one ray, padded to two
    (``lanes.MIN_LANES``, the copy's adjoint zero). Its gradients equal a traced pass's, in replays."""
    scene = mi.load_file(str(SCENES / "spot_floor.xml"), res_x=2, res_y=1)
    integ = mi.load_dict({"type": "airlight"})
    counts = _lit_counts(monkeypatch)
    for i in range(3):
        got = _gradients(scene, integ, SPOT, True, monkeypatch, seed=i)
        want = _gradients(scene, mi.load_dict({"type": "airlight"}), SPOT, False, monkeypatch, seed=i)
        assert _agree(got, want), (got, want)
    assert counts == [1, 1, 1] and integ.backward_recordings() <= 2


def test_a_deferred_light_that_cannot_record_is_traced(monkeypatch):
    """Where Dr.Jit refuses a deferred light's recording (simulated), the light's pass is traced, the
    replays stop with the reason named, and the gradients are a traced pass's."""
    scene = mi.load_file(str(SCENES / "spot_floor.xml"), res_x=24, res_y=16)
    integ = mi.load_dict({"type": "airlight"})
    # (patched on the plugin's own class: a test that registers another variant re-executes
    # common.py, whose AnalyticBase is then not the base of the llvm_ad_rgb plugin)
    replay = type(integ)._replay

    def refusing(self, name, *args, **kw):
        return (None, "refused for the test") if name == "_frozen_lights" else replay(self, name, *args, **kw)
    monkeypatch.setattr(type(integ), "_replay", refusing)
    keys = ["fog.sigma_t.value.value", "spot.intensity.value", "spot.to_world"]
    for _ in range(2):
        got = _gradients(scene, integ, keys, True, monkeypatch)
    assert "refused for the test" in integ.backward_unfrozen_because
    assert _agree(got, _gradients(scene, mi.load_dict({"type": "airlight"}), keys, False, monkeypatch))


def test_a_spot_that_lights_no_fog_has_no_fog_derivative(monkeypatch):
    """spot_floor's spot pointed up, its cone outside every camera ray's segment (the deferred light
    lights no lane: its pass is skipped): the fog's derivatives equal a traced pass's, also in the
    replays after a recording that lit rays."""
    scene = mi.load_file(str(SCENES / "spot_floor.xml"), res_x=24, res_y=16)
    integ = mi.load_dict({"type": "airlight"})
    up = {"spot.to_world": mi.Transform4f(mi.ScalarTransform4f().look_at(origin=[-1.5, 4.5, -1],
                                                                           target=[-1.5, 9, -1], up=[0, 0, 1]))}
    keys = ["fog.albedo.value.value", "fog.sigma_t.value.value", "spot.intensity.value"]
    counts = _lit_counts(monkeypatch)
    _gradients(scene, integ, keys, True, monkeypatch)
    for _ in range(2):
        got = _gradients(scene, integ, keys, True, monkeypatch, values=up)
    assert counts[0] > 100 and counts[1:] == [0, 0], counts
    want = _gradients(scene, mi.load_dict({"type": "airlight"}), keys, False, monkeypatch, values=up)
    for k in keys:
        assert np.all(np.isfinite(got[k])) and np.allclose(got[k], want[k], rtol=2e-5, atol=0), (k, got[k], want[k])
    assert integ.backward_recordings() <= 2


def test_a_key_that_changes_at_every_call_stops_the_replays(monkeypatch):
    """HG g set anew before every pass (an optimization of g): its host value keys the recording, so
    each pass records; after ``RECORDING_STREAK`` of them the passes are traced, with the gradients
    of traced passes throughout."""
    scene, integ = _halo(), mi.load_dict({"type": "airlight"})
    keys = [HALO["g"], HALO["sigma_t"]]
    for i in range(common.RECORDING_STREAK + 2):
        values = {HALO["g"]: 0.9 - 0.01 * i}
        got = _gradients(scene, integ, keys, True, monkeypatch, values=values)
        assert _agree(got, _gradients(scene, mi.load_dict({"type": "airlight"}), keys, False, monkeypatch,
                                      values=values)), i
    assert integ.backward_unfrozen_because and "in a row" in integ.backward_unfrozen_because
    assert integ.backward_recordings() == 0       # (the recordings were dropped)


@pytest.mark.parametrize("frozen", [True, False])
def test_reverse_pass_gradient_matches_finite_differences(frozen, monkeypatch):
    """sigma_t's gradient (grey, all channels) from a replayed pass against central differences of
    the primal image at the derivative pass's seed (the traced pass's accuracy is checked in
    tests/test_gradients.py)."""
    scene, integ = _halo(), mi.load_dict({"type": "airlight"})
    key = HALO["sigma_t"]
    for _ in range(2):
        got = _gradients(scene, integ, [key], frozen, monkeypatch, seed_grad=5)[key].sum()
    params = mi.traverse(scene)
    h, w = 16, 24
    pattern = mi.TensorXf(np.sin(np.arange(h * w * 3, dtype=np.float32) * 0.37).reshape(h, w, 3) + 1.0)

    def loss(st):
        params[key] = st
        params.update()
        img = mi.render(scene, integrator=mi.load_dict({"type": "airlight"}), spp=1, seed=5)
        return float(np.array(dr.mean(img * pattern, axis=None)).ravel()[0])

    eps = 1e-3
    fd = (loss(0.1 + eps) - loss(0.1 - eps)) / (2 * eps)
    loss(0.1)
    assert got == pytest.approx(fd, rel=2e-3), (got, fd)
