"""``lumistage export``: SVBRDF maps to glTF 2.0, MaterialX or a plain texture set."""

from __future__ import annotations

import argparse
from pathlib import Path

FORMAT_HELP = ("gltf: a textured quad (.glb self-contained, or .gltf with .bin and PNGs), "
               "metal-rough + KHR_materials_anisotropy + KHR_materials_specular; "
               "mtlx: a MaterialX standard_surface (.mtlx with EXR textures beside it); "
               "textures: a folder of EXR + PNG maps with textures.json stating every convention")


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "export", help="export SVBRDF maps for artists: glTF, MaterialX, texture set",
        description="Export an SVBRDF maps folder for other tools. The mapping of each "
        "parameter and what each format cannot represent: docs/export.md. " + FORMAT_HELP)
    parser.add_argument("maps", metavar="MAPS",
                        help="maps folder (maps.json), or a built-in sample: brushed-metal, "
                        "glossy-checker, leather, woven-fabric")
    parser.add_argument("--resolution", type=int, default=256,
                        help="texels per side for a built-in sample (default 256)")
    parser.add_argument("--format", required=True, choices=["gltf", "mtlx", "textures"],
                        dest="fmt", help=FORMAT_HELP)
    parser.add_argument("--out", required=True, metavar="PATH",
                        help="output: .glb or .gltf (gltf), .mtlx (mtlx), a folder (textures)")
    parser.add_argument("--png-bits", type=int, choices=[8, 16], default=16,
                        help="bits per channel of PNG textures (default 16; 8 for old viewers)")
    parser.add_argument("--check", action="store_true",
                        help="read the export back and print how much a render changes "
                        "(Lumistage's BRDF and the target's own) under standard lights")
    parser.add_argument("--json", action="store_true", help="print the result as JSON")
    parser.set_defaults(func=run)


def load_source(text: str, resolution: int):
    """A maps folder or a built-in sample (pipeline.acquisition.samples.load_sample)."""
    from pipeline.acquisition.samples import load_sample

    return load_sample(text, resolution)


def check_memory(args: argparse.Namespace) -> None:
    """Refuse, before building or reading the maps, an export beyond the memory budget."""
    from pipeline.acquisition.samples import SAMPLE_NAMES, TARGET_NAMES
    from pipeline.memory_budget import check_memory, export_estimate, sample_texels, source_estimate

    size = sample_texels(args.maps, args.resolution)
    if size is None:
        return
    w, h = size
    texels = w * h
    builtin = args.maps in SAMPLE_NAMES + TARGET_NAMES
    what = (f"export{' --check' if args.check else ''} of {w:,} x {h:,} texels"
            + (f" (--resolution {args.resolution})" if builtin else f" ({args.maps})"))
    advice = "use a lower --resolution" if builtin else "export smaller maps"
    if args.check:
        advice += " or leave out --check"
    check_memory(max(source_estimate(texels), export_estimate(texels, args.check)), what, advice)


def run(args: argparse.Namespace) -> int:
    from app.cli.common import print_json
    from pipeline.export import check_output, export_maps

    check_output(args.fmt, Path(args.out))  # before the maps are built or read
    check_memory(args)
    maps = load_source(args.maps, args.resolution)
    written = export_maps(maps, args.fmt, Path(args.out), png_bits=args.png_bits)
    result: dict = {"format": args.fmt, "written": str(written), "size": list(maps.shape[::-1])}
    if args.check:
        from pipeline.export.measure import measure_export

        result["check"] = measure_export(maps, args.fmt, Path(args.out))
    if args.json:
        print_json(result)
        return 0
    print(f"wrote {written} ({args.fmt}, {maps.shape[1]} x {maps.shape[0]} texels)")
    for key, err in result.get("check", {}).items():
        print(f"  {key:<24} relative RMSE {err['rel_rmse'] * 100:6.2f} %   "
              f"worst peak-relative error {err['peak_rel_max'] * 100:6.1f} %")
    return 0
