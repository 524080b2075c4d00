#!/usr/bin/env python3
"""ROS 2 test peer for the `posegnn-ros2` node, speaking DDS through Cyclone DDS.

No ROS installation is needed: the ROS 2 messages are declared below as
Cyclone IDL structs with ROS 2's DDS type names (`pkg::msg::dds_::T_`) and
topic prefixes (`rt/`, `rq/`, `rr/`), serialised as plain CDR (XCDR1,
little endian), which is what rmw_cyclonedds and RustDDS/ros2-client use.

    python3 tests/ros2/peer.py --frames a.jpg b.jpg --calls 2 --out result.json
    python3 tests/ros2/peer.py --selftest     # loopback self-test, prints OK

See tests/ros2/README.md for the options, the QoS per topic and the output.
"""

import os
import sys

# ---------------------------------------------------------------------------
# Pin all DDS traffic to loopback.  This must happen before cyclonedds is
# imported (the C library reads CYCLONEDDS_URI when the first domain is made).
# A caller that sets CYCLONEDDS_URI itself keeps its own value.
# ---------------------------------------------------------------------------
LOOPBACK_URI = (
    '<CycloneDDS><Domain id="any">'
    '<General>'
    '<Interfaces><NetworkInterface address="127.0.0.1"/></Interfaces>'
    '<AllowMulticast>spdp</AllowMulticast>'
    '</General>'
    '<Discovery>'
    '<ParticipantIndex>auto</ParticipantIndex>'
    '<MaxAutoParticipantIndex>20</MaxAutoParticipantIndex>'
    '<Peers><Peer address="127.0.0.1"/></Peers>'
    '</Discovery>'
    '</Domain></CycloneDDS>'
)
URI_SET_BY_PEER = not os.environ.get("CYCLONEDDS_URI")
if URI_SET_BY_PEER:
    os.environ["CYCLONEDDS_URI"] = LOOPBACK_URI

import argparse  # noqa: E402
import io  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import random  # noqa: E402
import struct  # noqa: E402
import subprocess  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
import traceback  # noqa: E402
from dataclasses import dataclass, field  # noqa: E402

from cyclonedds.core import (  # noqa: E402
    InstanceState, Policy, Qos, ReadCondition, SampleState, ViewState, WaitSet,
)
from cyclonedds.domain import DomainParticipant  # noqa: E402
from cyclonedds.idl import IdlStruct  # noqa: E402
import cyclonedds.idl.annotations as annotate  # noqa: E402
from cyclonedds.idl.types import (  # noqa: E402
    array, float64, int32, int64, sequence, uint8, uint32, uint64,
)
from cyclonedds.pub import DataWriter  # noqa: E402
from cyclonedds.sub import DataReader  # noqa: E402
from cyclonedds.topic import Topic  # noqa: E402
from cyclonedds.util import duration  # noqa: E402

try:  # fast path: write pre-serialised CDR (see Publisher.write_raw)
    from cyclonedds._clayer import ddspy_write as _ddspy_write  # noqa: E402
except ImportError:  # pragma: no cover
    _ddspy_write = None

HERE = os.path.dirname(os.path.abspath(__file__))
PEER_VERSION = 1


# ---------------------------------------------------------------------------
# ROS 2 message types (field order exactly as in the .msg/.srv files)
# ---------------------------------------------------------------------------
def _zeros(n):
    return lambda: [0.0] * n


@dataclass
@annotate.final
class Time(IdlStruct, typename="builtin_interfaces::msg::dds_::Time_"):
    sec: int32 = 0
    nanosec: uint32 = 0


@dataclass
@annotate.final
class Header(IdlStruct, typename="std_msgs::msg::dds_::Header_"):
    stamp: Time = field(default_factory=Time)
    frame_id: str = ""


@dataclass
@annotate.final
class Empty(IdlStruct, typename="std_msgs::msg::dds_::Empty_"):
    structure_needs_at_least_one_member: uint8 = 0


@dataclass
@annotate.final
class Image(IdlStruct, typename="sensor_msgs::msg::dds_::Image_"):
    header: Header = field(default_factory=Header)
    height: uint32 = 0
    width: uint32 = 0
    encoding: str = ""
    is_bigendian: uint8 = 0
    step: uint32 = 0
    data: sequence[uint8] = field(default_factory=list)


@dataclass
@annotate.final
class CompressedImage(IdlStruct, typename="sensor_msgs::msg::dds_::CompressedImage_"):
    header: Header = field(default_factory=Header)
    format: str = ""
    data: sequence[uint8] = field(default_factory=list)


@dataclass
@annotate.final
class RegionOfInterest(IdlStruct, typename="sensor_msgs::msg::dds_::RegionOfInterest_"):
    x_offset: uint32 = 0
    y_offset: uint32 = 0
    height: uint32 = 0
    width: uint32 = 0
    do_rectify: bool = False


@dataclass
@annotate.final
class CameraInfo(IdlStruct, typename="sensor_msgs::msg::dds_::CameraInfo_"):
    header: Header = field(default_factory=Header)
    height: uint32 = 0
    width: uint32 = 0
    distortion_model: str = ""
    d: sequence[float64] = field(default_factory=list)
    k: array[float64, 9] = field(default_factory=_zeros(9))
    r: array[float64, 9] = field(default_factory=_zeros(9))
    p: array[float64, 12] = field(default_factory=_zeros(12))
    binning_x: uint32 = 0
    binning_y: uint32 = 0
    roi: RegionOfInterest = field(default_factory=RegionOfInterest)


@dataclass
@annotate.final
class Point(IdlStruct, typename="geometry_msgs::msg::dds_::Point_"):
    x: float64 = 0.0
    y: float64 = 0.0
    z: float64 = 0.0


@dataclass
@annotate.final
class Vector3(IdlStruct, typename="geometry_msgs::msg::dds_::Vector3_"):
    x: float64 = 0.0
    y: float64 = 0.0
    z: float64 = 0.0


@dataclass
@annotate.final
class Quaternion(IdlStruct, typename="geometry_msgs::msg::dds_::Quaternion_"):
    x: float64 = 0.0
    y: float64 = 0.0
    z: float64 = 0.0
    w: float64 = 1.0


@dataclass
@annotate.final
class Pose(IdlStruct, typename="geometry_msgs::msg::dds_::Pose_"):
    position: Point = field(default_factory=Point)
    orientation: Quaternion = field(default_factory=Quaternion)


@dataclass
@annotate.final
class PoseWithCovariance(IdlStruct, typename="geometry_msgs::msg::dds_::PoseWithCovariance_"):
    pose: Pose = field(default_factory=Pose)
    covariance: array[float64, 36] = field(default_factory=_zeros(36))


@dataclass
@annotate.final
class PoseWithCovarianceStamped(
        IdlStruct, typename="geometry_msgs::msg::dds_::PoseWithCovarianceStamped_"):
    header: Header = field(default_factory=Header)
    pose: PoseWithCovariance = field(default_factory=PoseWithCovariance)


@dataclass
@annotate.final
class Transform(IdlStruct, typename="geometry_msgs::msg::dds_::Transform_"):
    translation: Vector3 = field(default_factory=Vector3)
    rotation: Quaternion = field(default_factory=Quaternion)


@dataclass
@annotate.final
class TransformStamped(IdlStruct, typename="geometry_msgs::msg::dds_::TransformStamped_"):
    header: Header = field(default_factory=Header)
    child_frame_id: str = ""
    transform: Transform = field(default_factory=Transform)


@dataclass
@annotate.final
class TFMessage(IdlStruct, typename="tf2_msgs::msg::dds_::TFMessage_"):
    transforms: sequence[TransformStamped] = field(default_factory=list)


@dataclass
@annotate.final
class KeyValue(IdlStruct, typename="diagnostic_msgs::msg::dds_::KeyValue_"):
    key: str = ""
    value: str = ""


@dataclass
@annotate.final
class DiagnosticStatus(IdlStruct, typename="diagnostic_msgs::msg::dds_::DiagnosticStatus_"):
    level: uint8 = 0          # ROS `byte` = IDL octet, one byte on the wire
    name: str = ""
    message: str = ""
    hardware_id: str = ""
    values: sequence[KeyValue] = field(default_factory=list)


@dataclass
@annotate.final
class DiagnosticArray(IdlStruct, typename="diagnostic_msgs::msg::dds_::DiagnosticArray_"):
    header: Header = field(default_factory=Header)
    status: sequence[DiagnosticStatus] = field(default_factory=list)


# std_srvs/Trigger in the Cyclone RMW service mapping: every payload starts
# with {uint64 client guid (low half), int64 sequence number}, 16 bytes at
# CDR offset 0, so the message fields keep their natural alignment after it.
@dataclass
@annotate.final
class TriggerRequest(IdlStruct, typename="std_srvs::srv::dds_::Trigger_Request_"):
    client_guid: uint64 = 0
    seq: int64 = 0
    structure_needs_at_least_one_member: uint8 = 0


@dataclass
@annotate.final
class TriggerResponse(IdlStruct, typename="std_srvs::srv::dds_::Trigger_Response_"):
    client_guid: uint64 = 0
    seq: int64 = 0
    success: bool = False
    message: str = ""


# ---------------------------------------------------------------------------
# Topics and QoS
# ---------------------------------------------------------------------------
T_IMAGE = "rt/image"
T_IMAGE_COMPRESSED = "rt/image/compressed"
T_CAMERA_INFO = "rt/camera_info"
T_TF = "rt/tf"
T_TF_STATIC = "rt/tf_static"
T_POSE = "rt/posegnn/pose"
T_INITIALPOSE = "rt/initialpose"
T_DIAGNOSTICS = "rt/diagnostics"
T_TRIGGER = "rt/posegnn/trigger"
T_REQUEST = "rq/posegnn/relocalizeRequest"
T_REPLY = "rr/posegnn/relocalizeReply"

XCDR1 = Policy.DataRepresentation(use_cdrv0_representation=True)


def qos(reliable, depth, transient_local=False, ignore_local=False, writer=False):
    policies = [
        Policy.Reliability.Reliable(max_blocking_time=duration(milliseconds=100))
        if reliable else Policy.Reliability.BestEffort,
        Policy.History.KeepLast(depth),
        Policy.Durability.TransientLocal if transient_local else Policy.Durability.Volatile,
    ]
    if writer:
        policies.append(XCDR1)  # plain CDR, as every ROS 2 RMW writes
    if ignore_local:
        policies.append(Policy.IgnoreLocal.Participant)
    return Qos(*policies)


def stamp_of(i):
    """Image i's stamp: it names the image (sec = 1000 + i)."""
    return (1000 + i, 250_000_000)


def image_index_of(stamp):
    sec, nsec = stamp
    if nsec == 250_000_000 and sec >= 1000:
        return sec - 1000
    return None


def mono():
    return time.monotonic()


# DDS QosPolicyId_t values (as dds_qos_policy_id_t in Cyclone)
QOS_POLICY_NAMES = {1: "USERDATA", 2: "DURABILITY", 3: "PRESENTATION", 4: "DEADLINE",
                    5: "LATENCYBUDGET", 6: "OWNERSHIP", 7: "OWNERSHIPSTRENGTH",
                    8: "LIVELINESS", 9: "TIMEBASEDFILTER", 10: "PARTITION", 11: "RELIABILITY",
                    12: "DESTINATIONORDER", 13: "HISTORY", 14: "RESOURCELIMITS",
                    23: "DATA_REPRESENTATION", 24: "TYPE_CONSISTENCY_ENFORCEMENT"}


class Endpoints:
    """Keeps every reader/writer with its topic name, for matched/QoS reports."""

    def __init__(self, dp):
        self.dp = dp
        self.topics = {}
        self.readers = {}   # key -> reader
        self.writers = {}   # key -> writer
        self.waitset = WaitSet(dp)
        self.conditions = []

    def topic(self, name, typ):
        key = (name, typ)
        if key not in self.topics:
            self.topics[key] = Topic(self.dp, name, typ)
        return self.topics[key]

    def reader(self, key, name, typ, q):
        r = DataReader(self.dp, self.topic(name, typ), qos=q)
        cond = ReadCondition(r, SampleState.Any | ViewState.Any | InstanceState.Any)
        self.waitset.attach(cond)
        self.conditions.append(cond)
        self.readers[key] = r
        return r

    def writer(self, key, name, typ, q):
        w = DataWriter(self.dp, self.topic(name, typ), qos=q)
        self.writers[key] = w
        return w

    def reader_matched(self, key, ever=True):
        st = self.readers[key].get_subscription_matched_status()
        return (st.total_count if ever else st.current_count) > 0

    def writer_matched(self, key, ever=True):
        st = self.writers[key].get_publication_matched_status()
        return (st.total_count if ever else st.current_count) > 0

    def matched(self):
        out = {}
        for k in self.writers:
            out[k] = self.writer_matched(k)
        for k in self.readers:
            out[k] = self.reader_matched(k)
        return out

    def incompatible_qos(self):
        out = {}
        for k, w in self.writers.items():
            st = w.get_offered_incompatible_qos_status()
            if st.total_count:
                out[k] = {"count": st.total_count, "last_policy_id": st.last_policy_id,
                          "last_policy": QOS_POLICY_NAMES.get(st.last_policy_id, "?")}
        for k, r in self.readers.items():
            st = r.get_requested_incompatible_qos_status()
            if st.total_count:
                out[k] = {"count": st.total_count, "last_policy_id": st.last_policy_id,
                          "last_policy": QOS_POLICY_NAMES.get(st.last_policy_id, "?")}
        return out

    def wait(self, seconds):
        seconds = max(0.0, seconds)
        self.waitset.wait(duration(seconds=seconds))


def take(reader, typ, n=100):
    """Valid samples only (no InvalidSample for writer-gone/disposed notices)."""
    return [m for m in reader.take(N=n) if isinstance(m, typ)]


def write_raw(writer, template, stamp):
    """Write a pre-serialised sample whose first member is a std_msgs/Header.

    The CDR stream is [4-byte encapsulation][int32 sec][uint32 nanosec]...,
    so the stamp is patched at bytes 4..12; everything else is reused.  This
    keeps a 640x480 rgb8 frame (0.9 MB) from being re-serialised element by
    element every time (that costs ~65 ms in cyclonedds-python).
    """
    buf = bytearray(template)
    struct.pack_into("<iI", buf, 4, stamp[0], stamp[1])
    ret = _ddspy_write(writer._ref, bytes(buf))
    if ret < 0:
        raise RuntimeError(f"dds write failed ({ret})")


def serialize_for_write(sample):
    ser = sample.serialize(use_version_2=False)
    if ser[:2] not in (b"\x00\x01", b"\x00\x00"):
        raise RuntimeError("expected plain CDR encapsulation")
    return ser.ljust((len(ser) + 3) & ~3, b"\0")


def publish(writer, sample, template, stamp):
    """Write `sample` (whose first member is a Header) with header.stamp = stamp."""
    if _ddspy_write is not None:
        write_raw(writer, template, stamp)
    else:
        sample.header.stamp = Time(*stamp)
        writer.write(sample)


# ---------------------------------------------------------------------------
# Conversions to JSON
# ---------------------------------------------------------------------------
def jnum(x):
    """JSON has no NaN/Inf: non-finite floats become the strings nan/inf/-inf."""
    if isinstance(x, float) and not math.isfinite(x):
        return "nan" if math.isnan(x) else ("inf" if x > 0 else "-inf")
    return x


def jstamp(h):
    return [h.stamp.sec, h.stamp.nanosec]


def pose_to_json(m, t, published_t):
    p = m.pose.pose
    stamp = jstamp(m.header)
    idx = image_index_of(tuple(stamp))
    pub_t = published_t.get(tuple(stamp))
    return {
        "stamp": stamp,
        "frame_id": m.header.frame_id,
        "position": [jnum(p.position.x), jnum(p.position.y), jnum(p.position.z)],
        "orientation": [jnum(p.orientation.x), jnum(p.orientation.y),
                        jnum(p.orientation.z), jnum(p.orientation.w)],
        "covariance": [jnum(c) for c in m.pose.covariance],
        "t": t,
        "image_i": idx if pub_t is not None else None,
        "after_image_s": (t - pub_t) if pub_t is not None else None,
    }


def validate_pose(topic, idx, m, published_stamps):
    """nav2 validate_messages checks, plus the peer's own ones."""
    where = f"{topic}[{idx}]"
    out = []
    p = m.pose.pose
    named = [("position.x", p.position.x), ("position.y", p.position.y),
             ("position.z", p.position.z), ("orientation.x", p.orientation.x),
             ("orientation.y", p.orientation.y), ("orientation.z", p.orientation.z),
             ("orientation.w", p.orientation.w)]
    named += [(f"covariance[{k}]", c) for k, c in enumerate(m.pose.covariance)]
    for name, v in named:
        if not math.isfinite(v):
            out.append(f"{where}: {name} is not finite ({v})")
    for k, c in enumerate(m.pose.covariance):
        if math.isfinite(c) and not (0.0 <= c <= 1e9):
            out.append(f"{where}: covariance[{k}] = {c!r} outside [0, 1e9]")
    q = p.orientation
    n2 = q.x * q.x + q.y * q.y + q.z * q.z + q.w * q.w
    if math.isfinite(n2) and abs(n2 - 1.0) >= 1e-4:
        out.append(f"{where}: orientation is not a unit quaternion (|q|^2 = {n2!r})")
    if not m.header.frame_id:
        out.append(f"{where}: header.frame_id is empty")
    if m.header.stamp.nanosec >= 1_000_000_000:
        out.append(f"{where}: header.stamp.nanosec = {m.header.stamp.nanosec} >= 1e9")
    st = (m.header.stamp.sec, m.header.stamp.nanosec)
    if st not in published_stamps:
        out.append(f"{where}: stamp {list(st)} is not the stamp of any published image")
    return out


# ---------------------------------------------------------------------------
# Frames
# ---------------------------------------------------------------------------
def _pil():
    try:
        from PIL import Image as PILImage
    except ImportError:
        sys.exit("peer.py: Pillow is needed (pip install -r tests/ros2/requirements.txt)")
    return PILImage


def synthetic_rgb(width=640, height=480):
    """A deterministic colour gradient (used when no --frames are given)."""
    row = bytearray()
    out = bytearray()
    for y in range(height):
        row = bytearray(width * 3)
        for x in range(width):
            row[3 * x] = (x * 255) // max(1, width - 1)
            row[3 * x + 1] = (y * 255) // max(1, height - 1)
            row[3 * x + 2] = ((x + y) * 3) & 0xFF
        out += row
    return width, height, bytes(out)


def encode_pixels(rgb, width, height, encoding):
    """rgb8 bytes -> (data, step) in the given encoding."""
    if encoding == "rgb8":
        return rgb, width * 3
    if encoding == "bgr8":
        b = bytearray(rgb)
        b[0::3], b[2::3] = rgb[2::3], rgb[0::3]
        return bytes(b), width * 3
    if encoding == "mono8":
        PILImage = _pil()
        im = PILImage.frombytes("RGB", (width, height), rgb).convert("L")
        return im.tobytes(), width
    raise ValueError(encoding)


class Frame:
    """One published image source: raw pixels and/or compressed bytes."""

    def __init__(self, file, width, height, rgb, compressed, fmt):
        self.file = file
        self.width = width
        self.height = height
        self.rgb = rgb
        self.compressed = compressed
        self.format = fmt


def load_frames(paths, need_raw):
    frames = []
    if not paths:
        w, h, rgb = synthetic_rgb()
        PILImage = _pil()
        bio = io.BytesIO()
        PILImage.frombytes("RGB", (w, h), rgb).save(bio, format="JPEG", quality=90)
        return [Frame(None, w, h, rgb, bio.getvalue(), "jpeg")]
    PILImage = _pil()
    for p in paths:
        with open(p, "rb") as f:
            blob = f.read()
        im = PILImage.open(io.BytesIO(blob))
        fmt = (im.format or "").lower()
        fmt = {"jpeg": "jpeg", "png": "png"}.get(fmt, fmt or "unknown")
        rgb = im.convert("RGB").tobytes() if need_raw else None
        frames.append(Frame(p, im.width, im.height, rgb, blob, fmt))
    return frames


def parse_floats(s, n, what):
    vals = [float(v) for v in s.replace(",", " ").split()]
    if len(vals) != n:
        raise argparse.ArgumentTypeError(f"{what}: expected {n} numbers, got {s!r}")
    return vals


def camera_info_msg(args, width, height, stamp, dist):
    fx, fy, cx, cy = args.camera
    return CameraInfo(
        header=Header(Time(*stamp), args.camera_frame),
        height=height, width=width,
        distortion_model="plumb_bob",
        d=list(dist),
        k=[fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0],
        r=[1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
        p=[fx, 0.0, cx, 0.0, 0.0, fy, cy, 0.0, 0.0, 0.0, 1.0, 0.0],
        binning_x=0, binning_y=0,
        roi=RegionOfInterest(0, 0, 0, 0, False),
    )


def transform(parent, child, stamp, xyz, q):
    return TransformStamped(
        header=Header(Time(*stamp), parent),
        child_frame_id=child,
        transform=Transform(Vector3(*xyz), Quaternion(*q)),
    )


# ---------------------------------------------------------------------------
# The peer
# ---------------------------------------------------------------------------
class Peer:
    def __init__(self, args):
        self.args = args
        self.domain_id = int(os.environ.get("ROS_DOMAIN_ID", "0") or 0)
        self.dp = DomainParticipant(self.domain_id)
        self.ep = Endpoints(self.dp)
        self.t0 = mono()
        self.result = {
            "peer_version": PEER_VERSION,
            "domain_id": self.domain_id,
            "cyclonedds_uri_set_by_peer": URI_SET_BY_PEER,
            "t0": self.t0,
            "args": {k: v for k, v in vars(args).items()},
            "published": [], "poses": [], "initialposes": [], "diagnostics": [],
            "tf": [], "trigger_replies": [], "late_replies": [], "empty_triggers": [],
            "violations": [], "matched": {}, "matched_at": {}, "incompatible_qos": {},
            "errors": [],
        }
        self.published_t = {}   # stamp -> monotonic publish time
        self.pose_msgs = []
        self.initialpose_msgs = []
        self.call = None        # the service call in flight

        a = args
        self.transport = "compressed" if a.bad == "corrupt-jpeg" else a.transport
        self.frames = load_frames(a.frames, need_raw=(self.transport == "raw"))
        img_rel = a.image_reliability == "reliable"
        ep = self.ep
        if self.transport == "raw":
            self.w_image = ep.writer(T_IMAGE, T_IMAGE, Image, qos(img_rel, 5, writer=True))
        else:
            self.w_image = ep.writer(T_IMAGE_COMPRESSED, T_IMAGE_COMPRESSED, CompressedImage,
                                     qos(img_rel, 5, writer=True))
        self.w_info = ep.writer(T_CAMERA_INFO, T_CAMERA_INFO, CameraInfo,
                                qos(img_rel, 5, writer=True))
        self.w_tf_static = None
        if a.tf_static:
            self.w_tf_static = ep.writer(T_TF_STATIC, T_TF_STATIC, TFMessage,
                                         qos(True, 1, transient_local=True, writer=True))
        self.w_odom = None
        if a.odom_tf is not None:
            self.w_odom = ep.writer(T_TF + ":writer", T_TF, TFMessage, qos(True, 100, writer=True))
        self.w_trigger = None
        if a.empty_triggers:
            self.w_trigger = ep.writer(T_TRIGGER, T_TRIGGER, Empty, qos(True, 10, writer=True))
        self.w_request = None
        if a.calls:
            self.w_request = ep.writer(T_REQUEST, T_REQUEST, TriggerRequest,
                                       qos(True, 10, writer=True))
            self.r_reply = ep.reader(T_REPLY, T_REPLY, TriggerResponse, qos(True, 10))
        # readers of the node's outputs (reliable, keep-last 100, ignore our own)
        self.r_pose = ep.reader(T_POSE, T_POSE, PoseWithCovarianceStamped,
                                qos(True, 100, ignore_local=True))
        self.r_initialpose = ep.reader(T_INITIALPOSE, T_INITIALPOSE, PoseWithCovarianceStamped,
                                       qos(True, 100, ignore_local=True))
        self.r_diag = ep.reader(T_DIAGNOSTICS, T_DIAGNOSTICS, DiagnosticArray,
                                qos(True, 100, ignore_local=True))
        self.r_tf = ep.reader(T_TF, T_TF, TFMessage, qos(True, 100, ignore_local=True))

        self.client_guid = 0x5045455200000000 | (os.getpid() & 0xFFFFFFFF)
        self._prepare_templates()

    # -- building the outgoing samples ------------------------------------
    def _prepare_templates(self):
        a = self.args
        self.templates = []     # per frame: (image sample, image template, info template)
        dist = list(a.distortion)
        if a.bad == "distortion":
            dist[4] = 0.1
        s0 = stamp_of(0)
        rng = random.Random(1234)
        for n, fr in enumerate(self.frames):
            hdr = Header(Time(*s0), a.camera_frame)
            w, h = fr.width, fr.height
            if self.transport == "raw":
                data, step = encode_pixels(fr.rgb, w, h, a.encoding)
                enc = a.encoding
                if a.bad == "short-data":
                    data = data[: (h * step) // 2]
                elif a.bad == "unknown-encoding":
                    enc = "yuv422"
                    step = w * 2
                    data = (data * 2)[: h * step]
                img = Image(header=hdr, height=h, width=w, encoding=enc, is_bigendian=0,
                            step=step, data=data)
            else:
                blob = fr.compressed
                fmt = a.compressed_format or fr.format
                if a.bad == "corrupt-jpeg":
                    junk = bytes(rng.getrandbits(8) for _ in range(8192))
                    # alternate: pure noise, and noise behind a JPEG SOI/APP0 marker
                    blob = junk if n % 2 == 0 else b"\xff\xd8\xff\xe0" + junk
                    fmt = a.compressed_format or "jpeg"
                img = CompressedImage(header=hdr, format=fmt, data=blob)
            info = camera_info_msg(a, w, h, s0, dist)
            self.templates.append((img, serialize_for_write(img), serialize_for_write(info), info))
        if a.bad == "corrupt-jpeg" and len(self.templates) == 1:
            # make sure both corruption flavours are published
            fr = self.frames[0]
            junk = bytes(rng.getrandbits(8) for _ in range(8192))
            img = CompressedImage(header=Header(Time(*s0), a.camera_frame),
                                  format=a.compressed_format or "jpeg",
                                  data=b"\xff\xd8\xff\xe0" + junk)
            info = camera_info_msg(a, fr.width, fr.height, s0, dist)
            self.templates.append((img, serialize_for_write(img), serialize_for_write(info), info))
            self.frames.append(fr)

    def publish_tf_static(self):
        a = self.args
        tfs = []
        for spec in a.tf_static:
            parts = spec.split()
            if len(parts) != 9:
                raise SystemExit(f"--tf-static needs 'parent child x y z qx qy qz qw', got {spec!r}")
            vals = [float(v) for v in parts[2:]]
            tfs.append(transform(parts[0], parts[1], (1000, 0), vals[:3], vals[3:]))
        self.w_tf_static.write(TFMessage(transforms=tfs))
        self.result["tf_static_published"] = [
            {"frame_id": t.header.frame_id, "child_frame_id": t.child_frame_id,
             "translation": [t.transform.translation.x, t.transform.translation.y,
                             t.transform.translation.z],
             "rotation": [t.transform.rotation.x, t.transform.rotation.y,
                          t.transform.rotation.z, t.transform.rotation.w]} for t in tfs]

    def publish_frame(self, i):
        a = self.args
        k = i % len(self.templates)
        img, img_t, info_t, info = self.templates[k]
        stamp = stamp_of(i)
        if self.w_odom is not None:
            x, y, z, qx, qy, qz, qw = a.odom_tf
            self.w_odom.write(TFMessage(transforms=[
                transform("odom", "base_link", stamp, (x, y, z), (qx, qy, qz, qw))]))
            time.sleep(0.002)  # odom strictly before the image
        publish(self.w_info, info, info_t, stamp)
        t = mono()
        publish(self.w_image, img, img_t, stamp)
        self.published_t[stamp] = t
        fr = self.frames[k]
        rec = {"i": i, "stamp": list(stamp), "file": fr.file if fr.file else "synthetic",
               "t": t, "transport": self.transport}
        if self.transport == "raw":
            rec.update({"encoding": img.encoding, "width": img.width, "height": img.height,
                        "step": img.step, "data_len": len(img.data)})
        else:
            rec.update({"format": img.format, "data_len": len(img.data)})
        if a.bad:
            rec["bad"] = a.bad
        self.result["published"].append(rec)

    # -- reading -----------------------------------------------------------
    def drain(self):
        now = mono()
        for m in self.r_pose.take(N=100):
            if isinstance(m, PoseWithCovarianceStamped):
                self.pose_msgs.append(m)
                self.result["poses"].append(pose_to_json(m, now, self.published_t))
        for m in self.r_initialpose.take(N=100):
            if isinstance(m, PoseWithCovarianceStamped):
                self.initialpose_msgs.append(m)
                self.result["initialposes"].append(pose_to_json(m, now, self.published_t))
        for m in self.r_diag.take(N=100):
            if isinstance(m, DiagnosticArray):
                self.result["diagnostics"].append({
                    "stamp": jstamp(m.header),
                    "frame_id": m.header.frame_id,
                    "status": [{"level": s.level, "name": s.name, "message": s.message,
                                "hardware_id": s.hardware_id,
                                "values": {kv.key: kv.value for kv in s.values}}
                               for s in m.status],
                    "t": now,
                })
        for m in self.r_tf.take(N=100):
            if isinstance(m, TFMessage):
                for ts in m.transforms:
                    tr, rot = ts.transform.translation, ts.transform.rotation
                    self.result["tf"].append({
                        "stamp": jstamp(ts.header), "frame_id": ts.header.frame_id,
                        "child_frame_id": ts.child_frame_id,
                        "translation": [jnum(tr.x), jnum(tr.y), jnum(tr.z)],
                        "rotation": [jnum(rot.x), jnum(rot.y), jnum(rot.z), jnum(rot.w)],
                        "t": now,
                    })
        if self.w_request is not None:
            for m in self.r_reply.take(N=100):
                if isinstance(m, TriggerResponse):
                    self.on_reply(m, now)

    def on_reply(self, m, now):
        if m.client_guid != self.client_guid:
            return  # a reply to some other client
        call = self.call
        if call is not None and m.seq == call["seq"]:
            call["reply"] = {"seq": m.seq, "success": bool(m.success), "message": m.message,
                             "seconds": now - call["t_sent"], "t": now,
                             "matched_before_send": call["matched"]}
        else:
            self.result["late_replies"].append({"seq": m.seq, "success": bool(m.success),
                                                "message": m.message, "t": now})

    def track_matches(self):
        now = mono()
        for k, v in self.ep.matched().items():
            if v and k not in self.result["matched_at"]:
                self.result["matched_at"][k] = now - self.t0

    # -- main loop -----------------------------------------------------------
    def run(self):
        a = self.args
        t0 = self.t0
        end = t0 + a.duration
        hard_end = (end + (a.calls + 1) * a.call_timeout + a.empty_triggers * 1.0
                    + a.wait_match + 5.0)
        if self.w_tf_static is not None:
            self.publish_tf_static()
        # image publishing starts once the image writer matched (or wait_match)
        pub_start = None
        next_pub = None
        i = 0
        period = 1.0 / a.rate if a.rate > 0 else None
        # service calls, one after another
        self.call = None
        calls_done = 0
        call_wait_since = None
        # empty triggers
        empties_done = 0
        next_empty = None
        empty_wait_since = None
        last_match_check = 0.0

        while True:
            now = mono()
            if now >= hard_end:
                self.result["errors"].append("hard time limit reached")
                break
            calls_pending = calls_done < a.calls
            empties_pending = empties_done < a.empty_triggers
            if now >= end and not calls_pending and not empties_pending:
                break
            if now - last_match_check > 0.1:
                self.track_matches()
                last_match_check = now

            # frames
            if pub_start is None and period is not None:
                if (self.ep.writer_matched(self.w_image_key())
                        or now - t0 >= min(a.wait_match, 0.5 * a.duration)):
                    pub_start = now
                    next_pub = now
            if next_pub is not None and now >= next_pub:
                self.publish_frame(i)
                i += 1
                next_pub += period
                if next_pub < mono():      # fell behind: do not burst
                    next_pub = mono() + period

            # service calls
            if calls_pending and now - t0 >= a.trigger_after:
                if self.call is None:
                    if call_wait_since is None:
                        call_wait_since = now
                    ready = (self.ep.writer_matched(T_REQUEST, ever=False)
                             and self.ep.reader_matched(T_REPLY, ever=False))
                    if ready and "service_ready_at" not in self.result:
                        self.result["service_ready_at"] = now - t0
                    settled = ready and now - t0 - self.result["service_ready_at"] >= a.match_settle
                    if settled or now - call_wait_since >= a.call_timeout:
                        seq = calls_done + 1
                        self.call = {"seq": seq, "t_sent": mono(), "matched": ready,
                                     "reply": None}
                        self.w_request.write(TriggerRequest(self.client_guid, seq, 0))
                else:
                    c = self.call
                    if c["reply"] is not None or now - c["t_sent"] >= a.call_timeout:
                        rec = c["reply"] or {"seq": c["seq"], "timeout": True,
                                             "seconds": now - c["t_sent"],
                                             "matched_before_send": c["matched"]}
                        rec["t_request"] = c["t_sent"]
                        self.result["trigger_replies"].append(rec)
                        self.call = None
                        calls_done += 1
                        call_wait_since = None

            # std_msgs/Empty triggers, 1 s apart
            if empties_pending and now - t0 >= a.trigger_after:
                if next_empty is None:
                    if empty_wait_since is None:
                        empty_wait_since = now
                    ready = self.ep.writer_matched(T_TRIGGER, ever=False)
                    if ready or now - empty_wait_since >= a.call_timeout:
                        next_empty = now + (a.match_settle if ready else 0.0)
                elif now >= next_empty:
                    self.w_trigger.write(Empty(0))
                    self.result["empty_triggers"].append(
                        {"t": mono(), "matched": self.ep.writer_matched(T_TRIGGER, ever=False)})
                    empties_done += 1
                    next_empty += 1.0

            self.drain()
            # sleep until the next thing to do, waking up on data
            deadline = now + 0.05
            if next_pub is not None:
                deadline = min(deadline, next_pub)
            if next_empty is not None and empties_done < a.empty_triggers:
                deadline = min(deadline, next_empty)
            self.ep.wait(deadline - mono())

        # linger for late outputs (the pose of the last image, late replies)
        linger_end = mono() + a.linger
        while mono() < linger_end:
            self.drain()
            self.ep.wait(min(0.05, linger_end - mono()))
        self.drain()
        self.track_matches()
        self.finish()
        return self.result

    def w_image_key(self):
        return T_IMAGE if self.transport == "raw" else T_IMAGE_COMPRESSED

    def finish(self):
        stamps = set(self.published_t)
        v = []
        for n, m in enumerate(self.pose_msgs):
            v += validate_pose("poses", n, m, stamps)
        for n, m in enumerate(self.initialpose_msgs):
            v += validate_pose("initialposes", n, m, stamps)
        self.result["violations"] = v
        self.result["matched"] = self.ep.matched()
        self.result["incompatible_qos"] = self.ep.incompatible_qos()
        self.result["t_end"] = mono()


# ---------------------------------------------------------------------------
# Fake node (stands in for posegnn-ros2 in the self-test; not a reference)
# ---------------------------------------------------------------------------
def fake_node(seconds):
    """Minimal stand-in: answers triggers with a pose of the next image,
    publishes a pose for every image whose index is a multiple of 3, and
    reports what it received through rt/diagnostics.  The pose of image 3
    carries a negative covariance entry on purpose (the self-test expects
    the peer to flag it)."""
    dp = DomainParticipant(int(os.environ.get("ROS_DOMAIN_ID", "0") or 0))
    ep = Endpoints(dp)
    r_img = ep.reader(T_IMAGE, T_IMAGE, Image, qos(False, 5))
    r_cimg = ep.reader(T_IMAGE_COMPRESSED, T_IMAGE_COMPRESSED, CompressedImage, qos(False, 5))
    r_info = ep.reader(T_CAMERA_INFO, T_CAMERA_INFO, CameraInfo, qos(False, 5))
    r_tfs = ep.reader(T_TF_STATIC, T_TF_STATIC, TFMessage, qos(True, 10, transient_local=True))
    r_tf = ep.reader(T_TF, T_TF, TFMessage, qos(True, 100, ignore_local=True))
    r_trig = ep.reader(T_TRIGGER, T_TRIGGER, Empty, qos(True, 10))
    r_req = ep.reader(T_REQUEST, T_REQUEST, TriggerRequest, qos(True, 10))
    w_pose = ep.writer(T_POSE, T_POSE, PoseWithCovarianceStamped, qos(True, 10, writer=True))
    w_init = ep.writer(T_INITIALPOSE, T_INITIALPOSE, PoseWithCovarianceStamped,
                       qos(True, 10, writer=True))
    w_diag = ep.writer(T_DIAGNOSTICS, T_DIAGNOSTICS, DiagnosticArray, qos(True, 10, writer=True))
    w_tf = ep.writer(T_TF, T_TF, TFMessage, qos(True, 100, writer=True))
    w_rep = ep.writer(T_REPLY, T_REPLY, TriggerResponse, qos(True, 10, writer=True))
    print("fake-node ready", flush=True)

    st = {}
    pending = []          # (guid, seq, t) service requests waiting for an image
    empties = 0
    end = mono() + seconds
    next_diag = mono() + 0.5

    def reset():  # a new peer run starts (image 0); tf_static came before it
        keep = st.get("tf_static", "")
        st.clear()
        st.update({"images": 0, "compressed": 0, "odom": 0, "tf_static": keep, "triggers": 0,
                   "requests": 0})

    reset()

    def check_image(m):
        known = {"rgb8": 3, "bgr8": 3, "mono8": 1}
        if m.encoding not in known:
            return False, f"unsupported encoding {m.encoding}"
        if m.step != m.width * known[m.encoding] or len(m.data) < m.height * m.step:
            return False, f"image data too short: {len(m.data)} < {m.height * m.step}"
        return True, "ok"

    def first_rgb(m):
        d = m.data
        if m.encoding == "rgb8":
            return f"{d[0]},{d[1]},{d[2]}"
        if m.encoding == "bgr8":
            return f"{d[2]},{d[1]},{d[0]}"
        return f"{d[0]}"

    def pose_for(stamp, bad_cov=False):
        cov = [0.0] * 36
        for k in range(6):
            cov[7 * k] = 0.01 * (k + 1)
        if bad_cov:
            cov[1] = -0.001
        s = math.sqrt(0.5)
        return PoseWithCovarianceStamped(
            header=Header(Time(*stamp), "map"),
            pose=PoseWithCovariance(Pose(Point(1.0, 2.0, 0.5), Quaternion(0.0, 0.0, s, s)), cov))

    def handle(stamp, ok, why):
        idx = image_index_of(stamp)
        served = False
        while pending:
            guid, seq, _ = pending.pop(0)
            w_rep.write(TriggerResponse(guid, seq, ok, f"{why} stamp={stamp[0]}.{stamp[1]:09d}"))
            served = True
        while st.get("empty_pending"):
            st["empty_pending"] -= 1
            served = True
        if ok and (served or (idx is not None and idx % 3 == 0)):
            msg = pose_for(stamp, bad_cov=(idx == 3))
            w_pose.write(msg)
            if served:
                w_init.write(msg)
            w_tf.write(TFMessage(transforms=[
                transform("map", "odom", stamp, (0.5, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0))]))

    while mono() < end:
        ep.wait(0.05)
        now = mono()
        for m in take(r_info, CameraInfo, 10):
            st["d"] = ",".join(f"{v:g}" for v in m.d)
            st["k"] = ",".join(f"{v:g}" for v in m.k)
            st["p"] = ",".join(f"{v:g}" for v in m.p)
            st["info_frame"] = m.header.frame_id
            st["distortion_model"] = m.distortion_model
            st["info_stamp"] = f"{m.header.stamp.sec}.{m.header.stamp.nanosec:09d}"
        for m in take(r_tfs, TFMessage, 10):
            st["tf_static"] = ";".join(
                f"{t.header.frame_id}->{t.child_frame_id}@{t.transform.translation.x:g},"
                f"{t.transform.translation.y:g},{t.transform.translation.z:g}"
                for t in m.transforms)
        for m in take(r_tf, TFMessage):
            for t in m.transforms:
                if t.header.frame_id == "odom":
                    st["odom"] += 1
                    st["odom_last"] = f"{t.header.stamp.sec}.{t.header.stamp.nanosec:09d}"
        for _m in take(r_trig, Empty, 10):
            st["triggers"] += 1
            st["empty_pending"] = st.get("empty_pending", 0) + 1
            empties += 1
        for m in take(r_req, TriggerRequest, 10):
            st["requests"] += 1
            st["last_seq"] = str(m.seq)
            pending.append((m.client_guid, m.seq, now))
        for m in take(r_img, Image, 5):
            stamp = (m.header.stamp.sec, m.header.stamp.nanosec)
            if image_index_of(stamp) == 0:
                reset()
            st["images"] += 1
            st.update({"encoding": m.encoding, "width": str(m.width), "height": str(m.height),
                       "step": str(m.step), "data_len": str(len(m.data)),
                       "frame_id": m.header.frame_id,
                       "last_stamp": f"{stamp[0]}.{stamp[1]:09d}"})
            ok, why = check_image(m)
            st["image_ok"] = str(ok)
            if ok:
                st["px0"] = first_rgb(m)
            handle(stamp, ok, why)
        for m in take(r_cimg, CompressedImage, 5):
            stamp = (m.header.stamp.sec, m.header.stamp.nanosec)
            if image_index_of(stamp) == 0:
                reset()
            st["compressed"] += 1
            d = bytes(m.data[:8])
            magic = ("jpeg" if d[:3] == b"\xff\xd8\xff" else
                     "png" if d[:8] == b"\x89PNG\r\n\x1a\n" else "unknown")
            ok = True
            why = "ok"
            try:
                PILImage = _pil()
                PILImage.open(io.BytesIO(bytes(m.data))).load()
            except Exception as e:  # corrupt image
                ok, why = False, f"decode failed: {type(e).__name__}"
            st.update({"format": m.format, "magic": magic, "data_len": str(len(m.data)),
                       "frame_id": m.header.frame_id, "image_ok": str(ok),
                       "last_stamp": f"{stamp[0]}.{stamp[1]:09d}"})
            handle(stamp, ok, why)
        # requests with no image for 3 s: fail them
        for item in list(pending):
            if now - item[2] > 3.0:
                pending.remove(item)
                w_rep.write(TriggerResponse(item[0], item[1], False, "no image"))
        if now >= next_diag:
            next_diag = now + 0.5
            vals = [KeyValue(k, str(v)) for k, v in sorted(st.items())]
            w_diag.write(DiagnosticArray(
                header=Header(Time(2000, 0), ""),
                status=[DiagnosticStatus(0, "posegnn: fake", "fake node", "selftest", vals)]))
    return 0


# ---------------------------------------------------------------------------
# Self-test
# ---------------------------------------------------------------------------
class _Cdr:
    """Independent little-endian plain-CDR writer for the wire checks."""

    def __init__(self):
        self.b = bytearray()

    def align(self, n):
        while len(self.b) % n:
            self.b.append(0)

    def prim(self, fmt, v):
        n = struct.calcsize("<" + fmt)
        self.align(n)
        self.b += struct.pack("<" + fmt, v)

    def string(self, s):
        raw = s.encode() + b"\0"
        self.prim("I", len(raw))
        self.b += raw

    def header(self, sec, nsec, frame):
        self.prim("i", sec)
        self.prim("I", nsec)
        self.string(frame)

    def bytes_(self):
        return b"\x00\x01\x00\x00" + bytes(self.b)


def wire_checks():
    """Compare cyclonedds-python's serialisation with hand-written CDR."""
    fails = []

    def check(name, sample, expected):
        got = sample.serialize(use_version_2=False)
        if got != expected:
            fails.append(f"{name}: serialisation differs\n  got {got.hex()}\n  exp {expected.hex()}")
        back = type(sample).deserialize(got)
        if back != sample:
            fails.append(f"{name}: round trip differs: {back} != {sample}")

    # std_srvs/Trigger request and reply with the 16-byte Cyclone header
    c = _Cdr()
    c.prim("Q", 0x0102030405060708)
    c.prim("q", 7)
    c.prim("B", 0)
    check("Trigger_Request", TriggerRequest(0x0102030405060708, 7, 0), c.bytes_())
    c = _Cdr()
    c.prim("Q", 0x0102030405060708)
    c.prim("q", 7)
    c.prim("?", True)
    c.string("pose ok")
    check("Trigger_Response", TriggerResponse(0x0102030405060708, 7, True, "pose ok"), c.bytes_())
    exp = TriggerResponse(0x0102030405060708, 7, True, "pose ok").serialize(use_version_2=False)
    if exp[4:20] != bytes.fromhex("0807060504030201" "0700000000000000"):
        fails.append("Trigger header bytes are not {guid LE, seq LE}")
    # std_msgs/Empty: one octet
    c = _Cdr()
    c.prim("B", 0)
    check("Empty", Empty(0), c.bytes_())
    # PoseWithCovarianceStamped, frame ids of two lengths to exercise padding
    for frame in ("map", "mapx"):
        cov = [float(k) for k in range(36)]
        m = PoseWithCovarianceStamped(
            Header(Time(1003, 250_000_000), frame),
            PoseWithCovariance(Pose(Point(1, 2, 3), Quaternion(0.1, 0.2, 0.3, 0.9)), cov))
        c = _Cdr()
        c.header(1003, 250_000_000, frame)
        for v in (1, 2, 3, 0.1, 0.2, 0.3, 0.9):
            c.prim("d", float(v))
        for v in cov:
            c.prim("d", v)
        check(f"PoseWithCovarianceStamped({frame})", m, c.bytes_())
    # Image
    m = Image(Header(Time(1000, 250_000_000), "camera_optical"), 2, 3, "rgb8", 0, 9,
              list(range(18)))
    c = _Cdr()
    c.header(1000, 250_000_000, "camera_optical")
    c.prim("I", 2)
    c.prim("I", 3)
    c.string("rgb8")
    c.prim("B", 0)
    c.prim("I", 9)
    c.prim("I", 18)
    c.b += bytes(range(18))
    check("Image", m, c.bytes_())
    # CompressedImage
    m = CompressedImage(Header(Time(1, 2), "c"), "jpeg", [0xFF, 0xD8, 0xFF])
    c = _Cdr()
    c.header(1, 2, "c")
    c.string("jpeg")
    c.prim("I", 3)
    c.b += b"\xff\xd8\xff"
    check("CompressedImage", m, c.bytes_())
    # CameraInfo
    ns = argparse.Namespace(camera=[525.0, 526.0, 320.0, 240.0], camera_frame="cam")
    m = camera_info_msg(ns, 640, 480, (1000, 250_000_000), [0.1, -0.2, 0.0, 0.0, 0.1])
    c = _Cdr()
    c.header(1000, 250_000_000, "cam")
    c.prim("I", 480)
    c.prim("I", 640)
    c.string("plumb_bob")
    c.prim("I", 5)
    for v in m.d:
        c.prim("d", v)
    for v in list(m.k) + list(m.r) + list(m.p):
        c.prim("d", v)
    c.prim("I", 0)
    c.prim("I", 0)
    for _ in range(4):
        c.prim("I", 0)
    c.prim("?", False)
    check("CameraInfo", m, c.bytes_())
    # TFMessage
    m = TFMessage([transform("odom", "base_link", (5, 6), (1, 2, 3), (0, 0, 0, 1)),
                   transform("map", "odom", (7, 8), (4, 5, 6), (0, 0, 1, 0))])
    c = _Cdr()
    c.prim("I", 2)
    for (parent, child, st, xyz, q) in (("odom", "base_link", (5, 6), (1, 2, 3), (0, 0, 0, 1)),
                                        ("map", "odom", (7, 8), (4, 5, 6), (0, 0, 1, 0))):
        c.header(st[0], st[1], parent)
        c.string(child)
        for v in list(xyz) + list(q):
            c.prim("d", float(v))
    check("TFMessage", m, c.bytes_())
    # DiagnosticArray
    m = DiagnosticArray(Header(Time(9, 1), ""), [
        DiagnosticStatus(2, "posegnn: relocalization", "stale", "cam0",
                         [KeyValue("a", "1"), KeyValue("bb", "")]),
        DiagnosticStatus(0, "x", "", "", [])])
    c = _Cdr()
    c.header(9, 1, "")
    c.prim("I", 2)
    c.prim("B", 2)
    c.string("posegnn: relocalization")
    c.string("stale")
    c.string("cam0")
    c.prim("I", 2)
    for k, v in (("a", "1"), ("bb", "")):
        c.string(k)
        c.string(v)
    c.prim("B", 0)
    c.string("x")
    c.string("")
    c.string("")
    c.prim("I", 0)
    check("DiagnosticArray", m, c.bytes_())
    # the fast write path patches bytes 4..12 of a header-first sample
    m = Image(Header(Time(1000, 250_000_000), "cam"), 1, 1, "mono8", 0, 1, [7])
    buf = bytearray(serialize_for_write(m))
    struct.pack_into("<iI", buf, 4, 1005, 250_000_000)
    back = Image.deserialize(bytes(buf))
    if (back.header.stamp.sec, back.header.stamp.nanosec) != (1005, 250_000_000) or back.data != [7]:
        fails.append("stamp patching of pre-serialised samples is wrong")
    # DDS type names
    names = {Image: "sensor_msgs::msg::dds_::Image_",
             TriggerRequest: "std_srvs::srv::dds_::Trigger_Request_",
             TriggerResponse: "std_srvs::srv::dds_::Trigger_Response_",
             Empty: "std_msgs::msg::dds_::Empty_"}
    for t, n in names.items():
        if t.__idl_typename__ != n:
            fails.append(f"type name {t.__idl_typename__} != {n}")
    # validation catches what nav2 rejects
    bad = PoseWithCovarianceStamped(Header(Time(1000, 250_000_000), ""), PoseWithCovariance(
        Pose(Point(float("nan"), 0, 0), Quaternion(0, 0, 0, 0.9)), [-1.0] + [0.0] * 35))
    v = validate_pose("poses", 0, bad, {(1001, 250_000_000)})
    wanted = ["position.x is not finite", "covariance[0] = -1.0", "unit quaternion",
              "frame_id is empty", "not the stamp of any published image"]
    for w in wanted:
        if not any(w in s for s in v):
            fails.append(f"validate_pose misses '{w}': {v}")
    return fails


def run_peer_subprocess(extra, out, timeout):
    cmd = [sys.executable, os.path.abspath(__file__), "--out", out] + extra
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    if p.returncode != 0:
        raise RuntimeError(f"peer {' '.join(extra)} exited {p.returncode}:\n{p.stderr[-3000:]}")
    with open(out) as f:
        return json.load(f)


def selftest(args):
    t_start = mono()
    # a domain of its own unless the caller chose one (keeps off a real node on 0)
    os.environ.setdefault("ROS_DOMAIN_ID", "42")
    fails = wire_checks()
    if fails:
        print("\n".join(fails))
        print("FAIL (wire checks)")
        return 1
    print("wire checks: ok", flush=True)

    tmp = tempfile.mkdtemp(prefix="peer-selftest-")
    # frames: the redkitchen fixtures if present, else two generated JPEGs
    fixture = "/work/shared/data/fixtures/redkitchen-40/seq-01"
    files = [os.path.join(fixture, f"frame-0000{n}.color.jpg") for n in ("00", "20")]
    if not all(os.path.exists(f) for f in files):
        PILImage = _pil()
        files = []
        for n in range(2):
            w, h, rgb = synthetic_rgb(160, 120)
            path = os.path.join(tmp, f"frame{n}.jpg")
            PILImage.frombytes("RGB", (w, h), rgb).rotate(90 * n).save(path, quality=95)
            files.append(path)
    PILImage = _pil()
    px0 = []
    for f in files:
        im = PILImage.open(f).convert("RGB")
        px0.append(im.getpixel((0, 0)))
    mono0 = PILImage.open(files[0]).convert("L").getpixel((0, 0))

    node = subprocess.Popen([sys.executable, os.path.abspath(__file__), "--fake-node",
                             "--fake-node-seconds", "120"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = node.stdout.readline()
        if "ready" not in line:
            raise RuntimeError(f"fake node did not start: {line!r} {node.stderr.read()[-2000:]}")
        fails += selftest_runs(tmp, files, px0, mono0)
    except Exception:
        fails.append(traceback.format_exc())
    finally:
        node.terminate()
        try:
            node.wait(timeout=5)
        except subprocess.TimeoutExpired:
            node.kill()
    if fails:
        print("\n".join(fails))
        print(f"FAIL ({len(fails)} problems, {mono() - t_start:.1f} s)")
        return 1
    print(f"OK ({mono() - t_start:.1f} s)")
    return 0


def _last_diag(res):
    for d in reversed(res["diagnostics"]):
        for s in d["status"]:
            if s["name"] == "posegnn: fake":
                return s["values"]
    return {}


def selftest_runs(tmp, files, px0, mono0):
    fails = []

    def need(cond, what):
        if not cond:
            fails.append(what)

    def stage_a():
        # A: raw rgb8, two service calls, tf_static and odom tf
        out = os.path.join(tmp, "a.json")
        r = run_peer_subprocess(
            ["--frames"] + files + ["--rate", "5", "--duration", "4", "--calls", "2",
                                    "--trigger-after", "1", "--call-timeout", "5",
                                    "--tf-static", "base_link camera_optical 0.1 0 0.2 -0.5 0.5 -0.5 0.5",
                                    "--tf-static", "base_link imu 0 0 0 0 0 0 1",
                                    "--odom-tf", "1 2 0 0 0 0 1", "--camera", "500,501,319.5,239.5"],
            out, 60)
        print(f"run A: {len(r['published'])} published, {len(r['poses'])} poses, "
              f"{len(r['trigger_replies'])} replies, matched {r['matched']}", flush=True)
        need(len(r["published"]) >= 12, f"A: too few published: {len(r['published'])}")
        need(r["published"][0]["stamp"] == [1000, 250_000_000], "A: first stamp")
        need(r["published"][1]["file"] == files[1], "A: round robin")
        need(all(r["matched"].values()), f"A: not all matched: {r['matched']}")
        reps = r["trigger_replies"]
        need(len(reps) == 2 and all(x.get("success") for x in reps), f"A: replies {reps}")
        need(all("stamp=10" in x.get("message", "") for x in reps), f"A: reply messages {reps}")
        need(all(0 <= x.get("seconds", -1) < 2 for x in reps), f"A: reply times {reps}")
        need([x.get("seq") for x in reps] == [1, 2], f"A: seqs {reps}")
        need(len(r["initialposes"]) >= 2, f"A: initialposes {len(r['initialposes'])}")
        need(len(r["poses"]) >= 4, f"A: poses {len(r['poses'])}")
        need(all(p["after_image_s"] is not None and 0 <= p["after_image_s"] < 2 for p in r["poses"]),
             "A: after_image_s")
        need(all(p["frame_id"] == "map" for p in r["poses"]), "A: pose frame")
        need(abs(r["poses"][0]["orientation"][3] - math.sqrt(0.5)) < 1e-12, "A: pose orientation")
        bad = [v for v in r["violations"] if "covariance[1] = -0.001" in v]
        idx3 = [n for n, p in enumerate(r["poses"] + r["initialposes"])
                if p["stamp"] == [1003, 250_000_000]]
        need(len(bad) == len(idx3) and len(bad) >= 1 and len(r["violations"]) == len(bad),
             f"A: violations {r['violations']} (image 3 poses at {idx3})")
        need(len(r["tf"]) >= 4 and all(t["frame_id"] == "map" and t["child_frame_id"] == "odom"
                                       for t in r["tf"]), f"A: tf {r['tf'][:3]}")
        d = _last_diag(r)
        need(d.get("encoding") == "rgb8" and d.get("image_ok") == "True", f"A: diag image {d}")
        need(d.get("width") == "640" and d.get("step") == str(640 * 3), f"A: diag geometry {d}")
        need(d.get("px0") in {"%d,%d,%d" % p for p in px0}, f"A: px0 {d.get('px0')} vs {px0}")
        need(d.get("k") == "500,0,319.5,0,501,239.5,0,0,1", f"A: k {d.get('k')}")
        need(d.get("p") == "500,0,319.5,0,0,501,239.5,0,0,0,1,0", f"A: p {d.get('p')}")
        need(d.get("d") == "0,0,0,0,0" and d.get("distortion_model") == "plumb_bob", f"A: d {d}")
        need(d.get("info_frame") == "camera_optical" and d.get("frame_id") == "camera_optical",
             f"A: frames {d}")
        need(d.get("info_stamp") == d.get("last_stamp"), f"A: info stamp {d}")
        need(d.get("tf_static") == "base_link->camera_optical@0.1,0,0.2;base_link->imu@0,0,0",
             f"A: tf_static {d.get('tf_static')}")
        need(int(d.get("odom", 0)) >= 10 and d.get("odom_last") == d.get("last_stamp"),
             f"A: odom {d}")
        need(d.get("requests") == "2", f"A: requests {d.get('requests')}")

    def stage_b():
        # B: compressed transport, std_msgs/Empty triggers
        out = os.path.join(tmp, "b.json")
        r = run_peer_subprocess(["--frames"] + files + [
            "--transport", "compressed", "--rate", "5", "--duration", "3", "--empty-triggers", "2",
            "--trigger-after", "0.5"], out, 60)
        print(f"run B: {len(r['published'])} published, {len(r['poses'])} poses, "
              f"{len(r['empty_triggers'])} empty triggers", flush=True)
        d = _last_diag(r)
        need(len(r["empty_triggers"]) == 2 and all(e["matched"] for e in r["empty_triggers"]),
             f"B: empties {r['empty_triggers']}")
        need(d.get("triggers") == "2", f"B: node saw triggers {d.get('triggers')}")
        need(d.get("magic") == "jpeg" and d.get("format") == "jpeg" and d.get("image_ok") == "True",
             f"B: diag {d}")
        need(d.get("data_len") == str(os.path.getsize(files[int(d.get("last_stamp", "1000.")
                                                                   .split(".")[0]) % 2])),
             f"B: compressed size {d}")
        need(len(r["initialposes"]) == 2, f"B: initialposes {len(r['initialposes'])}")

    def stage_c():
        # C: mono8 + bgr8 quick runs
        for enc, expect in (("mono8", str(mono0)), ("bgr8", None)):
            out = os.path.join(tmp, f"c-{enc}.json")
            r = run_peer_subprocess(["--frames", files[0], "--encoding", enc, "--duration", "1.5",
                                     "--linger", "0.6"], out, 60)
            d = _last_diag(r)
            need(d.get("encoding") == enc and d.get("image_ok") == "True", f"C {enc}: {d}")
            if expect is not None:
                need(d.get("px0") == expect and d.get("step") == "640", f"C {enc}: px0/step {d}")
            else:
                need(d.get("px0") == "%d,%d,%d" % px0[0], f"C {enc}: px0 {d.get('px0')} {px0[0]}")

    def stage_d():
        # D: malformed input
        for mode in ("short-data", "unknown-encoding", "distortion", "corrupt-jpeg"):
            out = os.path.join(tmp, f"d-{mode}.json")
            r = run_peer_subprocess(["--frames", files[0], "--bad", mode, "--duration", "2",
                                     "--calls", "1", "--trigger-after", "0.5",
                                     "--call-timeout", "5"], out, 60)
            d = _last_diag(r)
            reps = r["trigger_replies"]
            print(f"run D {mode}: replies {reps}", flush=True)
            need(len(reps) == 1 and "timeout" not in reps[0], f"D {mode}: replies {reps}")
            need(all(p.get("bad") == mode for p in r["published"]), f"D {mode}: published marks")
            if mode == "short-data":
                need(reps and reps[0]["success"] is False and "too short" in reps[0]["message"],
                     f"D {mode}: {reps}")
                need(r["published"][0]["data_len"] == 640 * 3 * 480 // 2, f"D {mode}: length")
            elif mode == "unknown-encoding":
                need(reps and reps[0]["success"] is False and "yuv422" in reps[0]["message"],
                     f"D {mode}: {reps}")
            elif mode == "distortion":
                need(d.get("d") == "0,0,0,0,0.1", f"D {mode}: d {d.get('d')}")
                need(reps and reps[0]["success"] is True, f"D {mode}: {reps}")
            else:
                need(r["published"][0]["transport"] == "compressed", f"D {mode}: transport")
                need(reps and reps[0]["success"] is False and "decode failed" in reps[0]["message"],
                     f"D {mode}: {reps}")
                need({p["data_len"] for p in r["published"]} == {8192, 8196}, f"D {mode}: sizes")

    def stage_e():
        # E: nothing listening on the service -> bounded timeout, still exit 0
        out = os.path.join(tmp, "e.json")
        t = mono()
        # a domain no one else uses: the call must time out, not hang
        env_domain = os.environ.get("ROS_DOMAIN_ID")
        lonely = (int(env_domain or 0) + 35) % 233
        os.environ["ROS_DOMAIN_ID"] = str(lonely)
        try:
            r = run_peer_subprocess(["--duration", "1", "--calls", "1", "--trigger-after", "0.2",
                                     "--call-timeout", "1", "--linger", "0.2", "--rate", "2"],
                                    out, 30)
        finally:
            if env_domain is None:
                del os.environ["ROS_DOMAIN_ID"]
            else:
                os.environ["ROS_DOMAIN_ID"] = env_domain
        need(r["trigger_replies"] and r["trigger_replies"][0].get("timeout") is True,
             f"E: {r['trigger_replies']}")
        need(r["domain_id"] == lonely and not any(r["matched"].values()), f"E: {r['matched']}")
        need(mono() - t < 8, f"E: took {mono() - t:.1f} s")
    for stage in (stage_a, stage_b, stage_c, stage_d, stage_e):
        try:
            stage()
        except Exception:
            fails.append(f"{stage.__name__}: {traceback.format_exc()}")
    return fails


# ---------------------------------------------------------------------------
# CLI
# ---------------------------------------------------------------------------
def build_parser():
    p = argparse.ArgumentParser(
        description="ROS 2 (Cyclone DDS) test peer for posegnn-ros2; see tests/ros2/README.md")
    p.add_argument("--out", help="result JSON file (required unless --selftest)")
    p.add_argument("--frames", nargs="+", default=[], metavar="F",
                   help="colour image files, published round-robin (default: a synthetic "
                        "640x480 gradient)")
    p.add_argument("--transport", choices=["raw", "compressed"], default="raw")
    p.add_argument("--encoding", choices=["rgb8", "bgr8", "mono8"], default="rgb8")
    p.add_argument("--compressed-format", default=None,
                   help="CompressedImage.format (default: 'jpeg' or 'png' from the file)")
    p.add_argument("--camera", type=lambda s: parse_floats(s, 4, "--camera"),
                   default=[525.0, 525.0, 320.0, 240.0], metavar="fx,fy,cx,cy")
    p.add_argument("--distortion", type=lambda s: parse_floats(s, 5, "--distortion"),
                   default=[0.0] * 5, metavar="d0,d1,d2,d3,d4")
    p.add_argument("--camera-frame", default="camera_optical")
    p.add_argument("--rate", type=float, default=5.0, help="images per second")
    p.add_argument("--duration", type=float, default=10.0, help="seconds to run")
    p.add_argument("--image-reliability", choices=["best_effort", "reliable"],
                   default="best_effort", help="QoS of the image and camera_info writers")
    p.add_argument("--calls", type=int, default=0, help="Trigger service calls to make")
    p.add_argument("--trigger-after", type=float, default=2.0)
    p.add_argument("--call-timeout", type=float, default=10.0)
    p.add_argument("--empty-triggers", type=int, default=0,
                   help="std_msgs/Empty messages to publish on rt/posegnn/trigger, 1 s apart")
    p.add_argument("--bad", choices=["short-data", "unknown-encoding", "distortion",
                                     "corrupt-jpeg"], default=None)
    p.add_argument("--tf-static", action="append", default=[],
                   metavar="'parent child x y z qx qy qz qw'")
    p.add_argument("--odom-tf", type=lambda s: parse_floats(s, 7, "--odom-tf"), default=None,
                   metavar="'x y z qx qy qz qw'")
    p.add_argument("--wait-match", type=float, default=5.0,
                   help="wait at most this long (and at most half of --duration) for the image "
                        "writer to match before publishing images anyway")
    p.add_argument("--match-settle", type=float, default=0.5,
                   help="after the service endpoints matched, wait this long before calling")
    p.add_argument("--linger", type=float, default=1.0,
                   help="keep reading this long after the last action")
    p.add_argument("--selftest", action="store_true",
                   help="loopback self-test against a built-in fake node; prints OK")
    p.add_argument("--fake-node", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--fake-node-seconds", type=float, default=60.0, help=argparse.SUPPRESS)
    return p


def main(argv=None):
    p = build_parser()
    args = p.parse_args(argv)
    if args.fake_node:
        return fake_node(args.fake_node_seconds)
    if args.selftest:
        return selftest(args)
    if not args.out:
        p.error("--out is required")
    for name in ("rate", "duration", "call_timeout", "trigger_after", "linger", "wait_match"):
        if getattr(args, name) < 0:
            p.error(f"--{name.replace('_', '-')} must be >= 0")
    for f in args.frames:
        if not os.path.isfile(f):
            p.error(f"no such frame file: {f}")
    for spec in args.tf_static:
        parts = spec.split()
        try:
            ok = len(parts) == 9 and all(math.isfinite(float(v)) for v in parts[2:])
        except ValueError:
            ok = False
        if not ok:
            p.error(f"--tf-static needs 'parent child x y z qx qy qz qw', got {spec!r}")
    peer = Peer(args)
    res = peer.run()
    tmp = args.out + ".tmp"
    with open(tmp, "w") as f:
        json.dump(res, f, indent=1, allow_nan=False)
    os.replace(tmp, args.out)
    print(f"peer: {len(res['published'])} images published, {len(res['poses'])} poses, "
          f"{len(res['trigger_replies'])} trigger replies, {len(res['violations'])} violations "
          f"-> {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
