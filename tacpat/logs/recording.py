"""The recording of a sort-and-pack run: one MCAP file Foxglove opens as it is (docs/logs.md).

Messages use Foxglove's well-known Protobuf schemas (``foxglove-schemas-protobuf``), written with
the ``mcap`` writer (zstd chunks, message and chunk indexes, summary at ``close``):

=====================  =========================  ==============================================
topic                  schema                     what
=====================  =========================  ==============================================
``/tactile/rgb``       ``foxglove.RawImage``      the tactile image (rgb8), frame ``sensor``
``/tactile/depth``     ``foxglove.RawImage``      the sensor's height map (32FC1, mm)
``/camera/depth``      ``foxglove.RawImage``      the 3D camera's depth image (32FC1, mm)
``/camera/points``     ``foxglove.PointCloud``    the camera's points in ``base`` (x, y, z; m)
``/tf``                ``foxglove.FrameTransform`` robot and part poses (translations in m)
``/decisions``         ``foxglove.Log``           each stage and decision of each part, as text
=====================  =========================  ==============================================

Foxglove's 3D panel works in metres, so transforms and point clouds are written in metres (the
line works in mm: converted here only). Frames: ``base`` (robot base), ``camera``, ``tool``,
``gripper``, ``sensor``, ``part/<part>`` (camera estimate), ``part/<part>/estimated`` (from the
tactile refinement, in ``gripper``), ``part/<part>/true`` (simulator only), ``place/<part>``.

Crash safety: ``end_part`` closes the chunk in progress, writes it and fsyncs the file, so every
message of a completed part is in a complete chunk on disk. A file cut short by a crash (SIGKILL:
no summary, no footer) is still read up to its last complete chunk by a streaming reader
(``mcap.reader.make_reader(...).iter_messages()`` falls back to streaming when there is no
summary; ``read_recording`` below does exactly that).
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Self

import numpy as np
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.Log_pb2 import Log
from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField
from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from google.protobuf.timestamp_pb2 import Timestamp
from mcap.well_known import MessageEncoding
from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter
from mcap_protobuf.schema import register_schema
from scipy.spatial.transform import Rotation

from tacpat.errors import TacpatError

PROFILE = ""  # no ROS profile: plain Protobuf channels with Foxglove schemas
LEVELS = {"debug": Log.DEBUG, "info": Log.INFO, "warning": Log.WARNING, "error": Log.ERROR}
MAX_CLOUD_POINTS = 20_000  # points per cloud kept in the recording (evenly subsampled)


def _stamp(t_ns: int) -> Timestamp:
    ts = Timestamp()
    ts.FromNanoseconds(int(t_ns))
    return ts


class Recording:
    """An MCAP recording being written. Use as a context manager, or call ``close``."""

    def __init__(self, path: str | Path, metadata: dict | None = None,
                 chunk_size: int = 4 * 1024 * 1024):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        try:
            self._fh = open(self.path, "xb")  # noqa: SIM115 (open for the life of the recording; never overwrite a run's file)
        except FileExistsError:
            raise TacpatError(f"{self.path}: a recording of this run exists already; each run "
                              "writes its own file") from None
        self._writer = McapWriter(self._fh, chunk_size=chunk_size,
                                  compression=CompressionType.ZSTD)
        self._writer.start(profile=PROFILE, library="tacpat")
        self._channels: dict[str, int] = {}
        self._schemas: dict[str, int] = {}
        self._seq: dict[str, int] = {}
        self.messages = 0
        self.parts = 0
        if metadata:
            self._writer.add_metadata("run", {k: str(v) for k, v in metadata.items()})

    # --- messages --------------------------------------------------------------------------

    def _write(self, topic: str, message, t_ns: int | None) -> None:
        if self._fh.closed:
            raise TacpatError(f"{self.path}: the recording is closed")
        t_ns = time.time_ns() if t_ns is None else int(t_ns)
        if topic not in self._channels:
            kind = type(message).DESCRIPTOR.full_name
            if kind not in self._schemas:  # one schema record per message type
                self._schemas[kind] = register_schema(self._writer, type(message))
            schema_id = self._schemas[kind]
            self._channels[topic] = self._writer.register_channel(
                topic=topic, message_encoding=MessageEncoding.Protobuf, schema_id=schema_id)
            self._seq[topic] = 0
        self._seq[topic] += 1
        self._writer.add_message(self._channels[topic], log_time=t_ns, publish_time=t_ns,
                                 data=message.SerializeToString(), sequence=self._seq[topic])
        self.messages += 1

    def image_rgb(self, topic: str, rgb: np.ndarray, frame_id: str, t_ns: int | None = None) -> None:
        rgb = np.ascontiguousarray(rgb, dtype=np.uint8)
        h, w = rgb.shape[:2]
        self._write(topic, RawImage(timestamp=_stamp(t_ns or time.time_ns()), frame_id=frame_id,
                                    width=w, height=h, encoding="rgb8", step=3 * w,
                                    data=rgb.tobytes()), t_ns)

    def image_depth(self, topic: str, depth_mm: np.ndarray, frame_id: str,
                    t_ns: int | None = None) -> None:
        d = np.ascontiguousarray(depth_mm, dtype="<f4")
        h, w = d.shape
        self._write(topic, RawImage(timestamp=_stamp(t_ns or time.time_ns()), frame_id=frame_id,
                                    width=w, height=h, encoding="32FC1", step=4 * w,
                                    data=d.tobytes()), t_ns)

    def point_cloud(self, topic: str, points_mm: np.ndarray, frame_id: str,
                    t_ns: int | None = None) -> None:
        pts = np.asarray(points_mm, dtype=float).reshape(-1, 3)
        if len(pts) > MAX_CLOUD_POINTS:  # even subsampling keeps the cloud's shape
            pts = pts[np.linspace(0, len(pts) - 1, MAX_CLOUD_POINTS).astype(int)]
        data = np.ascontiguousarray(pts / 1000.0, dtype="<f4")
        fields = [PackedElementField(name=n, offset=4 * i, type=PackedElementField.FLOAT32)
                  for i, n in enumerate("xyz")]
        self._write(topic, PointCloud(timestamp=_stamp(t_ns or time.time_ns()), frame_id=frame_id,
                                      point_stride=12, fields=fields, data=data.tobytes()), t_ns)

    def transform(self, parent: str, child: str, T_parent_child_mm: np.ndarray,
                  t_ns: int | None = None) -> None:
        T = np.asarray(T_parent_child_mm, dtype=float).reshape(4, 4)
        x, y, z, w = Rotation.from_matrix(T[:3, :3]).as_quat()
        msg = FrameTransform(timestamp=_stamp(t_ns or time.time_ns()), parent_frame_id=parent,
                             child_frame_id=child)
        msg.translation.x, msg.translation.y, msg.translation.z = (T[:3, 3] / 1000.0).tolist()
        msg.rotation.x, msg.rotation.y, msg.rotation.z, msg.rotation.w = x, y, z, w
        self._write("/tf", msg, t_ns)

    def log(self, message: str, level: str = "info", name: str = "sort-and-pack",
            t_ns: int | None = None) -> None:
        self._write("/decisions", Log(timestamp=_stamp(t_ns or time.time_ns()),
                                      level=LEVELS[level], message=message, name=name), t_ns)

    # --- one part --------------------------------------------------------------------------

    def record_part(self, label: str, result, t_ns: int | None = None) -> None:
        """A part's tactile frame, poses and decision (from a ``PartResult``), then ``end_part``."""
        t_ns = time.time_ns() if t_ns is None else t_ns
        frame = getattr(result, "frame", None)
        if frame is not None:
            self.image_rgb("/tactile/rgb", frame.rgb, "sensor", t_ns)
            self.image_depth("/tactile/depth", frame.depth_mm, "sensor", t_ns)
        poses = getattr(result, "poses", None) or {}
        frames = {"T_base_part_camera": ("base", f"part/{label}"),
                  "T_gripper_part_estimated": ("gripper", f"part/{label}/estimated"),
                  "T_gripper_part_true": ("gripper", f"part/{label}/true"),
                  "T_base_tool_place": ("base", f"place/{label}")}
        for key, T in poses.items():
            parent, child = frames.get(key, ("base", f"{key}/{label}"))
            self.transform(parent, child, T, t_ns)
        decision = {k: getattr(result, k, None) for k in (
            "part", "detected_model", "box", "status", "reason", "expected_pattern",
            "identified_pattern", "iou_loss", "margin", "x_mm", "y_mm", "theta_deg", "y_ref_mm",
            "fitness", "inserted", "insertion_reason", "regrasps", "regrasp_reason", "durations_ms")}
        level = {"inserted": "info", "rejected": "warning"}.get(result.status, "error")
        self.log(f"{label}: {result.status} -> {result.box} " + json.dumps(decision, default=_num),
                 level, t_ns=t_ns)
        self.end_part()

    def record_depth(self, image, with_points: bool = True, t_ns: int | None = None) -> None:
        """A 3D camera capture (``DepthImage``): depth image, camera pose, points in ``base``."""
        t_ns = time.time_ns() if t_ns is None else t_ns
        self.transform("base", "camera", image.T_base_camera, t_ns)
        self.image_depth("/camera/depth", image.depth_mm, "camera", t_ns)
        if with_points:
            self.point_cloud("/camera/points", image.points_base_mm(), "base", t_ns)
        self.flush()

    def flush(self) -> None:
        """Close the chunk in progress, write it and fsync the file."""
        self._writer.flush()
        os.fsync(self._fh.fileno())

    def end_part(self) -> None:
        """A part is complete: its messages go to disk in complete chunks (see the module doc)."""
        self.flush()
        self.parts += 1

    def close(self) -> Path:
        """Write the summary and the footer (the indexed, complete file)."""
        if not self._fh.closed:
            self._writer.finish()
            self._fh.flush()
            os.fsync(self._fh.fileno())
            self._fh.close()
        return self.path

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _num(v):
    if isinstance(v, np.generic):
        return v.item()
    return str(v)


def read_recording(path: str | Path) -> list[tuple[str, str, object]]:
    """(topic, schema name, decoded Protobuf message) of every message, in file order.

    A streaming read, so it works on a file cut short by a crash: every message of every complete
    chunk is returned, the truncated tail (the part in hand when the writer died) is dropped.
    """
    from mcap.exceptions import McapError
    from mcap.reader import NonSeekingReader
    from mcap_protobuf.decoder import DecoderFactory

    out = []
    with open(path, "rb") as fh:
        reader = NonSeekingReader(fh, decoder_factories=[DecoderFactory()])
        try:
            for schema, channel, _msg, decoded in reader.iter_decoded_messages(log_time_order=False):
                out.append((channel.topic, schema.name, decoded))
        except (McapError, EOFError):
            pass  # the truncated tail
    return out


def recording_summary(path: str | Path) -> dict | None:
    """Chunk, message and channel counts from the file's summary (None: no summary, a cut file)."""
    from mcap.exceptions import McapError
    from mcap.reader import make_reader

    with open(path, "rb") as fh:
        try:
            summary = make_reader(fh).get_summary()
        except (McapError, EOFError):
            return None
    if summary is None or summary.statistics is None:
        return None
    return {"chunks": len(summary.chunk_indexes), "messages": summary.statistics.message_count,
            "topics": sorted(c.topic for c in summary.channels.values()),
            "schemas": sorted(s.name for s in summary.schemas.values())}
