"""Reading and writing rosbag2 (MCAP) bags with rosbags: no rosbag2_py, no running graph.

Writing: `BagWriter` makes a rosbag2 folder (metadata.yaml version 9 + one `<name>.mcap`,
profile ros2, ros2msg schemas, CDR) and *always* finishes it on `close()`, also after an
exception (rosbags' own context manager aborts instead, leaving a bag without its index).
It writes nothing that depends on the wall clock: metadata.yaml's times come from the
message timestamps, so equal input gives bit-identical files (for one rosbags/zstd version).

Messages: `to_rosbags(msg, typename)` turns any message-like object (an rclpy message, a
rosbags object, anything with the field names) into the rosbags dataclass of `typename`,
walking the Jazzy typestore's field definitions; `serialize` gives its CDR bytes. The
bytes come from rosbags' serialiser, whose alignment padding is always zero.

Reading: `open_reader(path)` opens a rosbag2 folder or a bare .mcap with rosbags' AnyReader
(`BagError` with a plain message when it cannot); `topic_counts` summarises one.

Ground truth in bags (the scheme `osp fixtures`, `osp nuscenes-to-bag` and `osp replay --eval`
share), both clouds in the ego frame (base_link), stamped with the keyframe's anchor-camera
(CAM_FRONT) image stamp, voxel centres of the Occ3D grid [-40,-40,-1, 40,40,5.4] at 0.4 m:

    /ground_truth/occupancy    PointCloud2 x y z (float32) label (uint8, 0-16): every
                               occupied voxel inside the camera mask (what RViz should show)
    /ground_truth/mask_camera  PointCloud2 x y z (float32): every voxel inside the camera mask,
                               occupied or free (Occ3D `mask_camera`)

Together they give back the Occ3D arrays inside the mask exactly (`gt_grid`): a masked voxel
absent from the occupancy cloud is free (17). Voxels outside the mask are unknown, as in
Occ3D. The mask cloud is large (~300k points) but regular: bags holding it should use zstd
chunk compression (`BagWriter(compress=True)`), which shrinks it about 20x.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from osp_model.classes import FREE
from osp_model.grid import GRID_SHAPE, SCENE_RANGE, VOXEL_SIZE

__all__ = [
    "BagError",
    "BagWriter",
    "GT_MASK_TOPIC",
    "GT_TOPIC",
    "OCC3D_RANGE",
    "OCC3D_VOXEL",
    "gt_clouds",
    "gt_grid",
    "latched_qos",
    "open_reader",
    "reliable_qos",
    "serialize",
    "static_transforms",
    "to_rosbags",
    "topic_counts",
    "typestore",
    "voxel_labels",
    "voxel_mask",
]

GT_TOPIC = "/ground_truth/occupancy"
GT_MASK_TOPIC = "/ground_truth/mask_camera"
# The Occ3D grid the ground-truth topics use (osp_model.grid) under the names bag_io exports.
OCC3D_RANGE, OCC3D_VOXEL, OCC3D_SHAPE = SCENE_RANGE, VOXEL_SIZE, GRID_SHAPE

# rosbag2 (Jazzy) writes "infinite" QoS durations as this pair.
_INFINITE = (9223372036, 854775807)

_DTYPES = {
    "bool": np.bool_,
    "byte": np.uint8,
    "octet": np.uint8,
    "char": np.uint8,
    "uint8": np.uint8,
    "int8": np.int8,
    "int16": np.int16,
    "uint16": np.uint16,
    "int32": np.int32,
    "uint32": np.uint32,
    "int64": np.int64,
    "uint64": np.uint64,
    "float32": np.float32,
    "float64": np.float64,
}

_TYPESTORE = None


class BagError(RuntimeError):
    """A bag that cannot be opened, read or written; the message says why."""


def typestore():
    """The rosbags typestore of ROS 2 Jazzy (sensor_msgs, tf2_msgs, rosgraph_msgs, ...)."""
    global _TYPESTORE
    if _TYPESTORE is None:
        from rosbags.typesys import Stores, get_typestore

        _TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
    return _TYPESTORE


# ------------------------------------------------------------------------------------------
# QoS


def _qos(reliable: bool, transient_local: bool, depth: int):
    from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime

    inf = QosTime(*_INFINITE)
    return Qos(
        history=QosHistory.KEEP_LAST,
        depth=int(depth),
        reliability=QosReliability.RELIABLE if reliable else QosReliability.BEST_EFFORT,
        durability=QosDurability.TRANSIENT_LOCAL if transient_local else QosDurability.VOLATILE,
        deadline=inf,
        lifespan=inf,
        liveliness=QosLiveliness.AUTOMATIC,
        liveliness_lease_duration=inf,
        avoid_ros_namespace_conventions=False,
    )


def reliable_qos(depth: int = 10) -> list:
    """Offered QoS of an ordinary reliable, volatile publisher (keep last `depth`)."""
    return [_qos(True, False, depth)]


def latched_qos(depth: int = 1) -> list:
    """Offered QoS of a latched publisher (/tf_static): reliable, transient_local."""
    return [_qos(True, True, depth)]


# ------------------------------------------------------------------------------------------
# messages


def _base_value(value: Any, kind: str) -> Any:
    if kind == "string" or kind == "wstring":
        return str(value)
    if kind == "bool":
        return bool(value)
    if kind in ("float32", "float64"):
        return float(value)
    if isinstance(value, (bytes, bytearray)):  # rclpy byte/char fields
        return int(value[0]) if value else 0
    return int(value)


def _base_array(value: Any, kind: str) -> Any:
    if kind in ("string", "wstring"):
        return [str(v) for v in value]
    dtype = _DTYPES[kind]
    if isinstance(value, (bytes, bytearray, memoryview)):
        return np.frombuffer(bytes(value), np.uint8).astype(dtype, copy=True)
    if isinstance(value, (list, tuple)) and value and isinstance(value[0], (bytes, bytearray)):
        return np.frombuffer(b"".join(value), np.uint8).astype(dtype, copy=True)
    return np.array(value, dtype=dtype)  # array.array, ndarray, list: a copy of the values


def to_rosbags(msg: Any, typename: str) -> Any:
    """The rosbags message `typename` (e.g. 'sensor_msgs/msg/PointCloud2') with `msg`'s field
    values, converted field by field as the typestore defines them (nested messages,
    sequences, fixed arrays). Raises BagError for an unknown type or a missing field."""
    from rosbags.interfaces import Nodetype

    store = typestore()
    try:
        _, fields = store.fielddefs[typename]
        cls = store.types[typename]
    except KeyError:
        raise BagError(f"message type {typename!r} is not in the ROS 2 Jazzy typestore") from None
    kwargs = {}
    for name, (node, desc) in fields:
        try:
            value = getattr(msg, name)
        except AttributeError:
            raise BagError(f"{type(msg).__name__} has no field {name!r} of {typename}") from None
        if node == Nodetype.BASE:
            kwargs[name] = _base_value(value, desc[0])
        elif node == Nodetype.NAME:
            kwargs[name] = to_rosbags(value, desc)
        else:  # ARRAY or SEQUENCE: desc = ((element node, element desc), length)
            (enode, edesc), _ = desc
            if enode == Nodetype.BASE:
                kwargs[name] = _base_array(value, edesc[0])
            elif enode == Nodetype.NAME:
                kwargs[name] = [to_rosbags(v, edesc) for v in value]
            else:
                raise BagError(f"{typename}.{name}: nested arrays are not supported")
    return cls(**kwargs)


def serialize(msg: Any, typename: str) -> bytes:
    """CDR bytes (with the encapsulation header, as in bags and on the wire) of a message-like."""
    obj = msg if getattr(msg, "__msgtype__", None) == typename else to_rosbags(msg, typename)
    return bytes(typestore().serialize_cdr(obj, typename))


# ------------------------------------------------------------------------------------------
# writing


class BagWriter:
    """A rosbag2 MCAP folder being written; `close()` always leaves it complete and readable.

    `path` must not exist (rosbags never overwrites); the MCAP file inside is named after it.
    """

    def __init__(self, path: str | os.PathLike, compress: bool = False) -> None:
        from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer, WriterError

        self.path = Path(path)
        if self.path.exists():
            raise BagError(f"{self.path} exists already; choose a new output path")
        self._writer = Writer(self.path, version=9, storage_plugin=StoragePlugin.MCAP)
        if compress:
            self._writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
        try:
            self._writer.open()
        except (WriterError, OSError) as exc:
            raise BagError(f"cannot create {self.path}: {exc}") from None
        self._conns: dict[str, Any] = {}
        self._types: dict[str, str] = {}
        self.counts: dict[str, int] = {}
        self._open = True

    @property
    def mcap_path(self) -> Path:
        return self.path / f"{self.path.name}.mcap"

    def add_topic(
        self,
        topic: str,
        msgtype: str,
        qos: list | None = None,
        msgdef: str | None = None,
        digest: str | None = None,
    ) -> None:
        """Declare a topic. Without msgdef/digest the Jazzy typestore provides them."""
        if topic in self._conns:
            raise BagError(f"topic {topic} added twice")
        kw: dict[str, Any] = {"offered_qos_profiles": list(qos if qos is not None else reliable_qos())}
        if msgdef and digest:
            kw.update(msgdef=msgdef, rihs01=digest)
        else:
            kw["typestore"] = typestore()
        self._conns[topic] = self._writer.add_connection(topic, msgtype, **kw)
        self._types[topic] = msgtype
        self.counts[topic] = 0

    def has_topic(self, topic: str) -> bool:
        return topic in self._conns

    def write(self, topic: str, timestamp_ns: int, raw: bytes | memoryview) -> None:
        """Write CDR bytes on a declared topic at a log time (ns)."""
        self._writer.write(self._conns[topic], int(timestamp_ns), raw)
        self.counts[topic] += 1

    def write_msg(self, topic: str, timestamp_ns: int, msg: Any) -> None:
        """Serialise a message-like with the topic's type and write it."""
        self.write(topic, timestamp_ns, serialize(msg, self._types[topic]))

    def close(self) -> None:
        """Finish the MCAP (index, summary) and write metadata.yaml; idempotent."""
        if self._open:
            self._open = False
            self._writer.close()

    def __enter__(self) -> BagWriter:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


# ------------------------------------------------------------------------------------------
# reading


_READER_CLASS = None


def _reader_class():
    global _READER_CLASS
    if _READER_CLASS is None:
        from rosbags.highlevel import AnyReader

        class OpenedReader(AnyReader):
            """An AnyReader opened already: `with` only closes it."""

            def __enter__(self):
                return self

        _READER_CLASS = OpenedReader
    return _READER_CLASS


def open_reader(path: str | os.PathLike):
    """An opened rosbags AnyReader on a rosbag2 folder or a bare .mcap (close it, or use `with`)."""
    from rosbags.highlevel import AnyReaderError

    p = Path(path)
    if not p.exists():
        raise BagError(f"no such bag: {p}")
    if p.is_dir() and not (p / "metadata.yaml").is_file():
        mcaps = sorted(p.glob("*.mcap"))
        if len(mcaps) != 1:
            raise BagError(f"{p} is neither a rosbag2 folder (no metadata.yaml) nor holds exactly one .mcap")
        p = mcaps[0]
    try:
        reader = _reader_class()([p], default_typestore=typestore())
        reader.open()
    except (AnyReaderError, OSError, ValueError, KeyError) as exc:
        raise BagError(f"cannot read {p}: {exc}") from None
    return reader


def topic_counts(path: str | os.PathLike) -> dict[str, tuple[str, int]]:
    """{topic: (message type, message count)} of a bag."""
    reader = open_reader(path)
    try:
        return {name: (info.msgtype or "", int(info.msgcount)) for name, info in reader.topics.items()}
    finally:
        reader.close()


# ------------------------------------------------------------------------------------------
# ground truth scheme (module docstring)


def _centres(ijk: np.ndarray) -> np.ndarray:
    return (np.asarray(OCC3D_RANGE[:3]) + (ijk + 0.5) * OCC3D_VOXEL).astype(np.float32)


def gt_clouds(
    semantics: np.ndarray, mask_camera: np.ndarray, stamp_ns: int, frame_id: str = "base_link"
) -> tuple[Any, Any]:
    """(occupancy cloud, mask cloud) rclpy PointCloud2 of Occ3D arrays (200, 200, 16)."""
    from std_msgs.msg import Header

    from .conversions import ns_to_stamp, points_to_cloud

    sem = np.asarray(semantics)
    mask = np.asarray(mask_camera).astype(bool)
    if sem.shape != OCC3D_SHAPE or mask.shape != OCC3D_SHAPE:
        raise ValueError(f"semantics and mask_camera must be {OCC3D_SHAPE}, got {sem.shape} and {mask.shape}")
    occ = mask & (sem != FREE)
    ijk = np.argwhere(occ)  # C order: x-major, the order grid_centers uses
    header = Header(stamp=ns_to_stamp(stamp_ns), frame_id=frame_id)
    occ_cloud = points_to_cloud(_centres(ijk), header, label=sem[occ].astype(np.uint8))
    mask_cloud = points_to_cloud(_centres(np.argwhere(mask)), header)
    return occ_cloud, mask_cloud


def _voxels(xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    from osp_model.pois import points_to_voxel_index

    idx, inside = points_to_voxel_index(np.asarray(xyz, np.float32), OCC3D_RANGE, OCC3D_VOXEL)
    return idx, inside


def gt_grid(occ_xyz: np.ndarray, occ_label: np.ndarray, mask_xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(semantics uint8, mask_camera bool), (200, 200, 16), from the two ground-truth clouds."""
    sem = np.full(OCC3D_SHAPE, FREE, np.uint8)
    mask = np.zeros(OCC3D_SHAPE, bool)
    idx, inside = _voxels(mask_xyz)
    mask[tuple(idx[inside].T)] = True
    idx, inside = _voxels(occ_xyz)
    sem[tuple(idx[inside].T)] = np.asarray(occ_label)[inside]
    mask[tuple(idx[inside].T)] = True
    return sem, mask


def voxel_labels(xyz: np.ndarray, label: np.ndarray, fill: int = FREE) -> np.ndarray:
    """(200, 200, 16) uint8 grid: `fill` everywhere, each point's label in its voxel."""
    grid = np.full(OCC3D_SHAPE, fill, np.uint8)
    idx, inside = _voxels(xyz)
    grid[tuple(idx[inside].T)] = np.asarray(label)[inside]
    return grid


def voxel_mask(xyz: np.ndarray) -> np.ndarray:
    """(200, 200, 16) bool grid: True in every voxel holding one of the points."""
    grid = np.zeros(OCC3D_SHAPE, bool)
    idx, inside = _voxels(xyz)
    grid[tuple(idx[inside].T)] = True
    return grid


def static_transforms(
    cameras: Mapping[str, tuple[Sequence[float], Sequence[float]]], stamp_ns: int, base_frame: str = "base_link"
) -> Any:
    """rosbags tf2_msgs/TFMessage of base_frame -> camera transforms, as on /tf_static.

    cameras: {child frame: (rotation (w, x, y, z), translation (x, y, z))}, camera -> base.
    """
    store = typestore()
    t = store.types
    sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
    out = []
    for frame, (q, tr) in cameras.items():
        w, x, y, z = (float(v) for v in q)
        out.append(
            t["geometry_msgs/msg/TransformStamped"](
                header=t["std_msgs/msg/Header"](
                    stamp=t["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec), frame_id=base_frame
                ),
                child_frame_id=frame,
                transform=t["geometry_msgs/msg/Transform"](
                    translation=t["geometry_msgs/msg/Vector3"](x=float(tr[0]), y=float(tr[1]), z=float(tr[2])),
                    rotation=t["geometry_msgs/msg/Quaternion"](x=x, y=y, z=z, w=w),
                ),
            )
        )
    return t["tf2_msgs/msg/TFMessage"](transforms=out)
