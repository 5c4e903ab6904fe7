"""The depth wire format ``depthpilot.depth.v1``: bytes <-> :class:`DepthFrame`.

One depth image travels as one two-part message (a ZMQ multipart message on the
wire, but this module is pure and only sees ``bytes``):

1. a UTF-8 JSON header (an object) ::

       {"format": "depthpilot.depth.v1", "seq": 17, "stamp_s": 12.345,
        "encoding": "32FC1", "width": 640, "height": 360,
        "is_bigendian": false, "step": 2560,
        "intrinsics": {"fx": 320.0, "fy": 320.0, "cx": 319.5, "cy": 179.5},
        "range_m": {"min": 0.1, "max": 12.0},
        "extrinsics": {"p_BC_B": [0.08, 0.0, 0.02],
                       "R_CB": [[0, -1, 0], [0, 0, -1], [1, 0, 0]]},
        "pose": {"p_WB_W": [1.0, 0.0, 1.5], "q_WB_wxyz": [1, 0, 0, 0]}}

2. the raw pixels, row-major, ``height * step`` bytes.

Encodings follow ROS ``sensor_msgs/Image``: ``32FC1`` is float32 metres (NaN or 0
invalid), ``16UC1`` is uint16 millimetres (0 invalid). Depth is along the optical
axis (camera z). Frames: the pose is the body F_B (FLU) in the world F_W (x toward the
goal, y left, z up); ``R_CB`` maps body to optical coordinates (z forward, x right,
y down); ``p_BC_B`` is the camera origin in the body frame, metres. See
``docs/depth_wire_format.md`` for the full specification and a bridge example.

Decoding rejects every malformed message with :class:`app.errors.DepthFrameError`
(never another exception) so that a subscriber can count and drop it; a frame with
any negative or infinite depth is malformed (NaN is the legal invalid marker).
Decoded frames always mark invalid pixels NaN, whatever the encoding.
"""

from __future__ import annotations

import json
import math
from typing import Any, Literal, Sequence

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from app.errors import DepthFrameError
from app.perception.camera import CameraModel, DepthFrame

__all__ = ["WIRE_FORMAT", "ENCODINGS", "MAX_HEADER_BYTES", "encode_depth", "decode_depth"]

WIRE_FORMAT = "depthpilot.depth.v1"

# bytes per pixel of each supported encoding
ENCODINGS: dict[str, int] = {"32FC1": 4, "16UC1": 2}

# a header is a few hundred bytes; anything much larger is garbage
MAX_HEADER_BYTES = 65536

# tolerance on |q| - 1 and on R R^T - I of the pose and extrinsics
_UNIT_TOL = 1e-3

# largest depth representable in 16UC1 millimetres, metres
_U16_MAX_M = 65.535
# What a sender writes for a pixel with no return within the camera's range (open sky,
# a far wall): any finite depth above range_m.max means "free up to the range"; this
# value is also the largest 16UC1 can carry. inf is not allowed on the wire.
NO_RETURN_M = _U16_MAX_M

Encoding = Literal["32FC1", "16UC1"]


# --------------------------------------------------------------------------- encode


def _quat_wxyz(R_WB: NDArray[np.float64]) -> list[float]:
    """Unit quaternion (w, x, y, z) of a rotation matrix, with w >= 0."""
    q = Rotation.from_matrix(R_WB).as_quat(canonical=True, scalar_first=True)
    return [float(c) for c in q]


def encode_depth(frame: DepthFrame, encoding: Encoding = "32FC1") -> list[bytes]:
    """Serialise a depth frame as ``[header_json_utf8, pixels]``.

    Parameters
    ----------
    frame : DepthFrame
        ``frame.depth_m`` is (H, W) float32 metres, invalid pixels NaN or 0.
    encoding : {"32FC1", "16UC1"}
        ``32FC1``: little-endian float32 metres, invalid pixels written as NaN.
        ``16UC1``: little-endian uint16 millimetres (rounded), invalid pixels
        written as 0, depths beyond 65.535 m clamped to 65535 (still beyond any
        camera's range: "nothing seen within range", see NO_RETURN_M).

    Returns
    -------
    list of bytes
        Two parts: the UTF-8 JSON header and the pixel buffer (``height * step`` bytes).

    Raises
    ------
    DepthFrameError
        Unknown encoding, or the frame holds negative or infinite depths (which the
        decoder would reject).
    """
    if encoding not in ENCODINGS:
        raise DepthFrameError(f"unknown depth encoding {encoding!r} (use 32FC1 or 16UC1)")
    cam = frame.camera
    d = frame.depth_m
    if np.isinf(d).any():
        raise DepthFrameError("depth image holds infinite values; mark invalid pixels NaN")
    if (d < 0).any():
        raise DepthFrameError("depth image holds negative values; mark invalid pixels NaN")
    invalid = ~(d > 0)  # NaN or 0
    if encoding == "32FC1":
        px = d.astype("<f4", copy=True)
        px[invalid] = np.nan
    else:
        mm = np.rint(np.where(invalid, 0.0, np.minimum(d, _U16_MAX_M)) * 1000.0)
        px = mm.astype("<u2")
    header: dict[str, Any] = {
        "format": WIRE_FORMAT,
        "seq": int(frame.seq),
        "stamp_s": float(frame.stamp_s),
        "encoding": encoding,
        "width": int(cam.width_px),
        "height": int(cam.height_px),
        "is_bigendian": False,
        "step": int(cam.width_px) * ENCODINGS[encoding],
        "intrinsics": {
            "fx": float(cam.fx_px),
            "fy": float(cam.fy_px),
            "cx": float(cam.cx_px),
            "cy": float(cam.cy_px),
        },
        "range_m": {"min": float(cam.min_range_m), "max": float(cam.max_range_m)},
        "extrinsics": {
            "p_BC_B": [float(c) for c in np.asarray(cam.p_BC_B, dtype=float)],
            "R_CB": [[float(c) for c in row] for row in np.asarray(cam.R_CB, dtype=float)],
        },
        "pose": {
            "p_WB_W": [float(c) for c in frame.p_WB_W],
            "q_WB_wxyz": _quat_wxyz(frame.R_WB),
        },
    }
    head = json.dumps(header, separators=(",", ":"), allow_nan=False).encode("utf-8")
    return [head, px.tobytes()]


# --------------------------------------------------------------------------- decode


def _get(obj: dict[str, Any], key: str, where: str) -> Any:
    if key not in obj:
        raise DepthFrameError(f"header: missing field {where}{key}")
    return obj[key]


def _int(obj: dict[str, Any], key: str, where: str = "") -> int:
    v = _get(obj, key, where)
    if isinstance(v, bool) or not isinstance(v, int):
        raise DepthFrameError(f"header: {where}{key} must be an integer, not {type(v).__name__}")
    return v


def _float(obj: dict[str, Any], key: str, where: str = "") -> float:
    v = _get(obj, key, where)
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise DepthFrameError(f"header: {where}{key} must be a number, not {type(v).__name__}")
    x = float(v)
    if not math.isfinite(x):
        raise DepthFrameError(f"header: {where}{key} must be finite")
    return x


def _obj(obj: dict[str, Any], key: str) -> dict[str, Any]:
    v = _get(obj, key, "")
    if not isinstance(v, dict):
        raise DepthFrameError(f"header: {key} must be an object")
    return v


def _vector(obj: dict[str, Any], key: str, where: str, n: int) -> NDArray[np.float64]:
    v = _get(obj, key, where)
    if not isinstance(v, list) or len(v) != n:
        raise DepthFrameError(f"header: {where}{key} must be a list of {n} numbers")
    for c in v:
        if isinstance(c, bool) or not isinstance(c, (int, float)):
            raise DepthFrameError(f"header: {where}{key} must be a list of {n} numbers")
    out = np.asarray(v, dtype=float)
    if not np.isfinite(out).all():
        raise DepthFrameError(f"header: {where}{key} must be finite")
    return out


def _matrix3(obj: dict[str, Any], key: str, where: str) -> NDArray[np.float64]:
    v = _get(obj, key, where)
    if not isinstance(v, list) or len(v) != 3:
        raise DepthFrameError(f"header: {where}{key} must be a 3x3 nested list")
    rows = [_vector({key: row}, key, where, 3) for row in v]
    return np.stack(rows)


def _parse_header(raw: Any) -> dict[str, Any]:
    try:
        view = memoryview(raw)
    except TypeError:
        raise DepthFrameError(f"header part is {type(raw).__name__}, not bytes") from None
    if view.nbytes > MAX_HEADER_BYTES:
        raise DepthFrameError(f"header is {view.nbytes} bytes (limit {MAX_HEADER_BYTES})")
    try:
        text = view.tobytes().decode("utf-8")
    except UnicodeDecodeError as err:
        raise DepthFrameError(f"header is not UTF-8 (byte {err.start})") from None
    try:
        header = json.loads(text)
    except (json.JSONDecodeError, RecursionError) as err:
        raise DepthFrameError(f"header is not JSON: {err}") from None
    if not isinstance(header, dict):
        raise DepthFrameError("header must be a JSON object")
    return header


def decode_depth(parts: Sequence[bytes], max_pixels: int = 4096 * 4096) -> DepthFrame:
    """Parse ``[header_json_utf8, pixels]`` into a :class:`DepthFrame`.

    Parameters
    ----------
    parts : sequence of bytes-like
        The two parts of one message (``bytes``, ``bytearray`` or ``memoryview``).
    max_pixels : int
        Largest accepted ``width * height``; larger frames are rejected as absurd.

    Returns
    -------
    DepthFrame
        ``depth_m`` (H, W) float32 metres with invalid pixels NaN (0 in either
        encoding becomes NaN); ``R_WB`` from the header quaternion; ``camera`` from
        the intrinsics, range and extrinsics of the header.

    Raises
    ------
    DepthFrameError
        For any malformed message: wrong number of parts, header not UTF-8 JSON,
        wrong format tag, missing or wrongly typed fields, unknown encoding, absurd
        dimensions, a pixel buffer of the wrong length, non-finite or non-unit pose,
        bad intrinsics or extrinsics, negative or infinite depths.
    """
    if isinstance(parts, (bytes, bytearray, memoryview, str)):
        raise DepthFrameError("a depth message is a sequence of 2 parts, not a single buffer")
    try:
        n_parts = len(parts)
    except TypeError:
        raise DepthFrameError("a depth message is a sequence of 2 parts") from None
    if n_parts != 2:
        raise DepthFrameError(f"a depth message has 2 parts (header, pixels), got {n_parts}")
    header = _parse_header(parts[0])

    fmt = _get(header, "format", "")
    if fmt != WIRE_FORMAT:
        raise DepthFrameError(f"header: format is {fmt!r}, expected {WIRE_FORMAT!r}")
    seq = _int(header, "seq")
    if seq < 0:
        raise DepthFrameError("header: seq must be >= 0")
    stamp_s = _float(header, "stamp_s")
    encoding = _get(header, "encoding", "")
    if not isinstance(encoding, str) or encoding not in ENCODINGS:
        raise DepthFrameError(f"header: unknown encoding {encoding!r} (32FC1 or 16UC1)")
    width = _int(header, "width")
    height = _int(header, "height")
    if width <= 0 or height <= 0:
        raise DepthFrameError(f"header: absurd dimensions {width}x{height}")
    if width * height > max_pixels:
        raise DepthFrameError(
            f"header: absurd dimensions {width}x{height} (more than {max_pixels} pixels)"
        )
    big = _get(header, "is_bigendian", "")
    if not isinstance(big, bool):
        raise DepthFrameError("header: is_bigendian must be true or false")
    bpp = ENCODINGS[encoding]
    step = _int(header, "step")
    if step < width * bpp or step % bpp:
        raise DepthFrameError(
            f"header: step {step} is not a whole number of pixels >= width * {bpp} = {width * bpp}"
        )

    intr = _obj(header, "intrinsics")
    fx, fy = _float(intr, "fx", "intrinsics."), _float(intr, "fy", "intrinsics.")
    cx, cy = _float(intr, "cx", "intrinsics."), _float(intr, "cy", "intrinsics.")
    if fx <= 0 or fy <= 0:
        raise DepthFrameError("header: intrinsics.fx and fy must be > 0")
    rng = _obj(header, "range_m")
    r_min, r_max = _float(rng, "min", "range_m."), _float(rng, "max", "range_m.")
    if not 0 < r_min < r_max:
        raise DepthFrameError("header: range_m must satisfy 0 < min < max")
    ext = _obj(header, "extrinsics")
    p_BC_B = _vector(ext, "p_BC_B", "extrinsics.", 3)
    R_CB = _matrix3(ext, "R_CB", "extrinsics.")
    if not np.allclose(R_CB @ R_CB.T, np.eye(3), atol=_UNIT_TOL) or np.linalg.det(R_CB) < 0:
        raise DepthFrameError("header: extrinsics.R_CB is not a rotation matrix")
    pose = _obj(header, "pose")
    p_WB_W = _vector(pose, "p_WB_W", "pose.", 3)
    q = _vector(pose, "q_WB_wxyz", "pose.", 4)
    q_norm = float(np.linalg.norm(q))
    if abs(q_norm - 1.0) > _UNIT_TOL:
        raise DepthFrameError(f"header: pose.q_WB_wxyz is not a unit quaternion (|q| = {q_norm:.6g})")
    R_WB = Rotation.from_quat(q / q_norm, scalar_first=True).as_matrix()

    try:
        buf = memoryview(parts[1])
    except TypeError:
        raise DepthFrameError(f"pixel part is {type(parts[1]).__name__}, not bytes") from None
    expected = height * step
    if buf.nbytes != expected:
        raise DepthFrameError(
            f"pixel buffer is {buf.nbytes} bytes, header says {height} rows x {step} = {expected}"
        )
    dtype = np.dtype((">" if big else "<") + ("f4" if encoding == "32FC1" else "u2"))
    rows = np.frombuffer(buf.cast("B"), dtype=dtype).reshape(height, step // bpp)
    raw = rows[:, :width]
    if encoding == "32FC1":
        depth = raw.astype(np.float32)  # native byte order, own copy
        if np.isinf(depth).any():
            raise DepthFrameError("depth image holds infinite values")
        if (depth < 0).any():
            raise DepthFrameError("depth image holds negative values")
        depth[depth == 0] = np.nan
    else:
        depth = raw.astype(np.float32) * np.float32(0.001)
        depth[raw == 0] = np.nan

    camera = CameraModel(
        width_px=width,
        height_px=height,
        fx_px=fx,
        fy_px=fy,
        cx_px=cx,
        cy_px=cy,
        min_range_m=r_min,
        max_range_m=r_max,
        R_CB=R_CB,
        p_BC_B=p_BC_B,
    )
    return DepthFrame(depth_m=depth, stamp_s=stamp_s, R_WB=R_WB, p_WB_W=p_WB_W, camera=camera, seq=seq)
