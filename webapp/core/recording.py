"""Recording of everything the server receives and sends to MCAP files (`Recorder`).

Channels (JSON message encoding, one JSON schema each; the MCAP topic of each is its Zenoh
key `sopra/<robot>/…`, `TOPIC_OF_CHANNEL`): `commands` (every command the
runtime received, with the client and a per-server command seq), `api/requests` (every
mutating REST request and its status), `valves/cmd`, `valves/state`, `mocap/frame`,
`telemetry/state` and `telemetry/events` (mode changes, faults, task transitions).
Each message is an envelope `{"rec_seq", "t_ns", "monotonic_ns", "msg"}`: a gap-free
counter per channel (also the MCAP `sequence`), the wall clock and the monotonic clock [ns]
of the message's arrival (`mocap/frame` and `valves/state`, stamped on the link's Zenoh
thread; the wall clock then follows from the monotonic one at recording) or else of its
recording, and the message itself. MCAP `log_time` is that wall clock, `publish_time` the
message's own `t_ns` when it has one.

`record()` is what producers call, the control loop among them: it stamps the clocks and
appends a tuple to a deque (about a microsecond, and it never wakes another thread); one
writer thread takes the whole queue every `drain_s`, encodes, writes chunks and flushes them
to the OS about every `flush_s`, so after `kill -9` a file is readable up to
about the last second (`read_recording` reads a file without summary or footer). Files
rotate every `rotate_s` or `rotate_bytes`, named by their start time (UTC), under the
directory given to `start()` (`sopra serve`: `<data-dir>/recordings/`); with `max_bytes`,
each new file deletes the oldest ones until the directory fits (webapp/core/recording_retention.py).
"""

from __future__ import annotations

import collections
import contextlib
import contextvars
import fcntl
import itertools
import json
import logging
import os
import re
import struct
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import IO, Any, NamedTuple

import msgspec
import numpy as np
from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader
from mcap.writer import CompressionType, Writer

from hw.keys import DEFAULT_ROBOT, NAMESPACE
from hw.messages import MocapFrame, TelemetryEvent, TelemetryState, ValveCommand, ValveState
from webapp.core.recording_retention import Deleted, prune

log = logging.getLogger(__name__)


class CommandRecord(msgspec.Struct, frozen=True, kw_only=True):
    """A command as the runtime received it."""

    command: str  # e.g. "set_target", "estop", "task_submit"
    client: str  # who sent it: "rest 127.0.0.1:51234", "viewer", "task <id>", "server"
    client_seq: int | None = None  # the client's own counter (REST header `X-Client-Seq`)
    args: dict[str, Any] = {}


class RequestRecord(msgspec.Struct, frozen=True, kw_only=True):
    """A mutating REST request and how it was answered."""

    method: str
    path: str
    status: int
    client: str
    client_seq: int | None = None
    duration_s: float


CHANNEL_TYPES: dict[str, type] = {
    "commands": CommandRecord,
    "api/requests": RequestRecord,
    "valves/cmd": ValveCommand,
    "valves/state": ValveState,
    "mocap/frame": MocapFrame,
    "telemetry/state": TelemetryState,
    "telemetry/events": TelemetryEvent,
}
"""Every channel a recording has and the type of its `msg`."""

TOPIC_OF_CHANNEL: dict[str, str] = {
    "commands": "server/commands",
    "api/requests": "server/api_requests",
    "valves/cmd": "hw/valves/cmd",
    "valves/state": "hw/valves/state",
    "mocap/frame": "hw/mocap/frame",
    "telemetry/state": "telemetry/state",
    "telemetry/events": "telemetry/events",
}
"""The MCAP topic of each channel below `sopra/<robot>/`: the Zenoh key it travels on (the
two the server keeps to itself under `server/`), so MCAP tools show the wire's names."""
_CHANNEL_OF_TOPIC = {topic: channel for channel, topic in TOPIC_OF_CHANNEL.items()}


def topic_of(channel: str, robot: str) -> str:
    """`sopra/<robot>/<key>` of a channel."""
    return f"{NAMESPACE}/{robot}/{TOPIC_OF_CHANNEL[channel]}"


def channel_of(topic: str) -> str:
    """The channel of an MCAP topic (files written before topics were keys: as it is)."""
    parts = topic.split("/", 2)
    if len(parts) == 3 and parts[0] == NAMESPACE:
        return _CHANNEL_OF_TOPIC.get(parts[2], topic)
    return topic


client_label: contextvars.ContextVar[str] = contextvars.ContextVar("sopra_client", default="server")
"""Who the commands of the current request / job come from (see `as_client`)."""
client_seq: contextvars.ContextVar[int | None] = contextvars.ContextVar(
    "sopra_client_seq", default=None
)


@contextlib.contextmanager
def as_client(label: str, seq: int | None = None) -> Iterator[None]:
    """Attribute the commands issued inside the block to `label` (and its seq)."""
    t1, t2 = client_label.set(label), client_seq.set(seq)
    try:
        yield
    finally:
        client_label.reset(t1)
        client_seq.reset(t2)


WALL_STAMP = "wall clock at arrival (mocap/frame, valves/state) or at recording [ns]"
MONOTONIC_STAMP = "monotonic clock at arrival (mocap/frame, valves/state) or at recording [ns]"


def envelope_schema(channel: str) -> dict[str, Any]:
    """JSON schema of a channel's messages (the envelope around its `msg`)."""
    (ref,), defs = msgspec.json.schema_components([CHANNEL_TYPES[channel]])
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": channel,
        "type": "object",
        "properties": {
            "rec_seq": {"type": "integer", "description": "gap-free counter of this channel"},
            "t_ns": {"type": "integer", "description": WALL_STAMP},
            "monotonic_ns": {"type": "integer", "description": MONOTONIC_STAMP},
            "msg": ref,
        },
        "required": ["rec_seq", "t_ns", "monotonic_ns", "msg"],
        "$defs": defs,
    }


def _enc_hook(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    raise NotImplementedError(f"cannot record a {type(obj).__name__}")


class RecorderStats(NamedTuple):
    recorded: int
    """Messages written to a file."""
    dropped: int
    """Messages lost: queue full or a write error."""
    files: int
    """Files of this recorder still on disk (those `max_bytes` deleted are not counted)."""


class _File:
    """One MCAP file being written."""

    def __init__(self, path: Path, metadata: dict[str, str]) -> None:
        self.path = path
        self.stream: IO[bytes] = open(path, "xb")  # noqa: SIM115 (closed in `close`)
        # Held while the file is written (the OS drops it when the process dies, kill -9
        # too): crash recovery leaves a locked file alone (webapp/core/recording_recovery.py).
        fcntl.flock(self.stream.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        self.writer = Writer(self.stream, compression=CompressionType.ZSTD)
        self.writer.start(profile="", library="sopra-teleop")
        self.writer.add_metadata("sopra", metadata)
        self.channel_ids: dict[str, int] = {}
        robot = metadata.get("robot", DEFAULT_ROBOT)
        for channel in CHANNEL_TYPES:
            schema = json.dumps(envelope_schema(channel)).encode()
            schema_id = self.writer.register_schema(channel, "jsonschema", schema)
            self.channel_ids[channel] = self.writer.register_channel(
                topic_of(channel, robot), "json", schema_id
            )
        self.stream.flush()  # header and metadata on disk at once, not after the first second
        self.opened_s = time.monotonic()

    def size(self) -> int:
        return self.stream.tell()

    def close(self) -> None:
        try:
            self.writer.finish()
            self.stream.flush()
            os.fsync(self.stream.fileno())
        finally:
            self.stream.close()


class Recorder:
    """Records messages on named channels to rotating MCAP files; thread-safe `record`."""

    def __init__(
        self,
        *,
        rotate_s: float = 60.0,
        rotate_bytes: int = 64 * 2**20,
        flush_s: float = 1.0,
        drain_s: float = 0.05,
        max_queue: int = 100_000,
        max_bytes: int | None = None,
    ) -> None:
        if min(rotate_s, rotate_bytes, flush_s, drain_s, max_queue) <= 0:
            raise ValueError("rotate_s, rotate_bytes, flush_s, drain_s, max_queue must be > 0")
        if max_bytes is not None and max_bytes <= 0:
            raise ValueError(f"max_bytes must be > 0 (None: keep every file), got {max_bytes}")
        self.rotate_s = rotate_s
        self.rotate_bytes = rotate_bytes
        self.flush_s = flush_s
        self.drain_s = drain_s
        """The writer wakes this often and takes the whole queue (producers never wake it).
        Short on purpose: every 0.25 s, its larger batches held up the control loop
        (docs/architecture.md, "Recorder")."""
        self.max_queue = max_queue
        self.max_bytes = max_bytes
        """Each new file deletes the directory's oldest recordings until they fit in this
        (`webapp.core.recording_retention.prune`); None keeps every file."""
        self.on_pruned: Callable[[list[Deleted]], None] | None = None
        """Told of the files each new file deleted to keep `max_bytes`, oldest first (on the
        thread that opened it: `start()`'s, then the writer's)."""
        self.directory: Path | None = None
        self.files: list[Path] = []
        """Files written so far and still on disk, oldest first (the last one may be open)."""
        self.error: str | None = None
        """The first write error (recording stops writing after it)."""
        self._metadata: dict[str, str] = {}
        self._queue: collections.deque[tuple[str, int, int, int, Any]] | None = None
        self._stop = threading.Event()
        self._counters = {channel: itertools.count(1) for channel in CHANNEL_TYPES}
        self._thread: threading.Thread | None = None
        self._file: _File | None = None
        self._recorded = 0
        self._dropped = 0
        self._encoder = msgspec.json.Encoder(enc_hook=_enc_hook)

    # --- producers (any thread) -------------------------------------------------------------
    def record(self, channel: str, msg: Any, *, monotonic_ns: int | None = None) -> None:
        """Queue `msg` (a wire message, a record Struct, or JSON-like values) on `channel`.

        `monotonic_ns`: when it happened (`time.monotonic_ns`), e.g. a message's arrival on
        a Zenoh thread before the loop took it; both of its clocks are then of that moment.
        Default: now. Costs the caller about a microsecond (two clock reads and a deque
        append, no lock, no wake-up); does nothing before `start()` or after `close()`. The
        message must not be mutated afterwards (it is encoded later)."""
        q = self._queue
        if q is None:
            return
        counter = self._counters[channel]  # KeyError: not a channel of CHANNEL_TYPES
        if len(q) >= self.max_queue:  # the writer is stuck: lose messages, not memory
            self._dropped += 1
            return
        wall_ns, now_ns = time.time_ns(), time.monotonic_ns()
        if monotonic_ns is None:
            monotonic_ns = now_ns
        else:
            wall_ns -= now_ns - monotonic_ns
        q.append((channel, next(counter), wall_ns, monotonic_ns, msg))

    def command(self, command: str, **args: Any) -> None:
        """Record a command received, attributed to the current `as_client` label."""
        if self._queue is not None:
            rec = CommandRecord(
                command=command, client=client_label.get(), client_seq=client_seq.get(), args=args
            )
            self.record("commands", rec)

    @property
    def stats(self) -> RecorderStats:
        return RecorderStats(self._recorded, self._dropped, len(self.files))

    @property
    def active(self) -> bool:
        return self._queue is not None

    # --- life cycle -----------------------------------------------------------------------
    def start(self, directory: Path, metadata: dict[str, str] | None = None) -> None:
        """Create `directory` and start writing into it (the first file opens at once)."""
        if self._queue is not None:
            raise RuntimeError("the recorder is already started")
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        self.directory = directory
        self._metadata = {"pid": str(os.getpid()), **(metadata or {})}
        # The queue first: what the first file's prune reports is recorded too.
        self._queue = q = collections.deque()
        try:
            self._open_next()  # fail here (permissions, disk) rather than on the writer thread
        except BaseException:
            self._queue = None
            raise
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, args=(q,), name="recorder", daemon=True)
        self._thread.start()

    def close(self, timeout_s: float = 5.0) -> None:
        """Write what is queued, finish the file (summary and footer) and stop."""
        q, self._queue = self._queue, None
        if q is None:
            return
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
            self._thread = None

    # --- writer thread ----------------------------------------------------------------------
    def _open_next(self) -> None:
        assert self.directory is not None
        now = time.time()
        stamp = time.strftime("%Y%m%dT%H%M%S", time.gmtime(now)) + f".{int(now * 1e3) % 1000:03d}"
        path = self.directory / f"sopra-{stamp}Z.mcap"
        for n in itertools.count(1):
            if not path.exists():
                break
            path = self.directory / f"sopra-{stamp}Z-{n}.mcap"
        self._file = _File(path, self._metadata)
        self.files.append(path)
        if self.max_bytes is None:
            return
        deleted = prune(recording_files(self.directory), self.max_bytes, keep=path)
        for gone in deleted:
            log.info(
                "deleted %s (%.1f MB) to keep the recordings within %g GB",
                gone.path.name,
                gone.size_bytes / 1e6,
                self.max_bytes / 1e9,
            )
            with contextlib.suppress(ValueError):
                self.files.remove(gone.path)
        if deleted and self.on_pruned is not None:
            try:
                self.on_pruned(deleted)
            except Exception:  # a listener's bug must not stop the recording
                log.exception("on_pruned failed")

    def _write(self, item: tuple[str, int, int, int, Any]) -> None:
        channel, seq, t_ns, mono_ns, msg = item
        if self._file is None:
            self._dropped += 1
            return
        data = self._encoder.encode(
            {"rec_seq": seq, "t_ns": t_ns, "monotonic_ns": mono_ns, "msg": msg}
        )
        publish_ns = getattr(msg, "t_ns", None)
        self._file.writer.add_message(
            self._file.channel_ids[channel],
            log_time=t_ns,
            data=data,
            publish_time=publish_ns if isinstance(publish_ns, int) else t_ns,
            sequence=seq,
        )
        self._recorded += 1

    def _fail(self, exc: BaseException) -> None:
        self.error = f"{type(exc).__name__}: {exc}"
        log.error("recording stopped: %s", self.error)
        file, self._file = self._file, None
        if file is not None:
            with contextlib.suppress(Exception):
                file.stream.close()

    def _run(self, q: collections.deque[tuple[str, int, int, int, Any]]) -> None:
        next_flush = time.monotonic() + self.flush_s
        while not self._stop.wait(self.drain_s):
            self._drain(q)
            if time.monotonic() >= next_flush:
                next_flush = time.monotonic() + self.flush_s
                self._flush_and_rotate()
        self._drain(q)
        if self._file is not None:
            try:
                self._file.close()
            except OSError as exc:
                self._fail(exc)
            self._file = None

    def _drain(self, q: collections.deque[tuple[str, int, int, int, Any]]) -> None:
        while q:
            item = q.popleft()
            try:
                self._write(item)
            except Exception as exc:  # disk full, unencodable message, …
                if isinstance(exc, OSError):
                    self._fail(exc)
                self._dropped += 1

    def _flush_and_rotate(self) -> None:
        file = self._file
        if file is None:
            return
        try:
            file.writer.flush()
            if (
                time.monotonic() - file.opened_s >= self.rotate_s
                or file.size() >= self.rotate_bytes
            ):
                file.close()
                self._file = None
                self._open_next()
        except OSError as exc:
            self._fail(exc)


# --- reading --------------------------------------------------------------------------------
class RecordedMessage(NamedTuple):
    """One message read back from a recording."""

    channel: str
    seq: int
    """The channel's gap-free counter (MCAP sequence)."""
    log_time_ns: int
    """Wall clock at arrival (frames, valve states) or recording (the rest) [ns]."""
    publish_time_ns: int
    """The message's own `t_ns` when it has one, else log_time_ns [ns]."""
    data: dict[str, Any]
    """The decoded envelope: `rec_seq`, `t_ns`, `monotonic_ns`, `msg`."""


def read_recording(path: Path | str, channels: set[str] | None = None) -> Iterator[RecordedMessage]:
    """Messages of one MCAP file in file order; a file cut short (`kill -9`, no summary or
    footer) yields everything up to its last complete chunk."""
    with open(path, "rb") as stream:
        reader = NonSeekingReader(stream, validate_crcs=True)
        messages = reader.iter_messages(log_time_order=False)
        while True:
            try:
                _schema, channel, message = next(messages)
            except StopIteration:
                return
            except (McapError, struct.error):  # truncated: the writer was killed mid-file
                return
            name = channel_of(channel.topic)
            if channels is not None and name not in channels:
                continue
            yield RecordedMessage(
                name,
                message.sequence,
                message.log_time,
                message.publish_time,
                json.loads(message.data),
            )


def recording_files(directory: Path | str) -> list[Path]:
    """The MCAP files in `directory`, oldest first: by start stamp, and files opened in the
    same millisecond (`…Z.mcap`, then `…Z-1.mcap`, `…Z-2.mcap`, …) in the order they were
    opened, which their names alone would not give ('-' sorts before '.')."""
    return sorted(Path(directory).glob("sopra-*.mcap"), key=_opened_order)


_SAME_MS_SUFFIX = re.compile(r"^(?P<stem>sopra-.*Z)(?:-(?P<n>\d+))?\.mcap$")


def _opened_order(path: Path) -> tuple[str, int]:
    """Sort key of a recording's name (`Recorder._open_next` names them)."""
    m = _SAME_MS_SUFFIX.match(path.name)
    if m is None:  # not named by a recorder: by name, among the others
        return (path.name, 0)
    return (m["stem"], int(m["n"] or 0))
