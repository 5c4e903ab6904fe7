"""The depth wire codec: round trips and rejection of every kind of malformed message."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from app.config import CameraConfig
from app.errors import DepthFrameError
from app.frames import rotation_zxy
from app.perception.camera import CameraModel, DepthFrame
from app.perception.wire import NO_RETURN_M, WIRE_FORMAT, decode_depth, encode_depth


def _camera(w: int = 64, h: int = 36) -> CameraModel:
    return CameraModel.from_config(
        CameraConfig(width_px=w, height_px=h, mount_pitch_deg=10.0, mount_p_B_m=(0.08, 0.01, 0.02))
    )


def _frame(seed: int = 0, w: int = 64, h: int = 36) -> DepthFrame:
    rng = np.random.default_rng(seed)
    d = rng.uniform(0.2, 11.0, size=(h, w)).astype(np.float32)
    d[rng.random((h, w)) < 0.1] = np.nan
    d[0, 0] = 0.0
    return DepthFrame(
        depth_m=d,
        stamp_s=12.345678,
        R_WB=rotation_zxy(0.1, -0.2, 2.5),
        p_WB_W=np.array([1.0, -2.0, 1.5]),
        camera=_camera(w, h),
        seq=42,
    )


def _header(parts: list[bytes]) -> dict:
    return json.loads(parts[0].decode("utf-8"))


def _with_header(parts: list[bytes], **changes) -> list[bytes]:
    h = _header(parts)
    h.update(changes)
    return [json.dumps(h).encode(), parts[1]]


def _with_nested(parts: list[bytes], key: str, sub: str, value) -> list[bytes]:
    h = _header(parts)
    h[key] = dict(h[key])
    h[key][sub] = value
    return [json.dumps(h).encode(), parts[1]]


# --------------------------------------------------------------------------- round trips


def test_32fc1_round_trip_keeps_depth_pose_camera_and_stamp_exactly():
    f = _frame()
    g = decode_depth(encode_depth(f, "32FC1"))
    valid = f.depth_m > 0
    np.testing.assert_array_equal(g.depth_m[valid], f.depth_m[valid])
    assert np.isnan(g.depth_m[~valid]).all()  # NaN and 0 both decode as NaN
    assert g.depth_m.dtype == np.float32 and g.depth_m.shape == f.depth_m.shape
    np.testing.assert_allclose(g.R_WB, f.R_WB, atol=1e-12)
    np.testing.assert_array_equal(g.p_WB_W, f.p_WB_W)
    assert g.stamp_s == f.stamp_s and g.seq == f.seq
    for name in ("width_px", "height_px", "fx_px", "fy_px", "cx_px", "cy_px", "min_range_m", "max_range_m"):
        assert getattr(g.camera, name) == getattr(f.camera, name)
    np.testing.assert_allclose(g.camera.R_CB, f.camera.R_CB, atol=1e-15)
    np.testing.assert_array_equal(g.camera.p_BC_B, f.camera.p_BC_B)


def test_16uc1_round_trip_is_within_half_a_millimetre_and_zero_is_invalid():
    f = _frame(seed=3)
    parts = encode_depth(f, "16UC1")
    assert _header(parts)["step"] == 64 * 2 and len(parts[1]) == 36 * 64 * 2
    raw = np.frombuffer(parts[1], dtype="<u2").reshape(36, 64)
    valid = f.depth_m > 0
    assert (raw[~valid] == 0).all()
    g = decode_depth(parts)
    assert np.nanmax(np.abs(g.depth_m[valid] - f.depth_m[valid])) <= 0.0005 + 1e-5
    assert np.isnan(g.depth_m[~valid]).all()


def test_header_has_every_documented_field():
    h = _header(encode_depth(_frame()))
    assert h["format"] == WIRE_FORMAT
    assert set(h) == {
        "format", "seq", "stamp_s", "encoding", "width", "height", "is_bigendian", "step",
        "intrinsics", "range_m", "extrinsics", "pose",
    }
    assert set(h["intrinsics"]) == {"fx", "fy", "cx", "cy"}
    assert set(h["range_m"]) == {"min", "max"}
    assert len(h["pose"]["q_WB_wxyz"]) == 4 and h["pose"]["q_WB_wxyz"][0] >= 0
    assert np.array(h["extrinsics"]["R_CB"]).shape == (3, 3)
    assert h["is_bigendian"] is False and h["step"] == 64 * 4


def test_decoded_quaternion_matches_a_hand_derived_yaw():
    # a pure yaw of 90 deg: q = (cos 45, 0, 0, sin 45); body x maps to world y
    parts = _with_nested(encode_depth(_frame()), "pose", "q_WB_wxyz", [0.7071067811865476, 0, 0, 0.7071067811865476])
    g = decode_depth(parts)
    np.testing.assert_allclose(g.R_WB @ [1.0, 0, 0], [0, 1.0, 0], atol=1e-12)


def test_big_endian_and_padded_rows_decode_like_the_plain_message():
    f = _frame(seed=5)
    plain = decode_depth(encode_depth(f))
    padded = np.hstack([f.depth_m, np.full((36, 3), -7.0, dtype=np.float32)])
    buf = padded.astype(">f4").tobytes()  # padding is never read, even if negative
    parts = _with_header(encode_depth(f), is_bigendian=True, step=(64 + 3) * 4)
    g = decode_depth([parts[0], buf])
    np.testing.assert_array_equal(np.isnan(g.depth_m), np.isnan(plain.depth_m))
    np.testing.assert_array_equal(g.depth_m[~np.isnan(g.depth_m)], plain.depth_m[~np.isnan(plain.depth_m)])


def test_decode_accepts_bytearray_and_memoryview_parts():
    parts = encode_depth(_frame())
    g = decode_depth((bytearray(parts[0]), memoryview(parts[1])))
    assert g.seq == 42


def test_decoded_depth_is_a_writable_copy_not_a_view_of_the_message():
    parts = encode_depth(_frame())
    g = decode_depth(parts)
    g.depth_m[1, 1] = 99.0  # must not raise (read-only buffer) nor alias the bytes
    assert decode_depth(parts).depth_m[1, 1] != 99.0


@settings(max_examples=30, deadline=None)
@given(
    w=st.integers(1, 40),
    h=st.integers(1, 30),
    seed=st.integers(0, 2**31),
    enc=st.sampled_from(["32FC1", "16UC1"]),
    angles=st.tuples(*[st.floats(-1.4, 1.4)] * 2, st.floats(-3.1, 3.1)),
)
def test_round_trip_property_any_size_encoding_and_attitude(w, h, seed, enc, angles):
    cam = CameraModel(w, h, 50.0, 51.0, (w - 1) / 2, (h - 1) / 2)
    rng = np.random.default_rng(seed)
    d = rng.uniform(0.0, 20.0, size=(h, w)).astype(np.float32)
    d[rng.random((h, w)) < 0.1] = rng.uniform(60.0, 1e5)  # far returns, some past 16UC1's limit
    d[rng.random((h, w)) < 0.05] = NO_RETURN_M
    d[rng.random((h, w)) < 0.2] = np.nan
    f = DepthFrame(d, 1.0, rotation_zxy(*angles), rng.normal(size=3), cam, seq=seed)
    g = decode_depth(encode_depth(f, enc))
    # 16UC1 clamps at NO_RETURN_M (65535 mm) and rounds to the millimetre
    expected = d if enc == "32FC1" else np.minimum(d, np.float32(NO_RETURN_M))
    tol = 0.0 if enc == "32FC1" else 0.0005 + 1e-5
    both = ~np.isnan(g.depth_m)
    assert np.all(np.abs(g.depth_m[both] - expected[both]) <= tol)
    # a pixel decodes invalid only if it was invalid or rounds to 0 mm
    lost = np.isnan(g.depth_m) & ~np.isnan(d)
    assert np.all(d[lost] < (0.0005 if enc == "16UC1" else 1e-30))
    np.testing.assert_allclose(g.R_WB, f.R_WB, atol=1e-9)


# --------------------------------------------------------------------------- encoder refusals


@pytest.mark.parametrize("bad", [np.inf, -np.inf, -0.5])
def test_encode_refuses_inf_and_negative_depth(bad):
    f = _frame()
    f.depth_m[3, 3] = bad
    with pytest.raises(DepthFrameError):
        encode_depth(f)


def test_encode_refuses_unknown_encoding():
    with pytest.raises(DepthFrameError, match="encoding"):
        encode_depth(_frame(), "8UC1")  # type: ignore[arg-type]


def test_no_return_is_65_535_m_beyond_any_range_and_the_largest_16uc1_depth():
    assert NO_RETURN_M == 65.535 and np.rint(np.float32(NO_RETURN_M) * 1000.0) == np.iinfo(np.uint16).max
    assert NO_RETURN_M > _frame().camera.max_range_m


@pytest.mark.parametrize("far_m", [NO_RETURN_M, 65.5356, 70.0, 1e6, float(np.finfo(np.float32).max)])
def test_16uc1_clamps_depth_beyond_65_535_m_to_65535_and_decodes_as_no_return(far_m):
    f = _frame()
    f.depth_m[2, 2] = far_m
    parts = encode_depth(f, "16UC1")
    raw = np.frombuffer(parts[1], dtype="<u2").reshape(36, 64)
    assert raw[2, 2] == 65535
    g = decode_depth(parts)
    assert g.depth_m[2, 2] == np.float32(NO_RETURN_M) and g.depth_m[2, 2] > g.camera.max_range_m
    # its neighbours are untouched
    valid = f.depth_m > 0
    valid[2, 2] = False
    assert np.nanmax(np.abs(g.depth_m[valid] - f.depth_m[valid])) <= 0.0005 + 1e-5


def test_16uc1_keeps_finite_depth_beyond_range_below_65_535_m_to_the_millimetre():
    f = _frame()
    f.depth_m[2, 2] = 30.0  # beyond range_m.max = 12: "free up to the range", kept as sent
    f.depth_m[3, 3] = 65.534
    g = decode_depth(encode_depth(f, "16UC1"))
    assert g.depth_m[2, 2] == pytest.approx(30.0, abs=1e-5)
    assert g.depth_m[3, 3] == pytest.approx(65.534, abs=1e-5)


@pytest.mark.parametrize("far_m", [NO_RETURN_M, 70.0, 1e6])
def test_32fc1_carries_no_return_and_any_finite_far_depth_exactly(far_m):
    f = _frame()
    f.depth_m[2, 2] = far_m
    g = decode_depth(encode_depth(f, "32FC1"))
    assert g.depth_m[2, 2] == np.float32(far_m) and not np.isnan(g.depth_m[2, 2])


# --------------------------------------------------------------------------- decoder refusals


def _good() -> list[bytes]:
    return encode_depth(_frame())


@pytest.mark.parametrize(
    "parts",
    [
        [],
        [b"{}"],
        [b"{}", b"", b""],
        b"not a sequence of parts",
        "a string",
        None,
        42,
    ],
)
def test_decode_rejects_wrong_part_count_or_type(parts):
    with pytest.raises(DepthFrameError):
        decode_depth(parts)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    "head",
    [
        b"\xff\xfe\x00garbage",
        b"{not json",
        b"[1, 2, 3]",
        b'"a string"',
        b"null",
        b"[" * 100000 + b"]" * 100000,
        b" " * 70000 + b"{}",
    ],
)
def test_decode_rejects_bad_utf8_json_or_non_object_header(head):
    with pytest.raises(DepthFrameError, match="header"):
        decode_depth([head, _good()[1]])


def test_decode_rejects_non_bytes_parts():
    parts = _good()
    with pytest.raises(DepthFrameError):
        decode_depth([parts[0], 12345])  # type: ignore[list-item]
    with pytest.raises(DepthFrameError):
        decode_depth([{"format": WIRE_FORMAT}, parts[1]])  # type: ignore[list-item]


@pytest.mark.parametrize(
    "field",
    ["format", "seq", "stamp_s", "encoding", "width", "height", "is_bigendian", "step",
     "intrinsics", "range_m", "extrinsics", "pose"],
)
def test_decode_rejects_each_missing_top_level_field(field):
    h = _header(_good())
    del h[field]
    with pytest.raises(DepthFrameError, match=field):
        decode_depth([json.dumps(h).encode(), _good()[1]])


@pytest.mark.parametrize(
    "key,sub",
    [("intrinsics", "fx"), ("intrinsics", "cy"), ("range_m", "max"), ("extrinsics", "R_CB"),
     ("extrinsics", "p_BC_B"), ("pose", "p_WB_W"), ("pose", "q_WB_wxyz")],
)
def test_decode_rejects_each_missing_nested_field(key, sub):
    h = _header(_good())
    del h[key][sub]
    with pytest.raises(DepthFrameError, match=sub):
        decode_depth([json.dumps(h).encode(), _good()[1]])


@pytest.mark.parametrize(
    "changes",
    [
        {"format": "depthpilot.depth.v0"},
        {"seq": "42"},
        {"seq": 4.2},
        {"seq": True},
        {"seq": -1},
        {"stamp_s": "now"},
        {"stamp_s": None},
        {"encoding": "8UC1"},
        {"encoding": "mono16"},
        {"encoding": 32},
        {"width": 64.0},
        {"height": "36"},
        {"is_bigendian": 0},
        {"step": 255},
        {"step": 258},
        {"intrinsics": [320, 320, 32, 18]},
        {"pose": "identity"},
    ],
)
def test_decode_rejects_wrongly_typed_or_unknown_top_level_values(changes):
    with pytest.raises(DepthFrameError):
        decode_depth(_with_header(_good(), **changes))


@pytest.mark.parametrize(
    "key,sub,value",
    [
        ("intrinsics", "fx", 0.0),
        ("intrinsics", "fy", -1.0),
        ("intrinsics", "cx", "centre"),
        ("range_m", "min", 0.0),
        ("range_m", "max", 0.05),
        ("extrinsics", "p_BC_B", [0.0, 0.0]),
        ("extrinsics", "p_BC_B", [0.0, True, 0.0]),
        ("extrinsics", "R_CB", [[2, 0, 0], [0, 1, 0], [0, 0, 1]]),
        ("extrinsics", "R_CB", [[-1, 0, 0], [0, 1, 0], [0, 0, 1]]),  # a reflection
        ("extrinsics", "R_CB", [[1, 0, 0], [0, 1, 0]]),
        ("pose", "p_WB_W", [0.0, 0.0, "x"]),
        ("pose", "q_WB_wxyz", [1.0, 0.0, 0.0]),
        ("pose", "q_WB_wxyz", [2.0, 0.0, 0.0, 0.0]),
        ("pose", "q_WB_wxyz", [0.0, 0.0, 0.0, 0.0]),
    ],
)
def test_decode_rejects_bad_intrinsics_range_extrinsics_or_pose(key, sub, value):
    with pytest.raises(DepthFrameError):
        decode_depth(_with_nested(_good(), key, sub, value))


@pytest.mark.parametrize("bad", ["NaN", "Infinity", "-Infinity"])
def test_decode_rejects_non_finite_pose_and_stamp(bad):
    parts = _good()
    text = parts[0].decode()
    h = _header(parts)
    # JSON with NaN/Infinity literals, as Python's json.dumps writes them by default
    x = h["pose"]["p_WB_W"][0]
    pose_bad = text.replace(json.dumps(h["pose"]["p_WB_W"]).replace(" ", ""), f"[{bad},-2.0,1.5]")
    assert pose_bad != text and str(x) in text
    with pytest.raises(DepthFrameError, match="finite"):
        decode_depth([pose_bad.encode(), parts[1]])
    stamp_bad = text.replace('"stamp_s":12.345678', f'"stamp_s":{bad}')
    with pytest.raises(DepthFrameError, match="finite"):
        decode_depth([stamp_bad.encode(), parts[1]])


@pytest.mark.parametrize(
    "w,h", [(0, 36), (64, 0), (-64, 36), (64, -36), (5000, 5000), (2**40, 2**40)]
)
def test_decode_rejects_absurd_dimensions(w, h):
    with pytest.raises(DepthFrameError, match="dimensions"):
        decode_depth(_with_header(_good(), width=w, height=h, step=abs(w) * 4))


def test_decode_max_pixels_is_honoured():
    with pytest.raises(DepthFrameError, match="dimensions"):
        decode_depth(_good(), max_pixels=64 * 36 - 1)
    assert decode_depth(_good(), max_pixels=64 * 36).camera.width_px == 64


@pytest.mark.parametrize("delta", [-1, 1, -4, 4, -64 * 36 * 4])
def test_decode_rejects_truncated_or_oversized_pixel_buffer(delta):
    head, px = _good()
    buf = px[:delta] if delta < 0 else px + b"\x00" * delta
    with pytest.raises(DepthFrameError, match="pixel buffer"):
        decode_depth([head, buf])


def test_decode_rejects_a_16uc1_buffer_under_a_32fc1_header():
    head32 = _good()[0]
    px16 = encode_depth(_frame(), "16UC1")[1]
    with pytest.raises(DepthFrameError, match="pixel buffer"):
        decode_depth([head32, px16])


@pytest.mark.parametrize("bad", [np.inf, -np.inf, -0.001, -100.0])
def test_decode_rejects_inf_or_negative_depth_values(bad):
    head, px = _good()
    d = np.frombuffer(px, dtype="<f4").copy()
    d[100] = bad
    with pytest.raises(DepthFrameError, match="infinite|negative"):
        decode_depth([head, d.tobytes()])


def test_decode_accepts_nan_as_the_invalid_marker():
    head, px = _good()
    d = np.frombuffer(px, dtype="<f4").copy()
    d[:] = np.nan
    g = decode_depth([head, d.tobytes()])
    assert np.isnan(g.depth_m).all()


@pytest.mark.parametrize("seed", range(40))
def test_decode_of_random_garbage_raises_only_depth_frame_error(seed):
    rng = np.random.default_rng(seed)
    head, px = _good()
    mode = seed % 4
    if mode == 0:
        parts = [rng.bytes(rng.integers(0, 400)), rng.bytes(rng.integers(0, 4000))]
    elif mode == 1:  # flip bytes inside the header
        b = bytearray(head)
        for k in rng.integers(0, len(b), size=5):
            b[k] = int(rng.integers(0, 256))
        parts = [bytes(b), px]
    elif mode == 2:  # truncate the header
        parts = [head[: rng.integers(0, len(head))], px]
    else:  # random pixel bytes: inf/negative/NaN patterns
        parts = [head, rng.bytes(len(px))]
    try:
        f = decode_depth(parts)
    except DepthFrameError:
        return
    # the rare survivor must still be a valid frame
    assert f.depth_m.shape == (f.camera.height_px, f.camera.width_px)
    d = f.depth_m[~np.isnan(f.depth_m)]
    assert np.isfinite(d).all() and (d > 0).all()
