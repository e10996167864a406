"""The options the ``airlight`` subcommands share, and their conversion to library arguments.

Every subcommand's parser is built from these functions: ``render``, ``compare`` and ``info`` in
:func:`mitsuba_airlight.tools.cli.build_parser`, ``animate``, ``bench``, ``dataset`` and ``fit`` in
the ``add_parser(subparsers)`` of their own modules. An option such as ``-D`` is declared here once.

Imports point one way: :mod:`.cli` imports the tool modules (:mod:`.animate`, :mod:`.bench`,
:mod:`.dataset`, :mod:`.fit`) and this one; the tool modules import this one; this one imports no other module of
the package at import time.
"""
from __future__ import annotations

import argparse

INTEGRATOR_CHOICES = ("airlight", "volpath", "volpath_full", "equiangular", "raymarch")
DEFAULT_VARIANT = "llvm_ad_rgb"
SEED_HELP = "sampler seed (default 0)"


class CliError(Exception):
    """A one-line user error: printed as ``airlight: error: ...`` with exit code 2."""


# ---------------------------------------------------------------------------------------------
# option groups
# ---------------------------------------------------------------------------------------------
def add_variant_option(p: argparse.ArgumentParser, default=argparse.SUPPRESS) -> None:
    """``--variant``; a subcommand's is SUPPRESSed by default (the top-level parser's default stands)."""
    p.add_argument("--variant", default=default, help=f"Mitsuba variant (default: {DEFAULT_VARIANT})")


def add_seed_option(p: argparse.ArgumentParser, help: str = SEED_HELP) -> None:
    p.add_argument("--seed", type=int, default=0, help=help)


def add_scene_options(p: argparse.ArgumentParser, integrator_default: str | None = None,
                      integrator_help: str | None = None, seed_help: str = SEED_HELP) -> None:
    """The options of a command that renders one scene: ``SCENE``, ``--variant``, ``--integrator``,
    ``-I/--integrator-param``, ``-D/--define``, ``--seed`` (read back with :func:`integrator_from`,
    :func:`scene_params`, :func:`setup_variant`)."""
    p.add_argument("scene", metavar="SCENE", help="Mitsuba 3 XML scene file")
    add_variant_option(p)
    if integrator_help is None:
        integrator_help = (f"integrator: {'|'.join(INTEGRATOR_CHOICES)} or any Mitsuba plugin name; "
                           "'volpath' means max_depth=2 (single scattering + direct light)"
                           + ("" if integrator_default else " (default: the scene's)"))
    p.add_argument("--integrator", default=integrator_default, metavar="NAME", help=integrator_help)
    p.add_argument("-I", "--integrator-param", dest="iparam", action="append", metavar="KEY=VALUE",
                   help="integrator parameter, e.g. -I degree=8 -I max_depth=3 (repeatable)")
    p.add_argument("-D", "--define", action="append", metavar="NAME=VALUE",
                   help="scene parameter ($NAME in the XML, overrides its <default>; repeatable)")
    add_seed_option(p, help=seed_help)


def add_film_options(p: argparse.ArgumentParser) -> None:
    """``--spp`` and ``--res``: override the scene's sample count and film resolution."""
    p.add_argument("--spp", type=int, default=None, help="samples per pixel (default: the scene's)")
    p.add_argument("--res", default=None, metavar="WxH", help="film resolution (default: the scene's)")


def add_exposure_option(p: argparse.ArgumentParser,
                        help: str = "PNG exposure in stops (default: automatic, 99.5th luminance "
                                    "percentile -> 1)") -> None:
    p.add_argument("--exposure", type=float, default=None, metavar="EV", help=help)


def add_output_options(p: argparse.ArgumentParser, metavar: str, help: str,
                       quiet_help: str = "no progress bar") -> None:
    """``-o/--output``, ``--force`` (overwrite existing outputs) and ``-q/--quiet``."""
    p.add_argument("-o", "--output", default=None, metavar=metavar, help=help)
    p.add_argument("--force", action="store_true", help="overwrite existing outputs")
    p.add_argument("-q", "--quiet", action="store_true", help=quiet_help)


# ---------------------------------------------------------------------------------------------
# parsed options -> library arguments
# ---------------------------------------------------------------------------------------------
def parse_value(s: str):
    """``KEY=VALUE`` value -> bool / int / float / str."""
    low = s.strip().lower()
    if low in ("true", "false"):
        return low == "true"
    for conv in (int, float):
        try:
            return conv(s)
        except ValueError:
            pass
    return s


def parse_pairs(items, what: str) -> dict:
    """``["A=1", "B=x"]`` -> ``{"A": "1", "B": "x"}``; :class:`CliError` naming ``what`` otherwise."""
    out = {}
    for it in items or []:
        key, sep, val = it.partition("=")
        if not sep or not key.strip():
            raise CliError(f"{what} '{it}' is not of the form NAME=VALUE")
        out[key.strip()] = val
    return out


def scene_params(args) -> dict:
    """``-D NAME=VALUE`` options -> the ``params`` of :func:`mitsuba_airlight.tools.render.load_scene`."""
    return parse_pairs(getattr(args, "define", None), "scene parameter")


def integrator_from(args):
    """``--integrator NAME`` plus ``-I KEY=VALUE`` -> a name, a spec dict, or None (keep the scene's)."""
    extra = {k: parse_value(v) for k, v in parse_pairs(getattr(args, "iparam", None),
                                                       "integrator parameter").items()}
    name = getattr(args, "integrator", None)
    if not extra:
        return name
    if name is None:
        raise CliError("-I/--integrator-param needs --integrator")
    from mitsuba_airlight.tools.render import integrator_spec
    spec = integrator_spec(name)
    spec.update(extra)
    return spec


def exposure_from(args):
    """``--exposure EV`` (stops) -> a linear scale factor, or None (automatic)."""
    return None if args.exposure is None else 2.0 ** args.exposure


def setup_variant(args) -> None:
    """Set ``--variant`` (default :data:`DEFAULT_VARIANT`), then register this package's plugins."""
    from mitsuba_airlight.tools.render import ensure_variant
    ensure_variant(getattr(args, "variant", None) or DEFAULT_VARIANT)
