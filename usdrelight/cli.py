"""The ``usdrelight`` console tool: parse, call the public API, map errors to exit codes.

Exit codes: 0 success; 2 invalid input (the message names the prim, attribute or file, what is
wrong and what to do; nothing is written); 1 internal error.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import traceback
from pathlib import Path

EXIT_OK, EXIT_INTERNAL, EXIT_INPUT = 0, 1, 2


def _parse_param(text: str) -> tuple[str, object]:
    key, sep, value = text.partition("=")
    if not sep:
        raise argparse.ArgumentTypeError(f"expected STAGE.NAME=VALUE, got '{text}'")
    try:
        return key, json.loads(value)
    except json.JSONDecodeError:
        return key, value


def _build_parser() -> argparse.ArgumentParser:
    from usdrelight import __version__

    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("-q", "--quiet", action="store_true", help="only print warnings and errors")
    common.add_argument("-v", "--verbose", action="store_true", help="print debug messages")

    parser = argparse.ArgumentParser(prog="usdrelight", description="Relightable USD assets from photographs and mirror-sphere lightprobes.")
    parser.add_argument("--version", action="version", version=f"usdrelight {__version__}")
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    process = commands.add_parser("process", parents=[common], help="run the processing stages on a capture stage")
    process.add_argument("stage", type=Path, help="the capture's root layer (.usda); never modified")
    process.add_argument("-o", "--out", type=Path, default=None, help="output folder (default: STAGE_STEM.usdrelight beside the stage)")
    process.add_argument("--stages", default=None, help="comma-separated stages to run (default: all, in order)")
    process.add_argument("--force", action="store_true", help="rerun stages whose inputs are unchanged")
    process.add_argument("--preview", action="store_true", help="write PNG previews of each stage's results")
    process.add_argument("--param", action="append", type=_parse_param, default=[], metavar="STAGE.NAME=VALUE",
                         help="override a stage parameter (JSON value), e.g. calibrate.seed=3")

    validate = commands.add_parser("validate", parents=[common], help="validate a USD file (USD validators + the capture contract)")
    validate.add_argument("file", type=Path)

    render = commands.add_parser("render", parents=[common],
                                 help="render any camera of a processed stage under one of its lighting variants")
    render.add_argument("stage", type=Path, help="OUTDIR/result.usda, or a layer over it (virtual objects, edits)")
    render.add_argument("--camera", required=True, metavar="PRIM", help="path of a UsdGeomCamera prim")
    render.add_argument("--lighting", default=None, metavar="NAME",
                        help="a variant of the 'lighting' VariantSet (needed where the stage has them; without "
                             "them the stage renders under its own UsdLux lights)")
    render.add_argument("-o", "--out", type=Path, required=True, metavar="OUT.exr", help="the render (linear EXR)")
    render.add_argument("--spp", type=int, default=64, help="samples per pixel (default 64)")
    render.add_argument("--resolution", type=int, nargs=2, metavar=("W", "H"), default=None,
                        help="default: the input view's photo size, else 640 wide at the aperture's aspect")
    render.add_argument("--preview", type=Path, default=None, metavar="OUT.png", help="also write a PNG preview")
    render.add_argument("--seed", type=int, default=0, help="sampler seed (renders are deterministic per seed)")

    flatten = commands.add_parser("flatten", parents=[common],
                                  help="one lighting variant of a result as a single plain-USD layer (any renderer)")
    flatten.add_argument("stage", type=Path, help="OUTDIR/result.usda, or a layer over it")
    flatten.add_argument("--lighting", default=None, metavar="NAME",
                         help="the 'lighting' variant to keep (needed where the stage has them)")
    flatten.add_argument("-o", "--out", type=Path, required=True, metavar="OUT.usda", help="the flattened layer")
    flatten.add_argument("--strip", action="store_true",
                         help="remove every relight:* property and Relight* API schema (plain UsdGeom/UsdShade/UsdLux)")

    params = commands.add_parser("params", parents=[common],
                                 help="list the stages' parameters (--param STAGE.NAME=VALUE), defaults and meaning")
    params.add_argument("stages", nargs="*", metavar="STAGE", help="only these stages (default: all, in order)")

    sample = commands.add_parser("sample", parents=[common], help="generate a synthetic capture with ground truth")
    sample.add_argument("name", nargs="?", help="sample name (room, or a variant: see --list)")
    sample.add_argument("out", type=Path, nargs="?", help="output folder")
    sample.add_argument("--list", action="store_true", help="name every sample, one line each, and exit")
    sample.add_argument("--seed", type=int, default=0, help="placement seed (the variants: also the room's layout)")
    sample.add_argument("--quick", action="store_true", help="small images, few samples (for tests)")
    sample.add_argument("--locked-off", action=argparse.BooleanOptionalAction, default=None,
                        help="one input-view camera pose for every condition (default: the variant's own)")
    sample.add_argument("--centimetres", action="store_true",
                        help="a stage in centimetres (metersPerUnit 0.01); the photographs do not change")
    sample.add_argument("--z-up", action="store_true", help="a Z-up stage: the same room turned (x, y, z) -> (x, -z, y)")
    sample.add_argument("--yaw", type=float, default=0.0, metavar="DEGREES",
                        help="the room turned about its up axis (walls at an angle to the axes); the photographs do not change")
    sample.add_argument("--offset", type=float, nargs=3, default=None, metavar=("X", "Y", "Z"),
                        help="the room moved by this offset in stage units (a site's coordinates)")
    sample.add_argument("--ldr-views", nargs="?", const="png", default=None, choices=("png", "jpeg"),
                        help="input views as 8-bit sRGB photographs with clipped highlights (default format png)")
    sample.add_argument("--tessellate", type=int, default=0, metavar="K",
                        help="re-tessellate the meshes like a scan: 4^K irregular triangles per modelled one")
    return parser


class _StderrHandler(logging.StreamHandler):
    """Writes to whatever ``sys.stderr`` is at emit time (not the stream current at creation)."""

    @property
    def stream(self):
        return sys.stderr

    @stream.setter
    def stream(self, value):
        pass


def _configure_logging(args: argparse.Namespace) -> None:
    level = logging.WARNING if args.quiet else (logging.DEBUG if args.verbose else logging.INFO)
    handler = _StderrHandler()
    handler.setFormatter(logging.Formatter("%(message)s" if level > logging.DEBUG else "%(name)s: %(message)s"))
    root = logging.getLogger("usdrelight")
    root.handlers[:] = [handler]
    root.setLevel(level)
    root.propagate = False


def _cmd_process(args: argparse.Namespace) -> int:
    from usdrelight.pipeline import process

    parameters = dict(args.param)
    if args.preview:
        from usdrelight.pipeline import load_stage_modules

        for module in load_stage_modules():
            if "preview" in getattr(module, "DEFAULTS", {}):
                parameters.setdefault(f"{module.NAME}.preview", True)
    stages = args.stages.split(",") if args.stages else None
    result = process(args.stage, args.out, stages=stages, force=args.force, parameters=parameters)
    schemas = Path(__file__).resolve().parents[1] / "schemas"
    print("summary:")
    for line in result.summary():
        print(f"  {line}")
    print(f"result: {result.result_path}")
    print(f"  look at it: PXR_PLUGINPATH_NAME={schemas} usdview {result.result_path}")
    print(f"  check it:   usdrelight validate {result.result_path}")
    if result.contact_sheet is not None:
        print(f"  previews:   {result.contact_sheet} ({len(result.previews)} images)")
    else:
        print("  previews:   none (--preview writes them)")
    return EXIT_OK


def _cmd_validate(args: argparse.Namespace) -> int:
    from usdrelight.usd.validate import validate

    findings = validate(args.file)
    for finding in findings:
        if finding.severity != "info" or args.verbose:
            print(finding)
    errors = sum(f.severity == "error" for f in findings)
    warnings = sum(f.severity == "warning" for f in findings)
    print(f"{args.file}: {errors} error(s), {warnings} warning(s)")
    return EXIT_INPUT if errors else EXIT_OK


def _cmd_render(args: argparse.Namespace) -> int:
    from usdrelight.render.relight import render_view

    log = logging.getLogger("usdrelight.render")
    result = render_view(args.stage, args.camera, args.lighting, args.out, spp=args.spp,
                         resolution=tuple(args.resolution) if args.resolution else None, preview_path=args.preview,
                         seed=args.seed, progress=log.info)
    print(f"render: {args.out} ({result['width']}x{result['height']}, {result['spp']} spp, lighting "
          f"'{result['lighting']}', {result['seconds']:.1f} s, {result['samples_per_second'] / 1e6:.2f} M samples/s)")
    if args.preview:
        print(f"  preview: {args.preview}")
    return EXIT_OK


def _cmd_flatten(args: argparse.Namespace) -> int:
    from usdrelight.usd import layers
    from usdrelight.usd.lighting import authored_lightings
    from usdrelight.usd.plain_export import flatten_lighting, write_flattened
    from usdrelight.errors import InputError

    stage = layers.open_stage(args.stage, what="result stage")
    names = authored_lightings(stage)
    if names and args.lighting is None:
        raise InputError("the stage has 'lighting' variants: say which one to keep", where=str(args.stage),
                         fix=f"pass --lighting NAME, one of: {', '.join(names)}")
    out = write_flattened(flatten_lighting(stage, args.lighting, strip=args.strip), args.out)
    print(f"flatten: {out} (lighting '{args.lighting}'{', relight:* stripped' if args.strip else ''})")
    return EXIT_OK


def _cmd_params(args: argparse.Namespace) -> int:
    from usdrelight.errors import InputError
    from usdrelight.pipeline import load_stage_modules
    from usdrelight.stages.parameters import describe

    modules = load_stage_modules()
    names = [module.NAME for module in modules]
    unknown = [name for name in args.stages if name not in names]
    if unknown:
        raise InputError(f"unknown stage(s) {', '.join(unknown)}", where="usdrelight params",
                         fix=f"valid stages: {', '.join(names)}")
    for line in describe([module for module in modules if not args.stages or module.NAME in args.stages]):
        print(line)
    return 0


def _cmd_sample(args: argparse.Namespace) -> int:
    from usdrelight.errors import InputError
    from usdrelight.samplegen import SAMPLES, VARIANTS

    if args.list:
        width = max(len(name) for name in SAMPLES)
        for name in SAMPLES:
            print(f"{name:<{width}}  {VARIANTS[name].description}")
        return EXIT_OK
    if args.name is None or args.out is None:
        raise InputError("a sample name and an output folder are needed", where="usdrelight sample",
                         fix="usdrelight sample NAME OUT (usdrelight sample --list names the samples)")
    if args.name not in SAMPLES:
        raise InputError(f"unknown sample '{args.name}'", where="usdrelight sample", fix=f"choose one of: {', '.join(SAMPLES)}")
    log = logging.getLogger("usdrelight.sample")
    options = {}
    if args.locked_off is not None:
        if args.name == "room":
            raise InputError("the room sample has a camera per condition", where="usdrelight sample room --locked-off",
                             fix="use the locked-off variant (usdrelight sample locked-off OUT)")
        options["locked_off"] = args.locked_off
    if args.centimetres:
        options["units"] = "cm"
    if args.z_up:
        options["up_axis"] = "Z"
    if args.ldr_views is not None:
        options["ldr_views"] = args.ldr_views
    if args.tessellate:
        options["tessellate"] = args.tessellate
    if args.yaw:
        options["yaw_degrees"] = args.yaw
    if args.offset is not None:
        options["offset"] = tuple(args.offset)
    stage_path = SAMPLES[args.name](args.out, seed=args.seed, quick=args.quick, progress=log.info, **options)
    print(f"sample stage: {stage_path}")
    return EXIT_OK


_COMMANDS = {"process": _cmd_process, "validate": _cmd_validate, "render": _cmd_render, "sample": _cmd_sample,
             "params": _cmd_params, "flatten": _cmd_flatten}


def main(argv: list[str] | None = None) -> int:
    parser = _build_parser()
    args = parser.parse_args(argv)
    _configure_logging(args)
    from usdrelight.errors import UsdRelightError

    try:
        return _COMMANDS[args.command](args)
    except UsdRelightError as error:
        print(f"usdrelight: error: {error}", file=sys.stderr)
        return error.exit_code
    except KeyboardInterrupt:
        print("usdrelight: interrupted", file=sys.stderr)
        return 130
    except Exception as error:  # an internal error: say so, keep the traceback for the bug report
        traceback.print_exc(file=sys.stderr)
        print(f"usdrelight: internal error: {type(error).__name__}: {error} (please report it with the traceback above)",
              file=sys.stderr)
        return EXIT_INTERNAL


if __name__ == "__main__":
    sys.exit(main())
