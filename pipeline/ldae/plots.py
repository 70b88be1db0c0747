"""Plots drawn with OpenCV into PNG bytes (no matplotlib): loss curves and bar/line charts."""

from __future__ import annotations

import math

import numpy as np

COLOURS = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189),
           (140, 86, 75)]


def _png(rgb: np.ndarray) -> bytes:
    import cv2

    ok, buf = cv2.imencode(".png", np.ascontiguousarray(rgb[..., ::-1]))
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return buf.tobytes()


def line_plot(series: dict[str, list[tuple[float, float]]], title: str, xlabel: str, ylabel: str,
              log_y: bool = True, log_x: bool = False, size: tuple[int, int] = (720, 440),
              markers: bool = False) -> np.ndarray:
    """RGB uint8 image of one or more (x, y) series, log-scaled y by default."""
    import cv2

    w, h = size
    left, right, top, bottom = 70, 20, 36, 50
    img = np.full((h, w, 3), 255, np.uint8)
    pts = [(x, y) for s in series.values() for x, y in s if y is not None and math.isfinite(y)
           and (y > 0 or not log_y)]
    cv2.putText(img, title, (left, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
    if not pts:
        return img
    fx = (lambda v: math.log10(v)) if log_x else (lambda v: v)
    fy = (lambda v: math.log10(v)) if log_y else (lambda v: v)
    xs = [fx(x) for x, _ in pts]
    ys = [fy(y) for _, y in pts]
    x0, x1 = min(xs), max(xs)
    y0, y1 = min(ys), max(ys)
    if x1 - x0 < 1e-12:
        x0, x1 = x0 - 0.5, x1 + 0.5
    if y1 - y0 < 1e-12:
        y0, y1 = y0 - 0.5, y1 + 0.5
    pad = 0.05 * (y1 - y0)
    y0, y1 = y0 - pad, y1 + pad

    def px(x: float, y: float) -> tuple[int, int]:
        u = left + (fx(x) - x0) / (x1 - x0) * (w - left - right)
        v = h - bottom - (fy(y) - y0) / (y1 - y0) * (h - top - bottom)
        return round(u), round(v)

    cv2.rectangle(img, (left, top), (w - right, h - bottom), (0, 0, 0), 1)
    for i in range(5):
        yv = y0 + (y1 - y0) * i / 4
        v = int(h - bottom - i / 4 * (h - top - bottom))
        cv2.line(img, (left, v), (w - right, v), (225, 225, 225), 1)
        label = f"{10 ** yv:.3g}" if log_y else f"{yv:.3g}"
        cv2.putText(img, label, (4, v + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (60, 60, 60), 1, cv2.LINE_AA)
    for i in range(5):
        xv = x0 + (x1 - x0) * i / 4
        u = int(left + i / 4 * (w - left - right))
        label = f"{10 ** xv:.3g}" if log_x else f"{xv:.4g}"
        cv2.putText(img, label, (u - 14, h - bottom + 16), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (60, 60, 60),
                    1, cv2.LINE_AA)
    cv2.putText(img, xlabel, (w // 2 - 30, h - 10), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1,
                cv2.LINE_AA)
    cv2.putText(img, ylabel, (left + 4, top + 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1,
                cv2.LINE_AA)
    for i, (name, s) in enumerate(series.items()):
        colour = COLOURS[i % len(COLOURS)]
        good = [(x, y) for x, y in s if y is not None and math.isfinite(y) and (y > 0 or not log_y)]
        if len(good) >= 2:
            cv2.polylines(img, [np.array([px(x, y) for x, y in good], np.int32)], False, colour, 2,
                          cv2.LINE_AA)
        if markers or len(good) == 1:
            for x, y in good:
                cv2.circle(img, px(x, y), 4, colour, -1, cv2.LINE_AA)
        cv2.putText(img, name, (w - right - 260, top + 18 + 16 * i), cv2.FONT_HERSHEY_SIMPLEX, 0.42,
                    colour, 1, cv2.LINE_AA)
    return img


def loss_curve_png(series: dict[str, list[tuple[float, float]]]) -> bytes:
    return _png(line_plot(series, "L-DAE training", "step", "L_auto (log)"))


def png_bytes(rgb: np.ndarray) -> bytes:
    return _png(rgb)
