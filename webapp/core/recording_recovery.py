"""Recordings cut short (`kill -9`, a power loss) made whole again.

A recording the writer never finished has no summary, no chunk indexes and no footer, so
seeking MCAP readers (the `mcap` library's `make_reader`, Foxglove) refuse it. `recover`
reads such a file front to back up to its last complete chunk and writes the same records
(header, metadata, schemas, channels, messages in file order) into a complete, indexed MCAP
(summary, chunk and message indexes, statistics) that replaces it; a chunk the crash cut in
half is lost, as it was already. A file whose writer is still running is left alone: the
`Recorder` holds an exclusive `flock` on the file it writes (the OS releases it when the
process dies, `kill -9` too), and recovery works only on a file it can lock itself, holding
the lock until the rewrite has replaced it. `sopra serve` recovers its data directory's
recordings at start-up (webapp/serve.py); `sopra recording list|info|recover` does it by
hand.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any, BinaryIO, NamedTuple

from mcap.reader import make_reader
from mcap.records import Channel, Header, McapRecord, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

MAGIC = b"\x89MCAP0\r\n"
RECOVERING_SUFFIX = ".recovering"


class Recovery(NamedTuple):
    """What `recover` did to one file."""

    path: Path
    messages: int
    """Messages in the rewritten file."""
    seconds: float
    """How long the rewrite took [s]."""
    bytes_before: int
    bytes_after: int


def is_complete(path: Path | str) -> bool:
    """Whether a file ends as a finished MCAP does (footer, then the magic)."""
    with open(path, "rb") as f:
        f.seek(0, os.SEEK_END)
        if f.tell() < 2 * len(MAGIC):
            return False
        f.seek(-len(MAGIC), os.SEEK_END)
        return f.read(len(MAGIC)) == MAGIC


def _records(path: Path) -> Iterator[McapRecord]:
    """Records of a file in order, up to the first one the cut left incomplete or corrupt."""
    with open(path, "rb") as stream:
        records = StreamReader(stream, validate_crcs=True).records
        while True:
            try:
                yield next(records)
            except StopIteration:
                return
            except Exception:  # cut short or corrupt here (McapError, zstd, struct, …)
                return


class RecordingBusyError(RuntimeError):
    """The recording is locked: a running process is writing it (or recovering it)."""


@contextlib.contextmanager
def exclusive(path: Path) -> Iterator[BinaryIO]:
    """Hold the recording's lock for the block (the file, open for reading, is given);
    RecordingBusyError if someone holds it."""
    with open(path, "rb") as f:
        try:
            fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise RecordingBusyError(f"{path.name} is being written by a running process") from None
        yield f


def being_written(path: Path | str) -> bool:
    """Whether a process holds the recording's lock (writing it, or recovering it)."""
    try:
        with exclusive(Path(path)):
            return False
    except RecordingBusyError:
        return True


def recover(path: Path | str) -> Recovery:
    """Rewrite an unfinished recording as a complete, indexed MCAP in place (atomically: a
    crash during recovery leaves the original). A file cut before its header reached the
    disk (opened just before the crash) becomes an empty, valid MCAP."""
    path = Path(path)
    with exclusive(path):
        return _rewrite(path)


def _rewrite(path: Path) -> Recovery:
    t0 = time.perf_counter()
    before = path.stat().st_size
    tmp = path.with_name(path.name + RECOVERING_SUFFIX)
    try:
        messages = _copy_records(path, tmp)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    _fsync_directory(path.parent)
    return Recovery(path, messages, time.perf_counter() - t0, before, path.stat().st_size)


def _fsync_directory(directory: Path) -> None:
    fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _copy_records(path: Path, tmp: Path) -> int:
    """Write `path`'s readable records into a complete MCAP at `tmp`; messages written."""
    schema_ids: dict[int, int] = {}
    channel_ids: dict[int, int] = {}
    messages = 0
    with open(tmp, "wb") as out:
        writer = Writer(out, compression=CompressionType.ZSTD)
        started = False
        for record in _records(path):
            if isinstance(record, Header):
                writer.start(profile=record.profile, library=record.library)
                started = True
                continue
            if not started:  # no header: nothing before it can be trusted
                break
            if isinstance(record, Metadata):
                writer.add_metadata(record.name, dict(record.metadata))
            elif isinstance(record, Schema):
                schema_ids[record.id] = writer.register_schema(
                    record.name, record.encoding, record.data
                )
            elif isinstance(record, Channel):
                channel_ids[record.id] = writer.register_channel(
                    record.topic,
                    record.message_encoding,
                    schema_ids.get(record.schema_id, 0),
                    dict(record.metadata),
                )
            elif isinstance(record, Message) and record.channel_id in channel_ids:
                writer.add_message(
                    channel_ids[record.channel_id],
                    log_time=record.log_time,
                    data=record.data,
                    publish_time=record.publish_time,
                    sequence=record.sequence,
                )
                messages += 1
        if not started:  # cut before its header reached the disk: an empty recording
            writer.start(profile="", library="sopra-teleop (recovered, nothing was written)")
        writer.finish()
        out.flush()
        os.fsync(out.fileno())
    return messages


def recover_directory(directory: Path | str) -> list[Recovery | tuple[Path, str]]:
    """Recover every unfinished `sopra-*.mcap` in `directory`, oldest first: a `Recovery`
    each, or (path, why not) for a file that could not be (it is left as it was); a file
    gone since the listing is passed over. Leftovers of a recovery that was itself cut short
    are removed (their original is intact)."""
    directory = Path(directory)
    if not directory.is_dir():
        return []
    for leftover in directory.glob(f"sopra-*.mcap{RECOVERING_SUFFIX}"):
        original = leftover.with_name(leftover.name.removesuffix(RECOVERING_SUFFIX))
        try:
            if not original.exists():
                leftover.unlink(missing_ok=True)
                continue
            with exclusive(original):  # not while another process recovers it
                leftover.unlink(missing_ok=True)
        except (RecordingBusyError, OSError):
            continue
    out: list[Recovery | tuple[Path, str]] = []
    for path in sorted(directory.glob("sopra-*.mcap")):
        try:
            if not is_complete(path):
                out.append(recover(path))
        except RecordingBusyError:
            continue  # a running process writes it
        except FileNotFoundError:
            continue  # gone since the listing (another server's retention): nothing to do
        except Exception as exc:  # one bad file must not stop the others, nor sopra serve
            out.append((path, f"{type(exc).__name__}: {exc}"))
    return out


def summarize(path: Path | str) -> dict[str, Any]:
    """What a recording holds: state (complete / unfinished / being written), messages per
    channel, time span [ns], its `sopra` metadata. From the summary of a complete file;
    an unfinished one is read front to back."""
    path = Path(path)
    complete = is_complete(path)
    writing = not complete and being_written(path)
    counts: dict[str, int] = {}
    metadata: dict[str, str] = {}
    start_ns = end_ns = None
    if complete:
        with open(path, "rb") as f:
            reader = make_reader(f)
            summary = reader.get_summary()
            if summary is None or summary.statistics is None:
                raise ValueError(f"{path}: a finished MCAP without statistics")
            stats = summary.statistics
            for channel_id, n in stats.channel_message_counts.items():
                counts[summary.channels[channel_id].topic] = n
            start_ns, end_ns = stats.message_start_time, stats.message_end_time
            for record in reader.iter_metadata():
                if record.name == "sopra":
                    metadata = dict(record.metadata)
    else:
        topics: dict[int, str] = {}
        for record in _records(path):
            if isinstance(record, Channel):
                topics[record.id] = record.topic
            elif isinstance(record, Metadata) and record.name == "sopra":
                metadata = dict(record.metadata)
            elif isinstance(record, Message):
                topic = topics.get(record.channel_id, "?")
                counts[topic] = counts.get(topic, 0) + 1
                start_ns = record.log_time if start_ns is None else min(start_ns, record.log_time)
                end_ns = record.log_time if end_ns is None else max(end_ns, record.log_time)
    return {
        "file": str(path),
        "bytes": path.stat().st_size,
        "state": "complete" if complete else "being written" if writing else "unfinished",
        "messages": sum(counts.values()),
        "channels": dict(sorted(counts.items())),
        "start_ns": start_ns,
        "end_ns": end_ns,
        "duration_s": (end_ns - start_ns) * 1e-9 if start_ns is not None else 0.0,
        "metadata": metadata,
    }
