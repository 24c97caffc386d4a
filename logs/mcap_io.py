"""MCAP recording and reading of a replay.

Channels written by :mod:`logs.replay` (``log_time`` = measurement time, see below; ``fbnav link
--record`` writes some of them with the same schemas, :mod:`logs.link_record`):

====================================  =========================  ==================================
topic                                 schema                     content
====================================  =========================  ==================================
``/camera/image``                     foxglove.CompressedImage   each used frame, JPEG (capture t;
                                                                 sequence = frame index)
``/attitude``                         fbnav.Attitude (JSON)      every ATTITUDE sample (rad and deg)
``/air_data``                         fbnav.AirData (JSON)       every VFR_HUD sample (EAS, baro)
``/gps``                              fbnav.Gps (JSON)           every GPS sample, ``used`` flag
``/gps/fix``                          foxglove.LocationFix       GPS samples with a 3D fix
``/vision/fix``                       foxglove.LocationFix       vision fixes (capture time)
``/vision/fix_info``                  fbnav.VisionFix (JSON)     NED fix, 2×2/3×3 covariance,
                                                                 quality, prior, fused / rejected
``/vision/no_fix``                    fbnav.NoFix (JSON)         frames without a fix and why
``/vision/odometry``                  fbnav.FrameMotion (JSON)   each frame the visual odometry
                                                                 paired: displacement or failure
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
``frame`` (the navigation frame's origin and ground elevation), ``camera`` (``toml``: the camera
model, so a recording can be replayed again without its camera.toml). Nothing run-specific (host, wall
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
import itertools
import json
import math
import struct
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.LocationFix_pb2 import LocationFix
from google.protobuf.timestamp_pb2 import Timestamp
from mcap.opcode import Opcode
from mcap.records import MessageIndex
from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter
from mcap_protobuf.schema import register_schema

from fusion.errors import InputError
from logs.mcap_recover import (
    DEFAULT_CHUNK_SIZE,
    MAGIC,
    PROFILE,
    PROTO_TYPES,
    McapMessage,
    RecoveryReport,
    WalkStats,
    is_complete,
    read_messages,
    read_metadata,
    recover_mcap,
    scan_mcap,
    topic_counts,
    walk_mcap,
)

__all__ = ["DEFAULT_CHUNK_SIZE", "MAGIC", "PROFILE", "PROTO_TYPES", "McapMessage", "McapRecorder",
           "RecoveryReport", "WalkStats", "is_complete", "read_messages", "read_metadata",
           "recover_mcap", "scan_mcap", "topic_counts", "walk_mcap"]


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
    """Deterministic JSON encoding (sorted keys, compact, no NaN).

    Plain records (Python numbers, strings, lists) are encoded directly; a record holding NaN,
    inf or numpy values goes through :func:`clean_json` first. Both give the same bytes.
    """
    try:
        text = _encode(record)
    except (TypeError, ValueError):  # numpy values, NaN or inf: clean first
        text = _encode(clean_json(record))
    return text.encode("utf-8")


_ENCODER = json.JSONEncoder(sort_keys=True, separators=(",", ":"), allow_nan=False)


def _c_encoder() -> Any:
    """The C encoder ``_ENCODER.encode`` builds on every call, built once (``None`` when this
    Python has none or it does not give ``_ENCODER``'s bytes on a probe). No circular-reference
    check (records are trees): a stale marker left by a failed pass cannot affect the next."""
    make = getattr(json.encoder, "c_make_encoder", None)
    if make is None:
        return None
    try:
        enc = make(None, _ENCODER.default, json.encoder.encode_basestring_ascii, None, ":", ",",
                   True, False, False)
        probe = {"b": [1.0000000000000002, -0.1, 1e-05, 1e16, 3], "a": None, "c": "é\"\n",
                 "d": {"z": True, "y": 2**70}}
        if "".join(enc(probe, 0)) != _ENCODER.encode(probe):
            return None
    except Exception:  # noqa: BLE001 - any surprise: use the plain encoder
        return None
    return enc


_C_ENCODER = _c_encoder()


def _encode(record: Any) -> str:
    """``_ENCODER.encode(record)`` (the same text), through the prebuilt C encoder if any."""
    if _C_ENCODER is None:
        return _ENCODER.encode(record)
    return "".join(_C_ENCODER(record, 0))


def enu_covariance_from_ned(cov_ne: Any, var_up_m2: float) -> tuple[float, ...]:
    """Row-major 3×3 ENU covariance (m²) from a 2×2 (north, east) covariance and an up variance.

    ENU axes are (east, north, up): ``C_enu[0,0] = P_ee``, ``C_enu[1,1] = P_nn``,
    ``C_enu[0,1] = C_enu[1,0] = P_ne``, ``C_enu[2,2] = var_up``, no horizontal-vertical terms.
    """
    (nn, ne_), (en, ee) = np.asarray(cov_ne, dtype=float).reshape(2, 2).tolist()
    ne = 0.5 * (ne_ + en)
    return (ee, ne, 0.0, ne, nn, 0.0, 0.0, 0.0, float(var_up_m2))


def location_fix(t_s: float, frame_id: str, lat_deg: float, lon_deg: float, alt_m: float,
                 cov_ne: Any, var_up_m2: float) -> LocationFix:
    """A ``foxglove.LocationFix`` with a KNOWN ENU covariance (see :func:`enu_covariance_from_ned`).

    Built in one constructor call (about 25 % cheaper than setting fields one by one; the same
    bytes).
    """
    sec = math.floor(t_s)
    return LocationFix(
        timestamp=Timestamp(seconds=int(sec), nanos=int(round((t_s - sec) * 1e9)) % 10**9),
        frame_id=frame_id, latitude=float(lat_deg), longitude=float(lon_deg),
        altitude=float(alt_m) if math.isfinite(alt_m) else 0.0,
        position_covariance=enu_covariance_from_ned(cov_ne, var_up_m2),
        position_covariance_type=_KNOWN)


_KNOWN = LocationFix.PositionCovarianceType.KNOWN


def compressed_image(t_s: float, jpeg: bytes, frame_id: str = "camera",
                     fmt: str = "jpeg") -> CompressedImage:
    """A ``foxglove.CompressedImage`` holding encoded image bytes (``fmt`` "jpeg" or "png")."""
    msg = CompressedImage(frame_id=frame_id, data=jpeg, format=fmt)
    sec = math.floor(t_s)
    msg.timestamp.seconds, msg.timestamp.nanos = int(sec), int(round((t_s - sec) * 1e9)) % 10**9
    return msg


# --------------------------------------------------------------------------------------------------
# Writing
# --------------------------------------------------------------------------------------------------

_MESSAGE_HEAD = struct.Struct("<BQHIQQ")  # opcode, record length, channel, sequence, log, publish


class _MessageIndex(MessageIndex):
    """``mcap``'s MessageIndex record written with one ``struct`` pack for all its entries
    instead of two 8-byte writes per message (the same bytes)."""

    def write(self, stream: Any) -> None:
        stream.start_record(Opcode.MESSAGE_INDEX)
        stream.write2(self.channel_id)
        stream.write4(len(self.records) * 16)
        stream.write(struct.pack(f"<{2 * len(self.records)}Q",
                                 *itertools.chain.from_iterable(self.records)))
        stream.finish_record()


def fast_message_adder(writer: McapWriter) -> Any:
    """``writer.add_message`` without its per-message Python objects, or None when this ``mcap``
    writer does not have the internals it works on (then the public call is used).

    It does what ``mcap`` 1.x's ``Writer.add_message`` does for a chunked writer, byte for byte:
    the statistics (message count and time range, count per channel), the open chunk's time range,
    message index entry (log time, offset in the chunk) and the Message record (opcode 0x05,
    length, channel id, sequence, log time, publish time, data), and it closes the chunk once it
    exceeds the chunk size. ``tests/test_mcap_io.py`` checks that both give identical files.
    About 3x cheaper per message (no ``Message`` dataclass, one ``struct`` pack instead of six
    writes and a seek); the chunk's message indexes are packed in one call each
    (:class:`_MessageIndex`).
    """
    stats = getattr(writer, "_Writer__statistics", None)
    chunk = getattr(writer, "_Writer__chunk_builder", None)
    chunk_size = getattr(writer, "_Writer__chunk_size", None)
    finalize = getattr(writer, "_Writer__finalize_chunk", None)
    buffer = getattr(getattr(chunk, "record_writer", None), "_buffer", None)
    if (stats is None or chunk is None or not isinstance(chunk_size, int) or finalize is None
            or not isinstance(buffer, io.BytesIO)
            or not all(hasattr(stats, a) for a in ("message_count", "message_start_time",
                                                   "message_end_time", "channel_message_counts"))
            or not all(hasattr(chunk, a) for a in ("num_messages", "message_start_time",
                                                   "message_end_time", "message_indices"))):
        return None
    counts = stats.channel_message_counts
    indices = chunk.message_indices
    pack, opcode = _MESSAGE_HEAD.pack, int(Opcode.MESSAGE)

    def add_message(channel_id: int, log_time: int, data: bytes, publish_time: int,
                    sequence: int = 0) -> None:
        if stats.message_count == 0 or log_time < stats.message_start_time:
            stats.message_start_time = log_time
        if log_time > stats.message_end_time:
            stats.message_end_time = log_time
        counts[channel_id] += 1
        stats.message_count += 1
        if chunk.num_messages == 0 or log_time < chunk.message_start_time:
            chunk.message_start_time = log_time
        if log_time > chunk.message_end_time:
            chunk.message_end_time = log_time
        out = chunk.record_writer._buffer  # replaced by a new BytesIO whenever a chunk ends
        index = indices.get(channel_id)
        if index is None:
            index = indices[channel_id] = _MessageIndex(channel_id=channel_id, records=[])
        index.records.append((log_time, out.tell()))
        chunk.num_messages += 1
        out.write(pack(opcode, 22 + len(data), channel_id, sequence, log_time, publish_time))
        out.write(data)
        if out.tell() > chunk_size:
            finalize()

    return add_message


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
        self._add_message = fast_message_adder(self._writer) or self._writer.add_message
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
             data: bytes, sequence: int | None = None) -> None:
        seq = self._sequence.get(topic, 0)
        self._sequence[topic] = seq + 1
        if sequence is not None:
            seq = int(sequence)
        log_ns = log_time_ns(t_s)
        pub_ns = log_ns if publish_t_s is None else log_time_ns(publish_t_s)
        self._add_message(channel, log_ns, data, pub_ns, seq)
        self.message_count += 1
        if time.monotonic() - self._last_flush >= self.flush_interval_s:
            self.flush()

    def write_proto(self, topic: str, message: Any, t_s: float,
                    publish_t_s: float | None = None, sequence: int | None = None) -> None:
        """A protobuf message (its class's full name is the schema) at measurement time ``t_s``.

        ``sequence`` replaces the per-topic counter (the image channel stores the frame index).
        """
        channel = self._channels.get(topic)
        if channel is None:
            channel = self._channel(topic, type(message).DESCRIPTOR.full_name, "protobuf", None,
                                    type(message))
        self._add(channel, topic, t_s, publish_t_s, message.SerializeToString(), sequence)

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
VISION_ODOMETRY = "/vision/odometry"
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
                valid_overlap=_N, matcher=_S, attempt=_S, residual_correlation=_NN)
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
    "fbnav.FrameMotion": _schema("fbnav.FrameMotion", t_s=_N, frame_index=_I, t0_s=_NN,
                                 d_north_m=_NN, d_east_m=_NN, covariance="array|null",
                                 tracks="integer|null", inliers="integer|null", rms_px=_NN,
                                 height_agl_m=_N, height_sigma_m=_N, failure=_S),
    "fbnav.NavSolution": _schema("fbnav.NavSolution", **_SOLUTION),
    "fbnav.UpdateDiagnostics": _schema(
        "fbnav.UpdateDiagnostics", t_s=_N, source=_S, observation=_A, observation_variance=_A,
        innovation=_A, innovation_variance=_A, test_ratio=_NN, rejected=_B, fused=_B),
    "fbnav.Timing": _schema("fbnav.Timing", kind=_S, t_s=_N, frame_index="integer|null",
                            localizer_ms=_NN, wall_s=_NN, speed_x_realtime=_NN,
                            peak_rss_mb=_NN, host="string|null", cpu_s=_NN,
                            **{f"{stage}_s": _NN for stage in (
                                "log_reading", "setup", "video_decode", "frame_recording",
                                "telemetry", "navigator", "localiser")}),
}
TOPIC_SCHEMAS = {
    GPS: "fbnav.Gps", ATTITUDE: "fbnav.Attitude", AIR_DATA: "fbnav.AirData",
    VISION_FIX_INFO: "fbnav.VisionFix", VISION_NO_FIX: "fbnav.NoFix",
    VISION_ODOMETRY: "fbnav.FrameMotion", NAV_SOLUTION: "fbnav.NavSolution", DR_SOLUTION: "fbnav.NavSolution",
    DIAGNOSTICS: "fbnav.UpdateDiagnostics", TIMING: "fbnav.Timing",
}


def fbnav_recorder(path: str | Path, *, chunk_size: int = DEFAULT_CHUNK_SIZE,
                   flush_interval_s: float = 1.0) -> McapRecorder:
    """An :class:`McapRecorder` that knows every fbnav JSON channel's schema."""
    return McapRecorder(path, chunk_size=chunk_size, flush_interval_s=flush_interval_s,
                        json_schemas=JSON_SCHEMAS, topic_schema=TOPIC_SCHEMAS)


def solution_record(sol: Any) -> dict[str, Any]:
    """The ``fbnav.NavSolution`` JSON of a :class:`fusion.types.NavSolution` (plain Python values,
    so :func:`json_bytes` encodes it in one pass)."""
    return {
        "t_s": sol.t_s, "lat_deg": sol.lat_deg, "lon_deg": sol.lon_deg, "north_m": sol.north_m,
        "east_m": sol.east_m, "covariance_ne": np.asarray(sol.covariance_ne).ravel().tolist(),
        "eph_m": sol.eph_m, "wind_n_mps": sol.wind_n_mps, "wind_e_mps": sol.wind_e_mps,
        "heading_bias_rad": sol.heading_bias_rad,
        "heading_bias_deg": math.degrees(sol.heading_bias_rad), "mode": str(sol.mode.value),
        "alt_amsl_m": sol.alt_amsl_m, "vel_n_mps": sol.vel_n_mps, "vel_e_mps": sol.vel_e_mps,
        "last_update_source": sol.last_update.source if sol.last_update is not None else None,
    }


def odometry_record(t_s: float, frame_index: int, height: tuple[float, float], motion: Any,
                    failure: str) -> dict[str, Any]:
    """The ``fbnav.FrameMotion`` JSON of a frame the visual odometry paired (``/vision/odometry``;
    ``fbnav replay`` and ``fbnav link --record``): the :class:`fusion.types.FrameMotion` (``None``:
    no displacement, ``failure`` says why) and the ``(height_agl_m, height_sigma_m)`` it was
    measured with (:attr:`fusion.navigator.Navigator.last_odometry`)."""
    record: dict[str, Any] = {
        "t_s": t_s, "frame_index": frame_index, "t0_s": None, "d_north_m": None,
        "d_east_m": None, "covariance": None, "tracks": None, "inliers": None, "rms_px": None,
        "height_agl_m": height[0], "height_sigma_m": height[1],
        "failure": "" if motion is not None else failure}
    if motion is not None:
        m = motion
        record.update(t0_s=m.t0_s, d_north_m=m.d_north_m, d_east_m=m.d_east_m,
                      covariance=np.asarray(m.covariance).ravel().tolist(), tracks=m.tracks,
                      inliers=m.inliers, rms_px=m.rms_px if math.isfinite(m.rms_px) else None)
    return record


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
