"""MCAP recording and reading of a replay.

Channels written by :mod:`logs.replay` (``log_time`` = measurement time, see below):

====================================  =========================  ==================================
topic                                 schema                     content
====================================  =========================  ==================================
``/camera/image``                     foxglove.CompressedImage   each used frame, JPEG (capture t)
``/attitude``                         fbnav.Attitude (JSON)      every ATTITUDE sample (rad and deg)
``/air_data``                         fbnav.AirData (JSON)       every VFR_HUD sample (EAS, baro)
``/gps``                              fbnav.Gps (JSON)           every GPS sample, ``used`` flag
``/gps/fix``                          foxglove.LocationFix       GPS samples with a 3D fix
``/vision/fix``                       foxglove.LocationFix       vision fixes (capture time)
``/vision/fix_info``                  fbnav.VisionFix (JSON)     NED fix, 2×2/3×3 covariance,
                                                                 quality, prior, fused / rejected
``/vision/no_fix``                    fbnav.NoFix (JSON)         frames without a fix and why
``/nav/fix``                          foxglove.LocationFix       navigation solution (10 Hz)
``/nav/solution``                     fbnav.NavSolution (JSON)   mode, eph_m, wind, heading bias,
                                                                 NED covariance, velocity
``/nav/diagnostics``                  fbnav.UpdateDiagnostics    every measurement update record
``/dead_reckoning/fix``, ``/solution``  as ``/nav/...``            the same navigator without vision
``/timing``                           fbnav.Timing (JSON)        wall-clock values (the only
                                                                 non-deterministic channel)
====================================  =========================  ==================================

Metadata records: ``fbnav`` (version, mode, effective config TOML, notes), ``config`` (every
``section.key``), ``versions`` (packages), ``inputs`` (source file names, map, video offset),
``frame`` (the navigation frame's origin and ground elevation). Nothing run-specific (host, wall
time) goes into metadata; it is on ``/timing``.

Time: every message's ``log_time`` is the **measurement time** in nanoseconds on the autopilot's
boot-time base (``t_s * 1e9``; a vision fix's is its image's capture time). ``publish_time`` is
when the value became available to fbnav (a fix: capture time + processing latency; otherwise the
log time). Foxglove shows boot time as a date in January 1970; that is intended.

Schemas: Foxglove's well-known protobuf schemas (``foxglove_schemas_protobuf``, registered through
``mcap_protobuf.schema.register_schema``) for images (``foxglove.CompressedImage``, JPEG) and
positions (``foxglove.LocationFix`` with ``position_covariance`` a row-major 3×3 in **ENU**, type
KNOWN, converted from the NED covariance by :func:`enu_covariance_from_ned`); every other channel
is JSON with a JSON-schema. JSON is written with sorted keys, no NaN (``null`` instead), so equal
inputs give byte-identical messages.

Crash safety: the MCAP writer keeps the current chunk in memory and writes the summary only at
``finish``. :class:`McapRecorder` therefore closes the chunk and flushes the file whenever
``flush_interval_s`` (default 1 s) of wall-clock time has passed since the last flush, and chunks
are small (``chunk_size``), so a killed process loses at most the last second.
:func:`recover_mcap` walks the records of a truncated file and rewrites every complete chunk's
messages (and the metadata) into a valid file. Closing the chunk early uses the ``mcap`` writer's
private ``_Writer__finalize_chunk`` (there is no public call); if a future ``mcap`` lacks it the
small chunk size still bounds the loss.
"""

from __future__ import annotations

import dataclasses
import functools
import io
import json
import math
import os
import struct
import time
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.LocationFix_pb2 import LocationFix
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Channel, Chunk, DataEnd, Footer, Header, Message, Metadata, Schema
from mcap.stream_reader import breakup_chunk
from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter
from mcap_protobuf.schema import register_schema

from fusion.errors import InputError

MAGIC = struct.pack("<8B", 137, 77, 67, 65, 80, 48, 13, 10)
PROFILE = "fbnav"
PROTO_TYPES: dict[str, Any] = {"foxglove.LocationFix": LocationFix,
                               "foxglove.CompressedImage": CompressedImage}
DEFAULT_CHUNK_SIZE = 256 * 1024


def log_time_ns(t_s: float) -> int:
    """``t_s`` (boot seconds) as MCAP nanoseconds; a one-line InputError for negative/non-finite."""
    if not math.isfinite(t_s) or t_s < 0.0:
        raise InputError(f"MCAP log time {t_s} s must be finite and >= 0 (boot time)")
    return int(round(t_s * 1e9))


def clean_json(value: Any) -> Any:
    """Plain JSON types: NaN/inf -> None, numpy scalars/arrays -> Python, tuples -> lists."""
    kind = type(value)
    if kind is float:
        return value if math.isfinite(value) else None
    if kind is int or kind is str or kind is bool or value is None:
        return value
    if kind is dict:
        return {str(k): clean_json(v) for k, v in value.items()}
    if kind is list or kind is tuple:
        return [clean_json(v) for v in value]
    if isinstance(value, np.ndarray):
        return [clean_json(v) for v in value.tolist()]
    if isinstance(value, bool | np.bool_):
        return bool(value)
    if isinstance(value, int | np.integer):
        return int(value)
    if isinstance(value, float | np.floating):
        return clean_json(float(value))
    if isinstance(value, Mapping):
        return {str(k): clean_json(v) for k, v in value.items()}
    return value


def json_bytes(record: Mapping[str, Any]) -> bytes:
    """Deterministic JSON encoding (sorted keys, compact, no NaN)."""
    return json.dumps(clean_json(record), sort_keys=True, separators=(",", ":"),
                      allow_nan=False).encode("utf-8")


def enu_covariance_from_ned(cov_ne: Any, var_up_m2: float) -> tuple[float, ...]:
    """Row-major 3×3 ENU covariance (m²) from a 2×2 (north, east) covariance and an up variance.

    ENU axes are (east, north, up): ``C_enu[0,0] = P_ee``, ``C_enu[1,1] = P_nn``,
    ``C_enu[0,1] = C_enu[1,0] = P_ne``, ``C_enu[2,2] = var_up``, no horizontal-vertical terms.
    """
    P = np.asarray(cov_ne, dtype=float).reshape(2, 2)
    nn, ne, ee = float(P[0, 0]), float(0.5 * (P[0, 1] + P[1, 0])), float(P[1, 1])
    return (ee, ne, 0.0, ne, nn, 0.0, 0.0, 0.0, float(var_up_m2))


def location_fix(t_s: float, frame_id: str, lat_deg: float, lon_deg: float, alt_m: float,
                 cov_ne: Any, var_up_m2: float) -> LocationFix:
    """A ``foxglove.LocationFix`` with a KNOWN ENU covariance (see :func:`enu_covariance_from_ned`)."""
    msg = LocationFix(frame_id=frame_id, latitude=float(lat_deg), longitude=float(lon_deg),
                      altitude=float(alt_m) if math.isfinite(alt_m) else 0.0)
    sec = math.floor(t_s)
    msg.timestamp.seconds, msg.timestamp.nanos = int(sec), int(round((t_s - sec) * 1e9)) % 10**9
    msg.position_covariance.extend(enu_covariance_from_ned(cov_ne, var_up_m2))
    msg.position_covariance_type = LocationFix.PositionCovarianceType.KNOWN
    return msg


def compressed_image(t_s: float, jpeg: bytes, frame_id: str = "camera") -> CompressedImage:
    """A ``foxglove.CompressedImage`` holding JPEG bytes."""
    msg = CompressedImage(frame_id=frame_id, data=jpeg, format="jpeg")
    sec = math.floor(t_s)
    msg.timestamp.seconds, msg.timestamp.nanos = int(sec), int(round((t_s - sec) * 1e9)) % 10**9
    return msg


# --------------------------------------------------------------------------------------------------
# Writing
# --------------------------------------------------------------------------------------------------


class McapRecorder:
    """Write protobuf and JSON channels to ``path`` with bounded loss on a crash (module doc).

    JSON channels need their JSON schema once (``json_schemas``: schema name -> schema dict, and
    ``topic_schema``: topic -> schema name, or pass ``schema`` on the first write of a topic).
    Use as a context manager; :meth:`finish` writes the summary.
    """

    def __init__(self, path: str | Path, *, chunk_size: int = DEFAULT_CHUNK_SIZE,
                 flush_interval_s: float = 1.0,
                 json_schemas: Mapping[str, Mapping[str, Any]] | None = None,
                 topic_schema: Mapping[str, str] | None = None) -> None:
        self.path = Path(path)
        try:
            self._fh = self.path.open("wb")
        except OSError as exc:
            raise InputError(f"{self.path}: cannot write MCAP ({exc.strerror})") from None
        self._writer = McapWriter(self._fh, chunk_size=chunk_size,
                                  compression=CompressionType.ZSTD)
        self._writer.start(profile=PROFILE, library="fbnav")
        self._fh.flush()  # the magic and header reach the disk at once
        self._json_schemas = dict(json_schemas or {})
        self._topic_schema = dict(topic_schema or {})
        self._schema_ids: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._sequence: dict[str, int] = {}
        self.flush_interval_s = float(flush_interval_s)
        self._last_flush = time.monotonic()
        self._finished = False
        self.message_count = 0

    def __enter__(self) -> McapRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.finish()

    def _channel(self, topic: str, schema_name: str, encoding: str,
                 schema: Mapping[str, Any] | None, proto_class: Any = None) -> int:
        if topic in self._channels:
            return self._channels[topic]
        if schema_name not in self._schema_ids:
            if proto_class is not None:
                self._schema_ids[schema_name] = register_schema(self._writer, proto_class)
            else:
                body = schema or self._json_schemas.get(schema_name)
                if body is None:
                    raise InputError(f"MCAP topic {topic}: no JSON schema {schema_name!r}")
                self._schema_ids[schema_name] = self._writer.register_schema(
                    schema_name, "jsonschema", json.dumps(body, sort_keys=True).encode())
        self._channels[topic] = self._writer.register_channel(topic, encoding,
                                                              self._schema_ids[schema_name])
        return self._channels[topic]

    def _add(self, channel: int, topic: str, t_s: float, publish_t_s: float | None,
             data: bytes) -> None:
        seq = self._sequence.get(topic, 0)
        self._sequence[topic] = seq + 1
        log_ns = log_time_ns(t_s)
        pub_ns = log_ns if publish_t_s is None else log_time_ns(publish_t_s)
        self._writer.add_message(channel, log_ns, data, pub_ns, seq)
        self.message_count += 1
        if time.monotonic() - self._last_flush >= self.flush_interval_s:
            self.flush()

    def write_proto(self, topic: str, message: Any, t_s: float,
                    publish_t_s: float | None = None) -> None:
        """A protobuf message (its class's full name is the schema) at measurement time ``t_s``."""
        name = type(message).DESCRIPTOR.full_name
        channel = self._channel(topic, name, "protobuf", None, type(message))
        self._add(channel, topic, t_s, publish_t_s, message.SerializeToString())

    def write_json(self, topic: str, record: Mapping[str, Any], t_s: float,
                   publish_t_s: float | None = None, schema_name: str | None = None,
                   schema: Mapping[str, Any] | None = None) -> None:
        """A JSON record; the schema is ``schema_name`` or the topic's registered one."""
        name = schema_name or self._topic_schema.get(topic)
        if name is None:
            raise InputError(f"MCAP topic {topic}: no schema name given")
        channel = self._channel(topic, name, "json", schema)
        self._add(channel, topic, t_s, publish_t_s, json_bytes(record))

    def add_metadata(self, name: str, data: Mapping[str, Any]) -> None:
        """A metadata record (values become strings; non-strings as JSON)."""
        self._writer.add_metadata(name, {str(k): v if isinstance(v, str) else
                                         json.dumps(clean_json(v), sort_keys=True)
                                         for k, v in data.items()})
        self._fh.flush()

    def flush(self) -> None:
        """Close the current chunk and push everything written so far to the OS."""
        finalize = getattr(self._writer, "_Writer__finalize_chunk", None)
        if finalize is not None:
            finalize()
        self._fh.flush()
        self._last_flush = time.monotonic()

    def finish(self) -> None:
        """Write the summary and close the file (idempotent)."""
        if self._finished:
            return
        self._finished = True
        try:
            self._writer.finish()
        finally:
            self._fh.close()


# --------------------------------------------------------------------------------------------------
# Reading
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class McapMessage:
    """One message as stored: topic, schema name, encodings, times (ns) and raw bytes."""

    topic: str
    schema_name: str
    encoding: str
    log_time_ns: int
    publish_time_ns: int
    sequence: int
    data: bytes

    @property
    def t_s(self) -> float:
        return self.log_time_ns * 1e-9

    def decode(self) -> Any:
        """A dict for JSON channels, the protobuf object for Foxglove schemas."""
        if self.encoding == "json":
            return json.loads(self.data)
        cls = PROTO_TYPES.get(self.schema_name)
        if self.encoding != "protobuf" or cls is None:
            raise InputError(f"MCAP topic {self.topic}: cannot decode schema {self.schema_name}")
        return cls.FromString(self.data)


@dataclass(frozen=True, slots=True)
class RecoveryReport:
    """What :func:`walk_mcap` / :func:`recover_mcap` found in a (possibly damaged) file."""

    messages: int
    chunks: int
    bad_chunks: int
    metadata: int
    complete: bool
    trailing_bytes: int


@dataclass(slots=True)
class WalkStats:
    """Counters a :func:`walk_mcap` fills while it is iterated."""

    messages: int = 0
    chunks: int = 0
    bad_chunks: int = 0
    metadata: int = 0
    complete: bool = False
    trailing_bytes: int = 0
    skipped_bytes: int = 0

    def freeze(self) -> RecoveryReport:
        return RecoveryReport(self.messages, self.chunks, self.bad_chunks, self.metadata,
                              self.complete, self.trailing_bytes)


_READERS: dict[int, Any] = {0x01: Header.read, 0x02: Footer.read, 0x03: Schema.read,
                            0x04: Channel.read, 0x06: Chunk.read, 0x0C: Metadata.read,
                            0x0F: DataEnd.read}
_CHUNK = 0x06
_RESYNC_WINDOW = 1 << 20


def _record(opcode: int, body: bytes) -> Any:
    from mcap.data_stream import ReadDataStream

    stream = ReadDataStream(io.BytesIO(body))
    if opcode == 0x05:
        return Message.read(stream, len(body))
    reader = _READERS.get(opcode)
    return reader(stream) if reader is not None else None


def _open_chunk(fh: Any, pos: int, size: int) -> tuple[list[Any], int] | None:
    """The records of a CRC-valid chunk record at ``pos`` and its end offset, else None."""
    fh.seek(pos)
    head = fh.read(9)
    if len(head) < 9 or head[0] != _CHUNK:
        return None
    length = struct.unpack("<Q", head[1:])[0]
    if length > size - pos - 9:
        return None
    try:
        chunk = _record(_CHUNK, fh.read(length))
        return breakup_chunk(chunk, validate_crc=True), pos + 9 + length
    except Exception:  # noqa: BLE001 (any parse, decompression or CRC failure)
        return None


def _resync(fh: Any, pos: int, size: int) -> tuple[list[Any], int, int] | None:
    """The next valid chunk after damaged bytes at ``pos``: (records, start, end) or None."""
    while pos < size:
        fh.seek(pos)
        window = fh.read(_RESYNC_WINDOW)
        k = window.find(bytes([_CHUNK]))
        while k >= 0:
            found = _open_chunk(fh, pos + k, size)
            if found is not None:
                return found[0], pos + k, found[1]
            k = window.find(bytes([_CHUNK]), k + 1)
        pos += max(len(window) - 8, 1)
    return None


def walk_mcap(path: str | Path, stats: WalkStats | None = None,
              open_chunks: bool = True) -> Iterator[Any]:
    """Schema, Channel, Message and Metadata records of ``path`` in file order, streamed.

    Tolerates truncation (stops at the first incomplete record) and damage (a record that does
    not parse or a chunk whose CRC fails is skipped, counted, and reading resumes at the next
    valid chunk). ``stats`` is filled as the iterator advances. ``open_chunks=False`` skips
    decompression (metadata only). Raises only for a file that is not an MCAP at all.
    """
    p = Path(path)
    st = stats if stats is not None else WalkStats()
    try:
        fh = p.open("rb")
    except OSError as exc:
        raise InputError(f"{p}: cannot read MCAP ({exc.strerror})") from None
    with fh:
        size = os.fstat(fh.fileno()).st_size
        magic = fh.read(8)
        if magic != MAGIC:
            if MAGIC.startswith(magic):  # killed before even the header reached the disk
                st.trailing_bytes = len(magic)
                return
            raise InputError(f"{p}: not an MCAP file (bad magic)")
        pos = 8
        while pos + 9 <= size:
            fh.seek(pos)
            opcode, length = struct.unpack("<BQ", fh.read(9))
            cut = length > size - pos - 9  # a truncated file, or a damaged length field
            if opcode == _CHUNK and not cut and not open_chunks:
                pos, st.chunks = pos + 9 + length, st.chunks + 1
                continue
            if opcode == _CHUNK or cut:
                found = None if cut else _open_chunk(fh, pos, size)
                if found is None:
                    st.bad_chunks += not cut
                    again = _resync(fh, pos + 1, size) if open_chunks else None
                    if again is None:
                        break
                    st.skipped_bytes += again[1] - pos
                    found = again[0], again[2]
                inner, pos = found
                st.chunks += 1
                for r in inner:
                    if isinstance(r, Schema | Channel | Message):
                        st.messages += isinstance(r, Message)
                        yield r
                continue
            body = fh.read(length)
            pos += 9 + length
            try:
                record = _record(opcode, body)
            except (McapError, struct.error, ValueError, UnicodeDecodeError):
                continue
            if isinstance(record, Schema | Channel | Message):
                st.messages += isinstance(record, Message)
                yield record
            elif isinstance(record, Metadata):
                st.metadata += 1
                yield record
            elif isinstance(record, DataEnd | Footer):
                st.complete = True
                break
        if not st.complete:
            st.trailing_bytes = max(size - pos, 0)


def scan_mcap(path: str | Path) -> RecoveryReport:
    """Walk the whole file and report what is recoverable (nothing is kept in memory)."""
    stats = WalkStats()
    for _ in walk_mcap(path, stats):
        pass
    return stats.freeze()


def _messages_from_records(records: Iterable[Any], topics: set[str] | None
                           ) -> Iterator[McapMessage]:
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    for r in records:
        if isinstance(r, Schema):
            schemas[r.id] = r
        elif isinstance(r, Channel):
            channels[r.id] = r
        elif isinstance(r, Message) and r.channel_id in channels:
            ch = channels[r.channel_id]
            if topics is not None and ch.topic not in topics:
                continue
            schema = schemas.get(ch.schema_id)
            yield McapMessage(ch.topic, schema.name if schema else "", ch.message_encoding,
                              r.log_time, r.publish_time, r.sequence, r.data)


def read_messages(path: str | Path, topics: Iterable[str] | None = None,
                  allow_truncated: bool = False) -> Iterator[McapMessage]:
    """Messages of ``path`` in file order (optionally only ``topics``).

    A complete file is read with the ``mcap`` library's ordinary reader. A truncated one (no
    footer) raises InputError unless ``allow_truncated``, which salvages every complete chunk.
    """
    p = Path(path)
    wanted = None if topics is None else set(topics)
    if not p.is_file():
        raise InputError(f"{p}: MCAP file not found")
    if is_complete(p):
        with p.open("rb") as fh:
            reader = make_reader(fh)
            for schema, channel, msg in reader.iter_messages(topics=wanted, log_time_order=False):
                yield McapMessage(channel.topic, schema.name if schema else "",
                                  channel.message_encoding, msg.log_time, msg.publish_time,
                                  msg.sequence, msg.data)
        return
    if not allow_truncated:
        raise InputError(f"{p}: MCAP file is incomplete (killed writer?); run `fbnav recover {p}`")
    yield from _messages_from_records(walk_mcap(p), wanted)


def is_complete(path: str | Path) -> bool:
    """True when the file ends in a footer and magic the ordinary reader can use."""
    p = Path(path)
    try:
        with p.open("rb") as fh:
            make_reader(fh).get_summary()
        return True
    except (McapError, struct.error, ValueError, OSError, EOFError):
        return False
    except Exception:  # noqa: BLE001 (the mcap reader raises assorted errors on a cut file)
        return False


def read_metadata(path: str | Path) -> dict[str, dict[str, str]]:
    """Metadata records by name (the last wins); works on truncated files too."""
    return {r.name: dict(r.metadata) for r in walk_mcap(path, open_chunks=False)
            if isinstance(r, Metadata)}


def topic_counts(path: str | Path) -> dict[str, int]:
    """Messages per topic (truncated files: the complete chunks)."""
    counts: dict[str, int] = {}
    for m in read_messages(path, allow_truncated=True):
        counts[m.topic] = counts.get(m.topic, 0) + 1
    return counts


def recover_mcap(path: str | Path, out: str | Path) -> RecoveryReport:
    """Rewrite every complete message (and the metadata) of a possibly truncated MCAP into ``out``.

    The result is an ordinary, indexed MCAP with the same topics, schemas, log/publish times,
    sequence numbers and message order. ``out`` must differ from ``path``.
    """
    src, dst = Path(path), Path(out)
    if src.resolve() == dst.resolve():
        raise InputError(f"{dst}: recovery output must differ from the input file")
    stats = WalkStats()
    records = walk_mcap(src, stats)
    try:
        fh = dst.open("wb")
    except OSError as exc:
        raise InputError(f"{dst}: cannot write recovered MCAP ({exc.strerror})") from None
    with fh:
        writer = McapWriter(fh, chunk_size=DEFAULT_CHUNK_SIZE, compression=CompressionType.ZSTD)
        writer.start(profile=PROFILE, library="fbnav recover")
        schema_ids: dict[int, int] = {}
        channel_ids: dict[int, int] = {}
        schemas: dict[int, Schema] = {}
        for r in records:
            if isinstance(r, Schema):
                schemas[r.id] = r
            elif isinstance(r, Channel) and r.id not in channel_ids:
                if r.schema_id and r.schema_id not in schema_ids and r.schema_id in schemas:
                    s = schemas[r.schema_id]
                    schema_ids[r.schema_id] = writer.register_schema(s.name, s.encoding, s.data)
                channel_ids[r.id] = writer.register_channel(
                    r.topic, r.message_encoding, schema_ids.get(r.schema_id, 0), r.metadata)
            elif isinstance(r, Message) and r.channel_id in channel_ids:
                writer.add_message(channel_ids[r.channel_id], r.log_time, r.data, r.publish_time,
                                   r.sequence)
            elif isinstance(r, Metadata):
                writer.add_metadata(r.name, dict(r.metadata))
        writer.finish()
    return stats.freeze()


# --------------------------------------------------------------------------------------------------
# fbnav's channels (see the table in the module docstring)
# --------------------------------------------------------------------------------------------------

IMAGE = "/camera/image"
GPS_FIX = "/gps/fix"
GPS = "/gps"
ATTITUDE = "/attitude"
AIR_DATA = "/air_data"
VISION_FIX = "/vision/fix"
VISION_FIX_INFO = "/vision/fix_info"
VISION_NO_FIX = "/vision/no_fix"
NAV_FIX = "/nav/fix"
NAV_SOLUTION = "/nav/solution"
DIAGNOSTICS = "/nav/diagnostics"
DR_FIX = "/dead_reckoning/fix"
DR_SOLUTION = "/dead_reckoning/solution"
TIMING = "/timing"
NONDETERMINISTIC_TOPICS = frozenset({TIMING})
"""Topics that carry wall-clock values; every other topic is a pure function of inputs + config."""


def _schema(title: str, **props: str) -> dict[str, Any]:
    """A JSON schema of an object whose properties have the given types (``"number|null"``)."""
    return {"title": title, "type": "object",
            "properties": {k: {"type": v.split("|") if "|" in v else v} for k, v in props.items()}}


_N, _NN, _I, _S, _B, _A = "number", "number|null", "integer", "string", "boolean", "array"
_SOLUTION = dict(t_s=_N, lat_deg=_N, lon_deg=_N, north_m=_N, east_m=_N, covariance_ne=_A,
                 eph_m=_N, wind_n_mps=_N, wind_e_mps=_N, heading_bias_rad=_N,
                 heading_bias_deg=_N, mode=_S, alt_amsl_m=_NN, vel_n_mps=_N, vel_e_mps=_N,
                 last_update_source="string|null")
_QUALITY = dict(inliers=_I, matches=_I, inlier_ratio=_N, reprojection_rms_px=_NN,
                valid_overlap=_N, matcher=_S)
_PRIOR = dict(prior_north_m=_NN, prior_east_m=_NN, prior_eph_m=_NN, prior_yaw_rad=_NN,
              relocalise="boolean|null")
JSON_SCHEMAS: dict[str, dict[str, Any]] = {
    "fbnav.Attitude": _schema("fbnav.Attitude", t_s=_N, roll_rad=_N, pitch_rad=_N, yaw_rad=_N,
                              roll_deg=_N, pitch_deg=_N, yaw_deg=_N, rollspeed_rps=_NN,
                              pitchspeed_rps=_NN, yawspeed_rps=_NN),
    "fbnav.AirData": _schema("fbnav.AirData", t_s=_N, airspeed_eas_mps=_N, alt_amsl_m=_N,
                             heading_deg=_NN, groundspeed_mps=_NN, climb_mps=_NN),
    "fbnav.Gps": _schema("fbnav.Gps", t_s=_N, lat_deg=_N, lon_deg=_N, alt_amsl_m=_N,
                         fix_type=_I, h_acc_m=_NN, hdop=_NN, vel_n_mps=_NN, vel_e_mps=_NN,
                         satellites_visible="integer|null", used=_B, ignored=_S),
    "fbnav.VisionFix": _schema("fbnav.VisionFix", t_s=_N, frame_index=_I, arrival_t_s=_N,
                               north_m=_N, east_m=_N, yaw_rad=_NN, covariance=_A, eph_m=_N,
                               fused="boolean|null", rejected="boolean|null",
                               test_ratio=_NN, loop=_S, **_QUALITY, **_PRIOR),
    "fbnav.NoFix": _schema("fbnav.NoFix", t_s=_N, frame_index=_I, arrival_t_s=_N, reason=_S,
                           detail=_S, loop=_S, **_QUALITY, **_PRIOR),
    "fbnav.NavSolution": _schema("fbnav.NavSolution", **_SOLUTION),
    "fbnav.UpdateDiagnostics": _schema(
        "fbnav.UpdateDiagnostics", t_s=_N, source=_S, observation=_A, observation_variance=_A,
        innovation=_A, innovation_variance=_A, test_ratio=_NN, rejected=_B, fused=_B),
    "fbnav.Timing": _schema("fbnav.Timing", kind=_S, t_s=_N, frame_index="integer|null",
                            localizer_ms=_NN, wall_s=_NN, speed_x_realtime=_NN,
                            peak_rss_mb=_NN, host="string|null"),
}
TOPIC_SCHEMAS = {
    GPS: "fbnav.Gps", ATTITUDE: "fbnav.Attitude", AIR_DATA: "fbnav.AirData",
    VISION_FIX_INFO: "fbnav.VisionFix", VISION_NO_FIX: "fbnav.NoFix",
    NAV_SOLUTION: "fbnav.NavSolution", DR_SOLUTION: "fbnav.NavSolution",
    DIAGNOSTICS: "fbnav.UpdateDiagnostics", TIMING: "fbnav.Timing",
}


def fbnav_recorder(path: str | Path, *, chunk_size: int = DEFAULT_CHUNK_SIZE,
                   flush_interval_s: float = 1.0) -> McapRecorder:
    """An :class:`McapRecorder` that knows every fbnav JSON channel's schema."""
    return McapRecorder(path, chunk_size=chunk_size, flush_interval_s=flush_interval_s,
                        json_schemas=JSON_SCHEMAS, topic_schema=TOPIC_SCHEMAS)


def solution_record(sol: Any) -> dict[str, Any]:
    """The ``fbnav.NavSolution`` JSON of a :class:`fusion.types.NavSolution`."""
    return {
        "t_s": sol.t_s, "lat_deg": sol.lat_deg, "lon_deg": sol.lon_deg, "north_m": sol.north_m,
        "east_m": sol.east_m, "covariance_ne": np.asarray(sol.covariance_ne).ravel(),
        "eph_m": sol.eph_m, "wind_n_mps": sol.wind_n_mps, "wind_e_mps": sol.wind_e_mps,
        "heading_bias_rad": sol.heading_bias_rad,
        "heading_bias_deg": math.degrees(sol.heading_bias_rad), "mode": str(sol.mode.value),
        "alt_amsl_m": sol.alt_amsl_m, "vel_n_mps": sol.vel_n_mps, "vel_e_mps": sol.vel_e_mps,
        "last_update_source": sol.last_update.source if sol.last_update is not None else None,
    }


@functools.cache
def _field_names(cls: type) -> tuple[str, ...]:
    return tuple(f.name for f in dataclasses.fields(cls))


def sample_record(sample: Any, **extra: Any) -> dict[str, Any]:
    """Every field of a frozen sample dataclass (attitude, air data, GPS) plus ``extra``."""
    record = {name: getattr(sample, name) for name in _field_names(type(sample))}
    for name in ("roll", "pitch", "yaw"):
        if f"{name}_rad" in record:
            record[f"{name}_deg"] = math.degrees(record[f"{name}_rad"])
    record.update(extra)
    return record
