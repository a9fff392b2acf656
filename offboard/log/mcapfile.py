"""A lean MCAP writer for many small messages: the flight log's hot path.

The ``mcap`` package's Writer builds a dataclass and a dozen struct calls per message and keeps every chunk's
index as objects until the end; a flight log writes ~8 messages per control period. This writer appends each
message record to the open chunk with one ``struct`` call, indexes it with one tuple, and serialises each
chunk's index into the summary as soon as the chunk is finished, so memory stays flat in flight (the summary
grows by one ChunkIndex record, ~0.2 kB, per chunk; that is what an indexed file needs).

The file is what ``mcap.writer.Writer`` writes with ZSTD chunks and the chunk, message and metadata indexes: the
records are ``mcap.records``' own (their ``write``), except the message records and their message indexes,
which are laid out by hand as the MCAP specification defines them (a message, opcode 0x05: channel id u16,
sequence u32, log time u64, publish time u64, data). Schemas and channels go into the first chunk, ahead of its
messages (as mcap does); metadata records lie between chunks; CRCs of each chunk's uncompressed data and of the
summary.
"""

from __future__ import annotations

import struct
import sys
import zlib
from array import array
from itertools import chain
from typing import Protocol

import zstandard
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (Channel, Chunk, ChunkIndex, DataEnd, Footer, Header, McapRecord, Metadata,
                          MetadataIndex, Schema, Statistics, SummaryOffset)

MAGIC = b"\x89MCAP0\r\n"
_MESSAGE = struct.Struct("<BQHIQQ")  # opcode, record length, channel id, sequence, log time, publish time
_MESSAGE_FIXED = 2 + 4 + 8 + 8
_INDEX_HEAD = struct.Struct("<BQHI")          # opcode, record length, channel id, byte length of the pairs
if sys.byteorder != "little" or array("Q").itemsize != 8:  # the message indexes are written from array("Q")
    raise ImportError("offboard.log.mcapfile writes MCAP's little-endian u64 from array('Q'): not on this machine")


class Sink(Protocol):
    """Where the bytes go: a file with ``write`` and ``tell`` (offsets in the summary are tell()'s)."""

    def write(self, data: bytes | bytearray | memoryview) -> int: ...

    def tell(self) -> int: ...


def _record(record: McapRecord) -> bytes:
    builder = RecordBuilder()
    record.write(builder)
    return bytes(builder.end())


def _message_index(channel_id: int, records: list[tuple[int, int]]) -> bytes:
    """A MessageIndex record (opcode 0x07: channel id u16, then the (log time u64, offset u64) pairs behind their
    byte length u32), the pairs as one array of little-endian u64 (this machine's order is checked at import)."""
    pairs = array("Q", chain.from_iterable(records))
    size = 8 * len(pairs)
    return _INDEX_HEAD.pack(Opcode.MESSAGE_INDEX, 2 + 4 + size, channel_id, size) + pairs.tobytes()


class ChunkWriter:
    """Write an MCAP file: :meth:`add_message` into the open chunk, :meth:`finish_chunk` after whole records (the
    caller decides when: that is what bounds the loss on a crash), :meth:`finish` for the summary and footer."""

    def __init__(self, sink: Sink, *, library: str, profile: str = "") -> None:
        self._sink = sink
        self._chunk = bytearray()
        self._index: dict[int, list[tuple[int, int]]] = {}   # channel -> (log time, offset in the chunk)
        self._compressor = zstandard.ZstdCompressor(level=1)  # on JSON chunks: faster than 3 and as small
        self._schemas: list[Schema] = []
        self._channels: list[Channel] = []
        self._chunk_indexes = bytearray()                     # serialised ChunkIndex records, for the summary
        self._metadata_indexes = bytearray()
        self._counts: dict[int, int] = {}
        self._message_count = self._chunk_count = self._metadata_count = 0
        self._start_time: int | None = None
        self._end_time = 0
        self._sink.write(MAGIC + _record(Header(profile=profile, library=library)))

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        """A schema, into the open chunk; returns its id (1, 2, ...)."""
        schema = Schema(id=len(self._schemas) + 1, name=name, encoding=encoding, data=data)
        self._schemas.append(schema)
        self._chunk += _record(schema)
        return schema.id

    def register_channel(self, topic: str, message_encoding: str, schema_id: int) -> int:
        """A channel, into the open chunk; returns its id (1, 2, ...)."""
        channel = Channel(id=len(self._channels) + 1, topic=topic, message_encoding=message_encoding,
                          schema_id=schema_id, metadata={})
        self._channels.append(channel)
        self._counts[channel.id] = 0
        self._chunk += _record(channel)
        return channel.id

    def add_message(self, channel_id: int, log_time: int, data: bytes, sequence: int) -> None:
        """One message (publish time = log time), appended to the open chunk."""
        chunk = self._chunk
        index = self._index.get(channel_id)
        if index is None:
            index = self._index[channel_id] = []
        index.append((log_time, len(chunk)))
        chunk += _MESSAGE.pack(Opcode.MESSAGE, _MESSAGE_FIXED + len(data), channel_id, sequence, log_time, log_time)
        chunk += data

    @property
    def open_bytes(self) -> int:
        """Uncompressed bytes in the open chunk."""
        return len(self._chunk)

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        """A metadata record, written at once (between chunks), and its index for the summary."""
        record = _record(Metadata(name=name, metadata=data))
        offset = self._sink.tell()
        self._sink.write(record)
        self._metadata_count += 1
        self._metadata_indexes += _record(MetadataIndex(offset=offset, length=len(record), name=name))

    def finish_chunk(self) -> None:
        """Compress the open chunk and write it with its message indexes (nothing when it holds no message: its
        schemas and channels stay for the next)."""
        if not self._index:
            return
        data = bytes(self._chunk)
        times = [t for index in self._index.values() for t, _ in index]  # in any order (an event may look back)
        start, end = min(times), max(times)
        compressed = self._compressor.compress(data)
        chunk = _record(Chunk(compression="zstd", data=compressed, message_start_time=start, message_end_time=end,
                              uncompressed_crc=zlib.crc32(data), uncompressed_size=len(data)))
        chunk_offset = self._sink.tell()
        offsets, indexes = {}, bytearray()
        for channel_id, records in self._index.items():
            offsets[channel_id] = chunk_offset + len(chunk) + len(indexes)
            indexes += _message_index(channel_id, records)
            self._counts[channel_id] += len(records)
            self._message_count += len(records)
        self._sink.write(chunk + indexes)
        self._chunk_indexes += _record(ChunkIndex(
            message_start_time=start, message_end_time=end, chunk_start_offset=chunk_offset, chunk_length=len(chunk),
            message_index_offsets=offsets, message_index_length=len(indexes), compression="zstd",
            compressed_size=len(compressed), uncompressed_size=len(data)))
        self._start_time = start if self._start_time is None else min(self._start_time, start)
        self._end_time = max(self._end_time, end)
        self._chunk_count += 1
        self._chunk.clear()
        self._index = {}

    def finish(self) -> None:
        """The open chunk, the data end, the summary (schemas, channels, statistics, chunk and metadata indexes,
        their offsets) and the footer."""
        self.finish_chunk()  # a chunk of no message is not written (as mcap): the summary has the schemas, channels
        self._sink.write(_record(DataEnd(data_section_crc=0)))
        summary_start = self._sink.tell()
        statistics = Statistics(
            message_count=self._message_count, schema_count=len(self._schemas), channel_count=len(self._channels),
            attachment_count=0, metadata_count=self._metadata_count, chunk_count=self._chunk_count,
            message_start_time=self._start_time or 0, message_end_time=self._end_time,
            channel_message_counts={k: n for k, n in self._counts.items() if n})
        groups = ((Opcode.SCHEMA, b"".join(map(_record, self._schemas))),
                  (Opcode.CHANNEL, b"".join(map(_record, self._channels))),
                  (Opcode.STATISTICS, _record(statistics)),
                  (Opcode.CHUNK_INDEX, bytes(self._chunk_indexes)),
                  (Opcode.METADATA_INDEX, bytes(self._metadata_indexes)))
        summary, offsets = bytearray(), bytearray()
        for opcode, group in groups:
            offsets += _record(SummaryOffset(group_opcode=opcode, group_start=summary_start + len(summary),
                                             group_length=len(group)))
            summary += group
        summary_offset_start = summary_start + len(summary)
        summary += offsets
        crc = zlib.crc32(struct.pack("<BQQQ", Opcode.FOOTER, 8 + 8 + 4, summary_start, summary_offset_start),
                         zlib.crc32(summary))
        self._sink.write(bytes(summary) + _record(Footer(summary_start=summary_start,
                                                         summary_offset_start=summary_offset_start,
                                                         summary_crc=crc)) + MAGIC)
