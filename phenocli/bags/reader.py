"""Open any bag a field robot leaves behind and stream its messages one at a time.

Accepted: a ROS 1 ``.bag`` (uncompressed, bz2 or lz4 chunks, indexed or not, ``.bag.active``),
a ROS 2 bag folder (``metadata.yaml`` with sqlite3 ``.db3`` or mcap storage), a lone ``.mcap``
or ``.db3`` file. The format comes from the path. Indexed files go through ``rosbags``; a ROS 1
bag without a usable index and an MCAP cut short are walked record by record
(:mod:`.ros1scan`, :mod:`.mcapscan`), so what a recorder wrote before it lost power is read.

Damage is not raised mid-stream: iteration ends at the damage and :attr:`Bag.damage` says where
and what, so the caller keeps every frame before it and reports the rest.
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

from ..errors import PhenoError
from . import mcapscan, ros1scan

KIND_ROS1, KIND_ROS2 = "ros1", "ros2"
BAG_SUFFIXES = (".bag.active", ".bag", ".mcap", ".db3")     # the longest first, to strip from a name


def _split_order(path: Path) -> tuple:
    """A split recording's files in recording order: bag_2.mcap before bag_10.mcap."""
    return tuple(int(p) if p.isdigit() else p for p in re.split(r"(\d+)", path.name))


@dataclass(frozen=True)
class Topic:
    """One topic: ROS 2 style type name (``sensor_msgs/msg/Image``) and message count
    (None when the bag has no index to count from without reading it all)."""

    name: str
    msgtype: str
    count: int | None


@dataclass(frozen=True)
class Message:
    """One message as stored: its topic, type, record time (ns since the epoch) and bytes."""

    topic: str
    msgtype: str
    log_ns: int
    raw: bytes


@dataclass
class BagInfo:
    path: Path
    kind: str                                   # ros1 or ros2
    storage: str                                # bag, bag (no index), sqlite3, mcap, mcap (no summary)
    topics: dict[str, Topic] = field(default_factory=dict)
    start_ns: int | None = None
    end_ns: int | None = None
    size_bytes: int = 0
    notes: list[str] = field(default_factory=list)


def is_bag(path: Path) -> bool:
    """True for paths this module opens: .bag, .bag.active, .mcap, .db3, or a folder with metadata.yaml."""
    path = Path(path)
    name = path.name.lower()
    try:
        if path.is_dir():
            return (path / "metadata.yaml").is_file()
    except OSError:         # a folder that cannot be read (lost+found to a user) is no bag
        return False
    return name.endswith(BAG_SUFFIXES)


def ros2_name(msgtype: str) -> str:
    """'sensor_msgs/Image' -> 'sensor_msgs/msg/Image' (ROS 1 connection records drop the 'msg')."""
    parts = msgtype.split("/")
    return f"{parts[0]}/msg/{parts[1]}" if len(parts) == 2 else msgtype


def _size(path: Path) -> int:
    if path.is_dir():
        return sum(p.stat().st_size for p in path.iterdir() if p.is_file())
    return path.stat().st_size


class Bag:
    """An open bag. Use as a context manager; :meth:`messages` streams, :meth:`decode` deserialises."""

    def __init__(self, path: Path | str):
        self.path = Path(path)
        if not self.path.exists():
            raise PhenoError(self.path, "bag does not exist")
        if not is_bag(self.path):
            raise PhenoError(self.path, "not a bag (expected .bag, .bag.active, .mcap, .db3 or a ROS 2 bag folder "
                                        "with metadata.yaml)")
        self.damage: str | None = None
        self.bytes_done = 0
        self._reader = None
        self._scan_files: list[Path] = []      # walked record by record when there is no usable index
        name = self.path.name.lower()
        # a ROS 2 bag is a folder, whatever its name (rosbag2 names them after the recording, x.bag too)
        kind = KIND_ROS1 if name.endswith((".bag", ".bag.active")) and not self.path.is_dir() else KIND_ROS2
        self.info = BagInfo(self.path, kind, "", size_bytes=_size(self.path))
        from rosbags.typesys import Stores, get_typestore
        self.typestore = get_typestore(Stores.ROS1_NOETIC if kind == KIND_ROS1 else Stores.LATEST)
        self._open()

    # -- opening ----------------------------------------------------------------------------
    def _open(self) -> None:
        if self.info.kind == KIND_ROS1:
            self._open_ros1()
        else:
            self._open_ros2()

    def _open_ros1(self) -> None:
        from rosbags.rosbag1 import Reader
        try:
            reader = Reader(self.path)
            reader.open()
        except Exception as exc:   # not indexed, index cut off, damaged: read it record by record
            reason = " ".join(str(a) for a in getattr(exc, "args", ())) or type(exc).__name__
            self._start_scan([self.path], f"no usable index ({reason.rstrip('.')}): read record by record")
            return
        self._reader = reader
        self.info.storage = "bag"
        self._register(reader.connections)
        self._fill_topics(reader.connections)
        if reader.message_count:
            self.info.start_ns, self.info.end_ns = reader.start_time, reader.end_time

    def _open_ros2(self) -> None:
        from rosbags.rosbag2 import Reader
        try:
            reader = Reader(self.path)
            reader.open()
        except Exception as exc:
            mcaps = ([self.path] if self.path.suffix.lower() == ".mcap"
                     else sorted(self.path.glob("*.mcap"), key=_split_order) if self.path.is_dir() else [])
            reason = " ".join(str(a) for a in getattr(exc, "args", ())) or type(exc).__name__
            if mcaps:   # a split recording whose last file was cut short keeps the files before it
                self._start_scan(mcaps, f"unreadable summary ({reason.rstrip('.')}): read record by record"
                                        + (f", its {len(mcaps)} files in order" if len(mcaps) > 1 else ""))
                return
            raise PhenoError(self.path, f"cannot open bag: {reason}") from None
        self._reader = reader
        self.info.storage = self._storage_name(reader)
        self._register(reader.connections)
        self._fill_topics(reader.connections)
        if reader.message_count:
            self.info.start_ns, self.info.end_ns = reader.start_time, reader.end_time

    @staticmethod
    def _storage_name(reader) -> str:
        name = type(reader.storage).__name__.lower()
        if "mcap" in name:
            return "mcap"
        if "sqlite" in name:
            return "sqlite3"
        inner = getattr(reader.storage, "storages", [])
        return "mcap" if inner and "mcap" in type(inner[0]).__name__.lower() else "sqlite3"

    def _start_scan(self, files: list[Path], note: str) -> None:
        """Fall back to walking the files in order; a first pass finds topics and counts (and the damage)."""
        self._scan_files = list(files)
        self.info.storage = "bag (no index)" if self.info.kind == KIND_ROS1 else "mcap (no summary)"
        self.info.notes.append(note)
        counts: dict[str, list] = {}
        first = last = None
        try:
            for topic, msgtype, _defn, t, _raw in self._scan_raw():
                entry = counts.setdefault(topic, [msgtype, 0])
                entry[1] += 1
                first = t if first is None else min(first, t)
                last = t if last is None else max(last, t)
        except (ros1scan.ScanError, mcapscan.ScanError) as exc:
            raise PhenoError(self.path, str(exc)) from None
        self.info.topics = {k: Topic(k, v[0], v[1]) for k, v in sorted(counts.items())}
        self.info.start_ns, self.info.end_ns = first, (last + 1 if last is not None else None)
        if self.damage:
            self.info.notes.append(self.damage)

    def _scan_raw(self) -> Iterator[tuple[str, str, str, int, bytes]]:
        """(topic, ROS 2 type name, definition, time ns, bytes) from the fallback scanner."""
        from rosbags.typesys import get_types_from_msg
        registered: set[str] = set()
        self.damage = None
        done_before = 0
        for file in self._scan_files:
            if self.info.kind == KIND_ROS1:
                state = ros1scan.ScanState()
                it = ((c.topic, ros2_name(c.msgtype), c.msgdef, t, raw) for c, t, raw in ros1scan.scan(file, state))
            else:
                state = mcapscan.ScanState()
                it = ((c.topic, c.msgtype, c.msgdef if c.schema_encoding == "ros2msg" else "", t, raw)
                      for c, t, raw in mcapscan.scan(file, state))
            for topic, msgtype, defn, t, raw in it:
                if msgtype not in registered:
                    registered.add(msgtype)
                    if defn and msgtype not in self.typestore.fielddefs:
                        try:
                            self.typestore.register(get_types_from_msg(defn, msgtype))
                        except Exception:
                            pass   # undecodable types show up when decoded, naming the topic
                self.bytes_done = done_before + state.bytes_read
                yield topic, msgtype, defn, t, raw
            done_before += state.bytes_read
            self.bytes_done = done_before
            if state.problem:
                where = f" of {file.name}" if len(self._scan_files) > 1 else ""
                self.damage = f"damaged or cut short at byte {state.stopped_at}{where} ({state.problem})"
                return

    def _register(self, connections) -> None:
        """Add the bag's own message definitions to the type store (custom and newer types)."""
        from rosbags.interfaces import MessageDefinitionFormat
        from rosbags.typesys import get_types_from_idl, get_types_from_msg
        for c in connections:
            if c.msgtype in self.typestore.fielddefs:
                continue
            try:
                if c.msgdef.format == MessageDefinitionFormat.MSG and c.msgdef.data:
                    self.typestore.register(get_types_from_msg(c.msgdef.data, c.msgtype))
                elif c.msgdef.format == MessageDefinitionFormat.IDL and c.msgdef.data:
                    self.typestore.register(get_types_from_idl(c.msgdef.data))
            except Exception:
                pass

    def _fill_topics(self, connections) -> None:
        counts: dict[str, list] = {}
        for c in connections:
            entry = counts.setdefault(c.topic, [c.msgtype, 0])
            entry[1] += c.msgcount
        self.info.topics = {k: Topic(k, v[0], v[1]) for k, v in sorted(counts.items())}

    # -- reading ----------------------------------------------------------------------------
    def messages(self, topics: Iterable[str] | None = None, start_ns: int | None = None,
                 end_ns: int | None = None) -> Iterator[Message]:
        """Stream messages of ``topics`` (all when None) with start_ns <= record time < end_ns.

        Indexed bags come in record-time order; walked ones in file order. Damage ends the
        stream and sets :attr:`damage`.
        """
        wanted = None if topics is None else set(topics)
        lo = -1 if start_ns is None else start_ns
        hi = 1 << 63 if end_ns is None else end_ns
        if self._scan_files:
            for topic, msgtype, _d, t, raw in self._scan_raw():
                if (wanted is None or topic in wanted) and lo <= t < hi:
                    yield Message(topic, msgtype, t, raw)
            return
        conns = [c for c in self._reader.connections if wanted is None or c.topic in wanted]
        if not conns:
            return
        self.damage = None
        try:
            for conn, t, raw in self._reader.messages(connections=conns, start=start_ns, stop=end_ns):
                self.bytes_done += len(raw)
                yield Message(conn.topic, conn.msgtype, t, bytes(raw))
        except Exception as exc:  # noqa: BLE001 - readers raise ReaderError, apsw/sqlite3, zstd or bare
            # AssertionError on damaged data; the consumer's own errors are not thrown in here
            self.damage = f"damaged storage ({type(exc).__name__}: {exc})"

    def decode(self, message: Message):
        """The deserialised message; PhenoError naming the bag and topic if it cannot be decoded."""
        try:
            if self.info.kind == KIND_ROS1:
                return self.typestore.deserialize_ros1(message.raw, message.msgtype)
            return self.typestore.deserialize_cdr(message.raw, message.msgtype)
        except KeyError:
            raise PhenoError(self.path, f"topic {message.topic}: unknown message type {message.msgtype} "
                                        f"(the bag carries no definition for it)") from None
        except Exception as exc:
            raise PhenoError(self.path, f"topic {message.topic}: cannot decode {message.msgtype} "
                                        f"({type(exc).__name__}: {exc})") from None

    def close(self) -> None:
        if self._reader is not None:
            try:
                self._reader.close()
            finally:
                self._reader = None

    def __enter__(self) -> Bag:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
