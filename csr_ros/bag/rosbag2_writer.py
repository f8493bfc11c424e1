"""rosbags' rosbag2 Writer, made to write what Jazzy's ``ros2 bag record`` writes where rosbags 0.11 differs.

Every csr bag writer (EpisodeBagWriter, and through it ``record``/``make bags``/``csr_import``; ``csr_echo
--record``) uses ``Rosbag2Writer``. rosbags' Writer writes a version 9 metadata.yaml like rosbag2 Jazzy's,
and the type hashes (RIHS01, from the typestore), but:

- its mcap channels carry only ``offered_qos_profiles``; rosbag2_storage_mcap also writes
  ``topic_type_hash`` (the topic's RIHS01 type hash, metadata.yaml's ``type_description_hash``), so here
  every channel has it;
- it writes ``ros_distro: rosbags``; rosbag2 writes the distribution it runs on: ``jazzy`` here, the
  distribution whose message types (rosbags' ROS2_JAZZY typestore) and rclpy the project uses;
- it writes ``custom_data: null`` when there is none; rosbag2 writes a map, ``{}`` when empty.

The last two are fixed in metadata.yaml (rewritten atomically after rosbags wrote it) and in the copy that
rosbags embeds in the storage file (the mcap ``rosbag2`` metadata record, the sqlite3 metadata table).
Readers are unaffected: rosbags (csr_ros.bag.reader) reads these bags and the older ones alike.
"""

from __future__ import annotations

from collections.abc import Mapping
from io import BytesIO, StringIO
from pathlib import Path
from typing import Any, cast

from rosbags.interfaces import Connection, ConnectionExtRosbag2
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.rosbag2.storage_mcap import Channel, McapWriter, write_channel, write_string
from rosbags.rosbag2.storage_sqlite3 import Sqlite3Writer
from ruamel.yaml import YAML

from csr_ros.atomic_file import atomic_write

ROS_DISTRO = "jazzy"
METADATA_VERSION = 9  # what rosbag2_storage's metadata_io writes in Jazzy
INFO_KEY = "rosbag2_bagfile_information"


def conform_info(info: Mapping[str, Any]) -> dict[str, Any]:
    """The ``rosbag2_bagfile_information`` mapping with rosbag2's ros_distro and a custom_data map."""
    fixed = dict(info)
    fixed["ros_distro"] = ROS_DISTRO
    fixed["custom_data"] = dict(fixed.get("custom_data") or {})
    return fixed


def _yaml() -> YAML:
    yaml = YAML(typ="safe")  # as rosbags dumps it, so that only the changed fields differ
    yaml.default_flow_style = False
    return yaml


def _dump(data: Any) -> str:
    stream = StringIO()
    _yaml().dump(data, stream)
    return stream.getvalue()


def _conform_serialized(metadata: str) -> str:
    """The metadata text rosbags embeds in the storage file (the bagfile information, unwrapped), fixed."""
    return _dump(conform_info(_yaml().load(metadata))).strip()


class _ConformingStorage:
    """Storage writer mixin: fix the embedded copy of the metadata before the storage writes it."""

    def close(self, version: int, metadata: str) -> None:
        super().close(version, _conform_serialized(metadata))  # type: ignore[misc]


class _McapStorage(_ConformingStorage, McapWriter):
    def add_connection(self, connection: Connection, offered_qos_profiles: str) -> None:
        """rosbags' McapWriter.add_connection, with ``topic_type_hash`` in the channel metadata."""
        metadata = BytesIO()
        write_string(metadata, "offered_qos_profiles")
        write_string(metadata, offered_qos_profiles)
        write_string(metadata, "topic_type_hash")
        write_string(metadata, connection.digest)
        self.channels.append(
            Channel(
                connection.id,
                connection.msgtype,
                connection.topic,
                cast("ConnectionExtRosbag2", connection.ext).serialization_format,
                metadata.getvalue(),
            )
        )
        self.channel_stats[connection.id] = 0
        write_channel(self.chunk.bio, self.channels[-1], self.schemas)


class _Sqlite3Storage(_ConformingStorage, Sqlite3Writer):
    pass  # its topics table already has the type_description_hash column


class Rosbag2Writer(Writer):
    """rosbags.rosbag2.Writer (version 9) whose bags are rosbag2 Jazzy's in the points listed above."""

    STORAGE_PLUGINS = {StoragePlugin.SQLITE3: _Sqlite3Storage, StoragePlugin.MCAP: _McapStorage}

    def __init__(self, path: Path | str, *, storage_plugin: StoragePlugin = StoragePlugin.MCAP) -> None:
        super().__init__(path, version=METADATA_VERSION, storage_plugin=storage_plugin)

    def close(self) -> None:
        super().close()
        document = _yaml().load(self.metapath.read_text(encoding="utf-8"))
        document[INFO_KEY] = conform_info(document[INFO_KEY])
        with atomic_write(self.metapath, "w", encoding="utf-8") as stream:
            stream.write(_dump(document))
