"""Pictures for the figures: lumitexels and patterns on the unfolded layout, tiled with labels."""

from __future__ import annotations

import numpy as np

from pipeline.physics.rig import Rig


def lumitexel_image(rig: Rig, m: np.ndarray, vmax: float | None = None, scale: float = 0.6) -> np.ndarray:
    """A lumitexel on the layout, log(1 + m) through the inferno map (same scale as its input)."""
    from pipeline.physics.layout_image import colormap, layout_image

    v = np.log1p(np.clip(np.asarray(m, dtype=np.float64), 0, None))
    top = np.log1p(vmax) if vmax is not None else max(float(v.max()), 1e-6)
    return layout_image(rig, colormap(v, 0.0, top), scale=scale)


def pattern_tile(rig: Rig, p: np.ndarray, scale: float = 0.6) -> np.ndarray:
    from pipeline.physics.layout_image import colormap, layout_image

    return layout_image(rig, colormap(np.asarray(p, dtype=np.float64), 0.0, 1.0), scale=scale)


def labelled(img: np.ndarray, text: str) -> np.ndarray:
    import cv2

    bar = np.full((22, img.shape[1], 3), 255, np.uint8)
    cv2.putText(bar, text, (4, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    return np.concatenate([bar, img], axis=0)


def grid(rows: list[list[np.ndarray]], pad: int = 4) -> np.ndarray:
    """Tile equally sized RGB images row by row on white."""
    h = max(im.shape[0] for r in rows for im in r)
    w = max(im.shape[1] for r in rows for im in r)
    cols = max(len(r) for r in rows)
    out = np.full((len(rows) * (h + pad) + pad, cols * (w + pad) + pad, 3), 255, np.uint8)
    for i, r in enumerate(rows):
        for j, im in enumerate(r):
            y, x = pad + i * (h + pad), pad + j * (w + pad)
            out[y:y + im.shape[0], x:x + im.shape[1]] = im
    return out
