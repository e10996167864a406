"""The ``airlight`` command line (also ``python -m mitsuba_airlight``)."""
from __future__ import annotations

import argparse
import sys


def cmd_info(args) -> int:
    import platform
    import drjit as dr
    import mitsuba as mi
    from . import __version__
    from ._env import loaded_llvm_version, MIN_LLVM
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
        "compare with volpath, fit medium parameters, benchmark."))
    p.add_argument("--variant", default="llvm_ad_rgb", help="Mitsuba variant (default: llvm_ad_rgb)")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    s = sub.add_parser("info", help="print versions, the active variant and the libLLVM Dr.Jit loaded")
    s.set_defaults(func=cmd_info)
    return p


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 0
    return args.func(args)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
