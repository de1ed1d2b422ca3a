"""A linear, damage-tolerant reader of MCAP records.

``mcap``'s readers stop at the first damaged byte (a truncated file has no
summary, and a cut chunk raises). This reader walks the data section record
by record, keeps everything that is readable and reports what is not:

* a file that ends early (no footer): the records before the cut are read;
  a cut chunk is decompressed as far as its bytes go (zstd, lz4 and
  uncompressed chunks all stream) and its complete messages are kept;
* a chunk that does not decompress: skipped; its message count comes from
  the message index records that follow it (or the summary when present);
* a chunk whose CRC does not match: its messages are dropped (counted as
  lost, with a warning), because poses and images must never come from bytes
  known to be damaged; its schema and channel records are still read, so
  later chunks' messages on those channels stay usable. Both passes of a
  reader check CRCs, so they agree on which messages exist.

Records are parsed with ``struct`` on memoryviews of one chunk at a time, so
memory stays at about one chunk whatever the file size.
"""

from __future__ import annotations

import struct
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

from pipeline.errors import SourceError
from pipeline.stage import StageReport

MAGIC = b"\x89MCAP0\r\n"

OP_HEADER = 0x01
OP_FOOTER = 0x02
OP_SCHEMA = 0x03
OP_CHANNEL = 0x04
OP_MESSAGE = 0x05
OP_CHUNK = 0x06
OP_MESSAGE_INDEX = 0x07
OP_DATA_END = 0x0F

_KNOWN_OPS = frozenset(range(0x01, 0x10))
_REC = struct.Struct("<BQ")
_MSG = struct.Struct("<HIQQ")
_CHUNK_HEAD = struct.Struct("<QQQII")


@dataclass(frozen=True)
class SchemaRec:
    id: int
    name: str
    encoding: str
    data: bytes


@dataclass(frozen=True)
class ChannelRec:
    id: int
    schema_id: int
    topic: str
    message_encoding: str


@dataclass
class ReadStats:
    """What one linear pass saw and lost."""

    messages: int = 0
    messages_lost: int = 0
    chunks: int = 0
    chunks_lost: int = 0
    crc_mismatches: int = 0
    truncated_at: int | None = None
    damaged_records: int = 0
    footer: bool = False
    last_log_time: int | None = None
    problems: list[str] = field(default_factory=list)
    per_channel: dict[int, int] = field(default_factory=dict)


def _string(buf: memoryview, o: int) -> tuple[str, int]:
    (n,) = struct.unpack_from("<I", buf, o)
    o += 4
    if o + n > len(buf):
        raise ValueError("string runs past its record")
    return str(buf[o : o + n], "utf-8"), o + n


def _schema(buf: memoryview) -> SchemaRec:
    (sid,) = struct.unpack_from("<H", buf, 0)
    name, o = _string(buf, 2)
    enc, o = _string(buf, o)
    (n,) = struct.unpack_from("<I", buf, o)
    o += 4
    if o + n > len(buf):
        raise ValueError("schema data runs past its record")
    return SchemaRec(sid, name, enc, bytes(buf[o : o + n]))


def _channel(buf: memoryview) -> ChannelRec:
    cid, sid = struct.unpack_from("<HH", buf, 0)
    topic, o = _string(buf, 4)
    enc, o = _string(buf, o)
    return ChannelRec(cid, sid, topic, enc)


def _resync(f, start: int, size: int) -> int | None:  # noqa: ANN001
    """Offset of the next plausible Chunk record at or after ``start`` (None if there is none)."""
    window = 1 << 20
    at = start
    while at < size:
        f.seek(at)
        buf = f.read(window + 64)
        if not buf:
            return None
        i = buf.find(b"\x06")
        while 0 <= i < min(window, len(buf)):
            if i + 45 <= len(buf):
                length = struct.unpack_from("<Q", buf, i + 1)[0]
                _s, _e, usize, _crc, clen = _CHUNK_HEAD.unpack_from(buf, i + 9)
                comp = bytes(buf[i + 9 + _CHUNK_HEAD.size : i + 9 + _CHUNK_HEAD.size + clen]) if clen <= 8 else None
                if (
                    comp in (b"", b"zstd", b"lz4")
                    and 40 <= length
                    and at + i + 9 + length <= size
                    and usize < (1 << 34)
                    and _s <= _e
                ):
                    return at + i
            i = buf.find(b"\x06", i + 1)
        at += window
    return None


#: the most one chunk may decompress to. Writers cut chunks at a few MB (one large message at most), while a
#: zstd frame of a few kB can state any content size and expand to gigabytes: a bomb is refused at this size.
MAX_CHUNK_BYTES = 1 << 30


def _decompress(compression: str, data: memoryview, size: int, partial: bool) -> bytes | memoryview:
    """At most ``size`` bytes (the chunk header's uncompressed_size, never the frame's own claim)."""
    if compression == "":
        return data
    if size > MAX_CHUNK_BYTES:
        raise ValueError(f"the chunk declares {size} bytes uncompressed, more than decode reads ({MAX_CHUNK_BYTES})")
    # one byte past the declared size is enough to tell a chunk that expands further (its length check fails)
    limit = size if partial else size + 1
    if compression == "zstd":
        import zstandard

        # decompress() trusts the frame's content size over max_output_size; a stream read stops at `limit`
        with zstandard.ZstdDecompressor().stream_reader(bytes(data), read_across_frames=True) as reader:
            return reader.read(limit)
    if compression == "lz4":
        import lz4.frame

        out = lz4.frame.LZ4FrameDecompressor()
        got = out.decompress(bytes(data), max_length=limit)
        if not partial and not out.eof and len(got) < limit:
            raise ValueError("the lz4 frame ends early")
        return got
    raise ValueError(f"unsupported chunk compression {compression!r}")


@dataclass(frozen=True)
class _CrcFailed:
    """A chunk that decompressed but whose CRC does not match: its messages are not to be used."""

    data: memoryview
    start: int
    end: int


class McapRecords:
    """Iterate schemas, channels and messages of one MCAP file in file order.

    ``iter_records`` yields ``("schema", SchemaRec)``, ``("channel",
    ChannelRec)`` and ``("message", channel_id, log_time, data)`` where
    ``data`` is a memoryview valid until the next item. Damage is recorded in
    :attr:`stats` (and, if ``report`` is given, as warnings and counters).
    """

    def __init__(self, path: Path, report: StageReport | None) -> None:
        self.path = path
        self.report = report
        self.stats = ReadStats()
        self._partial_tail: tuple[int, int] | None = None

    # -- damage bookkeeping --------------------------------------------------
    def _problem(self, text: str) -> None:
        self.stats.problems.append(text)
        if self.report is not None:
            self.report.warn(f"{self.path.name}: {text}")

    def _lost(self, n: int) -> None:
        self.stats.messages_lost += n

    # -- reading -------------------------------------------------------------
    def iter_records(self) -> Iterator[tuple]:
        path = self.path
        try:
            f = open(path, "rb")
        except OSError as err:
            raise SourceError(f"{path}: cannot open the recording ({err.strerror})") from None
        with f:
            size = f.seek(0, 2)
            f.seek(0)
            if size == 0:
                raise SourceError(f"{path}: the recording is empty (0 bytes)")
            if f.read(8) != MAGIC:
                raise SourceError(f"{path}: not an MCAP file (its first bytes are not the MCAP magic)")
            f.seek(size - 8)
            has_tail = size >= 16 and f.read(8) == MAGIC  # complete files end with the magic again
            f.seek(8)
            pos = 8
            pending_lost_chunk: tuple[int, int, int] | None = None  # (offset, start, end) of a dropped chunk
            lost_index_count = 0
            while True:
                if pos >= size:
                    if not self.stats.footer:
                        self.stats.truncated_at = pos
                        self._problem(
                            f"the file ends at byte {pos} without its end-of-data record (recording "
                            f"interrupted?); everything before it was read"
                        )
                    break
                head = f.read(9)
                if len(head) < 9:
                    self.stats.truncated_at = size
                    self._problem(f"the file is truncated at byte {size} inside a record header")
                    break
                op, length = _REC.unpack(head)
                end = pos + 9 + length
                if op != OP_MESSAGE_INDEX and pending_lost_chunk is not None:
                    self._close_lost_chunk(pending_lost_chunk, lost_index_count)
                    pending_lost_chunk, lost_index_count = None, 0
                if (end > size and has_tail) or not (op in _KNOWN_OPS or op >= 0x80):
                    # a damaged record header in the middle of an otherwise complete file
                    nxt = _resync(f, pos + 1, size)
                    self.stats.damaged_records += 1
                    if nxt is None:
                        self._problem(
                            f"the record at byte {pos} is damaged (opcode {op:#04x}, length {length}) and no "
                            f"chunk follows it; bytes {pos}..{size} were skipped"
                        )
                        break
                    self._problem(
                        f"the record at byte {pos} is damaged (opcode {op:#04x}, length {length}); bytes "
                        f"{pos}..{nxt} were skipped up to the next chunk"
                    )
                    pos = nxt
                    f.seek(pos)
                    continue
                if end > size:
                    self.stats.truncated_at = size
                    yield from self._truncated(f, op, pos, length, size)
                    break
                if op == OP_CHUNK:
                    body = memoryview(f.read(length))
                    result = self._chunk(body, pos)
                    if isinstance(result, tuple):
                        pending_lost_chunk, lost_index_count = result, 0
                    elif isinstance(result, _CrcFailed):
                        lost_before = self.stats.messages_lost
                        yield from self._records(result.data, pos, in_chunk=True, drop_messages=True)
                        self._problem(
                            f"the chunk at byte {pos} (log times {result.start}..{result.end} ns) fails its CRC check; "
                            f"its {self.stats.messages_lost - lost_before} messages were dropped (their bytes are damaged)"
                        )
                    else:
                        yield from self._records(result, pos, in_chunk=True)
                elif op in (OP_MESSAGE, OP_SCHEMA, OP_CHANNEL):
                    body = memoryview(f.read(length))
                    yield from self._one(op, body, pos)
                elif op == OP_MESSAGE_INDEX and pending_lost_chunk is not None:
                    body = memoryview(f.read(length))
                    if len(body) >= 6:
                        (nbytes,) = struct.unpack_from("<I", body, 2)
                        lost_index_count += nbytes // 16
                elif op == OP_FOOTER or op == OP_DATA_END:
                    # the data section is over; the summary section only repeats schemas and channels
                    self.stats.footer = True
                    break
                elif op == OP_HEADER:
                    f.seek(length, 1)
                else:
                    f.seek(length, 1)  # index, attachment, metadata, unknown: not ours
                pos = end
            if pending_lost_chunk is not None:
                self._close_lost_chunk(pending_lost_chunk, lost_index_count)

    def _close_lost_chunk(self, chunk: tuple[int, int, int], count: int) -> None:
        offset, start, end = chunk
        if count:
            self._lost(count)
            what = f"{count} messages"
        else:
            what = "an unknown number of messages (no message index follows it)"
        self._problem(
            f"the chunk at byte {offset} (log times {start}..{end} ns) does not decompress; "
            f"{what} in it are lost"
        )

    def _chunk(self, body: memoryview, pos: int) -> memoryview | bytes | _CrcFailed | tuple[int, int, int]:
        self.stats.chunks += 1
        try:
            start, end, usize, crc, clen = _CHUNK_HEAD.unpack_from(body, 0)
            o = _CHUNK_HEAD.size
            compression = str(body[o : o + clen], "utf-8")
            o += clen
            (rlen,) = struct.unpack_from("<Q", body, o)
            o += 8
            if o + rlen > len(body):
                raise ValueError("records run past the chunk")
            data = _decompress(compression, body[o : o + rlen], usize, partial=False)
            if len(data) != usize:
                raise ValueError(f"decompressed to {len(data)} bytes, header says {usize}")
        except Exception:  # noqa: BLE001 - any failure means the chunk is unreadable
            self.stats.chunks_lost += 1
            try:
                start, end = struct.unpack_from("<QQ", body, 0)
            except struct.error:
                start = end = 0
            return (pos, start, end)
        view = memoryview(data) if not isinstance(data, memoryview) else data
        if crc != 0 and zlib.crc32(view) != crc:  # 0: the writer computed no CRC
            self.stats.crc_mismatches += 1
            return _CrcFailed(view, start, end)
        return view

    def _one(self, op: int, body: memoryview, pos: int) -> Iterator[tuple]:
        try:
            if op == OP_MESSAGE:
                if len(body) < _MSG.size:
                    raise ValueError("message record too short")
                cid, _seq, log_time, _pub = _MSG.unpack_from(body, 0)
                self._count_message(cid, log_time)
                yield ("message", cid, log_time, body[_MSG.size :])
            elif op == OP_SCHEMA:
                yield ("schema", _schema(body))
            elif op == OP_CHANNEL:
                yield ("channel", _channel(body))
        except (struct.error, ValueError, UnicodeDecodeError) as err:
            if op == OP_MESSAGE:
                self._lost(1)
            self._problem(f"the record at byte {pos} is damaged ({err}) and was skipped")

    def _count_message(self, cid: int, log_time: int) -> None:
        st = self.stats
        st.messages += 1
        st.per_channel[cid] = st.per_channel.get(cid, 0) + 1
        if st.last_log_time is None or log_time > st.last_log_time:
            st.last_log_time = log_time

    def _records(
        self, data: memoryview | bytes, chunk_pos: int, in_chunk: bool, partial: bool = False, drop_messages: bool = False
    ) -> Iterator[tuple]:
        buf = data if isinstance(data, memoryview) else memoryview(data)
        n = len(buf)
        o = 0
        unpack_rec = _REC.unpack_from
        unpack_msg = _MSG.unpack_from
        msg_size = _MSG.size
        while o < n:
            if o + 9 > n:
                if not partial:
                    self._problem(f"the chunk at byte {chunk_pos} ends inside a record header")
                break
            op, ln = unpack_rec(buf, o)
            body_start = o + 9
            body_end = body_start + ln
            if body_end > n:
                if op == OP_MESSAGE:
                    self._lost(1)
                if not partial:
                    self._problem(f"a record in the chunk at byte {chunk_pos} runs past the chunk's end")
                self._partial_tail = (op, n - o)
                break
            if op == OP_MESSAGE:
                if ln < msg_size or drop_messages:
                    self._lost(1)
                else:
                    cid, _seq, log_time, _pub = unpack_msg(buf, body_start)
                    self._count_message(cid, log_time)
                    yield ("message", cid, log_time, buf[body_start + msg_size : body_end])
            elif op == OP_SCHEMA or op == OP_CHANNEL:
                yield from self._one(op, buf[body_start:body_end], chunk_pos)
            o = body_end

    def _truncated(self, f, op: int, pos: int, length: int, size: int) -> Iterator[tuple]:  # noqa: ANN001
        avail = size - pos - 9
        rest = memoryview(f.read(avail))
        if op == OP_CHUNK:
            before = self.stats.messages
            start = end = None
            try:
                start, end, usize, _crc, clen = _CHUNK_HEAD.unpack_from(rest, 0)
                o = _CHUNK_HEAD.size
                compression = str(rest[o : o + clen], "utf-8")
                o += clen + 8
                if o > len(rest):
                    raise ValueError("cut inside the chunk header")
                data = _decompress(compression, rest[o:], usize, partial=True)
            except Exception:  # noqa: BLE001
                data = b""
                usize = 0
            self._partial_tail = None
            yield from self._records(data, pos, in_chunk=True, partial=True)
            got = self.stats.messages - before
            lost_known = 1 if self._partial_tail and self._partial_tail[0] == OP_MESSAGE else 0
            # The rest of the chunk is gone: estimate its messages from the average size of those read.
            missing_bytes = max(0, usize - len(data))
            est = 0
            if got and missing_bytes:
                est = int(round(missing_bytes / (len(data) / got)))
                est = max(est, lost_known)
            self.stats.chunks += 1
            span = f" (log times {start}..{end} ns)" if start is not None else ""
            last = self.stats.last_log_time
            self._problem(
                f"the file is truncated at byte {size}, inside the chunk that starts at byte {pos}{span} "
                f"and declares {length} bytes ({length - avail} missing); {got} messages were recovered "
                f"from the cut chunk, about {est} more in it are lost"
                + (f", and nothing logged after {last} ns is left" if last is not None else "")
                + "; the file has no summary, so messages in later chunks cannot be counted"
            )
            self._lost(max(est, lost_known))
        else:
            if op == OP_MESSAGE:
                self._lost(1)
            self._problem(
                f"the file is truncated at byte {size}, inside a record (opcode {op:#04x}) that starts at "
                f"byte {pos} and declares {length} bytes"
                + ("; that message is lost" if op == OP_MESSAGE else "")
            )
