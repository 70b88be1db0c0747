"""``lumistage render MAPS --light ... --view X,Y,Z --out IMG``: relight an SVBRDF maps folder."""

from __future__ import annotations

import argparse


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "render", help="render SVBRDF maps under a novel point or disk light and view",
        description="Render a maps folder on the sample plane (texel space: one pixel per texel, "
        "row 0 = back edge) under a point or disk light, seen from a view point. EXR output is "
        "linear radiance in lumitexel units; PNG is sRGB after exposure.")
    p.add_argument("maps", help="SVBRDF maps folder (maps.json)")
    p.add_argument("--light", required=True,
                   help="point:X,Y,Z[,POWER] or disk:X,Y,Z,RADIUS[,POWER] (mm); POWER in lumitexel "
                   "units, default: white Lambertian at the sample centre reads 1")
    p.add_argument("--view", default="0,-200,200", help="view point X,Y,Z in mm (default: the rig camera)")
    p.add_argument("--out", required=True, help="output .exr (linear) or .png (sRGB)")
    p.add_argument("--exposure", type=float, default=0.0,
                   help="PNG only: exposure in stops (radiance x 2**EXPOSURE before sRGB)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from app.cli.common import output_path
    from pipeline.exr import write_exr
    from pipeline.maps.render import (
        DEFAULT_CHUNK_TEXELS,
        check_exposure,
        check_render_memory,
        display_image,
        parse_light,
        parse_vec3,
        render_maps,
    )
    from pipeline.maps.svbrdf import load_maps
    from pipeline.memory_budget import maps_folder_size
    from pipeline.physics.layout_image import write_png

    check_exposure(args.exposure, "--exposure")  # before the render, not after it
    light = parse_light(args.light)
    view = parse_vec3(args.view, "--view")
    size = maps_folder_size(args.maps)
    if size is not None:  # before the maps are read: reading them is part of the estimate
        check_render_memory(*size, light.points().powers.size, DEFAULT_CHUNK_TEXELS, args.maps)
    out = output_path(args.out, (".exr", ".png"))
    maps = load_maps(args.maps)
    img = render_maps(maps, light, view)
    if out.suffix.lower() == ".exr":
        write_exr(out, img, {"lumistage_render": f"light={args.light} view={args.view} linear radiance"})
    else:
        write_png(out, display_image(img, args.exposure))
    h, w = maps.shape
    print(f"wrote {out} ({w}x{h}, max radiance {float(img.max()):.4g})")
    return 0
