"""ROS 2 as rmw_zenoh_cpp speaks it over Zenoh (0.2.4+ on Jazzy, Kilted): pure parts, no I/O.

Types, RIHS01 type hashes and CDR come from ``rosbags`` (its Jazzy message definitions);
the ``std_srvs/srv/Trigger`` pair, which rosbags lacks, is registered from its ``.srv`` text
the way rosidl generates a service (``_Request``, ``_Response``, ``_Event`` and the service
struct). Key expressions, liveliness tokens, QoS text, attachments and GIDs follow
rmw_zenoh_cpp's design (docs/design.md of ros2/rmw_zenoh). Stamps are passed in: nothing
here reads a clock.

The per-pose messages (``PoseStamped`` and a one-transform ``TFMessage``) have a fast
encoder, :class:`PoseCdr`, that packs precompiled layouts; a test proves it byte-identical to
rosbags' serializer, which stays the reference (and encodes everything else).
"""

from __future__ import annotations

import math
import struct
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import xxhash
from rosbags.interfaces import Nodetype
from rosbags.interfaces.typing import FieldDesc, Typesdict
from rosbags.serde import SerdeError
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.store import Typestore
from rosbags.typesys.stores.ros2_jazzy import (
    builtin_interfaces__msg__Time as Time,
)
from rosbags.typesys.stores.ros2_jazzy import (
    diagnostic_msgs__msg__DiagnosticArray as DiagnosticArray,
)
from rosbags.typesys.stores.ros2_jazzy import (
    diagnostic_msgs__msg__DiagnosticStatus as DiagnosticStatus,
)
from rosbags.typesys.stores.ros2_jazzy import (
    diagnostic_msgs__msg__KeyValue as KeyValue,
)
from rosbags.typesys.stores.ros2_jazzy import (
    geometry_msgs__msg__Point as Point,
)
from rosbags.typesys.stores.ros2_jazzy import (
    geometry_msgs__msg__Pose as Pose,
)
from rosbags.typesys.stores.ros2_jazzy import (
    geometry_msgs__msg__PoseStamped as PoseStamped,
)
from rosbags.typesys.stores.ros2_jazzy import (
    geometry_msgs__msg__Quaternion as RosQuaternion,
)
from rosbags.typesys.stores.ros2_jazzy import (
    geometry_msgs__msg__Transform as Transform,
)
from rosbags.typesys.stores.ros2_jazzy import (
    geometry_msgs__msg__TransformStamped as TransformStamped,
)
from rosbags.typesys.stores.ros2_jazzy import (
    geometry_msgs__msg__Vector3 as RosVector3,
)
from rosbags.typesys.stores.ros2_jazzy import (
    std_msgs__msg__Header as Header,
)
from rosbags.typesys.stores.ros2_jazzy import (
    tf2_msgs__msg__TFMessage as TFMessage,
)

from ..contract.calibration import AnyHoming
from ..contract.payloads import CommandResult, Status, VerifyResult
from ..core.homing import OutputPose
from ..core.rotations import matrix_to_quat
from ..core.samples import Sample, check_pose

StaticTransform = TransformStamped
"""One transform of /tf_static (a rosbags ``geometry_msgs/msg/TransformStamped``)."""

POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"
DIAGNOSTIC_ARRAY = "diagnostic_msgs/msg/DiagnosticArray"
TRIGGER = "std_srvs/srv/Trigger"
TRIGGER_SRV = """\
---
bool success   # indicate successful run of triggered service
string message # informational, e.g. for error messages
"""
"""``std_srvs/srv/Trigger.srv``, as the std_srvs package ships it."""

_SERVICE_EVENT_INFO = "service_msgs/msg/ServiceEventInfo"
_MESSAGES = (POSE_STAMPED, TF_MESSAGE, DIAGNOSTIC_ARRAY, _SERVICE_EVENT_INFO)


# --- type store -------------------------------------------------------------------------


def _idl_form(desc: FieldDesc) -> FieldDesc:
    """A ``.msg`` field as rosidl's IDL has it: ``char`` is ``uint8`` there (rosidl_adapter).

    The RIHS01 hash is taken over the IDL form; rosbags keeps ``char`` as written (as in
    ``ServiceEventInfo.client_gid``, which every service hash references).
    """
    if desc[0] == Nodetype.BASE:
        name, size = desc[1]
        return (Nodetype.BASE, ("uint8", size)) if name == "char" else desc
    if desc[0] in (Nodetype.ARRAY, Nodetype.SEQUENCE):
        inner, count = desc[1]
        inner_form = _idl_form(inner)
        assert inner_form[0] in (Nodetype.BASE, Nodetype.NAME)
        return (desc[0], (inner_form, count))
    return desc


def _referenced(desc: FieldDesc) -> list[str]:
    if desc[0] == Nodetype.NAME:
        return [desc[1]]
    if desc[0] in (Nodetype.ARRAY, Nodetype.SEQUENCE):
        return _referenced(desc[1][0])
    return []


def _closure(source: Typesdict, roots: Iterable[str]) -> Typesdict:
    """``roots`` and every type they reference, in their IDL form."""
    found: Typesdict = {}
    todo = list(roots)
    while todo:
        name = todo.pop()
        if name in found:
            continue
        constants, fields = source[name]
        found[name] = (constants, [(field, _idl_form(desc)) for field, desc in fields])
        todo.extend(ref for _, desc in fields for ref in _referenced(desc))
    return found


def service_types(name: str, srv_text: str) -> Typesdict:
    """The four types rosidl generates for the service ``pkg/srv/Name`` from its ``.srv``."""
    package, _, short = name.partition("/srv/")
    request_text, _, response_text = ("\n" + srv_text).partition("\n---")
    req, resp, event = (
        f"{package}/srv/{short}_{part}" for part in ("Request", "Response", "Event")
    )
    halves: Typesdict = {}
    for full, text in ((req, request_text), (resp, response_text)):
        parsed = get_types_from_msg(text, f"{package}/msg/{full.rsplit('/', 1)[1]}")
        ((constants, fields),) = parsed.values()
        # rosidl gives an empty structure this one member (and so does the IDL it writes)
        halves[full] = (
            constants,
            fields or [("structure_needs_at_least_one_member", (Nodetype.BASE, ("uint8", 0)))],
        )
    halves[event] = (
        [],
        [
            ("info", (Nodetype.NAME, _SERVICE_EVENT_INFO)),
            ("request", (Nodetype.SEQUENCE, ((Nodetype.NAME, req), 1))),
            ("response", (Nodetype.SEQUENCE, ((Nodetype.NAME, resp), 1))),
        ],
    )
    halves[name] = (
        [],
        [
            ("request_message", (Nodetype.NAME, req)),
            ("response_message", (Nodetype.NAME, resp)),
            ("event_message", (Nodetype.NAME, event)),
        ],
    )
    return halves


def build_typestore() -> Typestore:
    """A store of the types this node uses: Jazzy's definitions, plus std_srvs Trigger."""
    jazzy = get_typestore(Stores.ROS2_JAZZY)
    store = get_typestore(Stores.EMPTY)
    store.register(_closure(jazzy.fielddefs, _MESSAGES))
    store.register(service_types(TRIGGER, TRIGGER_SRV))
    return store


TYPESTORE = build_typestore()


def type_hash(type_name: str) -> str:
    """The RIHS01 hash of a message or service type (``RIHS01_<64 hex>``)."""
    return TYPESTORE.hash_rihs01(type_name)


def dds_type_name(type_name: str) -> str:
    """``geometry_msgs/msg/PoseStamped`` -> ``geometry_msgs::msg::dds_::PoseStamped_``."""
    package, kind, short = type_name.split("/")
    return f"{package}::{kind}::dds_::{short}_"


def serialize(message: object, type_name: str) -> bytes:
    """CDR (little endian, with its 4-byte encapsulation header) by rosbags."""
    return bytes(TYPESTORE.serialize_cdr(message, type_name, little_endian=True))


# --- graph: QoS, key expressions, liveliness tokens, GIDs ---------------------------------


@dataclass(frozen=True)
class Qos:
    """The QoS of an entity; deadline, lifespan and liveliness stay at rmw_zenoh's defaults."""

    depth: int = 10
    """keep last ``depth``"""
    transient_local: bool = False
    reliable: bool = True

    def text(self) -> str:
        """The token's QoS component, each field empty at rmw_zenoh's default (reliable,
        volatile, keep last 42, infinite deadline and lifespan, automatic liveliness):
        ``<rel>:<dur>:<hist>,<depth>:<deadline s>,<ns>:<lifespan s>,<ns>:<liveliness>,<s>,<ns>``."""
        reliability = "" if self.reliable else "2"
        durability = "1" if self.transient_local else ""
        depth = "" if self.depth == 42 else str(self.depth)
        return f"{reliability}:{durability}:,{depth}:,:,:,,"


EntityKind = Literal["MP", "MS", "SS"]


@dataclass(frozen=True)
class Endpoint:
    """A publisher (``MP``), subscription (``MS``) or service server (``SS``) of the node."""

    kind: EntityKind
    name: str
    """fully qualified topic or service name, e.g. ``/tracker_homing/vive1/pose``"""
    type_name: str
    qos: Qos


@dataclass(frozen=True)
class NodeName:
    """A node as the graph names it."""

    name: str
    namespace: str = "/"
    enclave: str = "/"


def mangle(component: str) -> str:
    """A token component: every ``/`` becomes ``%``."""
    return component.replace("/", "%")


def data_key(domain: int, endpoint: Endpoint) -> str:
    """``<domain>/<name without outer '/'>/<dds type>/<hash>``: where samples and queries go."""
    name = endpoint.name.strip("/")
    return f"{domain}/{name}/{dds_type_name(endpoint.type_name)}/{type_hash(endpoint.type_name)}"


def node_token(domain: int, zid: str, node: NodeName, node_id: int = 0) -> str:
    """``@ros2_lv/<domain>/<zid>/<node id>/<node id>/NN/<enclave>/<namespace>/<name>``."""
    return "/".join(
        [
            "@ros2_lv",
            str(domain),
            zid,
            str(node_id),
            str(node_id),
            "NN",
            mangle(node.enclave),
            mangle(node.namespace),
            mangle(node.name),
        ]
    )


def endpoint_token(
    domain: int, zid: str, node: NodeName, entity_id: int, endpoint: Endpoint, node_id: int = 0
) -> str:
    """The node's token with the entity's id and kind, then ``/<name>/<dds type>/<hash>/<qos>``."""
    parts = node_token(domain, zid, node, node_id).split("/")
    parts[4], parts[5] = str(entity_id), endpoint.kind
    parts += [
        mangle(endpoint.name),
        dds_type_name(endpoint.type_name),
        type_hash(endpoint.type_name),
        endpoint.qos.text(),
    ]
    return "/".join(parts)


def gid_of(token: str) -> bytes:
    """The entity's GID: XXH3-128 of its liveliness token, as a little-endian u128."""
    return xxhash.xxh3_128_intdigest(token.encode()).to_bytes(16, "little")


# --- attachments ------------------------------------------------------------------------

_ATTACHMENT = struct.Struct("<qqB16s")
ATTACHMENT_SIZE = _ATTACHMENT.size  # 33


@dataclass(frozen=True)
class Attachment:
    """What every sample, request and reply carries: sequence number, source time, GID."""

    sequence_number: int
    source_timestamp_ns: int
    """Unix time [ns]"""
    source_gid: bytes


def encode_attachment(sequence_number: int, source_timestamp_ns: int, gid: bytes) -> bytes:
    """``i64 seq, i64 Unix ns, varint(16), 16 GID bytes`` (rmw_zenoh_cpp 0.2.4 and later)."""
    return _ATTACHMENT.pack(sequence_number, source_timestamp_ns, 16, gid)


def decode_attachment(data: bytes) -> Attachment | None:
    """The attachment of a request, or None when it is not one of the current format."""
    if len(data) != ATTACHMENT_SIZE:
        return None
    seq, stamp, length, gid = _ATTACHMENT.unpack(data)
    if length != 16:
        return None
    return Attachment(seq, stamp, gid)


# --- messages ---------------------------------------------------------------------------

ROS2_BAD_CDR = "ros2_bad_cdr"
"""The reject reason of an input sample whose bytes are not a ``PoseStamped`` in CDR."""


def pose_stamped_sample(cdr: bytes, seq: int | None = None) -> Sample | str:
    """The raw sample of a ``geometry_msgs/msg/PoseStamped`` in CDR (either byte order): its
    pose (p_b [m], q_b,tr) with the header stamp as ``stamp`` [s] (none when the stamp is
    zero, i.e. unset: the receive time is taken) and ``seq``; or the reject reason:
    :data:`ROS2_BAD_CDR`, or one of :func:`~tracker_homing.core.samples.check_pose`'s."""
    try:
        message: Any = TYPESTORE.deserialize_cdr(cdr, POSE_STAMPED)  # the store's own class
    except SerdeError:
        return ROS2_BAD_CDR
    time = message.header.stamp
    stamp = None if time.sec == 0 and time.nanosec == 0 else time.sec + time.nanosec * 1e-9
    p, q = message.pose.position, message.pose.orientation
    return check_pose((p.x, p.y, p.z), (q.w, q.x, q.y, q.z), stamp, seq)


_INT32 = 2**31


def ros_time(stamp_s: float) -> tuple[int, int]:
    """``(sec, nanosec)`` of a Unix time [s], to the nearest nanosecond.

    Raises ValueError outside ``builtin_interfaces/Time`` (int32 seconds, years 1901-2038).
    """
    sec = math.floor(stamp_s)
    nanosec = round((stamp_s - sec) * 1e9)  # stamp_s - sec is exact (Sterbenz)
    if nanosec == 1_000_000_000:
        sec, nanosec = sec + 1, 0
    if not -_INT32 <= sec < _INT32:
        raise ValueError(f"stamp {stamp_s!r} s does not fit builtin_interfaces/Time")
    return sec, nanosec


def _header(stamp_s: float, frame_id: str) -> Header:
    sec, nanosec = ros_time(stamp_s)
    return Header(stamp=Time(sec=sec, nanosec=nanosec), frame_id=frame_id)


def pose_stamped(pose: OutputPose, frame_id: str) -> PoseStamped:
    """The ``PoseStamped`` of an output pose (position [m], orientation x, y, z, w)."""
    w, x, y, z = pose.orientation
    return PoseStamped(
        header=_header(pose.stamp, frame_id),
        pose=Pose(position=Point(*pose.position), orientation=RosQuaternion(x=x, y=y, z=z, w=w)),
    )


def transform_stamped(
    stamp_s: float,
    parent: str,
    child: str,
    translation: tuple[float, float, float],
    wxyz: tuple[float, float, float, float],
) -> TransformStamped:
    """``child`` in ``parent``: p_parent = R p_child + translation."""
    w, x, y, z = wxyz
    return TransformStamped(
        header=_header(stamp_s, parent),
        child_frame_id=child,
        transform=Transform(
            translation=RosVector3(*translation), rotation=RosQuaternion(x=x, y=y, z=z, w=w)
        ),
    )


def pose_transform(pose: OutputPose, parent: str, child: str) -> TFMessage:
    """The ``/tf`` message of an output pose: ``child`` (the tracker) in ``parent``."""
    return TFMessage(
        transforms=[transform_stamped(pose.stamp, parent, child, pose.position, pose.orientation)]
    )


def taught_frame(
    homing: AnyHoming, base_frame: str, frame: str, stamp_s: float
) -> TransformStamped:
    """The taught frame F_c in F_b (``base_frame`` -> ``frame``): rotation R_bc, its origin (P1,
    or the fitted origin)."""
    return transform_stamped(
        stamp_s,
        base_frame,
        frame,
        homing.origin.as_tuple(),
        matrix_to_quat(np.array(homing.r_bc, dtype=np.float64)),
    )


def tf_static_cdr(transforms: list[TransformStamped]) -> bytes:
    """The ``/tf_static`` message holding ``transforms``."""
    return serialize(TFMessage(transforms=transforms), TF_MESSAGE)


_CDR_HEADER = b"\x00\x01\x00\x00"  # CDR little endian, no options
_CDR_HEADER_AND_ONE = _CDR_HEADER + struct.pack("<I", 1)  # then a sequence of one transform


def _cdr_string(text: str, offset: int) -> tuple[bytes, int]:
    """A CDR string at body ``offset`` (aligned to 4, u32 length with the NUL), new offset."""
    data = text.encode()
    pad = -offset % 4
    blob = b"\x00" * pad + struct.pack("<I", len(data) + 1) + data + b"\x00"
    return blob, offset + len(blob)


def _layout(strings: list[str], offset: int) -> tuple[struct.Struct, bytes]:
    """``<iI`` (a Time), the strings from body ``offset``, padding to 8, then 7 float64."""
    blob = b""
    for text in strings:
        part, offset = _cdr_string(text, offset)
        blob += part
    blob += b"\x00" * (-offset % 8)
    return struct.Struct(f"<iI{len(blob)}s7d"), blob


class PoseCdr:
    """The ``PoseStamped`` and ``TFMessage`` of one tracker's poses, by precompiled layouts.

    Byte-identical to :func:`serialize` of :func:`pose_stamped` and :func:`pose_transform`
    (tested); about 30 times faster.
    """

    def __init__(self, tracker: str, frame: str, base_frame: str) -> None:
        self._layouts: dict[bool, tuple[struct.Struct, bytes, struct.Struct, bytes]] = {}
        for homed, frame_id in ((True, frame), (False, base_frame)):
            pose_layout, pose_blob = _layout([frame_id], 8)  # after the stamp
            tf_layout, tf_blob = _layout([frame_id, tracker], 12)  # after count and stamp
            self._layouts[homed] = (pose_layout, pose_blob, tf_layout, tf_blob)

    def encode(self, pose: OutputPose, homed: bool) -> tuple[bytes, bytes]:
        """``(PoseStamped, TFMessage)`` CDR; raises ValueError for a stamp outside Time."""
        pose_layout, pose_blob, tf_layout, tf_blob = self._layouts[homed]
        sec, nanosec = ros_time(pose.stamp)
        w, x, y, z = pose.orientation
        px, py, pz = pose.position
        return (
            _CDR_HEADER + pose_layout.pack(sec, nanosec, pose_blob, px, py, pz, x, y, z, w),
            _CDR_HEADER_AND_ONE + tf_layout.pack(sec, nanosec, tf_blob, px, py, pz, x, y, z, w),
        )


# --- diagnostics ------------------------------------------------------------------------

OK, WARN, ERROR = 0, 1, 2


def _flag(value: bool) -> str:
    return "True" if value else "False"


def _state(status: Status) -> tuple[int, str]:
    """The level and the short state sentence of a tracker's status."""
    if status.tracking == "lost":
        return ERROR, "tracking lost"
    if status.tracking == "never":
        return WARN, "no sample yet"
    if status.home_done and not status.frame_valid:
        ref = status.reference
        why = "" if ref is None else f": reference {ref.tracker} {ref.state}"
        return ERROR, f"homed frame not valid{why}; poses are not published"
    pending = status.pending
    if pending is not None:
        what = pending.command if pending.point is None else f"{pending.command} P{pending.point}"
        state = f"averaging {what} ({pending.collected}/{pending.target})"
    elif status.home_done:
        state = "homed" + (", zeroed" if status.zero_done else "")
    elif status.teach_point_order:
        state = f"raw, P{status.teach_point_order} taught"
    else:
        state = "raw, not homed"
    error, result = status.last_error, status.last_result
    if error is not None and (result is None or error.at >= result.at):
        return WARN, f"{state}; last {error.command} failed ({error.error})"
    return OK, state


@dataclass(frozen=True)
class UnsentPoses:
    """Output poses that could not be sent on ROS 2: ``recent`` since the last diagnostics,
    ``total`` since the start, and why the last one was not (a sentence)."""

    recent: int
    total: int
    reason: str


def diagnostic_status(
    status: Status, rate_hz: float, unsent: UnsentPoses | None = None
) -> DiagnosticStatus:
    """One tracker's ``DiagnosticStatus``: level from tracking, the frame's validity and the
    last command; at least WARN while poses cannot be sent on ROS 2 (``unsent.recent``)."""
    level, message = _state(status)
    if unsent is not None and unsent.recent:
        level = max(level, WARN)
        message = f"{message}; {unsent.recent} poses not sent on ROS 2: {unsent.reason}"
    values = {
        "frame": status.frame,
        "home_done": _flag(status.home_done),
        "zero_done": _flag(status.zero_done),
        "teach_point_order": str(status.teach_point_order),
        "waiting_for_avg": _flag(status.waiting_for_avg),
        "frame_valid": _flag(status.frame_valid),
        "tracking": status.tracking,
        "rate_hz": f"{rate_hz:.1f}",
        "poses_not_sent": str(0 if unsent is None else unsent.total),
    }
    return DiagnosticStatus(
        level=level,
        name=f"tracker_homing: {status.tracker}",
        message=message,
        hardware_id=status.tracker,
        values=[KeyValue(key=k, value=v) for k, v in values.items()],
    )


def diagnostics_cdr(statuses: list[DiagnosticStatus], stamp_s: float) -> bytes:
    """The ``/diagnostics`` message of ``statuses``."""
    return serialize(
        DiagnosticArray(header=_header(stamp_s, ""), status=statuses), DIAGNOSTIC_ARRAY
    )


# --- Trigger ----------------------------------------------------------------------------

MAX_TRIGGER_REQUEST = 64  # bytes; a Trigger request is 5


def is_trigger_request(payload: bytes) -> bool:
    """Whether ``payload`` is the CDR of a ``std_srvs/srv/Trigger_Request``."""
    if len(payload) > MAX_TRIGGER_REQUEST:
        return False
    try:
        TYPESTORE.deserialize_cdr(payload, f"{TRIGGER}_Request")
    except Exception:  # rosbags raises its SerdeError, or struct/index errors on garbage
        return False
    return True


def trigger_success(result: CommandResult) -> bool:
    """``success`` of a Trigger: the command's ``ok``, and for verify also within tolerance."""
    if isinstance(result, VerifyResult):
        return result.within_tolerance
    return result.ok


def trigger_response_cdr(result: CommandResult) -> bytes:
    """The ``std_srvs/srv/Trigger_Response`` of a command's result (its sentence as message)."""
    response = TYPESTORE.types[f"{TRIGGER}_Response"](
        success=trigger_success(result), message=result.message
    )
    return serialize(response, f"{TRIGGER}_Response")
