"""Sequential reader for ROS 1 bags that have no usable index.

A recorder that loses power leaves a ``.bag.active`` file whose bag header says ``index_pos = 0``,
and a copy cut short loses the index that sits at the end. ``rosbags.rosbag1.Reader`` refuses
both. The records themselves are still there, in order, so this module walks them from the start:
connection records (op 0x07) give topic, type and message definition, message records (op 0x02)
the payload and time, chunks (op 0x05) hold both, compressed with bz2 or lz4. It stops at the
first record that is cut or damaged and reports where, so everything before the damage is kept.

Format (ROS bag v2.0): ``#ROSBAG V2.0\\n`` then records of
``uint32 header_len | header | uint32 data_len | data``; the header is a list of
``uint32 field_len | name=value`` fields, ``op`` (one byte) giving the record type.
"""

from __future__ import annotations

import bz2
import struct
from collections.abc import Iterator
from dataclasses import dataclass, field
from io import BytesIO
from pathlib import Path
from typing import BinaryIO

MAGIC = b"#ROSBAG V2.0\n"
OP_MSGDATA, OP_BAGHEADER, OP_INDEX, OP_CHUNK, OP_CHUNK_INFO, OP_CONNECTION = 2, 3, 4, 5, 6, 7
MAX_RECORD = 1 << 31   # a header or data length beyond this is garbage, not a record


class ScanError(Exception):
    """The file is not a ROS 1 bag at all (bad magic); damage later on is reported, not raised."""


@dataclass(frozen=True)
class ScanConnection:
    conn_id: int
    topic: str
    msgtype: str       # ROS 1 name as recorded, e.g. sensor_msgs/Image
    msgdef: str
    md5sum: str


@dataclass
class ScanState:
    """What the scan found so far: connections by id, and where and why it stopped early."""

    connections: dict[int, ScanConnection] = field(default_factory=dict)
    stopped_at: int | None = None     # byte offset of the record that could not be read
    problem: str | None = None        # why, one line
    bytes_read: int = 0


def _fields(header: bytes) -> dict[str, bytes]:
    out, pos = {}, 0
    while pos + 4 <= len(header):
        (n,) = struct.unpack_from("<I", header, pos)
        pos += 4
        if n > len(header) - pos:
            raise ValueError("header field runs past the header")
        name, sep, value = header[pos:pos + n].partition(b"=")
        if not sep:
            raise ValueError("header field without '='")
        out[name.decode("latin-1")] = value
        pos += n
    return out


class _Cut(Exception):
    """A record cut short by the end of the file: its fields and the data bytes that are there."""

    def __init__(self, fields: dict[str, bytes], partial: bytes, expected: int):
        super().__init__(f"file ends inside a record ({len(partial)} of {expected} data bytes)")
        self.fields, self.partial = fields, partial


def _length(raw: bytes, where: str, what: str) -> int:
    """The little-endian uint32 length prefix ``raw``; ValueError if the file ended ``where`` or the
    ``what`` length is beyond MAX_RECORD (a garbled file, not a record to allocate)."""
    if len(raw) < 4:
        raise ValueError(f"file ends {where}")
    (n,) = struct.unpack("<I", raw)
    if n > MAX_RECORD:
        raise ValueError(f"implausible record {what} length {n}")
    return n


def _read_record(f: BinaryIO) -> tuple[dict[str, bytes], bytes] | None:
    """(header fields, data) of the next record; None at a clean end of file.

    ValueError for a cut or garbled header; :class:`_Cut` (with what data there is) for a record
    whose data the file ends inside, so a cut chunk can still give its first messages.
    """
    raw = f.read(4)
    if not raw:
        return None
    hlen = _length(raw, "inside a record length", "header")
    header = f.read(hlen)
    if len(header) < hlen:
        raise ValueError("file ends inside a record header")
    fields = _fields(header)
    dlen = _length(f.read(4), "before a record's data", "data")
    data = f.read(dlen)
    if len(data) < dlen:
        raise _Cut(fields, data, dlen)
    return fields, data


def _partial_chunk(fields: dict[str, bytes], data: bytes) -> list[tuple[dict[str, bytes], bytes]]:
    """The whole records at the start of a chunk that the file ends inside."""
    kind = fields.get("compression", b"none").decode()
    try:
        if kind == "bz2":
            data = bz2.BZ2Decompressor().decompress(data)
        elif kind == "lz4":
            import lz4.frame
            data = lz4.frame.LZ4FrameDecompressor().decompress(data)
        elif kind != "none":
            return []
    except Exception:
        return []
    out, inner = [], BytesIO(data)
    while True:
        try:
            r = _read_record(inner)
        except (ValueError, _Cut, struct.error):
            break
        if r is None:
            break
        out.append(r)
    return out


def _op(fields: dict[str, bytes]) -> int:
    op = fields.get("op")
    if op is None or len(op) != 1:
        raise ValueError("record without an op code")
    return op[0]


def _connection(fields: dict[str, bytes], data: bytes) -> ScanConnection:
    (conn_id,) = struct.unpack("<I", fields["conn"])
    info = _fields(data)
    topic = fields.get("topic", info.get("topic", b"")).decode()
    return ScanConnection(conn_id, topic, info.get("type", b"").decode(),
                          info.get("message_definition", b"").decode(), info.get("md5sum", b"").decode())


def _time_ns(raw: bytes) -> int:
    sec, nsec = struct.unpack("<II", raw)
    return sec * 1_000_000_000 + nsec


def _decompress(fields: dict[str, bytes], data: bytes) -> bytes:
    kind = fields.get("compression", b"none").decode()
    if kind == "none":
        return data
    if kind == "bz2":
        return bz2.decompress(data)
    if kind == "lz4":
        import lz4.frame
        return lz4.frame.decompress(data)
    raise ValueError(f"unknown chunk compression {kind!r}")


def scan(path: Path, state: ScanState) -> Iterator[tuple[ScanConnection, int, bytes]]:
    """Yield (connection, record time ns, serialised message) in file order.

    Fills ``state`` as it goes; when a record is cut or damaged the scan ends there and
    ``state.stopped_at``/``state.problem`` say so. Raises ScanError only for a file that is not a
    ROS 1 v2.0 bag. Memory: one chunk at a time (recorders write chunks of about 768 KB).
    """
    with open(path, "rb") as f:
        if f.read(len(MAGIC)) != MAGIC:
            raise ScanError("not a ROS 1 v2.0 bag (bad magic line)")
        while True:
            offset = f.tell()
            try:
                rec = _read_record(f)
                if rec is None:
                    break
                fields, data = rec
                op = _op(fields)
                if op == OP_CHUNK:
                    inner = BytesIO(_decompress(fields, data))
                    items = []
                    while (r := _read_record(inner)) is not None:
                        items.append(r)
                else:
                    items = [(fields, data)]
            except _Cut as cut:
                state.stopped_at, state.problem = offset, str(cut)
                items = _partial_chunk(cut.fields, cut.partial) if cut.fields.get("op") == bytes([OP_CHUNK]) else []
                yield from _messages(items, state)
                break
            except (ValueError, KeyError, OSError, EOFError, struct.error) as exc:
                state.stopped_at, state.problem = offset, str(exc) or type(exc).__name__
                break
            except Exception as exc:  # bz2/lz4 raise their own types on damaged data
                state.stopped_at, state.problem = offset, f"damaged chunk ({type(exc).__name__}: {exc})"
                break
            if not (yield from _messages(items, state)):
                state.stopped_at = offset
                return
            state.bytes_read = f.tell()


def _messages(items, state: ScanState):
    """Yield the messages among ``items`` (connection records are remembered); False on a garbled one."""
    for fields, data in items:
        try:
            op = _op(fields)
            if op == OP_CONNECTION:
                c = _connection(fields, data)
                state.connections.setdefault(c.conn_id, c)
            elif op == OP_MSGDATA:
                (conn_id,) = struct.unpack("<I", fields["conn"])
                conn = state.connections.get(conn_id)
                if conn is not None:
                    yield conn, _time_ns(fields["time"]), data
        except (ValueError, KeyError, struct.error) as exc:
            state.problem = f"damaged record in chunk ({exc})"
            return False
    return True
