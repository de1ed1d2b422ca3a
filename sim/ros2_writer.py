"""A ROS 2 MCAP writer whose bytes do not depend on installed library versions.

``mcap_ros2.writer.Writer`` stamps ``"python mcap <version> mcap-ros2-support/<version>"``
into the file header and compresses chunks with zstd, whose output may change
with any release of the bundled libzstd. A simulator recording must be the same
file for the same seed on every machine (its digest names it in the artifact
store), so this writer names the simulator in the header instead and writes
uncompressed chunks (the payload is JPEG, which zstd shrinks by a few percent).

CDR encoding is ``mcap_ros2``'s dynamic serialiser, the same one its writer uses.
"""

from __future__ import annotations

from typing import Any, BinaryIO

from mcap.records import Schema
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter
from mcap_ros2._dynamic import serialize_dynamic

from pipeline.errors import ConfigError


class Ros2McapWriter:
    """register_msgdef / write_message / add_metadata / finish, like ``mcap_ros2.writer.Writer``."""

    def __init__(self, output: BinaryIO, library: str, chunk_size: int = 1024 * 1024) -> None:
        self._writer = McapWriter(output, chunk_size=chunk_size, compression=CompressionType.NONE, enable_crcs=True)
        self._writer.start(profile="ros2", library=library)
        self._encoders: dict[int, Any] = {}
        self._channels: dict[str, int] = {}

    def register_msgdef(self, datatype: str, msgdef_text: str) -> Schema:
        data = msgdef_text.encode()
        schema_id = self._writer.register_schema(datatype, SchemaEncoding.ROS2, data)
        encoders = serialize_dynamic(datatype, msgdef_text)
        if datatype not in encoders:
            raise ConfigError(f"the message definition of {datatype} does not parse")
        self._encoders[schema_id] = encoders[datatype]
        return Schema(id=schema_id, name=datatype, encoding=SchemaEncoding.ROS2, data=data)

    def write_message(
        self, topic: str, schema: Schema, message: dict[str, Any], *, log_time: int, publish_time: int, sequence: int
    ) -> None:
        channel = self._channels.get(topic)
        if channel is None:
            channel = self._channels[topic] = self._writer.register_channel(
                topic=topic, message_encoding=MessageEncoding.CDR, schema_id=schema.id
            )
        data = self._encoders[schema.id](message)
        self._writer.add_message(
            channel_id=channel, log_time=log_time, publish_time=publish_time, sequence=sequence, data=data
        )

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        self._writer.add_metadata(name, data)

    def finish(self) -> None:
        self._writer.finish()
