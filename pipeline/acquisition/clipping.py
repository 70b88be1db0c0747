"""What a session lost to highlights saturated even at the shortest exposure of their bracket.

HDR bracketing ends at one PWM period (a shorter frame would see the PWM's phase, not the
pattern), so a bright enough sample still clips there. Those measurements are left out of
the refinement and the decoder sees them clipped; they are often the highlight's own, the
ones that pin a sharp lobe's width (docs/acquisition.md, "Clipped highlights"). The remedy is
optical, before capture: less light per exposure (stop the lens down, lower the gain)."""

from __future__ import annotations

from pipeline.acquisition.session import ImageRecord, Session


def clipped_records(session: Session) -> list[ImageRecord]:
    """The session's images with sample pixels saturated at every exposure of their bracket
    (read from the manifest: cheap enough for the GUI thread)."""
    return [r for r in session.records().values() if r.saturated_pixels > 0]


def clipped_note(session: Session, sample_pixels: int) -> str | None:
    """One sentence on the session's images with sample pixels (of ``sample_pixels``) saturated
    at every exposure of their bracket and what to do about it; None when no image has any."""
    clipped = clipped_records(session)
    if not clipped:
        return None
    worst = max(r.saturated_pixels for r in clipped)
    shortest = min(min(r.exposures_s) for r in clipped)
    timing = session.manifest.get("timing") or {}
    pwm_hz = timing.get("pwm_hz")
    floor = ""
    if pwm_hz and timing.get("exposures") == "whole PWM periods" and shortest * pwm_hz < 1.5:
        floor = ", one PWM period: the shortest a synchronised exposure can be"
    share = 100 * worst / max(1, sample_pixels)
    return (f"highlights clipped: {len(clipped)} of {len(session.records())} images have sample pixels "
            f"saturated even at their shortest exposure (up to {worst:,} pixels, {share:.0f} % of the "
            f"sample; shortest {shortest * 1e3:.3g} ms{floor}). Those measurements are left out of the "
            "fit and the decoder sees them clipped: stop the lens down or lower the camera gain, and "
            "capture again")
