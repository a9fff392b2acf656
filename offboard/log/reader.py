"""Reading flight logs back: a streaming read of every complete chunk (what a crash leaves), the recovery of an
indexed copy, and the decoding of a topic's JSON messages."""

from __future__ import annotations

import io
import json
import math
import os
import struct
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO, Iterator, Protocol

import numpy as np
import orjson
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import Channel, Message, Metadata, Schema
from mcap.writer import CompressionType, Writer
from numpy.typing import NDArray

from offboard import version
from offboard.log.mcapfile import MAGIC
from offboard.log.schema import FAILSAFE_PREFIX, Columns, LogError
from offboard.log.writer import DEFAULT_CHUNK_SIZE, INDEX_TYPES

Array = NDArray[np.float64]
RECOVERED = "recovered_from_truncated"  # the metadata record recover() adds to the copy of a cut-off log


@dataclass(frozen=True)
class StreamedLog:
    """Everything a streaming read of a (possibly truncated) log recovered."""

    schemas: dict[int, Schema]
    channels: dict[int, Channel]
    messages: list[Message]
    metadata: list[Metadata]
    complete: bool
    error: str | None


class _Cut(Exception):
    """The file ends inside a record, or a record is damaged: where a streaming read stops."""


_RECORD_HEAD = struct.Struct("<BQ")
_MESSAGE_HEAD = struct.Struct("<HIQQ")      # channel id, sequence, log time, publish time
_CHUNK_HEAD = struct.Struct("<QQQII")       # start, end, uncompressed size, crc, compression's length


def _parse(cls: Any, body: bytes | memoryview) -> Any:
    return cls.read(ReadDataStream(io.BytesIO(body)))


def _chunk_records(body: memoryview) -> bytes:
    """A chunk's records, decompressed and CRC checked."""
    if len(body) < _CHUNK_HEAD.size:
        raise _Cut("a chunk cut short")
    _, _, size, crc, n = _CHUNK_HEAD.unpack_from(body)
    compression = bytes(body[_CHUNK_HEAD.size:_CHUNK_HEAD.size + n]).decode()
    at = _CHUNK_HEAD.size + n
    (length,) = struct.unpack_from("<Q", body, at)
    data = body[at + 8:at + 8 + length]
    if compression == "zstd":
        records = zstandard.ZstdDecompressor().decompress(data, max_output_size=size)
    elif compression == "":
        records = bytes(data)
    elif compression == "lz4":
        import lz4.frame  # type: ignore[import-untyped]  # mcap's optional codec: a log another tool rechunked

        records = lz4.frame.decompress(data)
    else:
        raise _Cut(f"chunk compression {compression!r} unknown")
    if crc and zlib.crc32(records) != crc:
        raise _Cut(f"chunk CRC mismatch: {zlib.crc32(records):#x} against {crc:#x}")
    return records


class Selection(Protocol):
    """Which messages :func:`scan` yields: ``keep(channel id, log time)`` asked of each message in file order, and
    ``select(index)`` the same decisions for a whole chunk at once from its message index (channel id -> (log
    time, offset) pairs, shape (n, 2)), as (offset, channel id, log time) rows of the kept messages in file
    order. Both advance ``state`` (where in the file the selection is), which is set back when a chunk's index is
    found wrong and the chunk walked instead."""

    state: tuple[int, int, bool]

    def __call__(self, channel_id: int, log_ns: int) -> bool: ...

    def select(self, index: dict[int, NDArray[np.uint64]]) -> NDArray[np.uint64]: ...


def scan(path: str | Path, keep: Selection | None = None) -> Iterator[tuple[int, Any]]:
    """Every schema, channel, message and metadata record of a log, front to back (over the indexes), chunk by chunk
    (each chunk's CRC checked), as (opcode, record); messages as (channel id, sequence, log time, publish time,
    data) tuples, the rest as ``mcap.records``; with ``keep``, only the messages it takes (the others are neither
    copied nor yielded). A chunk followed by its message indexes whose channels are all known is read through
    them, only the kept messages parsed; any other chunk is walked record by record. Raises :class:`_Cut` at the
    first record that is cut off or damaged (what a crash leaves: every complete chunk before it was yielded);
    returns at the footer followed by the closing magic."""
    known: set[int] = set()  # the channel ids seen so far
    pending: bytes | None = None  # a chunk's records, read once its message indexes (if any) are
    index: dict[int, NDArray[np.uint64]] = {}
    with open(path, "rb") as stream:  # one chunk in memory at a time
        size = os.fstat(stream.fileno()).st_size
        if stream.read(8) != MAGIC:
            raise _Cut("not an MCAP file (no magic)")
        while True:
            try:
                opcode, length, body = _next_record(stream, size, indexes=keep is not None)
            except _Cut:
                if pending is not None:  # the chunk is whole: the crash came after it
                    yield from _inner(pending, keep, known)
                raise
            if pending is not None:
                if opcode == Opcode.MESSAGE_INDEX and body is not None:
                    channel_id, count = _INDEX_HEAD.unpack_from(body)
                    index[channel_id] = np.frombuffer(body, "<u8", count // 8, _INDEX_HEAD.size).reshape(-1, 2)
                    continue
                yield from _chunk(pending, index, keep, known)
                pending, index = None, {}
            if body is None or opcode == Opcode.MESSAGE_INDEX:
                continue
            if opcode == Opcode.CHUNK:
                records = _chunk_records(memoryview(body))
                if keep is None:
                    yield from _inner(records, keep, known)
                else:
                    pending = records
            elif opcode == Opcode.METADATA:
                yield opcode, _parse(Metadata, body)
            elif opcode == Opcode.FOOTER:
                if stream.read(len(MAGIC)) != MAGIC:   # all records there, the closing magic cut off
                    raise _Cut(f"the file ends at byte {size}, inside its closing magic")
                return
            else:
                yield from _inner(_RECORD_HEAD.pack(opcode, length) + body, keep, known)


_READ = (Opcode.CHUNK, Opcode.SCHEMA, Opcode.CHANNEL, Opcode.MESSAGE, Opcode.METADATA, Opcode.FOOTER)
_INDEX_HEAD = struct.Struct("<HI")  # a message index's channel id and the byte length of its pairs


def _next_record(stream: BinaryIO, size: int, indexes: bool) -> tuple[int, int, bytes | None]:
    """The next record's opcode, length and body: None for a record a streaming read skips (the chunk indexes, the
    summary; the message indexes unless ``indexes``)."""
    head = stream.read(_RECORD_HEAD.size)
    if len(head) < _RECORD_HEAD.size:
        raise _Cut(f"the file ends at byte {size}, inside a record's header")
    opcode, length = _RECORD_HEAD.unpack(head)
    if stream.tell() + length > size:
        raise _Cut(f"the file ends at byte {size}, inside a record of {length} bytes")
    if opcode not in _READ and not (indexes and opcode == Opcode.MESSAGE_INDEX):
        stream.seek(length, os.SEEK_CUR)
        return opcode, length, None
    return opcode, length, stream.read(length)


def _chunk(records: bytes, index: dict[int, NDArray[np.uint64]], keep: Selection | None,
           known: set[int]) -> Iterator[tuple[int, Any]]:
    """A chunk's records through its message index where it can be trusted (every channel in it already known,
    every entry a message record inside the chunk with the entry's channel and log time), else walked."""
    if keep is None or not index or not known.issuperset(index):
        yield from _inner(records, keep, known)
        return
    messages = []
    end = len(records)
    state = keep.state
    for offset, channel_id, log_ns in keep.select(index).tolist():
        start = offset + _RECORD_HEAD.size
        if start + _MESSAGE_HEAD.size > end:
            break
        opcode, length = _RECORD_HEAD.unpack_from(records, offset)
        head = _MESSAGE_HEAD.unpack_from(records, start)
        if opcode != Opcode.MESSAGE or start + length > end or head[0] != channel_id or head[2] != log_ns:
            break
        messages.append((*head, records[start + _MESSAGE_HEAD.size:start + length]))
    else:
        for message in messages:
            yield Opcode.MESSAGE, message
        return
    keep.state = state  # an index that does not fit its chunk: walk it
    yield from _inner(records, keep, known)


def _inner(records: bytes, keep: Selection | None, known: set[int]) -> Iterator[tuple[int, Any]]:
    at, end = 0, len(records)
    while at < end:
        opcode, length = _RECORD_HEAD.unpack_from(records, at)
        start = at + _RECORD_HEAD.size
        at = start + length
        if at > end:
            raise _Cut("a record runs past its chunk")
        if opcode == Opcode.MESSAGE:
            head = _MESSAGE_HEAD.unpack_from(records, start)
            if keep is None or keep(head[0], head[2]):
                yield opcode, (*head, records[start + _MESSAGE_HEAD.size:at])
        elif opcode == Opcode.SCHEMA:
            yield opcode, _parse(Schema, records[start:at])
        elif opcode == Opcode.CHANNEL:
            channel = _parse(Channel, records[start:at])
            known.add(channel.id)
            yield opcode, channel


def read_stream(path: str | Path) -> StreamedLog:
    """Read a log front to back without seeking, chunk by chunk (checking each chunk's CRC), and stop at the
    first record that is cut off or damaged: what a crash left behind, every complete chunk of it."""
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    messages: list[Message] = []
    metas: list[Metadata] = []
    complete, error = False, None
    try:
        for opcode, record in scan(path):
            if opcode == Opcode.MESSAGE:
                channel_id, sequence, log_time, publish_time, data = record
                messages.append(Message(channel_id=channel_id, sequence=sequence, log_time=log_time,
                                        publish_time=publish_time, data=data))
            elif opcode == Opcode.SCHEMA:
                schemas[record.id] = record
            elif opcode == Opcode.CHANNEL:
                channels[record.id] = record
            else:
                metas.append(record)
        complete = True
    except (_Cut, McapError, ValueError, EOFError, OSError, KeyError, struct.error, zstandard.ZstdError) as exc:
        error = f"{type(exc).__name__}: {exc}"
    return StreamedLog(schemas, channels, messages, metas, complete, error)


def recover(src: str | Path, dst: str | Path, *, chunk_size: int = DEFAULT_CHUNK_SIZE) -> StreamedLog:
    """Rewrite a truncated (or intact) log as an indexed MCAP file: every message of every complete chunk of
    src, with its schemas, channels and metadata, into dst (zstd chunks, summary and index), and when src was
    cut off a metadata record saying so (:data:`RECOVERED`: review of the copy still reports the truncation).
    Returns what was read; ``complete`` is False when src was cut off."""
    found = read_stream(src)
    with open(dst, "wb") as out:
        writer = Writer(out, chunk_size=chunk_size, compression=CompressionType.ZSTD, index_types=INDEX_TYPES)
        writer.start(profile="", library=f"slungload {version()} recover")
        schema_ids = {sid: writer.register_schema(s.name, s.encoding, s.data)
                      for sid, s in sorted(found.schemas.items())}
        channel_ids = {cid: writer.register_channel(c.topic, c.message_encoding, schema_ids.get(c.schema_id, 0),
                                                    dict(c.metadata))
                       for cid, c in sorted(found.channels.items())}
        for meta in found.metadata:
            writer.add_metadata(meta.name, dict(meta.metadata))
        if not found.complete:  # the copy is whole, the flight's log was not: say so for review
            writer.add_metadata(RECOVERED, {"source": Path(src).name, "error": found.error or ""})
        for m in found.messages:
            if m.channel_id in channel_ids:
                writer.add_message(channel_ids[m.channel_id], m.log_time, m.data, m.publish_time, m.sequence)
        writer.finish()
    return found


def iter_topic(messages: list[Message], channels: dict[int, Channel], topic: str) -> Iterator[dict[str, Any]]:
    """Decoded JSON messages of one topic, in file order."""
    ids = {cid for cid, c in channels.items() if c.topic == topic}
    for m in messages:
        if m.channel_id in ids:
            yield orjson.loads(m.data)


@dataclass(frozen=True)
class FlightData:
    """A log's channels as arrays over the /state records (N of them), for metrics and figures.

    t (N,) s; z (N, 12) (p, P, v, V) ENU; jet (N, k+1, 3) the desired jet; u (N, 3) N, ENU; xi (N, 12) with
    the layout (d_T, D_T, d_tau, D_tau); d_true, D_true (N, 3) NaN where unknown; tension_true,
    tension_predicted (N,) N, NaN where unknown; slack (N,) bool; mission: the
    mission table of the metadata, or None; name: the mission's name or the file's stem; complete: the log was
    whole (neither cut off nor the recovered copy of a cut-off log).
    """

    path: Path
    columns: Columns
    t: Array
    z: Array
    jet: Array
    u: Array
    xi: Array
    d_true: Array
    D_true: Array  # noqa: N815
    tension_true: Array
    tension_predicted: Array
    slack: NDArray[np.bool_]
    mission: dict[str, Any] | None
    name: str
    complete: bool
    failsafe: str | None = None
    decimated: bool = False   # a grid of the records (load's points): for figures, not for the metrics

    @property
    def truncated_at_s(self) -> float | None:
        """The flight time of the last complete record of a log that was cut off (a crash, a full disk; also
        when read from its recovered copy), or None for a whole log."""
        return None if self.complete else float(self.t[-1])


def _by_time(rows: list[dict[str, Any]]) -> dict[float, dict[str, Any]]:
    return {row["t"]: row for row in rows}


def _vec_or_nan(value: list[float] | None) -> list[float]:
    return [math.nan] * 3 if value is None else [math.nan if x is None else x for x in value]


TOPICS = ("/state", "/desired", "/control", "/estimates", "/tension", "/link", "/log")


@dataclass
class _Read:
    topic: dict[str, list[dict[str, Any]]]
    metadata: list[Metadata]
    complete: bool


def _rows(channel_id: int, pairs: NDArray[np.uint64]) -> NDArray[np.uint64]:
    """A channel's message index as (offset, channel id, log time) rows."""
    return np.column_stack((pairs[:, 1], np.full(len(pairs), channel_id, np.uint64), pairs[:, 0]))


class _Grid:
    """Which messages a read keeps, by (channel id, log time): those of the topics read (``channels``), and with a
    ``step_ns`` only the records (their messages share a log time) on a grid of that step of flight time, and
    every /log event."""

    def __init__(self, channels: dict[int, str]) -> None:
        self.channels, self.step_ns = channels, 0
        self._next_ns, self._record_ns, self._keep = -1, -1, True

    def __call__(self, channel_id: int, log_ns: int) -> bool:
        name = self.channels.get(channel_id)
        if name is None:
            return False
        if self.step_ns and log_ns != self._record_ns and name != "/log":  # a new record: on the grid?
            self._record_ns = log_ns
            self._keep = self._next_ns < 0 or log_ns >= self._next_ns
            if self._keep:
                self._next_ns = log_ns + self.step_ns
        return self._keep or name == "/log"

    @property
    def state(self) -> tuple[int, int, bool]:
        return self._next_ns, self._record_ns, self._keep

    @state.setter
    def state(self, state: tuple[int, int, bool]) -> None:
        self._next_ns, self._record_ns, self._keep = state

    def select(self, index: dict[int, NDArray[np.uint64]]) -> NDArray[np.uint64]:
        """The decisions of ``__call__`` for a chunk's messages at once, from its message index: the kept ones as
        (offset, channel id, log time) rows in file order (a record is a run of read messages, /log aside, with
        one log time)."""
        rows = [(name == "/log", _rows(cid, index[cid])) for cid, name in self.channels.items() if cid in index]
        kept = [entries for is_log, entries in rows if is_log]
        states = [entries for is_log, entries in rows if not is_log]
        if states:
            entries = np.concatenate(states)
            entries = entries[np.argsort(entries[:, 0], kind="stable")]
            kept.append(entries[self._records(entries[:, 2])] if self.step_ns else entries)
        if not kept:
            return np.zeros((0, 3), np.uint64)
        entries = np.concatenate(kept)
        return entries[np.argsort(entries[:, 0], kind="stable")]

    def _records(self, times: NDArray[np.uint64]) -> NDArray[np.bool_]:
        """Which of these messages (read, /log aside, in file order, by log time) lie in records on the grid."""
        starts = np.flatnonzero(np.concatenate(([True], times[1:] != times[:-1])))
        keep = np.empty(len(starts), bool)
        for k, log_ns in enumerate(times[starts].tolist()):
            if log_ns != self._record_ns:
                self._record_ns = log_ns
                self._keep = self._next_ns < 0 or log_ns >= self._next_ns
                if self._keep:
                    self._next_ns = log_ns + self.step_ns
            keep[k] = self._keep
        return np.repeat(keep, np.diff(np.append(starts, len(times))))


def _read(path: Path, points: int | None) -> _Read:
    """The decoded messages of the topics FlightData needs, streaming (only those are decoded). With ``points``
    and the mission's sim.duration_s in the metadata (written first), only the records on a grid of that many
    steps of flight time are kept (the figures' decimation; every /log event is kept)."""
    channels: dict[int, str] = {}
    grid = _Grid(channels)
    topic: dict[str, list[dict[str, Any]]] = {name: [] for name in TOPICS}
    metas: list[Metadata] = []
    complete = False
    try:
        for opcode, record in scan(path, grid):
            if opcode == Opcode.MESSAGE:
                topic[channels[record[0]]].append(orjson.loads(record[4]))
            elif opcode == Opcode.CHANNEL:
                if record.topic in topic:
                    channels[record.id] = record.topic
            elif opcode == Opcode.METADATA:
                metas.append(record)
                if points and record.name == "mission":
                    grid.step_ns = _grid_step_ns(record, points)
        complete = True
    except (_Cut, McapError, ValueError, EOFError, OSError, KeyError, struct.error, zstandard.ZstdError):
        pass
    return _Read(topic, metas, complete)


def _grid_step_ns(mission: Metadata, points: int) -> int:
    try:
        duration = float(json.loads(mission.metadata["json"])["sim"]["duration_s"])
    except (KeyError, TypeError, ValueError):
        return 0
    return max(0, int(duration / points * 1e9))


def load(log_path: str | Path, *, points: int | None = None) -> FlightData:
    """Read a flight log (complete or truncated: a streaming read of every complete chunk). ``points``: keep
    about that many records, evenly in flight time, for drawing (the metrics of such a load are not the
    flight's: take those from a whole load or from the flight)."""
    path = Path(log_path)
    found = _read(path, points)
    topic = found.topic
    states = sorted(topic["/state"], key=lambda row: row["t"])
    if not states:
        raise LogError(f"{path}: no /state message (not a slungload flight log, or nothing survived)")
    desired, control, estimates = (_by_time(topic[n]) for n in ("/desired", "/control", "/estimates"))
    tension, link = _by_time(topic["/tension"]), _by_time(topic["/link"])
    whole = [row["t"] in desired and row["t"] in estimates for row in states]
    kept = whole.index(False) if False in whole else len(whole)
    if any(whole[kept:]):
        raise LogError(f"{path}: /desired or /estimates lack records for some /state times")
    half = kept < len(states)
    states = states[:kept]  # a truncated log may end in half a record (if another tool rechunked it)
    if not states:
        raise LogError(f"{path}: no complete record")
    t = [row["t"] for row in states]
    last = estimates[t[-1]]
    xi_last = [x for key in ("d_T", "D_T", "d_tau", "D_tau") for x in last[key]]
    columns = Columns(
        t=t, wall_s=[row["wall_s"] for row in states], p=[row["p"] for row in states],
        p_star=[desired[tk]["p_star"] for tk in t], xi_last=[math.nan if x is None else x for x in xi_last],
        d_true=last["d_true"], D_true=last["D_true"],
        tension={tk: (row["true_n"], row["slack"]) for tk, row in tension.items()},
        link={tk: row for tk, row in link.items()})
    empty = {"true_n": None, "predicted_n": None, "slack": None}
    mission = next((json.loads(m.metadata["json"]) for m in found.metadata if m.name == "mission"), None)
    name = str(mission.get("name", path.stem)) if isinstance(mission, dict) else path.stem
    return FlightData(  # np.array(..., dtype=float) reads JSON's null (None) as NaN
        path=path, columns=columns, t=np.array(t, dtype=float),
        z=np.array([row["p"] + row["P"] + row["v"] + row["V"] for row in states], dtype=float),
        jet=np.array([desired[tk]["jet"] for tk in t], dtype=float),
        u=np.array([_vec_or_nan(control.get(tk, {}).get("u_enu_n")) for tk in t], dtype=float),
        xi=np.array([[x for k in ("d_T", "D_T", "d_tau", "D_tau") for x in estimates[tk][k]] for tk in t],
                    dtype=float),
        d_true=np.array([_vec_or_nan(estimates[tk]["d_true"]) for tk in t], dtype=float),
        D_true=np.array([_vec_or_nan(estimates[tk]["D_true"]) for tk in t], dtype=float),
        tension_true=np.array([tension.get(tk, empty)["true_n"] for tk in t], dtype=float),
        tension_predicted=np.array([tension.get(tk, empty)["predicted_n"] for tk in t], dtype=float),
        slack=np.array([bool(tension.get(tk, empty)["slack"]) for tk in t]),
        mission=mission if isinstance(mission, dict) else None, name=name,
        complete=found.complete and not half and not any(m.name == RECOVERED for m in found.metadata),
        decimated=points is not None,
        failsafe=next((row["message"].removeprefix(FAILSAFE_PREFIX) for row in topic["/log"]
                       if str(row.get("message", "")).startswith(FAILSAFE_PREFIX)), None))
