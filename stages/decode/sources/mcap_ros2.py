"""MCAP recordings: ROS 2 (CDR) channels, and Foxglove JSON channels.

Records are read by :class:`~stages.decode.sources.mcap_records.McapRecords`
(linear, damage tolerant); ROS 2 messages are deserialised with
``mcap_ros2``'s decoder generated from each channel's schema. Image messages
are not deserialised in the scan pass: their timestamp is the record's log
time (or, with ``timestamp_source="header"``, read straight from the first
bytes of the CDR payload).
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable, Collection, Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

from pipeline.stage import StageReport
from stages.decode.messages import PoseReading, cdr_header_stamp, cdr_pose, image_payload_from_message, pose_from_message
from stages.decode.sources import foxglove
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
from stages.decode.sources.mcap_records import MAGIC, ChannelRec, McapRecords, SchemaRec

if TYPE_CHECKING:
    from stages.decode.config import DecodeConfig


def _ros2_decoder(schema: SchemaRec) -> Callable[[bytes], Any]:
    """``mcap_ros2``'s decoder for a ros2msg schema (raises if the schema does not parse)."""
    from mcap.records import Schema
    from mcap_ros2.decoder import DecoderFactory

    decoder = DecoderFactory().decoder_for("cdr", Schema(id=schema.id, data=schema.data, encoding=schema.encoding, name=schema.name))
    if decoder is None:
        raise ValueError(f"schema {schema.name!r} is not a ros2msg schema")
    return decoder


class _Channel:
    __slots__ = ("topic", "msgtype", "kind", "family", "decoder", "error", "fast")

    def __init__(self, topic: str, msgtype: str, kind: str | None, family: str) -> None:
        self.topic = topic
        self.msgtype = msgtype
        self.kind = kind  # "image", "pose" or None
        self.family = family  # "ros2", "foxglove" or "other"
        self.decoder: Callable[[bytes], Any] | None = None
        self.error: str | None = None
        self.fast: bool | None = None  # pose fast path: None = not yet checked against the decoder


def _same(a: tuple, b: tuple) -> bool:  # type: ignore[type-arg]
    return all((u == v) or (isinstance(u, float) and math.isnan(u) and math.isnan(v)) for u, v in zip(a, b))


def _ros2_pose(ch: _Channel, data: memoryview) -> PoseReading:
    """Pose of a CDR message: struct fast path once it has matched the schema decoder on this channel."""
    if ch.fast:
        try:
            return cdr_pose(ch.msgtype, data)
        except (ValueError, struct.error):
            pass  # damaged or unusual: let the generic decoder decide
    assert ch.decoder is not None
    slow = pose_from_message(ch.msgtype, ch.decoder(bytes(data)))
    if ch.fast is None:
        try:
            ch.fast = _same(cdr_pose(ch.msgtype, data), slow)
        except (ValueError, struct.error):
            ch.fast = False
    return slow


#: the MCAP metadata record the built-in simulator writes (sim.recorder.METADATA_NAME)
SIMULATOR_METADATA = "hyperdcm_sim"


class McapReader(RecordingReader):
    format = "mcap"

    def __init__(self, path: Path, report: StageReport, timestamp_source: str = "log") -> None:
        super().__init__(path, report)
        self.header_stamps = timestamp_source == "header"
        self._table = TopicTable()
        self._schemas: dict[int, SchemaRec] = {}
        self._channels: dict[int, _Channel] = {}
        self._summary_checked = False
        self._known: TopicTable | None = None
        self._declared_messages: int | None = None

    def platform(self) -> dict[str, str] | None:
        try:
            from mcap.reader import make_reader

            with open(self.path, "rb") as f:
                for record in make_reader(f).iter_metadata():
                    if record.name == SIMULATOR_METADATA:
                        return dict(sorted(record.metadata.items()))
        except Exception:  # noqa: BLE001 - damaged or without an index: no platform claim
            return None
        return None

    # -- topics --------------------------------------------------------------
    def known_topics(self) -> TopicTable | None:
        """Topics from the summary section of an intact file (None if it has none)."""
        if self._summary_checked:
            return self._known
        self._summary_checked = True
        try:
            from mcap.reader import make_reader

            with open(self.path, "rb") as f:
                summary = make_reader(f).get_summary()
            if summary is None or not summary.channels:
                return None
            counts = summary.statistics.channel_message_counts if summary.statistics else {}
            if summary.statistics is not None:
                self._declared_messages = int(summary.statistics.message_count)
            table = TopicTable()
            for cid, ch in summary.channels.items():
                schema = summary.schemas.get(ch.schema_id)
                table.add(ch.topic, normalise_type(schema.name) if schema else "(no schema)", counts.get(cid))
            self._known = table
        except Exception:  # noqa: BLE001 - damaged or truncated: the linear scan will find the topics
            self._known = None
        return self._known

    def topics(self) -> TopicTable:
        return self._table

    def _register(self, ch: ChannelRec) -> _Channel:
        schema = self._schemas.get(ch.schema_id)
        name = schema.name if schema else ""
        msgtype = normalise_type(name) if name else "(no schema)"
        if ch.message_encoding == "cdr" and schema is not None and schema.encoding == "ros2msg":
            family = "ros2"
        elif name.startswith("foxglove."):
            family = "foxglove"
        else:
            family = "other"
        kind = "image" if msgtype in IMAGE_TYPES else "pose" if msgtype in POSE_TYPES else None
        info = _Channel(ch.topic, msgtype, kind, family)
        if kind is not None and family == "foxglove" and not foxglove.supported_encoding(ch.message_encoding):
            info.error = (
                f"channel {ch.topic} is {name} in {ch.message_encoding!r} encoding; decode reads Foxglove "
                f"channels in JSON encoding only (protobuf needs the protobuf package)"
            )
        elif kind is not None and family == "other":
            info.error = f"channel {ch.topic} ({name}) has encoding {ch.message_encoding!r}, which decode cannot read"
        elif kind is not None and family == "ros2":
            try:
                info.decoder = _ros2_decoder(schema)  # type: ignore[arg-type]
            except Exception as err:  # noqa: BLE001
                info.error = f"the schema of {ch.topic} ({name}) does not parse: {err}"
        self._channels[ch.id] = info
        return info

    # -- pass 1 ----------------------------------------------------------------
    def scan(self, image_topics: Collection[str] | None, pose_topics: Collection[str] | None) -> Iterator[ScanEvent]:
        records = McapRecords(self.path, self.report)
        ordinal: dict[str, int] = {}
        bad_pose: dict[str, int] = {}
        header = self.header_stamps
        channels = self._channels
        seen_topics: dict[int, str] = {}
        for item in records.iter_records():
            tag = item[0]
            if tag == "message":
                cid = item[1]
                ch = channels.get(cid)
                if ch is None or ch.kind is None:
                    continue
                data = item[3]
                if ch.kind == "image":
                    if image_topics is not None and ch.topic not in image_topics:
                        continue
                    k = ordinal.get(ch.topic, 0)
                    ordinal[ch.topic] = k + 1
                    if header:
                        t = cdr_header_stamp(data) if ch.family == "ros2" else foxglove.image_header_stamp(data)
                    else:
                        t = item[2]
                    yield ImageStamp(ch.topic, k, t)
                else:
                    if pose_topics is not None and ch.topic not in pose_topics:
                        continue
                    if ch.error is not None:
                        continue
                    try:
                        if ch.family == "ros2":
                            *pose, stamp = _ros2_pose(ch, data)
                        else:
                            *pose, stamp = foxglove.pose(data)
                    except Exception:  # noqa: BLE001 - a damaged pose message is skipped and counted
                        bad_pose[ch.topic] = bad_pose.get(ch.topic, 0) + 1
                        continue
                    yield PoseStamp(ch.topic, stamp if header else item[2], *pose)
            elif tag == "channel":
                rec = item[1]
                if rec.id not in channels or seen_topics.get(rec.id) != rec.topic:
                    info = self._register(rec)
                    seen_topics[rec.id] = rec.topic
                    self._table.add(rec.topic, info.msgtype)
            else:
                rec = item[1]
                self._schemas[rec.id] = rec
        st = records.stats
        self.known_topics()  # the summary's message count, when the file has one
        declared = self._declared_messages
        if declared is not None and st.messages + st.messages_lost < declared:
            missing = declared - st.messages - st.messages_lost
            st.messages_lost += missing
            self.report.warn(
                f"{self.path.name}: the summary declares {declared} messages but only {st.messages} were readable; "
                f"{declared - st.messages} are lost"
            )
        if st.damaged_records:
            self.report.count("damaged_records", st.damaged_records)
        for cid, n in st.per_channel.items():
            ch = channels.get(cid)
            if ch is not None:
                self._table.add(ch.topic, ch.msgtype, n)
        if st.messages_lost:
            self.report.count("messages_lost", st.messages_lost)
        if st.chunks_lost:
            self.report.count("chunks_lost", st.chunks_lost)
        if st.crc_mismatches:
            self.report.count("crc_mismatches", st.crc_mismatches)
        if st.truncated_at is not None:
            self.report.info["truncated_at_byte"] = st.truncated_at
            if st.last_log_time is not None:
                self.report.info["last_readable_log_time_ns"] = st.last_log_time
        for topic, n in bad_pose.items():
            self.report.count("corrupt_poses", n)
            self.report.warn(f"{self.path.name}: {n} messages on {topic} do not deserialise and were skipped")
        self.report.info["messages_read"] = st.messages

    def channel_error(self, topic: str) -> str | None:
        for ch in self._channels.values():
            if ch.topic == topic and ch.error:
                return ch.error
        return None

    # -- pass 2 ----------------------------------------------------------------
    def read_images(self, topic: str, keys: Collection[int]) -> Iterator[tuple[int, ImagePayload]]:
        wanted = keys if isinstance(keys, (set, frozenset)) else set(keys)
        if not wanted:
            return
        last = max(wanted)
        records = McapRecords(self.path, None)  # the same CRC checks as the scan: the same messages exist
        channels: dict[int, _Channel] = {}
        schemas: dict[int, SchemaRec] = {}
        k = -1
        for item in records.iter_records():
            tag = item[0]
            if tag == "message":
                ch = channels.get(item[1])
                if ch is None or ch.kind != "image" or ch.topic != topic:
                    continue
                k += 1
                if k in wanted:
                    yield k, self._payload(ch, item[3])
                    if k >= last:
                        return
            elif tag == "channel":
                rec = item[1]
                if rec.topic == topic:
                    known = self._channels.get(rec.id)
                    if known is not None and known.topic == topic:
                        channels[rec.id] = known
                    else:  # pragma: no cover - channel ids are stable between passes
                        self._schemas.update(schemas)
                        channels[rec.id] = self._register(rec)
                else:
                    channels[rec.id] = _Channel(rec.topic, "", None, "other")
            else:
                schemas[item[1].id] = item[1]

    @staticmethod
    def _payload(ch: _Channel, data: memoryview) -> ImagePayload:
        if ch.error is not None:
            return CorruptImage(ch.error)
        try:
            if ch.family == "ros2":
                assert ch.decoder is not None
                return image_payload_from_message(ch.msgtype, ch.decoder(bytes(data)))
            return foxglove.image_payload(ch.msgtype, data)
        except Exception as err:  # noqa: BLE001 - damaged CDR
            return CorruptImage(f"message does not deserialise as {ch.msgtype} ({type(err).__name__}: {err})")


def _open(path: Path, config: DecodeConfig, report: StageReport) -> McapReader:
    return McapReader(path, report, config.timestamp_source)


FORMAT = RecordingFormat(
    "MCAP", _open, lambda path, head: head is not None and head.startswith(MAGIC), suffixes=(".mcap",)
)
