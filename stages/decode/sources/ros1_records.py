"""A linear, damage-tolerant reader of ROS 1 bag (v2.0) records.

``rosbags`` reads a ROS 1 bag through its index, which sits at the end of
the file: a bag cut short (disk full, ``rosbag record`` killed) or never
indexed cannot be opened that way. This reader walks the records from the
start instead (bag header, then chunks of connection and message records,
each chunk followed by its index records), keeps every complete message,
decompresses a cut chunk as far as its bytes go, and reports the rest.
"""

from __future__ import annotations

import bz2
import struct
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO

from pipeline.errors import SourceError
from pipeline.stage import StageReport

MAGIC = b"#ROSBAG V2.0\n"
OP_MSG_DATA = 0x02
OP_BAG_HEADER = 0x03
OP_INDEX_DATA = 0x04
OP_CHUNK = 0x05
OP_CHUNK_INFO = 0x06
OP_CONNECTION = 0x07

_U32 = struct.Struct("<I")


@dataclass(frozen=True)
class Ros1Connection:
    conn: int
    topic: str
    msgtype: str  # as written in the bag, e.g. "sensor_msgs/CompressedImage"
    msgdef: str


@dataclass
class Ros1Stats:
    messages: int = 0
    messages_lost: int = 0
    chunks: int = 0
    chunk_count: int | None = None  # as declared by the bag header
    truncated_at: int | None = None
    last_time: int | None = None
    problems: list[str] = field(default_factory=list)


def _fields(buf: memoryview) -> dict[str, memoryview]:
    out: dict[str, memoryview] = {}
    o, n = 0, len(buf)
    while o + 4 <= n:
        (ln,) = _U32.unpack_from(buf, o)
        o += 4
        if o + ln > n:
            raise ValueError("header field runs past its header")
        item = buf[o : o + ln]
        o += ln
        raw = bytes(item)
        eq = raw.find(b"=")
        if eq < 0:
            raise ValueError("header field without '='")
        out[raw[:eq].decode("ascii", "replace")] = item[eq + 1 :]
    return out


#: the most one chunk may decompress to: bag writers cut chunks at 768 kB (one large message at most),
#: while a bz2 stream of a few kB expands to gigabytes
MAX_CHUNK_BYTES = 1 << 30
#: a chunk record's header holds two short fields (compression, size)
_MAX_HEADER_BYTES = 1 << 16


def _decompress(compression: str, data: memoryview, size: int, partial: bool) -> bytes | memoryview:
    """At most the chunk header's ``size`` bytes, whatever the stream itself expands to."""
    if compression == "none":
        return data
    if size > MAX_CHUNK_BYTES:
        raise ValueError(f"the chunk declares {size} bytes uncompressed, more than decode reads ({MAX_CHUNK_BYTES})")
    limit = size if partial else size + 1  # one byte more tells a stream that expands past its header
    if compression == "bz2":
        out = bz2.BZ2Decompressor()
        got = out.decompress(bytes(data), max_length=limit)
    elif compression == "lz4":
        import lz4.frame

        out = lz4.frame.LZ4FrameDecompressor()
        got = out.decompress(bytes(data), max_length=limit)
    else:
        raise ValueError(f"unsupported chunk compression {compression!r}")
    if len(got) > size:
        raise ValueError(f"decompresses to more than the {size} bytes its header says")
    return got


def bounded_chunk_decompressor(f: BinaryIO, pos: int) -> Callable[[bytes], bytes] | None:
    """For the chunk record at ``pos`` of an open bag: a function expanding its data to at most the
    uncompressed size its header declares (ValueError past it); None for an uncompressed chunk."""
    f.seek(pos)
    head = f.read(4)
    if len(head) < 4:
        raise ValueError(f"the chunk at byte {pos} is cut short")
    (hlen,) = _U32.unpack(head)
    if hlen > _MAX_HEADER_BYTES:
        raise ValueError(f"the chunk at byte {pos} has a {hlen}-byte header")
    header = _fields(memoryview(f.read(hlen)))
    compression = bytes(header.get("compression", b"none")).decode("ascii", "replace")
    if compression == "none":
        return None
    (size,) = _U32.unpack(header["size"])

    def expand(data: bytes) -> bytes:
        try:
            return bytes(_decompress(compression, memoryview(data), size, partial=False))
        except ValueError as err:
            raise ValueError(f"the chunk at byte {pos} does not decompress: {err}") from None

    return expand


class Ros1Records:
    """Iterate ``("connection", Ros1Connection)`` and ``("message", conn, time_ns, data)`` in file order."""

    def __init__(self, path: Path, report: StageReport | None) -> None:
        self.path = path
        self.report = report
        self.stats = Ros1Stats()
        self._lost_chunk_pending = False

    def _problem(self, text: str) -> None:
        self.stats.problems.append(text)
        if self.report is not None:
            self.report.warn(f"{self.path.name}: {text}")

    def iter_records(self) -> Iterator[tuple]:
        try:
            f = open(self.path, "rb")
        except OSError as err:
            raise SourceError(f"{self.path}: cannot open the recording ({err.strerror})") from None
        with f:
            size = f.seek(0, 2)
            f.seek(0)
            if size == 0:
                raise SourceError(f"{self.path}: the recording is empty (0 bytes)")
            if f.read(len(MAGIC)) != MAGIC:
                raise SourceError(f"{self.path}: not a ROS 1 bag (v2.0) file")
            pos = len(MAGIC)
            while pos < size:
                head = f.read(4)
                if len(head) < 4:
                    self._truncated(size, pos, "a record header")
                    return
                (hlen,) = _U32.unpack(head)
                if pos + 4 + hlen + 4 > size:
                    self._truncated(size, pos, "a record header")
                    return
                try:
                    header = _fields(memoryview(f.read(hlen)))
                    op = header["op"][0]
                except (ValueError, KeyError, IndexError) as err:
                    self.stats.truncated_at = pos
                    self._problem(f"the record at byte {pos} is damaged ({err}); nothing after it can be read")
                    return
                (dlen,) = _U32.unpack(f.read(4))
                data_pos = pos + 4 + hlen + 4
                if op == OP_INDEX_DATA:
                    if self._lost_chunk_pending:
                        try:
                            self.stats.messages_lost += _U32.unpack(header["count"])[0]
                        except (KeyError, struct.error):
                            pass
                else:
                    self._lost_chunk_pending = False
                avail = min(dlen, size - data_pos)
                if op == OP_CHUNK:
                    data = memoryview(f.read(avail))
                    if avail < dlen:
                        self.stats.truncated_at = size
                    yield from self._chunk(header, data, pos, partial=avail < dlen)
                    if avail < dlen:
                        return
                elif op == OP_BAG_HEADER:
                    try:
                        self.stats.chunk_count = _U32.unpack(header["chunk_count"])[0]
                    except (KeyError, struct.error):
                        pass
                    f.seek(avail, 1)
                elif op == OP_CONNECTION:
                    data = memoryview(f.read(avail))
                    if avail == dlen:
                        conn = self._connection(header, data)
                        if conn is not None:
                            yield ("connection", conn)
                elif op == OP_MSG_DATA:
                    data = memoryview(f.read(avail))
                    if avail == dlen:
                        yield from self._message(header, data)
                    else:
                        self.stats.messages_lost += 1
                elif op == OP_CHUNK_INFO:
                    return  # the index section: all chunks are behind us
                else:
                    f.seek(avail, 1)
                if avail < dlen:
                    self._truncated(size, pos, "a record")
                    return
                pos = data_pos + dlen

    def _truncated(self, size: int, pos: int, what: str) -> None:
        self.stats.truncated_at = size
        self._problem(f"the file is truncated at byte {size}, inside {what} that starts at byte {pos}")

    @staticmethod
    def _connection(header: dict[str, memoryview], data: memoryview) -> Ros1Connection | None:
        try:
            conn = _U32.unpack(header["conn"])[0]
            fields = _fields(data)
            topic = bytes(header.get("topic", fields.get("topic", b""))).decode()
            msgtype = bytes(fields["type"]).decode()
            msgdef = bytes(fields.get("message_definition", b"")).decode()
        except (KeyError, ValueError, struct.error, UnicodeDecodeError):
            return None
        return Ros1Connection(conn, topic, msgtype, msgdef)

    def _message(self, header: dict[str, memoryview], data: memoryview) -> Iterator[tuple]:
        try:
            conn = _U32.unpack(header["conn"])[0]
            sec, nsec = struct.unpack("<II", header["time"])
        except (KeyError, struct.error):
            self.stats.messages_lost += 1
            return
        t = sec * 1_000_000_000 + nsec
        self.stats.messages += 1
        if self.stats.last_time is None or t > self.stats.last_time:
            self.stats.last_time = t
        yield ("message", conn, t, data)

    def _chunk(self, header: dict[str, memoryview], data: memoryview, pos: int, partial: bool) -> Iterator[tuple]:
        self.stats.chunks += 1
        before = self.stats.messages
        try:
            compression = bytes(header["compression"]).decode()
            usize = _U32.unpack(header["size"])[0]
            raw = _decompress(compression, data, usize, partial)
        except Exception as err:  # noqa: BLE001
            self._problem(f"the chunk at byte {pos} does not decompress ({err}); its messages are lost")
            self._lost_chunk_pending = True
            return
        buf = raw if isinstance(raw, memoryview) else memoryview(raw)
        o, n = 0, len(buf)
        tail_lost = 0  # a message record cut by the end of the (partial) chunk
        while o < n:
            if o + 4 > n:
                break
            (hlen,) = _U32.unpack_from(buf, o)
            if o + 4 + hlen + 4 > n:
                tail_lost = 1 if partial else 0
                break
            try:
                header_i = _fields(buf[o + 4 : o + 4 + hlen])
                op = header_i["op"][0]
            except (ValueError, KeyError, IndexError):
                self._problem(f"a record in the chunk at byte {pos} is damaged; the rest of the chunk is skipped")
                break
            (dlen,) = _U32.unpack_from(buf, o + 4 + hlen)
            d0 = o + 8 + hlen
            if d0 + dlen > n:
                tail_lost = 1 if op == OP_MSG_DATA else 0
                break
            body = buf[d0 : d0 + dlen]
            if op == OP_MSG_DATA:
                yield from self._message(header_i, body)
            elif op == OP_CONNECTION:
                conn = self._connection(header_i, body)
                if conn is not None:
                    yield ("connection", conn)
            o = d0 + dlen
        if not partial:
            self.stats.messages_lost += tail_lost
            return
        got = self.stats.messages - before
        # The rest of the cut chunk is gone: estimate its messages from the average size of those read.
        missing = max(0, usize - o)
        est = max(tail_lost, int(round(missing / (o / got))) if got and missing else tail_lost)
        self.stats.messages_lost += est
        later = ""
        declared = self.stats.chunk_count
        if declared and declared > self.stats.chunks:
            left = declared - self.stats.chunks
            full = self.stats.chunks - 1
            per_chunk = (before / full) if full > 0 else (got + est)
            later_est = int(round(left * per_chunk))
            self.stats.messages_lost += later_est
            later = (
                f"; the bag header declares {declared} chunks, so {left} later chunks "
                f"(about {later_est} messages) are missing too"
            )
        self._problem(
            f"the file is truncated at byte {self.stats.truncated_at or '?'}, inside the chunk that starts at "
            f"byte {pos}; {got} messages were recovered from it, about {est} more in it are lost{later}"
        )
