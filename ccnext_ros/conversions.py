"""sensor_msgs / stereo_msgs messages <-> numpy arrays and ccnext_core.stereo.geometry.CameraInfoData.

Readers are duck-typed on the message fields, so rclpy messages and messages deserialised by
other libraries (rosbags) both work; writers build rclpy message classes.

Conventions: images are row-major (H, W) or (H, W, C); stamps are int nanoseconds; points are in
the left optical frame (x right, y down, z forward, metres); NaN marks an invalid value.
"""

from __future__ import annotations

import array

import numpy as np
from builtin_interfaces.msg import Time
from sensor_msgs.msg import CameraInfo, Image, PointCloud2, PointField
from std_msgs.msg import Header
from stereo_msgs.msg import DisparityImage

from ccnext_core.errors import CalibrationError
from ccnext_core.stereo.geometry import CameraInfoData
from ccnext_core.stereo.image_encoding import decode_image, encode_image

_NS_PER_S = 1_000_000_000


def stamp_to_ns(stamp) -> int:
    """builtin_interfaces/Time (sec, nanosec) -> int nanoseconds."""
    return int(stamp.sec) * _NS_PER_S + int(stamp.nanosec)


def ns_to_stamp(ns: int) -> Time:
    """int nanoseconds -> builtin_interfaces/Time."""
    sec, nanosec = divmod(int(ns), _NS_PER_S)
    return Time(sec=sec, nanosec=nanosec)


def copy_header(header) -> Header:
    """A fresh std_msgs/Header with the stamp and frame_id of `header` (any message flavour)."""
    return Header(stamp=Time(sec=int(header.stamp.sec), nanosec=int(header.stamp.nanosec)),
                  frame_id=str(header.frame_id))


def _byte_array(data: bytes | bytearray | memoryview | np.ndarray) -> array.array:
    # rclpy checks every element of a plain sequence in Python; an array.array('B') is taken as is.
    buffer = array.array("B")
    buffer.frombytes(np.ascontiguousarray(data) if isinstance(data, np.ndarray) else data)
    return buffer


def image_to_array(msg) -> np.ndarray:
    """sensor_msgs/Image -> (H, W) or (H, W, C) array of the encoding's dtype (a copy, native order).

    Raises ImageEncodingError naming the problem (unsupported encoding, short data, bad step).
    """
    return decode_image(int(msg.height), int(msg.width), str(msg.encoding), int(msg.step), msg.data,
                        bool(msg.is_bigendian))


def array_to_image(image: np.ndarray, encoding: str, header=None) -> Image:
    """(H, W) or (H, W, C) array -> sensor_msgs/Image with `encoding` (little-endian, no row padding)."""
    step, data = encode_image(image, encoding)
    msg = Image(height=int(image.shape[0]), width=int(image.shape[1]), encoding=encoding,
                is_bigendian=0, step=int(step))
    if header is not None:
        msg.header = copy_header(header)
    msg.data = _byte_array(data)
    return msg


def camera_info_to_data(msg) -> CameraInfoData:
    """sensor_msgs/CameraInfo -> CameraInfoData (K, P, R as float64 matrices).

    Raises CalibrationError when a matrix does not have its 9 / 12 entries.
    """
    try:
        k = np.asarray(msg.k, dtype=np.float64).reshape(3, 3)
        p = np.asarray(msg.p, dtype=np.float64).reshape(3, 4)
        r = np.asarray(msg.r, dtype=np.float64).reshape(3, 3)
    except ValueError as err:
        raise CalibrationError(f"camera_info matrices have the wrong size: {err}") from err
    return CameraInfoData(width=int(msg.width), height=int(msg.height), k=k, p=p, r=r,
                          d=tuple(float(v) for v in msg.d),
                          distortion_model=str(msg.distortion_model),
                          frame_id=str(msg.header.frame_id))


def camera_info_data_to_msg(info: CameraInfoData, header=None) -> CameraInfo:
    """CameraInfoData -> sensor_msgs/CameraInfo; `header` (stamp, frame_id) is copied when given."""
    msg = CameraInfo(width=int(info.width), height=int(info.height),
                     distortion_model=info.distortion_model)
    msg.header = copy_header(header) if header is not None else Header(frame_id=info.frame_id)
    msg.k = np.ascontiguousarray(info.k, dtype=np.float64).reshape(9)
    msg.p = np.ascontiguousarray(info.p, dtype=np.float64).reshape(12)
    msg.r = np.ascontiguousarray(info.r, dtype=np.float64).reshape(9)
    msg.d = [float(v) for v in info.d]
    return msg


def pack_rgb(colours: np.ndarray) -> np.ndarray:
    """(..., 3) uint8 RGB -> (...) float32 holding 0x00RRGGBB bit-for-bit (the PCL/RViz `rgb` field)."""
    c = colours.astype(np.uint32)
    packed = (c[..., 0] << 16) | (c[..., 1] << 8) | c[..., 2]
    return packed.view(np.float32)


def unpack_rgb(packed: np.ndarray) -> np.ndarray:
    """Inverse of pack_rgb: (...) float32 -> (..., 3) uint8 RGB."""
    bits = np.ascontiguousarray(packed, dtype=np.float32).view(np.uint32)
    return np.stack([(bits >> 16) & 0xFF, (bits >> 8) & 0xFF, bits & 0xFF], axis=-1).astype(np.uint8)


def points_to_cloud(points: np.ndarray, colours: np.ndarray | None = None, header=None) -> PointCloud2:
    """Organised cloud (H, W, 3) float32 metres (NaN invalid) [+ (H, W, 3) uint8 RGB] -> PointCloud2.

    Fields x, y, z float32 and, with colours, rgb as packed float32; little-endian, is_dense False
    (invalid points stay in place as NaN so the cloud keeps the image layout).
    """
    height, width = int(points.shape[0]), int(points.shape[1])
    names = ["x", "y", "z"] + (["rgb"] if colours is not None else [])
    record = np.dtype({"names": names, "formats": [np.float32] * len(names),
                       "offsets": [4 * i for i in range(len(names))], "itemsize": 4 * len(names)})
    packed = np.empty((height, width), dtype=record)
    for axis, name in enumerate(("x", "y", "z")):
        packed[name] = points[..., axis]
    if colours is not None:
        packed["rgb"] = pack_rgb(colours)
    msg = PointCloud2(height=height, width=width, is_bigendian=False, is_dense=False,
                      point_step=record.itemsize, row_step=record.itemsize * width)
    if header is not None:
        msg.header = copy_header(header)
    msg.fields = [PointField(name=name, offset=4 * i, datatype=PointField.FLOAT32, count=1)
                  for i, name in enumerate(names)]
    msg.data = _byte_array(packed.tobytes())
    return msg


def cloud_to_arrays(msg) -> dict[str, np.ndarray]:
    """PointCloud2 with float32 fields -> {field name: (height, width) float32} (reader for tests/tools)."""
    formats = {PointField.FLOAT32: "<f4" if not msg.is_bigendian else ">f4"}
    unknown = [f.name for f in msg.fields if f.datatype not in formats]
    if unknown:
        raise ValueError(f"only float32 fields are supported, not {unknown}")
    record = np.dtype({"names": [f.name for f in msg.fields],
                       "formats": [formats[f.datatype] for f in msg.fields],
                       "offsets": [f.offset for f in msg.fields], "itemsize": msg.point_step})
    rows = np.frombuffer(bytes(msg.data), dtype=np.uint8).reshape(msg.height, msg.row_step)
    packed = rows[:, : msg.width * msg.point_step].copy().view(record).reshape(msg.height, msg.width)
    return {f.name: packed[f.name].astype(np.float32) for f in msg.fields}


def make_disparity_image(disparity: np.ndarray, f: float, t: float, min_disparity: float,
                         max_disparity: float, delta_d: float, header=None) -> DisparityImage:
    """(H, W) float32 disparity px (NaN invalid) -> stereo_msgs/DisparityImage.

    f: focal length px and t: baseline m of the disparity image's resolution (depth = f*t/d);
    valid_window is the bounding box of the finite disparities (all zeros when none is finite).
    """
    disparity = np.ascontiguousarray(disparity, dtype=np.float32)
    msg = DisparityImage(f=float(f), t=float(t), min_disparity=float(min_disparity),
                         max_disparity=float(max_disparity), delta_d=float(delta_d))
    msg.image = array_to_image(disparity, "32FC1", header)
    if header is not None:
        msg.header = copy_header(header)
    valid = np.isfinite(disparity)
    rows, cols = np.flatnonzero(valid.any(axis=1)), np.flatnonzero(valid.any(axis=0))
    if rows.size:
        msg.valid_window.x_offset, msg.valid_window.y_offset = int(cols[0]), int(rows[0])
        msg.valid_window.width = int(cols[-1] - cols[0] + 1)
        msg.valid_window.height = int(rows[-1] - rows[0] + 1)
    return msg
