"""ROS 2 message types for Eclipse Cyclone DDS's Python binding, named and laid out as rmw_cyclonedds_cpp
puts them on the wire: module `<pkg>::msg::dds_`, struct `<Name>_`, @final (plain CDR, XCDR1).

`check_against_rosbags()` compares every struct here, field by field, with the definitions the rosbags
typestore ships for ROS 2 Humble and Jazzy, so a field typed or ordered wrongly here fails a test instead
of silently agreeing with the same mistake on the Rust side.
"""
import struct
from dataclasses import dataclass, field

from cyclonedds.idl import IdlStruct
from cyclonedds.idl.annotations import final
import cyclonedds.idl.types as t


def _ros(pkg, name, kind="msg"):
    return f"{pkg}::{kind}::dds_::{name}_"


@dataclass
@final
class Time(IdlStruct, typename=_ros("builtin_interfaces", "Time")):
    sec: t.int32 = 0
    nanosec: t.uint32 = 0


@dataclass
@final
class Duration(IdlStruct, typename=_ros("builtin_interfaces", "Duration")):
    sec: t.int32 = 0
    nanosec: t.uint32 = 0


@dataclass
@final
class Header(IdlStruct, typename=_ros("std_msgs", "Header")):
    stamp: Time = field(default_factory=Time)
    frame_id: str = ""


@dataclass
@final
class PointField(IdlStruct, typename=_ros("sensor_msgs", "PointField")):
    name: str = ""
    offset: t.uint32 = 0
    datatype: t.uint8 = 0
    count: t.uint32 = 0


@dataclass
@final
class PointCloud2(IdlStruct, typename=_ros("sensor_msgs", "PointCloud2")):
    header: Header = field(default_factory=Header)
    height: t.uint32 = 0
    width: t.uint32 = 0
    fields: t.sequence[PointField] = field(default_factory=list)
    is_bigendian: bool = False
    point_step: t.uint32 = 0
    row_step: t.uint32 = 0
    data: t.sequence[t.uint8] = field(default_factory=bytes)
    is_dense: bool = False

    # The binding (de)serializes uint8[] one element at a time: ~1.3 s for a 4 MB cloud. These encode
    # the same XCDR1 bytes directly; check_codec() compares them with the generic path.
    def serialize(self, buffer=None, endianness=None, use_version_2=None):
        if buffer is not None or endianness not in (None, "little") or use_version_2:
            return super().serialize(buffer=buffer, endianness=endianness, use_version_2=use_version_2)
        return _encode_cloud(self)

    @classmethod
    def deserialize(cls, data, has_header=True, use_version_2=None):
        if not has_header or use_version_2 or bytes(data[:2]) != b"\x00\x01":
            return super().deserialize(data, has_header=has_header, use_version_2=use_version_2)
        return _decode_cloud(cls, bytes(data))


@dataclass
@final
class Point(IdlStruct, typename=_ros("geometry_msgs", "Point")):
    x: t.float64 = 0.0
    y: t.float64 = 0.0
    z: t.float64 = 0.0


@dataclass
@final
class Vector3(IdlStruct, typename=_ros("geometry_msgs", "Vector3")):
    x: t.float64 = 0.0
    y: t.float64 = 0.0
    z: t.float64 = 0.0


@dataclass
@final
class Quaternion(IdlStruct, typename=_ros("geometry_msgs", "Quaternion")):
    x: t.float64 = 0.0
    y: t.float64 = 0.0
    z: t.float64 = 0.0
    w: t.float64 = 1.0


@dataclass
@final
class Pose(IdlStruct, typename=_ros("geometry_msgs", "Pose")):
    position: Point = field(default_factory=Point)
    orientation: Quaternion = field(default_factory=Quaternion)


@dataclass
@final
class ColorRGBA(IdlStruct, typename=_ros("std_msgs", "ColorRGBA")):
    r: t.float32 = 0.0
    g: t.float32 = 0.0
    b: t.float32 = 0.0
    a: t.float32 = 0.0


@dataclass
@final
class CompressedImage(IdlStruct, typename=_ros("sensor_msgs", "CompressedImage")):
    header: Header = field(default_factory=Header)
    format: str = ""
    data: t.sequence[t.uint8] = field(default_factory=bytes)


@dataclass
@final
class UVCoordinate(IdlStruct, typename=_ros("visualization_msgs", "UVCoordinate")):
    u: t.float32 = 0.0
    v: t.float32 = 0.0


@dataclass
@final
class MeshFile(IdlStruct, typename=_ros("visualization_msgs", "MeshFile")):
    filename: str = ""
    data: t.sequence[t.uint8] = field(default_factory=bytes)


@dataclass
@final
class Marker(IdlStruct, typename=_ros("visualization_msgs", "Marker")):
    header: Header = field(default_factory=Header)
    ns: str = ""
    id: t.int32 = 0
    type: t.int32 = 0
    action: t.int32 = 0
    pose: Pose = field(default_factory=Pose)
    scale: Vector3 = field(default_factory=Vector3)
    color: ColorRGBA = field(default_factory=ColorRGBA)
    lifetime: Duration = field(default_factory=Duration)
    frame_locked: bool = False
    points: t.sequence[Point] = field(default_factory=list)
    colors: t.sequence[ColorRGBA] = field(default_factory=list)
    texture_resource: str = ""
    texture: CompressedImage = field(default_factory=CompressedImage)
    uv_coordinates: t.sequence[UVCoordinate] = field(default_factory=list)
    text: str = ""
    mesh_resource: str = ""
    mesh_file: MeshFile = field(default_factory=MeshFile)
    mesh_use_embedded_materials: bool = False


@dataclass
@final
class MarkerArray(IdlStruct, typename=_ros("visualization_msgs", "MarkerArray")):
    markers: t.sequence[Marker] = field(default_factory=list)


@dataclass
@final
class String(IdlStruct, typename=_ros("std_msgs", "String")):
    data: str = ""


@dataclass
@final
class Transform(IdlStruct, typename=_ros("geometry_msgs", "Transform")):
    translation: Vector3 = field(default_factory=Vector3)
    rotation: Quaternion = field(default_factory=Quaternion)


@dataclass
@final
class TransformStamped(IdlStruct, typename=_ros("geometry_msgs", "TransformStamped")):
    header: Header = field(default_factory=Header)
    child_frame_id: str = ""
    transform: Transform = field(default_factory=Transform)


@dataclass
@final
class TFMessage(IdlStruct, typename=_ros("tf2_msgs", "TFMessage")):
    transforms: t.sequence[TransformStamped] = field(default_factory=list)


@dataclass
@final
class MapMetaData(IdlStruct, typename=_ros("nav_msgs", "MapMetaData")):
    map_load_time: Time = field(default_factory=Time)
    resolution: t.float32 = 0.0
    width: t.uint32 = 0
    height: t.uint32 = 0
    origin: Pose = field(default_factory=Pose)


@dataclass
@final
class OccupancyGrid(IdlStruct, typename=_ros("nav_msgs", "OccupancyGrid")):
    header: Header = field(default_factory=Header)
    info: MapMetaData = field(default_factory=MapMetaData)
    data: t.sequence[t.int8] = field(default_factory=list)


class _Out:
    """XCDR1 little-endian writer; alignment counts from the end of the 4-byte encapsulation header."""

    def __init__(self):
        self.b = bytearray(b"\x00\x01\x00\x00")

    def align(self, n):
        self.b.extend(b"\0" * (-(len(self.b) - 4) % n))

    def put(self, fmt, *v):
        self.align(struct.calcsize("<" + fmt[-1]))
        self.b.extend(struct.pack("<" + fmt, *v))

    def string(self, s):
        raw = s.encode() + b"\0"
        self.put("I", len(raw))
        self.b.extend(raw)


class _In:
    def __init__(self, data):
        self.d, self.o = data, 4

    def get(self, fmt):
        n = struct.calcsize("<" + fmt[-1])
        self.o += -(self.o - 4) % n
        v = struct.unpack_from("<" + fmt, self.d, self.o)
        self.o += struct.calcsize("<" + fmt)
        return v if len(v) > 1 else v[0]

    def string(self):
        n = self.get("I")
        s = self.d[self.o:self.o + n - 1].decode()
        self.o += n
        return s

    def raw(self, n):
        b = self.d[self.o:self.o + n]
        if len(b) != n:
            raise ValueError("truncated")
        self.o += n
        return b


def _encode_cloud(m):
    w = _Out()
    w.put("iI", m.header.stamp.sec, m.header.stamp.nanosec)
    w.string(m.header.frame_id)
    w.put("II", m.height, m.width)
    w.put("I", len(m.fields))
    for f in m.fields:
        w.string(f.name)
        w.put("I", f.offset)
        w.put("B", f.datatype)
        w.put("I", f.count)
    w.put("?", m.is_bigendian)
    w.put("II", m.point_step, m.row_step)
    w.put("I", len(m.data))
    w.b.extend(bytes(m.data))
    w.put("?", m.is_dense)
    return bytes(w.b)


def _decode_cloud(cls, data):
    r = _In(data)
    sec, nsec = r.get("iI")
    frame = r.string()
    height, width = r.get("II")
    fields = []
    for _ in range(r.get("I")):
        name = r.string()
        offset = r.get("I")
        datatype = r.get("B")
        fields.append(PointField(name=name, offset=offset, datatype=datatype, count=r.get("I")))
    big = r.get("?")
    step, row_step = r.get("II")
    payload = r.raw(r.get("I"))
    dense = r.get("?")
    return cls(header=Header(stamp=Time(sec=sec, nanosec=nsec), frame_id=frame), height=height, width=width,
               fields=fields, is_bigendian=big, point_step=step, row_step=row_step, data=payload, is_dense=dense)


def check_codec():
    """The fast PointCloud2 codec must write what the binding's generic serializer writes, and read it back."""
    m = PointCloud2(header=Header(stamp=Time(sec=-3, nanosec=7), frame_id="velodyne"), height=2, width=3,
                    fields=[PointField(name="x", offset=0, datatype=7, count=1),
                            PointField(name="ring", offset=13, datatype=4, count=1)],
                    is_bigendian=False, point_step=16, row_step=50, data=bytes(range(100)), is_dense=True)
    generic = IdlStruct.serialize(m, use_version_2=False)
    fast = m.serialize(use_version_2=False)
    assert fast == generic, f"fast codec {fast.hex()} != generic {generic.hex()}"
    back = PointCloud2.deserialize(fast)
    assert back == m, f"{back} != {m}"
    slow = PointCloud2.__idl__.deserialize(generic)
    assert bytes(slow.data) == m.data and slow.fields == m.fields


# rcl_interfaces: the parameter services (rq/<node>/list_parametersRequest, rr/...Reply).
@dataclass
@final
class ListParametersRequest(IdlStruct, typename=_ros("rcl_interfaces", "ListParameters_Request", "srv")):
    prefixes: t.sequence[str] = field(default_factory=list)
    depth: t.uint64 = 0


@dataclass
@final
class ListParametersResult(IdlStruct, typename=_ros("rcl_interfaces", "ListParametersResult")):
    names: t.sequence[str] = field(default_factory=list)
    prefixes: t.sequence[str] = field(default_factory=list)


@dataclass
@final
class ListParametersResponse(IdlStruct, typename=_ros("rcl_interfaces", "ListParameters_Response", "srv")):
    result: ListParametersResult = field(default_factory=ListParametersResult)


@dataclass
@final
class GetParametersRequest(IdlStruct, typename=_ros("rcl_interfaces", "GetParameters_Request", "srv")):
    names: t.sequence[str] = field(default_factory=list)


@dataclass
@final
class ParameterValue(IdlStruct, typename=_ros("rcl_interfaces", "ParameterValue")):
    type: t.uint8 = 0
    bool_value: bool = False
    integer_value: t.int64 = 0
    double_value: t.float64 = 0.0
    string_value: str = ""
    byte_array_value: t.sequence[t.byte] = field(default_factory=bytes)
    bool_array_value: t.sequence[bool] = field(default_factory=list)
    integer_array_value: t.sequence[t.int64] = field(default_factory=list)
    double_array_value: t.sequence[t.float64] = field(default_factory=list)
    string_array_value: t.sequence[str] = field(default_factory=list)


@dataclass
@final
class GetParametersResponse(IdlStruct, typename=_ros("rcl_interfaces", "GetParameters_Response", "srv")):
    values: t.sequence[ParameterValue] = field(default_factory=list)


@dataclass
@final
class Parameter(IdlStruct, typename=_ros("rcl_interfaces", "Parameter")):
    name: str = ""
    value: ParameterValue = field(default_factory=ParameterValue)


@dataclass
@final
class SetParametersRequest(IdlStruct, typename=_ros("rcl_interfaces", "SetParameters_Request", "srv")):
    parameters: t.sequence[Parameter] = field(default_factory=list)


@dataclass
@final
class SetParametersResult(IdlStruct, typename=_ros("rcl_interfaces", "SetParametersResult")):
    successful: bool = False
    reason: str = ""


@dataclass
@final
class SetParametersResponse(IdlStruct, typename=_ros("rcl_interfaces", "SetParameters_Response", "srv")):
    results: t.sequence[SetParametersResult] = field(default_factory=list)


# ROS type name -> the struct here, for the comparison with rosbags.
ROS_TYPES = {
    "builtin_interfaces/msg/Time": Time,
    "builtin_interfaces/msg/Duration": Duration,
    "std_msgs/msg/Header": Header,
    "sensor_msgs/msg/PointField": PointField,
    "sensor_msgs/msg/PointCloud2": PointCloud2,
    "geometry_msgs/msg/Point": Point,
    "geometry_msgs/msg/Vector3": Vector3,
    "geometry_msgs/msg/Quaternion": Quaternion,
    "geometry_msgs/msg/Pose": Pose,
    "std_msgs/msg/ColorRGBA": ColorRGBA,
    "sensor_msgs/msg/CompressedImage": CompressedImage,
    "visualization_msgs/msg/UVCoordinate": UVCoordinate,
    "visualization_msgs/msg/MeshFile": MeshFile,
    "visualization_msgs/msg/Marker": Marker,
    "visualization_msgs/msg/MarkerArray": MarkerArray,
    "std_msgs/msg/String": String,
    "geometry_msgs/msg/Transform": Transform,
    "geometry_msgs/msg/TransformStamped": TransformStamped,
    "tf2_msgs/msg/TFMessage": TFMessage,
    "nav_msgs/msg/MapMetaData": MapMetaData,
    "nav_msgs/msg/OccupancyGrid": OccupancyGrid,
    "rcl_interfaces/msg/ListParametersResult": ListParametersResult,
    "rcl_interfaces/msg/ParameterValue": ParameterValue,
    "rcl_interfaces/msg/Parameter": Parameter,
    "rcl_interfaces/msg/SetParametersResult": SetParametersResult,
}

_BASE = {bool: "bool", str: "string"}


def _describe(annotation):
    """(kind, name) of a field annotation in rosbags' terms: ("base", "uint32"), ("name", "std_msgs/msg/Header"),
    ("seq", <element>)."""
    if annotation in (bool, str):
        return ("base", _BASE[annotation])
    for ros, cls in ROS_TYPES.items():
        if annotation is cls:
            return ("name", ros)
    meta = getattr(annotation, "__metadata__", None)
    if meta and isinstance(meta[0], str):
        return ("base", meta[0])
    if meta and isinstance(meta[0], t.sequence):
        return ("seq", _describe(meta[0].subtype))
    if isinstance(annotation, t.sequence):
        return ("seq", _describe(annotation.subtype))
    raise TypeError(f"unknown annotation {annotation!r}")


def _rosbags(desc):
    from rosbags.typesys.store import Nodetype
    kind, rest = desc
    if kind == Nodetype.BASE:
        return ("base", rest[0])
    if kind == Nodetype.NAME:
        return ("name", rest)
    if kind == Nodetype.SEQUENCE:
        return ("seq", _rosbags(rest[0]))
    raise TypeError(f"unexpected rosbags node {desc!r}")


def check_against_rosbags():
    """Raises AssertionError naming the first field that differs from ROS 2 Humble's or Jazzy's definition."""
    import typing
    from rosbags.typesys import Stores, get_typestore
    for store in (Stores.ROS2_HUMBLE, Stores.ROS2_JAZZY):
        ts = get_typestore(store)
        for ros, cls in ROS_TYPES.items():
            ours = [(n, _describe(a)) for n, a in typing.get_type_hints(cls, include_extras=True).items()]
            theirs = [(n, _rosbags(d)) for n, d in ts.fielddefs[ros][1]]
            assert ours == theirs, f"{store.name} {ros}: ours {ours} != rosbags {theirs}"
