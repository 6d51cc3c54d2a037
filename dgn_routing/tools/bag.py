"""Recordings as rosbag2 folders (MCAP storage) that survive the recorder's crash. No rclpy.

A recording is a folder ``BAG/`` of MCAP files ``BAG_0.mcap``, ``BAG_1.mcap``, ... (one
per recorder start: a respawned recorder goes on in the next file, as rosbag2 splits) and
a ``metadata.yaml`` that is *derived from the files*, so it can always be rebuilt:

- :class:`BagWriter` writes raw CDR messages with the ``mcap`` library, profile ``ros2``,
  no compression (a recorder shares two cores with the network). A chunk is closed and
  written through to the operating system when it reaches ``chunk_bytes`` or when
  :meth:`BagWriter.flush` is called (the recorder does so every ``FLUSH_S``): a SIGKILL
  loses at most the messages since the last flush. ``close`` finishes the file (summary,
  footer) and writes the metadata.
- :func:`read_messages` reads every complete record of every file in order, stopping
  cleanly where a file breaks off (a killed recorder, a full disk), and says per file
  how much it read: no metadata needed.
- :func:`reindex` (``dgn-routing reindex BAG``, as ``ros2 bag reindex``) rewrites a file
  that breaks off as a complete MCAP file of its complete records (the broken original is
  kept beside it as ``*.mcap.broken``) and rebuilds ``metadata.yaml`` from the files, so
  any rosbag2 reader (rosbags, mcap, Foxglove, ``ros2 bag``) opens the folder.
"""

from __future__ import annotations

import importlib.util
import os
import re
from dataclasses import dataclass
from io import StringIO
from pathlib import Path

__all__ = ["BagWriter", "FileCoverage", "read_messages", "reindex", "bag_files", "write_metadata", "typestore",
           "FLUSH_S", "qos_yaml", "needs_reindex"]

FLUSH_S = 0.25  # the recorder flushes this often: a crash loses at most this much of the record
CHUNK_BYTES = 1 << 20


def msg_dir() -> Path:
    """``share/dgn_routing_msgs/msg`` of the installed interface package (found, not
    imported: reading a recording needs no ROS)."""
    spec = importlib.util.find_spec("dgn_routing_msgs")
    if spec is None or spec.origin is None:
        raise FileNotFoundError("the interface package dgn_routing_msgs is not installed: "
                                "run dgn-routing build-interfaces")
    here = Path(spec.origin).resolve()
    for parent in here.parents:
        cand = parent / "share" / "dgn_routing_msgs" / "msg"
        if cand.is_dir():
            return cand
    raise FileNotFoundError("share/dgn_routing_msgs/msg not found next to the installed package")


def schema_version() -> int:
    """The message schema version of this release (every message of ours states the same)."""
    text = (msg_dir() / "TickReport.msg").read_text()
    return int(re.search(r"SCHEMA_VERSION=(\d+)", text).group(1))


def typestore():
    """A rosbags typestore with Jazzy's standard types and ours, from the .msg texts."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    types = {}
    for path in sorted(msg_dir().glob("*.msg")):
        types.update(get_types_from_msg(path.read_text(), f"dgn_routing_msgs/msg/{path.stem}"))
    store.register(types)
    return store


def qos_yaml(depth: int, transient_local: bool) -> str:
    """rosbag2's ``offered_qos_profiles`` (metadata v8) for a reliable keep-last writer:
    what ``ros2 bag play`` and Foxglove offer again on playback."""
    import yaml

    return yaml.safe_dump([{
        "history": 1, "depth": depth, "reliability": 1, "durability": 1 if transient_local else 2,
        "deadline": {"sec": 0, "nsec": 0}, "lifespan": {"sec": 0, "nsec": 0}, "liveliness": 1,
        "liveliness_lease_duration": {"sec": 0, "nsec": 0}, "avoid_ros_namespace_conventions": False,
    }], sort_keys=False).strip()


def bag_files(bag: Path) -> list[Path]:
    """The folder's MCAP files in recording order (by split index)."""
    def index(p: Path) -> tuple[int, str]:
        m = re.search(r"_(\d+)\.mcap$", p.name)
        return (int(m.group(1)) if m else -1, p.name)

    return sorted(bag.glob("*.mcap"), key=index)


class BagWriter:
    """One recorder start's file in the folder ``bag`` (created if missing; with
    ``append`` an existing recording goes on in its next file, else it must not exist)."""

    def __init__(self, bag: Path, append: bool = False, chunk_bytes: int = CHUNK_BYTES) -> None:
        from mcap.writer import CompressionType, Writer

        bag = Path(bag)
        if bag.exists() and not append:
            raise FileExistsError(f"{bag} exists: a recording is never overwritten")
        bag.mkdir(parents=True, exist_ok=True)
        files = bag_files(bag)
        self.bag = bag
        self.path = bag / f"{bag.name}_{len(files)}.mcap"
        self.store = typestore()
        self._file = open(self.path, "xb")  # noqa: SIM115 - closed in close()
        self._mcap = Writer(self._file, chunk_size=chunk_bytes, compression=CompressionType.NONE)
        self._mcap.start(profile="ros2", library="dgn_routing")
        self._schemas: dict[str, int] = {}
        self.channels: dict[str, int] = {}
        self.count = 0
        self.closed = False

    def add_topic(self, topic: str, msgtype: str, qos: str = "") -> None:
        if msgtype not in self._schemas:
            text, _ = self.store.generate_msgdef(msgtype, ros_version=2)
            self._schemas[msgtype] = self._mcap.register_schema(msgtype, "ros2msg", text.encode())
        self.channels[topic] = self._mcap.register_channel(topic, "cdr", self._schemas[msgtype],
                                                           {"offered_qos_profiles": qos})

    def write(self, topic: str, stamp_ns: int, data: bytes) -> None:
        self._mcap.add_message(self.channels[topic], log_time=stamp_ns, data=data, publish_time=stamp_ns)
        self.count += 1

    def flush(self) -> None:
        """Close the open chunk and hand it to the operating system (a killed process
        loses nothing of it; ``fsync`` is not needed for that and would cost a disk wait)."""
        self._mcap.flush()

    def close(self) -> None:
        """Finish the file (summary and footer) and write the folder's metadata."""
        if self.closed:
            return
        self.closed = True
        self._mcap.finish()
        self._file.close()
        reindex(self.bag)  # the metadata; and an earlier recorder's file that breaks off, rebuilt

    def abandon(self) -> None:
        """After a write error: let go of the file as it is (its complete chunks read back)."""
        self.closed = True
        try:
            self._file.close()
        except OSError:
            pass


@dataclass
class FileCoverage:
    path: str
    complete: bool  # a finished file (footer read)
    messages: int  # complete messages read
    bytes_read: int  # up to the end of the last complete record
    size: int
    problem: str = ""  # where and why the read stopped early


def scan_file(path: Path, coverage: list[FileCoverage]):
    """Yield ``(channel, schema, message)`` for each complete message of one file, streamed
    (no index needed); at the end its :class:`FileCoverage` is appended to ``coverage``."""
    from mcap.records import Channel, Footer, Message, Schema
    from mcap.stream_reader import StreamReader

    size = path.stat().st_size
    schemas, channels = {}, {}  # ids are per file
    n, complete, problem, good = 0, False, "", 0
    with open(path, "rb") as f:
        reader = StreamReader(f, record_size_limit=max(size, 1))  # a cut record's length runs past the end
        try:
            for rec in reader.records:
                if isinstance(rec, Schema):
                    schemas[rec.id] = rec
                elif isinstance(rec, Channel):
                    channels[rec.id] = rec
                elif isinstance(rec, Message) and rec.channel_id in channels:
                    ch = channels[rec.channel_id]
                    n += 1
                    yield ch, schemas.get(ch.schema_id), rec
                elif isinstance(rec, Footer):
                    complete = True
                good = f.tell()
            if not complete:
                problem = "no footer"
        except Exception as exc:  # noqa: BLE001 - a file that breaks off raises whatever the cut record makes it
            problem = f"breaks off after byte {good} of {size} ({type(exc).__name__})"
    coverage.append(FileCoverage(str(path), complete and not problem, n, good, size, problem))


def read_messages(bag: Path, coverage: list[FileCoverage]):
    """Yield ``(file_index, topic, msgtype, log_time_ns, cdr_bytes)`` for every complete
    message of every file, in recording order; ``coverage`` gets one :class:`FileCoverage`
    per file."""
    bag = Path(bag)
    files = bag_files(bag)
    if not files:
        raise ValueError(f"{bag}: not a recording (no .mcap file in it)")
    for i, path in enumerate(files):
        for ch, schema, msg in scan_file(path, coverage):
            yield i, ch.topic, schema.name if schema else "", msg.log_time, msg.data


def _rewrite(path: Path) -> FileCoverage:
    """A complete MCAP file of ``path``'s complete records; the original is kept as
    ``*.mcap.broken``. Returns what was read."""
    from mcap.writer import CompressionType, Writer

    tmp = path.with_suffix(".mcap.tmp")
    with open(tmp, "wb") as f:
        w = Writer(f, compression=CompressionType.NONE)
        w.start(profile="ros2", library="dgn_routing reindex")
        ids: dict[int, int] = {}
        schema_ids: dict[int, int] = {}

        def copy(ch, schema, msg) -> None:
            if ch.id not in ids:
                sid = 0
                if schema is not None:
                    if schema.id not in schema_ids:
                        schema_ids[schema.id] = w.register_schema(schema.name, schema.encoding, schema.data)
                    sid = schema_ids[schema.id]
                ids[ch.id] = w.register_channel(ch.topic, ch.message_encoding, sid, dict(ch.metadata))
            w.add_message(ids[ch.id], log_time=msg.log_time, data=msg.data, publish_time=msg.publish_time,
                          sequence=msg.sequence)

        coverage: list[FileCoverage] = []
        for ch, schema, msg in scan_file(path, coverage):
            copy(ch, schema, msg)
        w.finish()
    broken = path.with_suffix(".mcap.broken")
    if broken.exists():  # never overwrite an earlier original
        broken = path.with_suffix(f".mcap.broken.{os.getpid()}")
    os.replace(path, broken)
    os.replace(tmp, path)
    return coverage[0]


def write_metadata(bag: Path, store=None) -> Path:
    """``metadata.yaml`` (rosbag2 version 8) from the folder's complete MCAP files' summaries."""
    bag = Path(bag)
    store = store or typestore()
    topics: dict[str, dict] = {}
    files, total, start_all, end_all = [], 0, None, None
    for path in bag_files(bag):
        summary = _summary(path)
        if summary is None:
            raise ValueError(f"{path}: no summary (run `dgn-routing reindex {bag}`)")
        st = summary.statistics
        for cid, ch in summary.channels.items():
            schema = summary.schemas.get(ch.schema_id)
            t = topics.setdefault(ch.topic, {
                "topic_metadata": {
                    "name": ch.topic, "type": schema.name if schema else "",
                    "serialization_format": ch.message_encoding,
                    "offered_qos_profiles": ch.metadata.get("offered_qos_profiles", ""),
                    "type_description_hash": _rihs01(store, schema.name) if schema else "",
                }, "message_count": 0})
            t["message_count"] += int(st.channel_message_counts.get(cid, 0))
        count = int(st.message_count)
        first, last = (int(st.message_start_time), int(st.message_end_time)) if count else (0, 0)
        files.append({"path": path.name, "starting_time": {"nanoseconds_since_epoch": first},
                      "duration": {"nanoseconds": max(0, last - first)}, "message_count": count})
        total += count
        if count:
            start_all = first if start_all is None else min(start_all, first)
            end_all = last if end_all is None else max(end_all, last)
    info = {
        "version": 8, "storage_identifier": "mcap", "relative_file_paths": [f["path"] for f in files],
        "duration": {"nanoseconds": (end_all - start_all) if total else 0},
        "starting_time": {"nanoseconds_since_epoch": start_all or 0}, "message_count": total,
        "topics_with_message_count": list(topics.values()), "compression_format": "", "compression_mode": "",
        "files": files, "custom_data": None, "ros_distro": "jazzy",
    }
    import yaml

    text = StringIO()
    yaml.safe_dump({"rosbag2_bagfile_information": info}, text, sort_keys=False)
    tmp = bag / "metadata.yaml.tmp"
    tmp.write_text(text.getvalue())
    os.replace(tmp, bag / "metadata.yaml")
    return bag / "metadata.yaml"


def _rihs01(store, msgtype: str) -> str:
    try:
        return store.hash_rihs01(msgtype)
    except Exception:  # noqa: BLE001 - a type this store does not know: the hash is optional in v8
        return ""


def _summary(path: Path):
    """A finished file's summary (with statistics), else None."""
    from mcap.reader import make_reader

    try:
        with open(path, "rb") as f:
            summary = make_reader(f).get_summary()
    except Exception:  # noqa: BLE001 - no footer, a cut file: whatever the reader raises on it
        return None
    return summary if summary is not None and summary.statistics is not None else None


def needs_reindex(bag: Path, complete: list[bool]) -> bool:
    """Whether ``reindex`` would change the folder, given which of its files read complete."""
    return not (Path(bag) / "metadata.yaml").is_file() or not all(complete)


def reindex(bag: Path) -> list[FileCoverage]:
    """Make the folder a complete rosbag2 recording of everything that can be read from it:
    files that break off rewritten from their complete records, metadata rebuilt."""
    bag = Path(bag)
    if not bag.is_dir():
        raise ValueError(f"{bag}: no such recording folder")
    files = bag_files(bag)
    if not files:
        raise ValueError(f"{bag}: not a recording (no .mcap file in it)")
    out: list[FileCoverage] = []
    for path in files:
        summary = _summary(path)
        if summary is not None:  # finished: nothing to rebuild
            size = path.stat().st_size
            out.append(FileCoverage(str(path), True, int(summary.statistics.message_count), size, size))
        else:
            out.append(_rewrite(path))
    write_metadata(bag)
    return out
