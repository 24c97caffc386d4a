"""Reading fbnav MCAP files, also damaged ones: messages, metadata, a record walker that survives
truncation and corrupt chunks, and :func:`recover_mcap` (``fbnav recover``).

Split out of :mod:`logs.mcap_io`, which re-exports every public name here. Crash-safety design:
see :mod:`logs.mcap_io`.
"""

from __future__ import annotations

import io
import json
import os
import struct
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.LocationFix_pb2 import LocationFix
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Channel, Chunk, DataEnd, Footer, Header, Message, Metadata, Schema
from mcap.stream_reader import breakup_chunk
from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter

from fusion.errors import InputError

MAGIC = struct.pack("<8B", 137, 77, 67, 65, 80, 48, 13, 10)
PROFILE = "fbnav"
PROTO_TYPES: dict[str, Any] = {"foxglove.LocationFix": LocationFix,
                               "foxglove.CompressedImage": CompressedImage}
DEFAULT_CHUNK_SIZE = 256 * 1024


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
