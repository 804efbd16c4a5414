"""rosbag2 bags read and written with rosbags (pure Python: no rclpy, no DDS).

Bags are standard rosbag2 directories: ``metadata.yaml`` (version 9) and one storage file,
MCAP (the default, as in Jazzy's ``ros2 bag record``) or SQLite3, with messages in CDR. The
standard rosbag2 tools and ``rclpy.serialization.deserialize_message`` read them.

Messages pass through this module as raw CDR bytes (:class:`BagMessage`): the command-line
tools serialize and deserialize them with rclpy and convert them with ``msg_adapters``, so
that a bag's messages go through exactly the code the node runs. :func:`deserialize` (with
rosbags' Jazzy type store) is there for tools and tests that want to look inside a message
without rclpy.

``custom_data`` in metadata.yaml (string keys and values) holds what a tool wants to record
about the bag, e.g. the scene parameters of ``shape-bag synth`` under :data:`SCENE_METADATA_KEY`.
"""
from __future__ import annotations

import json
import shutil
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Iterable, Iterator

import yaml
from rosbags.rosbag2 import Reader, ReaderError, StoragePlugin, Writer, WriterError
from rosbags.typesys import Stores, get_typestore

BAG_VERSION = 9                      # rosbag2 metadata version written by Jazzy
STORAGES = {'mcap': StoragePlugin.MCAP, 'sqlite3': StoragePlugin.SQLITE3}
SCENE_METADATA_KEY = 'shape_estimator.scene'


class BagError(ValueError):
    """A bag that cannot be read or written; the message names the bag (and topic or field)."""


@lru_cache(maxsize=1)
def typestore():
    """rosbags' message definitions of ROS 2 Jazzy (for definitions, hashes and CDR), and the
    node's typed output (shape_estimator_msgs, registered from its .msg files when found)."""
    store = get_typestore(Stores.ROS2_JAZZY)
    from msg_adapters.typed import register_rosbags_types   # needs only the .msg text, no rclpy
    register_rosbags_types(store)
    return store


@dataclass(frozen=True)
class BagMessage:
    """One message as stored: topic, type (e.g. 'sensor_msgs/msg/PointCloud2'), the bag's
    receive timestamp in nanoseconds, and the CDR bytes."""

    topic: str
    msgtype: str
    timestamp_ns: int
    data: bytes


@dataclass(frozen=True)
class TopicInfo:
    name: str
    msgtype: str
    message_count: int


@dataclass(frozen=True)
class BagInfo:
    """What metadata.yaml says about a bag (checked against the storage by rosbags' reader)."""

    path: Path
    storage: str
    version: int
    message_count: int
    start_ns: int
    end_ns: int
    topics: dict = field(default_factory=dict)         # name -> TopicInfo
    custom_data: dict = field(default_factory=dict)    # str -> str

    @property
    def duration_s(self) -> float:
        return max(self.end_ns - self.start_ns, 0) / 1e9

    def custom_json(self, key: str):
        """custom_data[key] parsed as JSON, or None when the key is absent."""
        if key not in self.custom_data:
            return None
        try:
            return json.loads(self.custom_data[key])
        except json.JSONDecodeError as error:
            raise BagError(f'{self.path}: custom_data {key!r} is not valid JSON ({error.msg})') from None


def check_storage(storage: str) -> StoragePlugin:
    if storage not in STORAGES:
        raise BagError(f'storage: unknown storage {storage!r}; choose one of {", ".join(STORAGES)}')
    return STORAGES[storage]


def check_msgtype(msgtype: str, topic: str) -> str:
    if msgtype not in typestore().types:
        raise BagError(f'{topic}: unknown message type {msgtype!r} (expected e.g. sensor_msgs/msg/PointCloud2)')
    return msgtype


class BagWriter:
    """Write a new bag. Use as a context manager; the bag is complete once closed.

    ``overwrite``: replace an existing bag at ``path`` (only a directory holding a
    metadata.yaml is ever removed, so a mistyped path cannot delete anything else).
    """

    def __init__(self, path, storage: str = 'mcap', overwrite: bool = False):
        self.path = Path(path)
        plugin = check_storage(storage)
        if self.path.exists():
            if overwrite and self.path.is_dir() and (self.path / 'metadata.yaml').is_file():
                shutil.rmtree(self.path)
            elif overwrite:
                raise BagError(f'{self.path}: exists and is not a bag (no metadata.yaml); not overwriting')
            else:
                raise BagError(f'{self.path}: already exists (choose another output, or overwrite it: --overwrite)')
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.storage = storage
        self._writer = Writer(self.path, version=BAG_VERSION, storage_plugin=plugin)
        self._connections = {}
        self._open = False

    def __enter__(self) -> 'BagWriter':
        self.open()
        return self

    def __exit__(self, exc_type, exc, traceback) -> None:
        self.close()

    def open(self) -> None:
        try:
            self._writer.open()
        except WriterError as error:
            raise BagError(f'{self.path}: cannot create the bag ({error})') from None
        self._open = True

    def close(self) -> None:
        if self._open:
            self._writer.close()
            self._open = False

    @property
    def topics(self) -> dict:
        """topic -> message type of the topics added so far."""
        return {topic: connection.msgtype for topic, connection in self._connections.items()}

    def add_topic(self, topic: str, msgtype: str) -> None:
        """Declare a topic (once) before writing to it."""
        if topic in self._connections:
            if self._connections[topic].msgtype != msgtype:
                raise BagError(f'{topic}: already added with type {self._connections[topic].msgtype}, not {msgtype}')
            return
        check_msgtype(msgtype, topic)
        self._connections[topic] = self._writer.add_connection(topic, msgtype, typestore=typestore())

    def write(self, topic: str, timestamp_ns: int, data: bytes) -> None:
        """Write CDR bytes (e.g. from rclpy.serialization.serialize_message) to an added topic."""
        if topic not in self._connections:
            raise BagError(f'{topic}: not added to {self.path}; call add_topic first')
        self._writer.write(self._connections[topic], int(timestamp_ns), bytes(data))

    def write_message(self, topic: str, timestamp_ns: int, message) -> None:
        """Write a rosbags message object (from :func:`typestore`), adding the topic if needed."""
        self.add_topic(topic, message.__msgtype__)
        self.write(topic, timestamp_ns, typestore().serialize_cdr(message, message.__msgtype__))

    def set_custom_data(self, key: str, value) -> None:
        """Record a string (or, for anything else, its JSON) in metadata.yaml's custom_data."""
        self._writer.set_custom_data(key, value if isinstance(value, str) else json.dumps(value))


def _open_reader(path: Path) -> Reader:
    if not path.exists():
        raise BagError(f'{path}: no such bag')
    if not (path / 'metadata.yaml').is_file():
        raise BagError(f'{path}: not a rosbag2 bag (no metadata.yaml)')
    try:
        reader = Reader(path)
        reader.open()
    except ReaderError as error:
        raise BagError(f'{path}: cannot read the bag ({error})') from None
    return reader


def bag_info(path) -> BagInfo:
    """Open a bag, check its metadata.yaml and return its summary."""
    path = Path(path)
    reader = _open_reader(path)
    try:
        with open(path / 'metadata.yaml') as stream:
            metadata = yaml.safe_load(stream)['rosbag2_bagfile_information']
        topics = {c.topic: TopicInfo(c.topic, c.msgtype, c.msgcount) for c in reader.connections}
        count = reader.message_count
        return BagInfo(path=path, storage=metadata.get('storage_identifier', ''),
                       version=int(metadata.get('version', 0)), message_count=count,
                       start_ns=reader.start_time if count else 0, end_ns=reader.end_time if count else 0,
                       topics=topics, custom_data=dict(metadata.get('custom_data') or {}))
    except (KeyError, TypeError, yaml.YAMLError) as error:
        raise BagError(f'{path}/metadata.yaml: invalid ({error})') from None
    finally:
        reader.close()


def read_messages(path, topics: Iterable[str] | None = None, start_ns: int | None = None,
                  stop_ns: int | None = None) -> Iterator[BagMessage]:
    """The bag's messages in timestamp order, optionally only some topics and a time window
    [start_ns, stop_ns)."""
    path = Path(path)
    reader = _open_reader(path)
    try:
        wanted = None if topics is None else set(topics)
        connections = [c for c in reader.connections if wanted is None or c.topic in wanted]
        if not connections:
            return
        for connection, timestamp, data in reader.messages(connections, start=start_ns, stop=stop_ns):
            yield BagMessage(connection.topic, connection.msgtype, int(timestamp), bytes(data))
    finally:
        reader.close()


def deserialize(message: BagMessage):
    """The rosbags message object of a stored message (fields named as in the .msg files)."""
    return typestore().deserialize_cdr(message.data, message.msgtype)
