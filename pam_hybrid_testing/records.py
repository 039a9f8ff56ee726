"""Checks on the monitor's record folders: finished, whole, unchanged (test/ and benchmarks/)."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import yaml
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory


def finished_records(root: Path) -> list[Path]:
    return sorted(p for p in root.iterdir() if p.is_dir() and not p.name.startswith(".")) \
        if root.exists() else []


def records_of(root: Path, throw_id: str) -> list[Path]:
    out = []
    for path in finished_records(root):
        try:
            if json.loads((path / "summary.json").read_text()).get("throw_id") == throw_id:
                out.append(path)
        except (OSError, ValueError):
            out.append(path)  # unreadable: check_record will say so
    return out


def check_record(path: Path, decode: bool = True) -> dict:
    """A finished record folder is whole: summary.json parses, the MCAP has its summary
    section and every message reads back (decoded with its embedded schema), and
    metadata.yaml counts the same messages. Returns summary.json."""
    try:
        summary = json.loads((path / "summary.json").read_text())
    except (OSError, ValueError) as err:
        raise AssertionError(f"{path}: summary.json unreadable: {err}") from None
    bags = sorted((path / "bag").glob("*.mcap"))
    assert len(bags) == 1, f"{path}: expected one MCAP file, found {bags}"
    with open(bags[0], "rb") as handle:
        reader = make_reader(handle, decoder_factories=[DecoderFactory()] if decode else ())
        assert reader.get_summary() is not None, f"{bags[0]}: no MCAP summary section"
        try:
            items = reader.iter_decoded_messages() if decode else reader.iter_messages()
            count = sum(1 for _ in items)
        except Exception as err:  # noqa: BLE001 - any read error means a corrupt file
            raise AssertionError(f"{bags[0]}: unreadable: {type(err).__name__}: {err}") \
                from None
    metadata = yaml.safe_load((path / "bag" / "metadata.yaml").read_text())
    listed = metadata["rosbag2_bagfile_information"]["message_count"]
    assert listed == count, f"{path}: metadata.yaml counts {listed}, the bag holds {count}"
    summary["_bag_messages"] = count
    return summary


def flushed_messages(partial: Path) -> int:
    """Messages that reached the file of a bag still being written."""
    from mcap.records import Message
    from mcap.stream_reader import StreamReader

    count = 0
    for path in (partial / "bag").glob("*.mcap"):
        with open(path, "rb") as handle:
            try:
                for record in StreamReader(handle).records:
                    count += isinstance(record, Message)
            except Exception:  # noqa: BLE001 - the file ends mid-record: count what is there
                pass
    return count


def digest(paths: list[Path]) -> dict[str, str]:
    """sha256 of every file under ``paths``."""
    out = {}
    for root in paths:
        for file in sorted(root.rglob("*")):
            if file.is_file():
                out[str(file)] = hashlib.sha256(file.read_bytes()).hexdigest()
    return out
