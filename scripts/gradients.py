#!/usr/bin/env python3
"""Cost of differentiating an ``airlight`` render through ``mi.render(scene, params)``.

    python scripts/gradients.py [SCENE] [--res 256x256] [--spp 1] [--repeats 5] [-o out/gradients] [--force]

Measures (medians of ``--repeats`` rounds after one compiling warm-up call each, reported apart;
the phases are interleaved round by round and every ratio is the median of the per-round ratios to
that round's primal, so load from other jobs on the machine moves both sides of a ratio alike):

* ``primal``: ``mi.render(scene)`` (no gradients);
* ``reverse``: ``mi.render(scene, params)`` + ``dr.backward`` of an L2 loss against a target (the
  primal image scaled by 0.9) + evaluating the gradients of every differentiable medium and light
  parameter (``--params``: short names, or any key of ``mi.traverse`` or its ending, e.g.
  ``spot.to_world`` for a spot's pose; default all that it exposes of sigma_t, albedo, HG g, the
  lights' intensity and position);
* ``reverse[sigma_t]``: the same with only sigma_t differentiated;
* ``forward``: ``dr.forward_to`` of the image for a tangent on sigma_t (all channels): the gradient
  image d image / d sigma_t;
* with ``--each``: ``reverse`` with one parameter differentiated at a time;
* with ``--per-channel``: ``reverse[sigma_t]`` and ``reverse`` once more with a grey sigma_t
  integrated per channel (what the model does once the channels differ; by default a grey sigma_t
  integrates once, ``dual._linearized``), in the same rounds;
* with ``--traced``: ``reverse`` once more with its derivative pass traced at every call
  (``common.FREEZE_BACKWARD`` off: no ``dr.freeze`` replay), in the same rounds;
* with ``--undeferred``: ``reverse`` once more with the lights on compacted rays integrated inside
  the reverse-mode pass (``common.DEFER_LIGHTS`` off: the pass reads their counts back and is
  traced), in the same rounds;

and the peak memory of each phase (Dr.Jit's allocator watermark, and the process's peak RSS).
Writes ``DIR/d_image_d_sigma_t.png`` (the forward-mode gradient image, channel sum, diverging
colormap centred on 0), ``DIR/d_image_d_sigma_t.exr`` (raw, per channel) and ``DIR/gradients.json``.
The medium's ``scale`` is a plain float in Mitsuba 3.9.1 (not differentiable); the script reports it
and the derivative it would have, ``d/d scale = (sigma_t / scale) d/d sigma_t`` (the image depends
on scale x sigma_t only).
"""
from __future__ import annotations

import argparse
import os
import resource
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

SUFFIXES = {"sigma_t": "sigma_t.value.value", "albedo": "albedo.value.value", "g": "phase_function.g",
            "intensity": "intensity.value", "position": "position"}


def _maxrss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _rss_mb() -> float:
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2 ** 20
    except OSError:  # pragma: no cover
        return float("nan")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("scene", nargs="?", default="scenes/hg_halo.xml", help="scene (default scenes/hg_halo.xml)")
    ap.add_argument("-o", "--output", default="out/gradients", metavar="DIR")
    ap.add_argument("--res", default="256x256", metavar="WxH")
    ap.add_argument("--spp", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--params", default=",".join(SUFFIXES), help="comma list (default: all)")
    ap.add_argument("--force", action="store_true")
    ap.add_argument("--each", action="store_true", help="also one reverse phase per parameter")
    ap.add_argument("--per-channel", action="store_true",
                    help="also reverse phases with a grey sigma_t integrated per channel")
    ap.add_argument("--traced", action="store_true",
                    help="also the reverse phase with its derivative pass traced (no dr.freeze replay)")
    ap.add_argument("--undeferred", action="store_true",
                    help="also the reverse phase with the lights on compacted rays left inside its pass")
    args = ap.parse_args(argv)

    import drjit as dr
    import mitsuba as mi
    from mitsuba_airlight.tools.render import ensure_variant, load_scene
    ensure_variant("llvm_ad_rgb")
    from mitsuba_airlight.tools.io import atomic_path, check_writable, write_exr, write_json
    from mitsuba_airlight.model.params import matrix_of

    out = Path(args.output)
    files = {"png": out / "d_image_d_sigma_t.png", "exr": out / "d_image_d_sigma_t.exr",
             "json": out / "gradients.json"}
    for f in files.values():
        check_writable(f, force=args.force, create_dirs=True)

    scene = load_scene(args.scene, integrator="airlight", spp=args.spp, res=args.res)
    params = mi.traverse(scene)
    keys = {}
    for name in [n.strip() for n in args.params.split(",") if n.strip()]:
        suf = SUFFIXES.get(name, name)
        found = [k for k in params.keys() if k.endswith("." + suf) or k == suf]
        # (Mitsuba flags a point light's position NonDifferentiable, an advisory flag for its
        # optimizers: AD differentiates it like any other array)
        for k in found:
            if isinstance(params[k], (float, int)):
                continue
            keys[f"{name}" if len(found) == 1 else k] = k
    st_key = next((k for n, k in keys.items() if k.endswith("sigma_t.value.value")), None)
    if st_key is None:
        print("gradients: the scene has no differentiable sigma_t", file=sys.stderr)
        return 2
    scale_keys = [k for k in params.keys()
                  if k.endswith(".scale") and k[:-len("scale")] + "sigma_t.value.value" in params.keys()]
    w, h = (int(x) for x in scene.sensors()[0].film().size())
    backend = dr.JitBackend.LLVM
    print(f"scene {args.scene}, {w}x{h}, {args.spp} spp, airlight; differentiating: "
          + ", ".join(f"{n} ({k})" for n, k in keys.items()), file=sys.stderr)

    phases = {}

    def phase(key, label, fn):
        phases[key] = (label, fn)

    def measure():
        """One compiling warm-up call per phase (in order), then ``--repeats`` rounds, each calling
        every phase once; a phase's Dr.Jit peak is the largest watermark over its calls."""
        res = {}
        for key, (label, fn) in phases.items():
            dr.sync_thread()
            dr.detail.malloc_clear_statistics()
            t0 = time.perf_counter()
            fn()
            dr.sync_thread()        # (LLVM kernels run asynchronously: a phase's time ends here)
            res[key] = {"warmup_s": time.perf_counter() - t0, "times_s": [],
                        "drjit_peak_mib": dr.detail.malloc_watermark(backend) / 2 ** 20}
        for _ in range(args.repeats):
            for key, (label, fn) in phases.items():
                dr.sync_thread()
                dr.detail.malloc_clear_statistics()
                t0 = time.perf_counter()
                fn()
                dr.sync_thread()
                res[key]["times_s"].append(time.perf_counter() - t0)
                res[key]["drjit_peak_mib"] = max(res[key]["drjit_peak_mib"],
                                                 dr.detail.malloc_watermark(backend) / 2 ** 20)
        primal_ts = np.array(res["primal"]["times_s"])
        for key, (label, fn) in phases.items():
            r = res[key]
            r["median_s"] = float(np.median(r["times_s"]))
            r["process_peak_rss_mib"] = _maxrss_mb()
            if key != "primal":
                r["ratio_to_primal"] = float(np.median(np.array(r["times_s"]) / primal_ts))
            if getattr(fn, "backward_s", None):
                bw = np.array(fn.backward_s[1:])          # the warm-up call's left out
                r["backward_only_median_s"] = float(np.median(bw))
                r["backward_only_ratio_to_primal"] = float(np.median(bw / primal_ts))
            print(f"  {label:22s} median {r['median_s'] * 1e3:9.1f} ms  {r.get('ratio_to_primal', 1.0):5.2f}x "
                  f"(compiling first call {r['warmup_s']:7.2f} s, Dr.Jit peak {r['drjit_peak_mib']:8.1f} MiB)",
                  file=sys.stderr)
        return res

    rss0 = _rss_mb()

    def primal():
        img = mi.render(scene, spp=args.spp)
        dr.eval(img)
        primal.img = img
        return img

    def target():
        # the primal image scaled by 0.9 (made from the first primal call, once)
        if not hasattr(target, "v"):
            target.v = mi.TensorXf(np.asarray(primal.img) * 0.9)
        return target.v

    res = {"scene": args.scene, "resolution": [w, h], "spp": args.spp, "repeats": args.repeats,
           "parameters": keys, "rss_after_load_mib": rss0,
           "not_differentiable": {k: "plain float in Mitsuba 3.9.1" for k in scale_keys},
           "cpu_threads": dr.thread_count()}
    phase("primal", "primal", primal)

    def reverse(which):
        def run():
            for k in which:
                dr.enable_grad(params[k])
            params.update()
            img = mi.render(scene, params, spp=args.spp)
            dr.eval(img)
            dr.sync_thread()
            t_b = time.perf_counter()
            loss = dr.mean(dr.square(img - target()), axis=None)
            dr.backward(loss)
            grads = [dr.grad(params[k]) for k in which]
            dr.eval(grads)
            dr.sync_thread()
            run.backward_s.append(time.perf_counter() - t_b)
            for k in which:
                dr.disable_grad(params[k])
            params.update()
            # (a transform's gradient is a transform: its matrix)
            run.grads = {k: np.asarray(matrix_of(g), dtype=float).ravel().tolist()
                         for k, g in zip(which, grads)}
        run.backward_s = []
        return run

    run_all = reverse(list(keys.values()))
    phase("reverse_all", "reverse (all)", run_all)
    run_st = reverse([st_key])
    phase("reverse_sigma_t", "reverse (sigma_t)", run_st)
    if args.each:
        for n, k in keys.items():
            if k != st_key:
                phase(f"reverse_{n}", f"reverse ({n})", reverse([k]))
    def patched(run, owner, name, value):
        """``run`` with ``owner.name`` set to ``value`` while it runs (its backward times shared)."""
        def call():
            before = getattr(owner, name)
            setattr(owner, name, value)
            try:
                run()
            finally:
                setattr(owner, name, before)
        call.backward_s = run.backward_s
        return call

    if args.per_channel:
        from mitsuba_airlight.model.scene import MediumModel
        per_channel = lambda run: patched(run, MediumModel, "grey_valued", lambda self: False)  # noqa: E731
        phase("reverse_all_per_channel", "reverse (all), sigma_t per channel", per_channel(reverse(list(keys.values()))))
        phase("reverse_sigma_t_per_channel", "reverse (sigma_t), per channel", per_channel(reverse([st_key])))
    if args.traced:
        from mitsuba_airlight.integrators import common
        phase("reverse_all_traced", "reverse (all), traced",
              patched(reverse(list(keys.values())), common, "FREEZE_BACKWARD", False))
    if args.undeferred:
        from mitsuba_airlight.integrators import common
        phase("reverse_all_undeferred", "reverse (all), undeferred",
              patched(reverse(list(keys.values())), common, "DEFER_LIGHTS", False))
    # all but the light position (a point light's width-1 position, read by Mitsuba's emitter
    # code too): reported apart
    no_pos = [k for n, k in keys.items() if not n.startswith("position") and not k.endswith(".position")]
    if len(no_pos) != len(keys):
        phase("reverse_no_position", "reverse (no position)", reverse(no_pos))

    grad_img = {}

    def forward():
        p = params[st_key]
        dr.enable_grad(p)
        params.update()
        t = type(p)(1.0, 1.0, 1.0)
        dr.make_opaque(t)
        dr.set_grad(p, t)
        img = mi.render(scene, params, spp=args.spp)
        dr.forward_to(img)
        g = dr.grad(img)
        dr.eval(g)
        dr.disable_grad(p)
        params.update()
        grad_img["v"] = g

    phase("forward_sigma_t", "forward (sigma_t)", forward)
    res.update(measure())
    res["reverse_all"]["gradients"] = run_all.grads

    gimg = np.asarray(grad_img["v"], dtype=np.float32)
    st = float(np.asarray(params[st_key]).ravel()[0])
    for k in scale_keys:
        sc = float(params[k])
        res["not_differentiable"][k] += (f"; d loss/d scale would be (sigma_t/scale) d loss/d sigma_t = "
                                         f"{st / sc * float(np.sum(res['reverse_all']['gradients'][st_key])):.6g}")
    write_exr(files["exr"], gimg, header={"quantity": "d image / d sigma_t (tangent 1,1,1)"},
              force=args.force, create_dirs=True)
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import SymLogNorm
    s = gimg.sum(axis=2)
    # the derivative spans decades (glow next to the light, dim floor): symmetric log scale, linear
    # below the median magnitude, so both signs show
    lim = float(np.percentile(np.abs(s), 99.5)) or 1.0
    lin = max(float(np.median(np.abs(s[s != 0]))) if np.any(s != 0) else 1.0, lim * 1e-4)
    fig, ax = plt.subplots(figsize=(5.6, 4.8))
    im = ax.imshow(s, cmap="RdBu_r", norm=SymLogNorm(linthresh=lin, vmin=-lim, vmax=lim, base=10),
                   interpolation="nearest")
    ax.set_axis_off()
    ax.set_title(f"d image / d σt  ({Path(args.scene).name}, forward mode)", fontsize=10)
    fig.colorbar(im, ax=ax, fraction=0.046, pad=0.04,
                 label="channel sum (symmetric log, clipped at 99.5th pct)")
    fig.tight_layout()
    with atomic_path(files["png"], force=args.force, create_dirs=True, suffix=".png") as tmp:
        fig.savefig(tmp, format="png", dpi=110)
    plt.close(fig)
    write_json(files["json"], res, force=args.force, create_dirs=True)

    print(f"\n| phase ({w}x{h}, {args.spp} spp) | median | × primal | of which dr.backward (× primal) "
          "| first call (compiling) | Dr.Jit peak | process peak RSS |")
    print("|---|---|---|---|---|---|---|")
    rows = (("primal", "primal render"), ("reverse_all", "reverse, all parameters"),
            ("reverse_no_position", "reverse, all but the light position"),
            ("reverse_sigma_t", "reverse, sigma_t only"), ("forward_sigma_t", "forward, sigma_t"),
            ("reverse_all_per_channel", "reverse, all parameters, a grey sigma_t per channel"),
            ("reverse_all_traced", "reverse, all parameters, derivative pass traced"),
            ("reverse_all_undeferred", "reverse, all parameters, lights not deferred"),
            ("reverse_sigma_t_per_channel", "reverse, sigma_t only, per channel"))
    rows += tuple((k, phases[k][0]) for k in phases if k.startswith("reverse_") and k not in dict(rows))
    for k, label in [(k, label) for k, label in rows if k in res]:
        r = res[k]
        ratio = r.get("ratio_to_primal", 1.0)
        bw = (f"{r['backward_only_median_s'] * 1e3:.1f} ms ({r['backward_only_ratio_to_primal']:.2f})"
              if "backward_only_median_s" in r else "")
        print(f"| {label} | {r['median_s'] * 1e3:.1f} ms | {ratio:.2f} | {bw} | {r['warmup_s']:.2f} s | "
              f"{r['drjit_peak_mib']:.0f} MiB | {r['process_peak_rss_mib']:.0f} MiB |")
    print(f"\nwrote {files['png']}, {files['exr']}, {files['json']}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
