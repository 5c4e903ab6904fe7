"""Square-gate detection in a depth image (thesis section 5.2.2).

The gate is a square frame with an opening. The depth image is thresholded to the range
where the gate is expected, closed (dilate, then erode) so that stereo holes and thin
gaps in the frame do not break it, and its contours are found with their hierarchy. The
gate's opening is a *hole* of the thresholded mask (the background seen through it lies
outside the range window); each hole gets a rotated rectangle (``cv2.minAreaRect``), and
the most square, most rectangular hole of the expected size is the gate. Posts under the
frame and speckle inside the opening do not change the hole's outline, which is why the
opening, not the outer outline, is fitted.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from app.errors import PerceptionError
from app.perception.camera import DepthFrame

__all__ = ["GateDetection", "detect_gate"]

_CLOSE_KERNEL_PX = 5  # closes holes and gaps up to ~4 px wide in the frame
_MIN_OPENING_PX2 = 400.0  # 20 x 20 px; a 1 m opening at 12 m is 27 px wide
_MIN_SQUARENESS = 0.6  # short / long side; an oblique view shortens one side
_MIN_FILL = 0.75  # hole area / rectangle area
_SIZE_TOLERANCE = 0.45  # accepted relative error of the opening's size when it is known


@dataclass(frozen=True)
class GateDetection:
    """A gate found in a depth frame.

    Attributes
    ----------
    center_px : (2,) float
        Centre of the opening in the image, pixels (u right, v down).
    size_px : (2,) float
        Width and height of the opening's rotated rectangle, pixels.
    angle_deg : float
        Rotation of that rectangle in the image (``cv2.minAreaRect`` convention), degrees.
    center_W : (3,) float
        Centre of the opening in F_W, metres (the centre pixel's ray at ``range_m``).
    range_m : float
        Median optical depth of the frame around the opening, metres.
    score : float
        In (0, 1]: squareness x rectangularity (x size agreement when the size is known).
    """

    center_px: NDArray[np.float64]
    size_px: NDArray[np.float64]
    angle_deg: float
    center_W: NDArray[np.float64]
    range_m: float
    score: float


def detect_gate(
    frame: DepthFrame, expected_range_m: float, window_m: float, inner_size_m: float | None = None
) -> GateDetection | None:
    """Find the square gate expected at about ``expected_range_m``.

    Parameters
    ----------
    frame : DepthFrame
        Depth image and capture pose.
    expected_range_m : float
        Optical depth at which the gate frame is expected, metres.
    window_m : float
        Half width of the accepted depth band around it, metres.
    inner_size_m : float, optional
        Side of the gate's opening, metres; when given, openings whose apparent size
        disagrees with it at the measured range are rejected.

    Returns
    -------
    GateDetection or None
        The best candidate, or None when no hole of the mask looks like a gate opening.
    """
    if not (np.isfinite(expected_range_m) and expected_range_m > 0):
        raise PerceptionError(f"expected_range_m must be > 0, got {expected_range_m}")
    if not (np.isfinite(window_m) and window_m > 0):
        raise PerceptionError(f"window_m must be > 0, got {window_m}")
    if inner_size_m is not None and not (np.isfinite(inner_size_m) and inner_size_m > 0):
        raise PerceptionError(f"inner_size_m must be > 0, got {inner_size_m}")
    cam = frame.camera
    d = frame.depth_m
    lo = max(expected_range_m - window_m, cam.min_range_m)
    hi = min(expected_range_m + window_m, cam.max_range_m)
    with np.errstate(invalid="ignore"):
        band = (d >= lo) & (d <= hi)  # NaN compares False: holes are not gate
    mask = band.astype(np.uint8) * 255
    kernel = np.ones((_CLOSE_KERNEL_PX, _CLOSE_KERNEL_PX), np.uint8)
    mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, kernel)  # dilate, then erode
    contours, hierarchy = cv2.findContours(mask, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_SIMPLE)
    if hierarchy is None:
        return None
    best: tuple[float, int, tuple] | None = None
    for k, (_, _, _, parent) in enumerate(hierarchy[0]):
        if parent < 0:
            continue  # an outer boundary; openings are holes
        c = contours[k]
        area = cv2.contourArea(c)
        if area < _MIN_OPENING_PX2:
            continue
        rect = cv2.minAreaRect(c)
        w, h = rect[1]
        if min(w, h) <= 0:
            continue
        squareness = min(w, h) / max(w, h)
        fill = area / (w * h)
        if squareness < _MIN_SQUARENESS or fill < _MIN_FILL:
            continue
        score = squareness * min(fill, 1.0)
        if inner_size_m is not None:
            r = _frame_range(d, band, contours[parent])
            if r is None:
                continue
            expected_px = cam.fx_px * inner_size_m / r
            err = abs(np.sqrt(w * h) / expected_px - 1.0)
            if err > _SIZE_TOLERANCE:
                continue
            score *= 1.0 - err
        if best is None or score > best[0]:
            best = (score, parent, rect)
    if best is None:
        return None
    score, parent, rect = best
    r = _frame_range(d, band, contours[parent])
    if r is None:
        return None
    (u, v), (w, h), angle = rect
    # eq. 3.1 inverted at the frame's depth, then camera -> world
    p_C = np.array([(u - cam.cx_px) / cam.fx_px * r, (v - cam.cy_px) / cam.fy_px * r, r])
    R_WC, p_WC_W = cam.camera_pose_W(frame.R_WB, frame.p_WB_W)
    return GateDetection(
        center_px=np.array([u, v], dtype=float),
        # the hole's contour runs along the frame's inner pixels, half a pixel outside
        # the opening on each side
        size_px=np.array([max(w - 1.0, 0.0), max(h - 1.0, 0.0)]),
        angle_deg=float(angle),
        center_W=R_WC @ p_C + p_WC_W,
        range_m=r,
        score=float(score),
    )


def _frame_range(depth_m: NDArray[np.float32], band: NDArray[np.bool_], outer: NDArray[np.int32]) -> float | None:
    """Median depth of the in-band pixels inside the frame's outer contour's box, metres."""
    x, y, w, h = cv2.boundingRect(outer)
    vals = depth_m[y : y + h, x : x + w][band[y : y + h, x : x + w]]
    return float(np.median(vals)) if vals.size else None
