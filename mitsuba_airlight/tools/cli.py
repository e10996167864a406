"""The ``airlight`` command line (also ``python -m mitsuba_airlight``).

One parser: ``render``, ``compare`` and ``info`` are declared here, ``animate``, ``bench``,
``dataset`` and ``fit`` by the ``add_parser(subparsers)`` of their own modules; the options they
share come from :mod:`.options` (imports point one way: this module -> the tool modules ->
:mod:`.options`).
:func:`main` runs the chosen command and turns every user error into one ``airlight: error: ...``
line with exit code 2 (130 on Ctrl-C); it adds the command-line hints (``--force``) that the
library's messages leave out.
"""
from __future__ import annotations

import argparse
import sys

from mitsuba_airlight.tools import animate, bench, dataset, fit, options
from mitsuba_airlight.tools.options import INTEGRATOR_CHOICES, CliError  # noqa: F401  (part of this module's API)

#: the hint added to "output ... already exists" for a command that has --force
FORCE_HINT = "; use --force to overwrite it"


def cmd_render(args) -> int:
    from mitsuba_airlight.tools.render import render_to_file
    options.setup_variant(args)
    render_to_file(args.scene, output=args.output, integrator=options.integrator_from(args), spp=args.spp,
                   res=args.res, force=args.force, seed=args.seed, passes=args.passes,
                   exposure=options.exposure_from(args), progress=not args.quiet,
                   params=options.scene_params(args))
    return 0


def cmd_compare(args) -> int:
    from mitsuba_airlight.tools.render import compare
    options.setup_variant(args)
    if args.seconds is not None and not args.seconds > 0:
        raise CliError(f"impossible time budget --seconds {args.seconds}: must be positive")
    compare(args.scene, spp=args.spp, seconds=args.seconds, out_dir=args.output, force=args.force,
            res=args.res, integrator=options.integrator_from(args) or "airlight", repeats=args.repeats,
            seed=args.seed, exposure=options.exposure_from(args), progress=not args.quiet,
            params=options.scene_params(args), passes=args.passes)
    return 0


def cmd_info(args) -> int:
    import platform
    import drjit as dr
    import mitsuba as mi
    from mitsuba_airlight import __version__
    from mitsuba_airlight._env import loaded_llvm_version, MIN_LLVM
    v = loaded_llvm_version()
    print(f"mitsuba-airlight {__version__}")
    print(f"python           {platform.python_version()}")
    print(f"mitsuba          {mi.__version__}")
    print(f"drjit            {dr.__version__}")
    print(f"variant          {mi.variant() or '(none set; commands use ' + args.variant + ')'}")
    ok = v is not None and v >= MIN_LLVM
    print(f"libLLVM          {'.'.join(map(str, v)) if v else 'not found'}"
          f"{'' if ok else '  <-- too old: run make setup (installs libllvm19)'}")
    print(f"cpu threads      {dr.thread_count()}")
    return 0 if ok else 1


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="airlight", description=(
        "Analytic single scattering for Mitsuba 3: render scenes with the 'airlight' integrator, "
        "compare with volpath, fit medium parameters, render datasets, benchmark."))
    options.add_variant_option(p, default=options.DEFAULT_VARIANT)
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    s = sub.add_parser("info", help="print versions, the active variant and the libLLVM Dr.Jit loaded")
    options.add_variant_option(s)
    s.set_defaults(func=cmd_info)

    s = sub.add_parser("render", help="render a scene to a float EXR (+ PNG preview)",
                       description="Render SCENE to a float EXR whose header records the integrator "
                                   "settings and timing, plus a tone-mapped sRGB PNG next to it.")
    options.add_scene_options(s)
    options.add_film_options(s)
    options.add_exposure_option(s)
    options.add_output_options(s, "OUT.exr", "output EXR (default out/SCENE.exr); a directory gets "
                                             "SCENE.exr inside it")
    s.add_argument("--passes", type=int, default=None,
                   help="render in N passes with different seeds (>= 4 adds a 'stderr' EXR layer)")
    s.set_defaults(func=cmd_render)

    s = sub.add_parser("compare", help="render with airlight and volpath (max_depth=2), write metrics",
                       description="Render SCENE with the analytic integrator (timed: median of repeats "
                                   "after a compiling warm-up) and with volpath max_depth=2 (equal spp, or "
                                   "--seconds of wall time), then write compare.png, compare.exr, the two "
                                   "PNGs and metrics.json into the output directory.")
    options.add_scene_options(s, integrator_default="airlight")
    options.add_film_options(s)
    options.add_exposure_option(s)
    options.add_output_options(s, "DIR", "output directory (default out/SCENE; created if missing)")
    s.add_argument("--seconds", type=float, default=None, metavar="S",
                   help="equal-time mode: give volpath S seconds of rendering (default: equal spp)")
    s.add_argument("--repeats", type=int, default=3, help="timed repeats of the analytic render (default 3)")
    s.add_argument("--passes", type=int, default=None,
                   help="volpath passes for the standard error (default: 16, or one per spp if fewer)")
    s.set_defaults(func=cmd_compare)

    # the other tools declare their commands next to their code, from the same option groups
    for tool in (animate, bench, dataset, fit):
        tool.add_parser(sub)
    return p


def _fail(msg: str) -> int:
    msg = " ".join(str(msg).split())  # one line
    print(f"airlight: error: {msg}", file=sys.stderr)
    return 2


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 0
    from mitsuba_airlight.tools.render import SceneError
    from mitsuba_airlight._env import AirlightEnvironmentError
    from mitsuba_airlight.tools.io import OutputExistsError
    try:
        return args.func(args)
    except (CliError, SceneError, AirlightEnvironmentError) as e:
        return _fail(str(e))
    except OutputExistsError as e:
        return _fail(f"{e}{FORCE_HINT if hasattr(args, 'force') else ''}")
    except (FileExistsError, FileNotFoundError, IsADirectoryError, NotADirectoryError,
            PermissionError) as e:
        return _fail(e.args[0] if len(e.args) == 1 else str(e))
    except KeyboardInterrupt:
        print("airlight: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
