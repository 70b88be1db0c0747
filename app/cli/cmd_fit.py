"""``lumistage fit``: fit anisotropic GGX and a local frame to lumitexels (.npy) -> params.npz."""

from __future__ import annotations

import argparse
from pathlib import Path

from app.cli.common import add_device_option
from pipeline.errors import FileFormatError, LumistageError


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "fit", help="fit GGX BRDFs and local frames to lumitexels",
        description="Fit an anisotropic GGX BRDF and a local frame to every lumitexel "
        "(batched Levenberg-Marquardt in one grey channel, then per-channel NNLS albedos). "
        "Writes params.npz (format lumistage-fit-params, see docs/fitting.md).")
    parser.add_argument("--rig", required=True, help="built-in rig name or rig file")
    parser.add_argument("--lumitexels", required=True,
                        help=".npy of (N, c) grey or (N, 3, c) RGB lumitexels")
    parser.add_argument("--positions", required=True, help=".npy of (N, 3) point positions, mm")
    parser.add_argument("--out", required=True, help="output params .npz")
    parser.add_argument("--saturation", type=float, default=None,
                        help="lumitexel value from which entries count as clipped (left out)")
    parser.add_argument("--threads", type=int, default=None,
                        help="torch CPU threads (default: torch's choice; 1 is best on a busy machine)")
    add_device_option(parser)
    parser.set_defaults(func=run)


def read_array(path_text: str, what: str):  # -> np.ndarray
    """A finite, numeric .npy array (never unpickled); errors name the file."""
    import numpy as np

    path = Path(path_text)
    if not path.exists():
        raise LumistageError(f"{path}: file not found")
    try:
        a = np.load(path, allow_pickle=False)
    except ValueError as exc:
        raise FileFormatError(path, "", f"not a plain .npy array ({exc})") from None
    except OSError as exc:
        raise FileFormatError(path, "", f"cannot be read as .npy ({exc})") from None
    if not isinstance(a, np.ndarray) or a.dtype.kind not in "fiu":
        raise FileFormatError(path, what, f"must be a numeric array, got dtype {getattr(a, 'dtype', '?')}")
    if not np.all(np.isfinite(a)):
        bad = np.argwhere(~np.isfinite(a))[0]
        raise FileFormatError(path, what, f"contains NaN or infinite values (first at index "
                              f"{tuple(int(i) for i in bad)})")
    return a


def run(args: argparse.Namespace) -> int:
    import time

    import numpy as np

    from app.cli.common import output_path, torch_device
    from pipeline.fit import FitFlags, fit_lumitexels
    from pipeline.fit.fitter import check_inputs
    from pipeline.fit.io import save_params
    from pipeline.physics.rig import load_rig

    rig = load_rig(args.rig)
    out = output_path(args.out, (".npz",))
    lum = read_array(args.lumitexels, "lumitexels")
    pos = read_array(args.positions, "positions")
    try:
        import torch

        check_inputs(rig, torch.as_tensor(lum), torch.as_tensor(pos))
    except LumistageError as exc:
        raise LumistageError(f"{args.lumitexels}, {args.positions}: {exc}") from None
    device = torch_device(args.torch_device)
    if args.threads:
        torch.set_num_threads(args.threads)
    t0 = time.perf_counter()
    result = fit_lumitexels(rig, lum, pos, device=device, saturation=args.saturation)
    dt = time.perf_counter() - t0
    save_params(result, out, rig.name, rig.hash)
    n = len(result)
    counts = {f.name: int(np.count_nonzero(result.flags & f.value)) for f in FitFlags if f.value}
    flagged = ", ".join(f"{k} {v}" for k, v in counts.items() if v) or "none"
    med = float(np.median(result.residual)) if n else 0.0
    print(f"wrote {out}: {n} points in {dt:.1f} s ({n / max(dt, 1e-9):.0f} points/s on {device}); "
          f"median relative residual {med:.4f}; flagged: {flagged}")
    return 0
