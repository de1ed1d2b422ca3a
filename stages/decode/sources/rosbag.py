"""ROS 1 ``.bag`` files and ROS 2 bags (``.db3`` file, or a bag folder with
``metadata.yaml``) through ``rosbags``.

A ROS 1 bag whose index is missing or damaged (cut short, or never
indexed) is read record by record by
:class:`~stages.decode.sources.ros1_records.Ros1Records` instead, with a
warning. A ROS 2 bag that fails part-way (a truncated SQLite file) keeps
the messages read up to that point; the number lost is the container's
message count minus those read.
"""

from __future__ import annotations

import struct
from array import array
from collections.abc import Callable, Collection, Iterable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

from pipeline.errors import SourceError
from pipeline.stage import StageReport
from stages.decode.messages import (
    cdr_header_stamp,
    image_payload_from_message,
    pose_from_message,
    ros1_header_stamp,
)
from stages.decode.sources.base import (
    IMAGE_TYPES,
    POSE_TYPES,
    CorruptImage,
    ImagePayload,
    ImageStamp,
    PoseStamp,
    RecordingFormat,
    RecordingReader,
    ScanEvent,
    TopicTable,
    normalise_type,
)
from stages.decode.sources.db3_records import Db3Recovery
from stages.decode.sources.ros1_records import MAGIC as ROS1_MAGIC
from stages.decode.sources.ros1_records import Ros1Records, bounded_chunk_decompressor

if TYPE_CHECKING:
    import numpy as np

    from stages.decode.config import DecodeConfig


def _role(msgtype: str, topic: str, image_topics: Collection[str] | None, pose_topics: Collection[str] | None) -> str | None:
    """"image" or "pose" for a topic of (normalised) ``msgtype`` that the decode reads, else None (None: every topic of its kind)."""
    if msgtype in IMAGE_TYPES and (image_topics is None or topic in image_topics):
        return "image"
    if msgtype in POSE_TYPES and (pose_topics is None or topic in pose_topics):
        return "pose"
    return None


def _head(path: Path) -> bytes:
    try:
        with open(path, "rb") as f:
            return f.read(16)
    except OSError:
        return b""


def _is_ros1(path: Path) -> bool:
    if path.is_dir():
        return False
    try:
        with open(path, "rb") as f:
            return f.read(len(ROS1_MAGIC)) == ROS1_MAGIC
    except OSError:
        return False


class RosbagReader(RecordingReader):
    format = "rosbag"

    def __init__(self, path: Path, report: StageReport, timestamp_source: str = "log") -> None:
        super().__init__(path, report)
        self.header_stamps = timestamp_source == "header"
        self.ros1 = _is_ros1(path)
        self._any: Any = None
        self._linear = False
        self._typestore: Any = None
        self._table = TopicTable()
        self._db3: Db3Recovery | None = None
        # per topic, the recorded position of each message the rosbags scan yielded (see recorded_order)
        self._positions: dict[str, array] | None = None
        self._open()

    # -- opening ---------------------------------------------------------------
    def _open(self) -> None:
        from rosbags.highlevel import AnyReader
        from rosbags.typesys import Stores, get_typestore

        path = self.path
        if path.is_file() and path.stat().st_size == 0:
            raise SourceError(f"{path}: the recording is empty (0 bytes)")
        if not self.ros1 and path.is_file() and path.suffix not in (".db3", ".mcap"):
            if _head(path).startswith(_SQLITE_MAGIC):
                # rosbags picks a ROS 2 bag's storage by the file name; decode.format cannot change that
                raise SourceError(
                    f"{path}: an SQLite file (a ROS 2 .db3 bag) whose name ends in {path.suffix or 'no suffix'!r}; "
                    f"rename it to end in .db3"
                )
            raise SourceError(
                f"{path}: not a ROS 1 bag (no '#ROSBAG V2.0' magic) and not a ROS 2 .db3 file; "
                f"set decode.format or check the file"
            )
        default = get_typestore(Stores.ROS1_NOETIC if self.ros1 else Stores.ROS2_HUMBLE)
        if self.ros1 and path.suffix != ".bag":
            # rosbags tells ROS 1 from ROS 2 by the ".bag" suffix (".bag.active", renamed files)
            self.report.info["rosbag_reader"] = "record by record (file name does not end in .bag)"
            self._linear = True
            self._typestore = default
            return
        try:
            reader = AnyReader([path], default_typestore=default)
            reader.open()
            if self.ros1:
                _bound_ros1_chunks(path, reader)
        except Exception as err:  # noqa: BLE001 - rosbags raises several types
            if self.ros1:
                self.report.warn(
                    f"{path.name}: rosbags cannot use the bag's index ({err}); reading it record by record "
                    f"(a bag cut short or never indexed)"
                )
                self._linear = True
                self._typestore = default
                return
            db3 = self._db3_file()
            if db3 is None:
                raise SourceError(
                    f"{path}: cannot read the ROS 2 bag ({err}); check the file (or its metadata.yaml)"
                ) from None
            self._db3 = Db3Recovery(db3)
            self.report.warn(
                f"{path.name}: rosbags cannot open the bag ({err}); reading the readable rows of "
                f"{db3.name} directly (a file cut short?)"
            )
            self._linear = True
            self._typestore = default
            for tid, (topic, msgtype) in self._db3.topics.items():
                self._table.add(topic, normalise_type(msgtype))
            return
        self._any = reader
        for conn in reader.connections:
            self._table.add(conn.topic, normalise_type(conn.msgtype), conn.msgcount)

    def _db3_file(self) -> Path | None:
        if self.path.is_file() and self.path.suffix == ".db3":
            return self.path
        if self.path.is_dir():
            files = sorted(self.path.glob("*.db3"))
            if len(files) == 1:
                return files[0]
        return None

    def close(self) -> None:
        if self._db3 is not None:
            self._db3.close()
            self._db3 = None
        if self._any is not None:
            try:
                self._any.close()
            except Exception:  # noqa: BLE001
                pass
            self._any = None

    def known_topics(self) -> TopicTable | None:
        # rosbags lists the topics at open; so does a damaged .db3's topics table; a ROS 1 bag read
        # record by record only reveals them as its connection records go by
        return None if (self._linear and self._db3 is None) else self._table

    def topics(self) -> TopicTable:
        return self._table

    def recorded_order(self, topic: str) -> np.ndarray | None:
        if self._positions is None:
            return None
        import numpy as np

        return np.frombuffer(self._positions.get(topic, array("q")), dtype=np.int64)

    def _file_positions(self, conns: list[Any]) -> Callable[[Any, int, int], int | None] | None:
        """For the rosbags scan over ``conns``: a function of (connection, log time, the message's ordinal on its
        topic) giving the message's position in the order it was recorded, or None where that order cannot be
        read (then the scan's order is all the clock check sees, and the manifest says so).

        rosbags yields an intact bag's messages sorted by log time (a ROS 1 bag through its index, a .db3 with
        "ORDER BY timestamp"), which hides a log clock that was reset. The recorded order is a ROS 1 index
        entry's place in the file (chunk, offset), a .db3 row's id and an MCAP message index entry's place
        (chunk, offset), file by file in a bag folder.
        """
        try:
            return self._ros1_positions(conns) if self.ros1 else self._ros2_positions(conns)
        except Exception as err:  # noqa: BLE001 - rosbags internals or a storage plain SQL cannot read
            self._no_recorded_order(f"{type(err).__name__}: {err}")
            return None

    def _no_recorded_order(self, why: str) -> None:
        self._positions = None
        self.report.info["clock_reset_check"] = (
            f"read order only: the order the messages were recorded in cannot be read ({why}), so a clock reset "
            f"can go unnoticed"
        )
        # a warning, not only a manifest note: the check that stops interleaved poses did not run (a storage
        # plain SQL cannot read, or a rosbags release whose internals moved)
        self.report.count("clock_check_skipped", 1)
        self.report.warn(
            f"{self.path.name}: the order the messages were recorded in cannot be read ({why}); a reset log clock "
            "would go unnoticed. If the recording may hold one, set decode.timestamp_source = \"header\""
        )

    def _ros1_positions(self, conns: list[Any]) -> Callable[[Any, int, int], int | None]:
        import heapq

        (bag,) = self._any.readers
        chunk = {pos: i for i, pos in enumerate(sorted(c.pos for c in bag.chunk_infos))}
        # the same merge of the per-connection (time-sorted) indexes that rosbags' messages() walks, so the
        # n-th entry is the n-th message it yields
        entries = heapq.merge(*[bag.indexes[c.id] for c in conns])

        def position(conn: Any, t: int, ordinal: int) -> int | None:
            e = next(entries, None)
            if e is None or e.time != t:
                return None
            return (chunk[e.chunk_pos] << 32) | e.offset

        return position

    def _ros2_positions(self, conns: list[Any]) -> Callable[[Any, int, int], int | None] | None:
        import numpy as np

        parts: list[Any] = []
        for reader in self._any.readers:
            storage = reader.storage
            # a bag folder holds one storage per file, in the order they were recorded (metadata.yaml)
            parts += getattr(storage, "storages", None) or [storage]
        topics = {c.topic for c in conns}
        t: dict[str, list[np.ndarray]] = {topic: [] for topic in topics}
        rank: dict[str, list[np.ndarray]] = {topic: [] for topic in topics}
        for i, part in enumerate(parts):
            found = _part_file_order(part, topics)
            if found is None:
                self._no_recorded_order(f"{getattr(part, 'path', 'a storage file')} has no message index to read it from")
                return None
            for topic, (ti, ri) in found.items():
                t[topic].append(ti)
                rank[topic].append((i << 40) | ri)
        by_topic: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        for topic in topics:
            ta = np.concatenate(t[topic]) if t[topic] else np.zeros(0, dtype=np.int64)
            ra = np.concatenate(rank[topic]) if rank[topic] else np.zeros(0, dtype=np.int64)
            # the topic's k-th message in rosbags' time order; among equal log times the file order is a guess,
            # which cannot matter: they were logged at the same instant
            order = np.lexsort((ra, ta))
            by_topic[topic] = (ta[order], ra[order])

        def position(conn: Any, t: int, ordinal: int) -> int | None:
            ta, ra = by_topic[conn.topic]
            if ordinal >= len(ta) or ta[ordinal] != t:
                return None
            return int(ra[ordinal])

        return position

    # -- helpers -----------------------------------------------------------------
    def _selected(self, image_topics: Collection[str] | None, pose_topics: Collection[str] | None) -> list[Any]:
        return [c for c in self._any.connections if _role(normalise_type(c.msgtype), c.topic, image_topics, pose_topics)]

    def _stamp(self, raw: Any) -> int | None:
        return ros1_header_stamp(raw) if self.ros1 else cdr_header_stamp(raw)

    def _deserialize(self, raw: Any, msgtype: str) -> Any:
        if self._db3 is not None:
            return self._typestore.deserialize_cdr(raw, msgtype)
        if self._linear:
            return self._typestore.deserialize_ros1(raw, msgtype)
        return self._any.deserialize(raw, msgtype)

    def _register_linear_types(self, msgtype: str, msgdef: str) -> None:
        if not msgdef:
            return
        try:
            from rosbags.typesys import get_types_from_msg

            self._typestore.register(get_types_from_msg(msgdef, msgtype))
        except Exception:  # noqa: BLE001 - the bundled ROS 1 types are the fallback
            pass

    # -- pass 1 ------------------------------------------------------------------
    def scan(self, image_topics: Collection[str] | None, pose_topics: Collection[str] | None) -> Iterator[ScanEvent]:
        self._scan_args = (image_topics, pose_topics)
        if self._db3 is not None:
            yield from self._scan_db3(image_topics, pose_topics)
            return
        if self._linear:
            yield from self._scan_linear(image_topics, pose_topics)
            return
        conns = self._selected(image_topics, pose_topics)
        if not conns:
            return
        expected = {c.topic: 0 for c in conns}
        for c in conns:
            expected[c.topic] += c.msgcount
        read = dict.fromkeys(expected, 0)
        ordinal: dict[str, int] = {}
        bad_pose: dict[str, int] = {}
        last_t = None
        self._positions = {c.topic: array("q") for c in conns}
        position = self._file_positions(conns)
        try:
            for conn, t, raw in self._any.messages(connections=conns):
                n = read[conn.topic]
                read[conn.topic] = n + 1
                last_t = t
                pos = None
                if position is not None:
                    try:
                        pos = position(conn, t, n)
                    except Exception:  # noqa: BLE001 - an index that disagrees with itself: no recorded order
                        pos = None
                    if pos is None:
                        position = None
                        self._no_recorded_order(f"message {n} of {conn.topic} is not where the index says")
                msgtype = normalise_type(conn.msgtype)
                if msgtype in IMAGE_TYPES:
                    k = ordinal.get(conn.topic, 0)
                    ordinal[conn.topic] = k + 1
                    event: ScanEvent | None = ImageStamp(conn.topic, k, self._stamp(raw) if self.header_stamps else t)
                else:
                    event = self._pose_event(conn.topic, msgtype, raw, conn.msgtype, t, bad_pose)
                if event is not None:
                    if self._positions is not None:
                        self._positions[conn.topic].append(pos or 0)
                    yield event
        except Exception as err:  # noqa: BLE001 - a damaged container: keep what was read
            total_read = sum(read.values())
            lost = max(0, sum(expected.values()) - total_read)
            self.report.count("messages_lost", lost)
            where = f" after message {total_read}" + (f" (log time {last_t} ns)" if last_t is not None else "")
            self.report.warn(
                f"{self.path.name}: reading stopped{where}: {type(err).__name__}: {err}; "
                f"{lost} of {sum(expected.values())} messages on the decoded topics are lost"
            )
            self.report.info["messages_read"] = total_read
        self._finish_pose_errors(bad_pose)

    def _finish_pose_errors(self, bad_pose: dict[str, int]) -> None:
        for topic, n in bad_pose.items():
            self.report.count("corrupt_poses", n)
            self.report.warn(f"{self.path.name}: {n} messages on {topic} do not deserialise and were skipped")

    def _pose_event(self, topic: str, msgtype: str, raw: Any, wire_type: str, t: int, bad_pose: dict[str, int]) -> PoseStamp | None:
        """The pose in ``raw`` (ROS type ``msgtype``), or None counted in ``bad_pose`` when it does not deserialise."""
        try:
            *pose, stamp = pose_from_message(msgtype, self._deserialize(raw, wire_type))
        except Exception:  # noqa: BLE001 - any damage to one message: counted, reported once per topic
            bad_pose[topic] = bad_pose.get(topic, 0) + 1
            return None
        return PoseStamp(topic, stamp if self.header_stamps else t, *pose)

    def _scan_linear(self, image_topics: Collection[str] | None, pose_topics: Collection[str] | None) -> Iterator[ScanEvent]:
        records = Ros1Records(self.path, self.report)
        roles: dict[int, tuple[str, str, str | None]] = {}
        ordinal: dict[str, int] = {}
        bad_pose: dict[str, int] = {}
        counts: dict[int, int] = {}
        for item in records.iter_records():
            if item[0] == "connection":
                conn = item[1]
                if conn.conn not in roles:
                    msgtype = normalise_type(conn.msgtype)
                    self._register_linear_types(msgtype, conn.msgdef)
                    roles[conn.conn] = (conn.topic, msgtype, _role(msgtype, conn.topic, image_topics, pose_topics))
                    self._table.add(conn.topic, msgtype)
                continue
            _, cid, t, data = item
            counts[cid] = counts.get(cid, 0) + 1
            role = roles.get(cid)
            if role is None or role[2] is None:
                continue
            topic, msgtype, kind = role
            if kind == "image":
                k = ordinal.get(topic, 0)
                ordinal[topic] = k + 1
                yield ImageStamp(topic, k, ros1_header_stamp(data) if self.header_stamps else t)
            elif (event := self._pose_event(topic, msgtype, bytes(data), msgtype, t, bad_pose)) is not None:
                yield event
        for cid, n in counts.items():
            if cid in roles:
                self._table.add(roles[cid][0], roles[cid][1], n)
        st = records.stats
        if st.messages_lost:
            self.report.count("messages_lost", st.messages_lost)
        if st.truncated_at is not None:
            self.report.info["truncated_at_byte"] = st.truncated_at
            if st.last_time is not None:
                self.report.info["last_readable_log_time_ns"] = st.last_time
        self.report.info["messages_read"] = st.messages
        self._finish_pose_errors(bad_pose)

    def _scan_db3(self, image_topics: Collection[str] | None, pose_topics: Collection[str] | None) -> Iterator[ScanEvent]:
        assert self._db3 is not None
        roles: dict[int, tuple[str, str, str]] = {}
        for tid, (topic, msgtype) in self._db3.topics.items():
            t = normalise_type(msgtype)
            if kind := _role(t, topic, image_topics, pose_topics):
                roles[tid] = (topic, t, kind)
        need_data = {tid for tid, r in roles.items() if r[2] == "pose" or self.header_stamps}
        bad_pose: dict[str, int] = {}
        counts: dict[int, int] = {}
        for rid, tid, t, data in self._db3.rows(need_data):
            counts[tid] = counts.get(tid, 0) + 1
            role = roles.get(tid)
            if role is None:
                continue
            topic, msgtype, kind = role
            if kind == "image":
                yield ImageStamp(topic, rid, cdr_header_stamp(data) if self.header_stamps and data else t)
            elif (event := self._pose_event(topic, msgtype, data, msgtype, t, bad_pose)) is not None:
                yield event
        for tid, n in counts.items():
            topic, msgtype = self._db3.topics[tid]
            self._table.add(topic, normalise_type(msgtype), n)
        st = self._db3.stats
        declared = self._db3.declared_messages()
        lost = st.messages_lost
        if declared is not None:
            lost = max(lost, declared - st.messages)
        if lost:
            self.report.count("messages_lost", lost)
        where = f"after row id {st.stopped_at_id}" if st.stopped_at_id is not None else "at the last readable row"
        total = (
            f"; the bag's metadata declares {declared} messages, so {lost} are lost"
            if declared is not None
            else (f"; {lost} unreadable rows were skipped" if lost else "")
            + "; rows stored in the missing part of the file cannot be counted"
        )
        self.report.warn(
            f"{self.path.name}: recovered {st.messages} messages; reading stopped {where}"
            + (f" (log time {st.last_time} ns)" if st.last_time is not None else "")
            + total
        )
        self.report.info["messages_read"] = st.messages
        self._finish_pose_errors(bad_pose)

    # -- pass 2 ------------------------------------------------------------------
    def read_images(self, topic: str, keys: Collection[int]) -> Iterator[tuple[int, ImagePayload]]:
        wanted = keys if isinstance(keys, (set, frozenset)) else set(keys)
        if not wanted:
            return
        if self._db3 is not None:
            msgtype = next((normalise_type(t) for n, t in self._db3.topics.values() if n == topic), "")
            for rid in sorted(wanted):
                data = self._db3.data(rid)
                if data is None:
                    yield rid, CorruptImage("the row cannot be read from the damaged bag")
                else:
                    yield rid, self._payload(data, msgtype)
            return
        last = max(wanted)
        k = -1
        if self._linear:
            records = Ros1Records(self.path, None)
            msgtypes: dict[int, str] = {}
            for item in records.iter_records():
                if item[0] == "connection":
                    conn = item[1]
                    if conn.topic == topic:
                        msgtypes[conn.conn] = normalise_type(conn.msgtype)
                    continue
                msgtype = msgtypes.get(item[1])
                if msgtype is None or msgtype not in IMAGE_TYPES:
                    continue
                k += 1
                if k in wanted:
                    yield k, self._payload(item[3], msgtype)
                    if k >= last:
                        return
            return
        # Same connection set as the scan, so the per-topic order (hence the keys) is identical.
        image_topics, pose_topics = getattr(self, "_scan_args", (None, None))
        conns = self._selected(image_topics, pose_topics)
        try:
            for conn, _t, raw in self._any.messages(connections=conns):
                if conn.topic != topic:
                    continue
                msgtype = normalise_type(conn.msgtype)
                if msgtype not in IMAGE_TYPES:
                    continue
                k += 1
                if k in wanted:
                    yield k, self._payload(raw, conn.msgtype)
                    if k >= last:
                        return
        except Exception:  # noqa: BLE001 - damage already reported by the scan
            return

    def _payload(self, raw: Any, msgtype: str) -> ImagePayload:
        try:
            return image_payload_from_message(normalise_type(msgtype), self._deserialize(bytes(raw), msgtype))
        except Exception as err:  # noqa: BLE001
            return CorruptImage(f"message does not deserialise as {msgtype} ({type(err).__name__}: {err})")


_SQLITE_MAGIC = b"SQLite format 3\x00"
_MCAP_INDEX_HEAD = struct.Struct("<BQHI")  # opcode, record length, channel id, entries' byte length
_MCAP_INDEX_ENTRY = struct.Struct("<QQ")  # log time, offset in the chunk's records


def _part_file_order(part: Any, topics: Collection[str]) -> dict[str, tuple[np.ndarray, np.ndarray]] | None:
    """Per topic, (log times, positions in the file) of its messages in one storage file of a ROS 2 bag (a
    rosbags storage reader), or None where the file does not say where its messages are."""
    import numpy as np

    db = getattr(part, "dbconn", None)
    if db is not None:  # SQLite: rows are inserted as the messages arrive; one scan of the table for all topics
        names = sorted(topics)
        query = (
            "SELECT topics.name, messages.timestamp, messages.id FROM messages JOIN topics ON "
            f"messages.topic_id = topics.id WHERE topics.name IN ({','.join('?' * len(names))})"
        )
        try:
            return _db3_file_order(db.execute(query, names), names)
        except (TypeError, OverflowError, KeyError):
            pass  # a column that is not an integer in some row: numpy's conversion below decides, as it always did
        rows = list(db.execute(query, names))
        out: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        for name in names:
            arr = np.asarray([(ts, rid) for n, ts, rid in rows if n == name], dtype=np.int64).reshape(-1, 2)
            out[name] = (arr[:, 0].copy(), arr[:, 1].copy())
        return out
    path = getattr(part, "path", None)
    if path is None or Path(str(path)).suffix != ".mcap":
        return None
    found: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for topic in topics:
        one = _mcap_file_order(Path(str(path)), topic)
        if one is None:
            return None
        found[topic] = one
    return found


def _db3_file_order(rows: Iterable[tuple[Any, Any, Any]], names: list[str]) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Per topic, (log times, row ids) of the rows ``(topic name, timestamp, id)``, gathered 16 bytes a message:
    a list of the rows would hold hundreds of bytes a message, gigabytes for a day-long bag."""
    import numpy as np

    times = {name: array("q") for name in names}
    ids = {name: array("q") for name in names}
    for name, ts, rid in rows:
        if type(ts) is not int or type(rid) is not int:
            raise TypeError("not an integer")
        times[name].append(ts)
        ids[name].append(rid)
    return {
        name: (np.frombuffer(times[name], dtype=np.int64).copy(), np.frombuffer(ids[name], dtype=np.int64).copy())
        for name in names
    }


def _mcap_file_order(path: Path, topic: str) -> tuple[np.ndarray, np.ndarray] | None:
    """From the summary's chunk indexes and each chunk's message index records (no chunk is decompressed)."""
    import numpy as np
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
        if summary is None or not summary.chunk_indexes:
            return None
        ids = {cid for cid, ch in summary.channels.items() if ch.topic == topic}
        times: list[int] = []
        chunk_no: list[int] = []
        offsets: list[int] = []
        for n, chunk in enumerate(sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)):
            for cid in ids:
                at = chunk.message_index_offsets.get(cid)
                if at is None:
                    continue
                f.seek(at)
                op, _length, got, size = _MCAP_INDEX_HEAD.unpack(f.read(_MCAP_INDEX_HEAD.size))
                if op != 0x07 or got != cid:
                    return None
                for t, off in _MCAP_INDEX_ENTRY.iter_unpack(f.read(size)):
                    times.append(t)
                    chunk_no.append(n)
                    offsets.append(off)
    if not times:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    order = np.lexsort((np.asarray(offsets), np.asarray(chunk_no)))
    rank = np.empty(len(order), dtype=np.int64)
    rank[order] = np.arange(len(order))
    return np.asarray(times, dtype=np.int64), rank


def _bound_ros1_chunks(path: Path, reader: Any) -> None:
    """Give each chunk rosbags indexed a decompressor that stops at the size its header declares: rosbags
    expands a chunk whole (bz2 reaches ~100000:1, so a few kB of bag can ask for gigabytes)."""
    for part in getattr(reader, "readers", ()):
        chunks = getattr(part, "chunks", None)
        if not isinstance(chunks, dict):
            continue  # a rosbags version that keeps chunks otherwise: its own decompression stands
        with open(path, "rb") as f:
            for pos, chunk in chunks.items():
                bounded = bounded_chunk_decompressor(f, pos)
                if bounded is not None and hasattr(chunk, "_replace"):
                    chunks[pos] = chunk._replace(decompressor=bounded)


def _is_rosbag(path: Path, head: bytes | None) -> bool:
    if head is None:
        return (path / "metadata.yaml").is_file()
    return head.startswith(ROS1_MAGIC) or head.startswith(_SQLITE_MAGIC)


def _open(path: Path, config: DecodeConfig, report: StageReport) -> RosbagReader:
    return RosbagReader(path, report, config.timestamp_source)


FORMAT = RecordingFormat(
    "ROS 1 .bag, ROS 2 .db3 / bag folders", _open, _is_rosbag,
    suffixes=(".bag", ".db3"), folder="a ROS 2 bag (metadata.yaml)",
)  # fmt: skip
