"""The record of one throw: an MCAP bag, summary.json and the caller's files.

Pure Python (no rclpy): the node hands over CDR bytes (from
``rclpy.serialization.serialize_message``), plain dicts and the bytes of the
other files; the record knows nothing of what they mean (the monitor's are
made by :mod:`pam_hybrid_control.analysis.tracking_files`).

Layout, under ``record_dir`` (default ``runs/``)::

    <UTC time>_<mode>/
        bag/<name>_0.mcap     every project topic, CDR, ros2msg schemas (rosbag2 layout)
        bag/metadata.yaml     rosbag2 bag metadata (version 8, Jazzy), for ``ros2 bag info``
        summary.json          the caller's summary + record_path, bag_path, bag_messages
        <name>                each file the caller gives to finalise (the monitor:
                              tracking.csv, tracking.png)

Files appear complete or not at all: everything is written into the hidden
folder ``.<name>.partial/``, each file fsynced, and the folder renamed to
``<name>`` at the end (one atomic rename on POSIX). A monitor killed mid-throw
leaves only the ``.partial`` folder (its MCAP lacks the summary section);
:func:`recover_partials`, run by the monitor at startup, salvages the
messages of every complete chunk into a fresh, valid bag and finalises the
folder as a record with ``complete: false`` and ``end_reason: "killed"``, so
no finished record ever holds a corrupt file. A folder that cannot be
salvaged is renamed ``.<name>.unrecoverable`` and left for a human.

Write errors (unwritable folder, disk full) never raise: the record logs the
first one, stops writing, removes its partial folder (freeing the space) and
reports the reason in :attr:`ThrowRecord.error`; the caller keeps its summary.
"""

from __future__ import annotations

import csv
import io
import json
import os
import re
import shutil
import sys
from collections.abc import Callable, Iterable, Mapping, Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import yaml
from mcap.records import Channel, Message, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter

from pam_hybrid_control.recording.files import atomic_write, fsync_dir
from pam_hybrid_msgs_py.wire import json_safe, to_json

__all__ = ["ThrowRecord", "RecordError", "message_definition", "type_hash", "qos_profile_yaml",
           "recover_partials", "record_name", "csv_bytes", "PARTIAL_SUFFIX", "BAG_FOLDER",
           "SUMMARY_FILE", "ROS_DISTRO"]

PARTIAL_SUFFIX = ".partial"
UNRECOVERABLE_SUFFIX = ".unrecoverable"
BAG_FOLDER = "bag"
SUMMARY_FILE = "summary.json"
ROS_DISTRO = "jazzy"
# rosbag2's metadata version in Jazzy (offered_qos_profiles as a YAML string).
BAG_METADATA_VERSION = 8
# Small chunks: a killed monitor loses at most one chunk (~1 s of streams).
CHUNK_SIZE = 256 * 1024
DELIMITER = "=" * 80 + "\n"
# Field types of a .msg, as rosbag2's LocalMessageDefinitionSource finds them.
_MSG_FIELD_TYPE = re.compile(r"(?:^|\n)\s*([a-zA-Z0-9_/]+)(?:\[[^\]]*\])?\s+")
_PRIMITIVES = frozenset({"bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16",
                         "uint16", "int32", "uint32", "int64", "uint64", "string", "wstring"})
_LIBRARY = "pam_hybrid monitor (python mcap)"

Log = Callable[[str], None]


class RecordError(RuntimeError):
    """A message definition or a record file could not be found or written."""


# -- message definitions -----------------------------------------------------------------

def _share_dir(package: str) -> Path:
    """``<prefix>/share/<package>`` via the ament index, else under this interpreter's prefix
    (the venv of a pip install, where AMENT_PREFIX_PATH may be unset)."""
    try:
        from ament_index_python.packages import get_package_share_directory

        return Path(get_package_share_directory(package))
    except (ImportError, LookupError, OSError, ValueError):
        candidate = Path(sys.prefix) / "share" / package
        if candidate.is_dir():
            return candidate
    raise RecordError(f"package '{package}' not found in the ament index nor in {sys.prefix}")


def _split_type(type_name: str) -> tuple[str, str, str]:
    parts = type_name.split("/")
    if len(parts) == 2:
        return parts[0], "msg", parts[1]
    if len(parts) == 3:
        return parts[0], parts[1], parts[2]
    raise RecordError(f"not a ROS type name: '{type_name}'")


_DEFINITIONS: dict[str, str] = {}
_HASHES: dict[str, str] = {}


def _msg_text(type_name: str) -> str:
    package, namespace, name = _split_type(type_name)
    path = _share_dir(package) / namespace / f"{name}.msg"
    try:
        return path.read_text()
    except OSError as err:
        raise RecordError(f"no message definition for '{type_name}' at {path}: "
                          f"{err.strerror}") from None


def _dependencies(text: str, package: str) -> list[str]:
    deps = set()
    for match in _MSG_FIELD_TYPE.finditer(text):
        field_type = match.group(1)
        if field_type in _PRIMITIVES:
            continue
        deps.add(field_type if "/" in field_type else f"{package}/{field_type}")
    return sorted(deps)  # rosbag2 keeps them in a std::set: byte order


def message_definition(type_name: str) -> str:
    """The complete ``ros2msg`` definition of ``type_name`` (``pkg/msg/Type``): its .msg
    text, then each dependency once, depth first, behind an 80-``=`` line and
    ``MSG: pkg/Type`` exactly as rosbag2 writes it."""
    cached = _DEFINITIONS.get(type_name)
    if cached is not None:
        return cached
    seen: set[str] = set()

    def append(name: str, depth: int) -> str:
        if depth <= 0:
            raise RecordError(f"message definition of '{type_name}' nests too deep")
        text = _msg_text(name)
        out = text
        for dep in _dependencies(text, _split_type(name)[0]):
            if dep not in seen:
                seen.add(dep)
                out += "\n" + DELIMITER + f"MSG: {dep}\n" + append(dep, depth - 1)
        return out

    full = append(type_name, 50)
    _DEFINITIONS[type_name] = full
    return full


def type_hash(type_name: str) -> str:
    """The RIHS01 type hash rosidl generated for ``type_name`` ("" if unknown)."""
    cached = _HASHES.get(type_name)
    if cached is not None:
        return cached
    value = ""
    try:
        package, namespace, name = _split_type(type_name)
        data = json.loads((_share_dir(package) / namespace / f"{name}.json").read_text())
        full = f"{package}/{namespace}/{name}"
        for entry in data.get("type_hashes", []):
            if entry.get("type_name") == full:
                value = str(entry.get("hash_string", ""))
                break
    except (RecordError, OSError, ValueError):
        value = ""
    _HASHES[type_name] = value
    return value


def qos_profile_yaml(qos: dict[str, Any] | None) -> str:
    """rosbag2's ``offered_qos_profiles`` string for one publisher profile.

    ``qos``: ints ``history``, ``depth``, ``reliability``, ``durability`` (rmw enum
    values, as ``int(QoSProfile.history)``); the durations are left at their
    default (infinite). None gives an empty list.
    """
    if not qos:
        return "[]"
    infinite = {"sec": 9223372036, "nsec": 854775807}
    profile = {
        "history": int(qos.get("history", 1)),
        "depth": int(qos.get("depth", 0)),
        "reliability": int(qos.get("reliability", 1)),
        "durability": int(qos.get("durability", 2)),
        "deadline": dict(infinite),
        "lifespan": dict(infinite),
        "liveliness": 1,
        "liveliness_lease_duration": dict(infinite),
        "avoid_ros_namespace_conventions": False,
    }
    return yaml.safe_dump([profile], sort_keys=False)


# -- file helpers ------------------------------------------------------------------------

def record_name(mode: str, when: datetime | None = None) -> str:
    """``<UTC time>_<mode>``, e.g. ``2025-01-31T12-00-00.123Z_pressure`` (no colons: safe on
    every file system; sorts by time)."""
    when = (when or datetime.now(UTC)).astimezone(UTC)
    stamp = when.strftime("%Y-%m-%dT%H-%M-%S.") + f"{when.microsecond // 1000:03d}Z"
    safe_mode = re.sub(r"[^A-Za-z0-9_-]", "-", mode or "unknown")
    return f"{stamp}_{safe_mode}"


def _bag_metadata(file_name: str, topics: dict[str, dict[str, Any]],
                  start_ns: int, end_ns: int, compression: str) -> str:
    total = sum(t["count"] for t in topics.values())
    duration = max(0, end_ns - start_ns) if total else 0
    info = {
        "rosbag2_bagfile_information": {
            "version": BAG_METADATA_VERSION,
            "storage_identifier": "mcap",
            "duration": {"nanoseconds": duration},
            "starting_time": {"nanoseconds_since_epoch": start_ns if total else 0},
            "message_count": total,
            "topics_with_message_count": [
                {"topic_metadata": {"name": name, "type": t["type"],
                                    "serialization_format": "cdr",
                                    "offered_qos_profiles": t["qos"],
                                    "type_description_hash": t["hash"]},
                 "message_count": t["count"]}
                for name, t in topics.items()],
            "compression_format": "",
            "compression_mode": "",
            "relative_file_paths": [file_name],
            "files": [{"path": file_name,
                       "starting_time": {"nanoseconds_since_epoch": start_ns if total else 0},
                       "duration": {"nanoseconds": duration},
                       "message_count": total}],
            "custom_data": {"writer": _LIBRARY, "chunk_compression": compression},
            "ros_distro": ROS_DISTRO,
        }
    }
    return yaml.safe_dump(info, sort_keys=False)


class _Bag:
    """An MCAP file in rosbag2's layout, written from CDR bytes."""

    def __init__(self, folder: Path, name: str, compression: str = "zstd") -> None:
        self.folder = folder
        self.file_name = f"{name}_0.mcap"
        self.compression = compression
        kind = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4,
                "none": CompressionType.NONE}[compression]
        folder.mkdir(parents=True, exist_ok=False)
        self._handle = open(folder / self.file_name, "wb")
        self._writer = McapWriter(self._handle, chunk_size=CHUNK_SIZE, compression=kind)
        self._writer.start(profile="ros2", library=_LIBRARY)
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self.topics: dict[str, dict[str, Any]] = {}
        self.start_ns = 0
        self.end_ns = 0
        self.count = 0
        self.closed = False

    def add_topic(self, topic: str, type_name: str, qos: str = "[]",
                  definition: str | None = None, hash_string: str = "") -> None:
        if topic in self._channels:
            return
        schema_id = self._schemas.get(type_name)
        if schema_id is None:
            if definition is None:
                schema_id = 0  # no definition found: a channel without schema
            else:
                schema_id = self._writer.register_schema(type_name, "ros2msg",
                                                         definition.encode())
            self._schemas[type_name] = schema_id
        self._channels[topic] = self._writer.register_channel(
            topic, "cdr", schema_id,
            {"offered_qos_profiles": qos, "topic_type_hash": hash_string})
        self.topics[topic] = {"type": type_name, "qos": qos, "hash": hash_string, "count": 0}

    def write(self, topic: str, data: bytes, log_time_ns: int, publish_time_ns: int) -> None:
        channel = self._channels[topic]
        sequence = self.topics[topic]["count"]
        self._writer.add_message(channel, log_time=log_time_ns, data=data,
                                 publish_time=publish_time_ns, sequence=sequence)
        self.topics[topic]["count"] += 1
        self.start_ns = log_time_ns if self.count == 0 else min(self.start_ns, log_time_ns)
        self.end_ns = max(self.end_ns, log_time_ns)
        self.count += 1

    def flush(self) -> None:
        """Write the chunk in progress to the file (a killed writer loses only what came
        after the last flush)."""
        self._writer.flush()

    def close(self) -> None:
        """Finish the MCAP (summary, footer), fsync it and write metadata.yaml."""
        if self.closed:
            return
        self.closed = True
        try:
            self._writer.finish()
            self._handle.flush()
            os.fsync(self._handle.fileno())
        finally:
            self._handle.close()
        metadata = _bag_metadata(self.file_name, self.topics, self.start_ns, self.end_ns,
                                 self.compression)
        atomic_write(self.folder / "metadata.yaml", metadata)

    def discard(self) -> None:
        """Close the file without finishing it (after a write error)."""
        self.closed = True
        try:
            self._handle.close()
        except OSError:
            pass


class ThrowRecord:
    """The record folder of one throw, open from the throw's start to its end.

    ``record_dir`` is created if needed; ``mode`` goes into the name; ``log`` gets one
    line for the first error. ``started`` (the started event) is kept in the partial
    folder so that a killed monitor's record can be recovered with its identity.
    """

    def __init__(self, record_dir: str | os.PathLike[str], mode: str,
                 started: dict[str, Any] | None = None, log: Log | None = None,
                 when: datetime | None = None, compression: str = "zstd") -> None:
        self.record_dir = Path(record_dir)
        self._log = log or (lambda text: print(text, file=sys.stderr))
        self.error: str | None = None
        self.final_path: Path | None = None
        self.written_summary: dict[str, Any] | None = None  # summary.json as written
        self._bag: _Bag | None = None
        self._created = False  # only a folder this record made is ever removed
        base = record_name(mode, when)
        self.name = base
        self.partial_path = self.record_dir / f".{base}{PARTIAL_SUFFIX}"
        try:
            self.record_dir.mkdir(parents=True, exist_ok=True)
            suffix = 1
            while (self.record_dir / self.name).exists() or self.partial_path.exists():
                suffix += 1
                self.name = f"{base}-{suffix}"
                self.partial_path = self.record_dir / f".{self.name}{PARTIAL_SUFFIX}"
            self.partial_path.mkdir()
            self._created = True
            if started is not None:
                atomic_write(self.partial_path / "event.json", to_json(started))
            self._bag = _Bag(self.partial_path / BAG_FOLDER, self.name, compression)
        except (OSError, ValueError) as err:
            self._fail("cannot create the record folder", err)

    @property
    def ok(self) -> bool:
        """True while nothing went wrong."""
        return self.error is None

    @property
    def message_counts(self) -> dict[str, int]:
        """Messages written so far, per topic."""
        return {t: v["count"] for t, v in self._bag.topics.items()} if self._bag else {}

    def _fail(self, what: str, err: BaseException) -> None:
        if self.error is not None:
            return
        reason = err.strerror if isinstance(err, OSError) and err.strerror else str(err)
        where = getattr(err, "filename", None) or self.partial_path
        self.error = f"{what}: {reason} ({where})"
        self._log(f"record {self.name}: {self.error}; the tracking summary is kept, "
                  "this record is dropped")
        if self._bag is not None:
            self._bag.discard()
        if self._created:  # frees the space of a full disk
            shutil.rmtree(self.partial_path, ignore_errors=True)

    def add_topic(self, topic: str, type_name: str, qos: dict[str, Any] | None = None) -> None:
        """Declare a topic of type ``pkg/msg/Type`` (schema with its full definition)."""
        if not self.ok or self._bag is None:
            return
        try:
            definition: str | None = message_definition(type_name)
        except RecordError as err:
            self._log(f"record {self.name}: {err}; topic {topic} recorded without schema")
            definition = None
        try:
            self._bag.add_topic(topic, type_name, qos_profile_yaml(qos), definition,
                                type_hash(type_name))
        except (OSError, ValueError) as err:
            self._fail("cannot write the bag", err)

    def write(self, topic: str, data: bytes, log_time_ns: int,
              publish_time_ns: int | None = None) -> None:
        """Append one CDR message of a declared topic; times in ns since the epoch."""
        if not self.ok or self._bag is None:
            return
        try:
            self._bag.write(topic, bytes(data), int(log_time_ns),
                            int(publish_time_ns if publish_time_ns is not None
                                else log_time_ns))
        except KeyError:
            self._log(f"record {self.name}: topic {topic} was not declared; message dropped")
        except (OSError, ValueError) as err:
            self._fail("cannot write the bag", err)

    def flush(self) -> None:
        """Hand the messages written so far to the OS (see :func:`recover_partials`)."""
        if not self.ok or self._bag is None:
            return
        try:
            self._bag.flush()
        except (OSError, ValueError) as err:
            self._fail("cannot write the bag", err)

    def finalise(self, summary: dict[str, Any],
                 files: Mapping[str, bytes] | None = None) -> Path | None:
        """Close the bag, write summary.json (``summary`` with ``record_path``, ``bag_path``
        and ``bag_messages``) and ``files`` (file name -> bytes), then rename the folder
        to its final name. Returns the final path, or None after an error (see
        :attr:`error`); never raises for I/O."""
        if not self.ok or self._bag is None:
            return None
        final = self.record_dir / self.name
        files = dict(files or {})
        reserved = {SUMMARY_FILE, BAG_FOLDER}.intersection(files)
        if reserved:
            raise ValueError(f"the record writes {sorted(reserved)} itself")
        try:
            self._bag.close()
            summary = dict(summary)
            summary["record_path"] = str(final.resolve())
            summary["bag_path"] = str((final / BAG_FOLDER).resolve())
            summary["bag_messages"] = self.message_counts
            atomic_write(self.partial_path / SUMMARY_FILE, to_json(summary, indent=2) + "\n")
            for file_name, data in files.items():
                atomic_write(self.partial_path / file_name, data)
            (self.partial_path / "event.json").unlink(missing_ok=True)
            os.rename(self.partial_path, final)
            fsync_dir(self.record_dir)
        except (OSError, ValueError) as err:
            self._fail("cannot finalise the record", err)
            return None
        self.final_path = final
        self.written_summary = json_safe(summary)
        return final

    def abandon(self) -> None:
        """Drop the record without finalising it (the partial folder is removed)."""
        if self._bag is not None:
            self._bag.discard()
        if self._created and self.final_path is None:
            shutil.rmtree(self.partial_path, ignore_errors=True)


def csv_bytes(columns: Sequence[str], rows: Iterable[Mapping[str, Any]]) -> bytes:
    """A CSV table: a header of ``columns``, then one line per row (keys not in
    ``columns`` left out); None as an empty cell, floats as ``repr`` (exact)."""
    text = io.StringIO()
    writer = csv.DictWriter(text, fieldnames=list(columns), extrasaction="ignore",
                            lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow({k: ("" if v is None else repr(v) if isinstance(v, float) else v)
                         for k, v in row.items()})
    return text.getvalue().encode()


# -- recovery of a killed monitor's records ----------------------------------------------

def _salvage_bag(source: Path, target_folder: Path, name: str) -> tuple[int, str | None]:
    """Copy every readable message of a truncated MCAP into a new, valid bag.
    Returns (messages recovered, why reading stopped or None)."""
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    bag = _Bag(target_folder, name)
    stopped: str | None = None
    try:
        with open(source, "rb") as handle:
            try:
                for record in StreamReader(handle, record_size_limit=1 << 30).records:
                    if isinstance(record, Schema):
                        schemas[record.id] = record
                    elif isinstance(record, Channel):
                        channels[record.id] = record
                        schema = schemas.get(record.schema_id)
                        bag.add_topic(record.topic, schema.name if schema else "",
                                      record.metadata.get("offered_qos_profiles", "[]"),
                                      schema.data.decode() if schema else None,
                                      record.metadata.get("topic_type_hash", ""))
                    elif isinstance(record, Message) and record.channel_id in channels:
                        bag.write(channels[record.channel_id].topic, record.data,
                                  record.log_time, record.publish_time)
            except Exception as err:  # truncated or torn: keep what came before
                stopped = f"{type(err).__name__}: {err}"
        bag.close()
    except BaseException:
        bag.discard()
        raise
    return bag.count, stopped


def recover_partials(record_dir: str | os.PathLike[str], log: Log | None = None) -> list[Path]:
    """Finalise every ``.<name>.partial`` folder left in ``record_dir`` by a monitor that
    was killed: salvage its bag into a valid one and write a summary.json with
    ``complete: false``, ``end_reason: "killed"``, then rename it to ``<name>``. Returns
    the recovered record paths. A folder that cannot be salvaged is renamed
    ``.<name>.unrecoverable``. Never raises for I/O."""
    log = log or (lambda text: print(text, file=sys.stderr))
    root = Path(record_dir)
    recovered: list[Path] = []
    try:
        leftovers = sorted(p for p in root.iterdir()
                           if p.is_dir() and p.name.startswith(".")
                           and p.name.endswith(PARTIAL_SUFFIX))
    except OSError:
        return recovered
    for partial in leftovers:
        name = partial.name[1:-len(PARTIAL_SUFFIX)]
        final = root / name
        try:
            if final.exists():
                raise RecordError(f"{final} exists already")
            event: dict[str, Any] = {}
            try:
                event = json.loads((partial / "event.json").read_text())
            except (OSError, ValueError):
                pass
            bag_folder = partial / BAG_FOLDER
            old = sorted(bag_folder.glob("*.mcap")) if bag_folder.is_dir() else []
            salvage = partial / (BAG_FOLDER + ".salvage")
            shutil.rmtree(salvage, ignore_errors=True)
            if old:
                count, stopped = _salvage_bag(old[0], salvage, name)
            else:
                count, stopped = 0, "no bag file"
                _Bag(salvage, name).close()
            shutil.rmtree(bag_folder, ignore_errors=True)
            os.rename(salvage, bag_folder)
            summary = {
                "throw_id": event.get("throw_id"),
                "mode": event.get("mode"),
                "execution": event.get("execution"),
                "complete": False,
                "end_reason": "killed",
                "aborted_reason": None,
                "incomplete_reason": "the monitor stopped without closing this record; "
                                     f"{count} messages recovered at the next start"
                                     + (f" (reading stopped at: {stopped})" if stopped else ""),
                "recovered_messages": count,
                "record_dir": str(root.resolve()),
                "record_path": str(final.resolve()),
                "bag_path": str((final / BAG_FOLDER).resolve()),
                "start_time": event.get("start_time"),
                "plan": event.get("plan"),
            }
            atomic_write(partial / SUMMARY_FILE, to_json(summary, indent=2) + "\n")
            (partial / "event.json").unlink(missing_ok=True)
            os.rename(partial, final)
            fsync_dir(root)
            log(f"recovered the record of a stopped monitor: {final} ({count} messages, "
                "complete: false)")
            recovered.append(final)
        except (OSError, RecordError, ValueError) as err:
            log(f"cannot recover {partial}: {err}")
            try:
                os.rename(partial, root / f".{name}{UNRECOVERABLE_SUFFIX}")
            except OSError:
                pass
    return recovered
