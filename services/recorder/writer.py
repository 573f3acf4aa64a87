"""The writer core: one run's messages -> one MCAP file. No Zenoh, no clock (times are given).

Layout of a file (``<run_id>.mcap``, written as ``<run_id>.mcap.part`` and renamed on close):

* one channel per key expression (topic = the key); typed msgpack channels are stored as JSON
  with a JSON schema named after the message class, MAVLink channels raw (``mavlink2``);
* a payload that fails validation is counted as ``rejected`` and written, as received, to the channel
  ``@invalid/<key>`` (``application/octet-stream``, metadata ``invalid_of``, ``expected``), its reason logged
  (``codec.Rejects``) and kept as the channel's ``last_reason``: nothing published is silently lost, and
  replay skips those channels. Validation: on a typed channel the codec's verdict, and the message must not
  contradict its key (``channels.key_check``: its ``run_id`` the key's run, on a per-vehicle key its
  ``uav_id``/``uav_ids`` the key's vehicle); on a MAVLink channel whole MAVLink 2 frames of the common dialect
  with good CRCs (``channels.mavlink2_problem``);
* metadata ``skylane`` (version, run_id, start time), ``scenario`` (``scenario_json``, when known)
  and, last, ``counts`` (totals, plus one JSON entry per topic: received/written/rejected/dropped);
* log time = receive wall time (ns). Publish time: on the channels of message classes with a
  ``t_sim_s`` field (channel metadata ``publish_time: t_sim_s``) the sim time, a message without a
  valid one taking the channel's last sim time (0 at first), so one channel never mixes time bases;
  on the others (``publish_time: log_time``) the log time.
* the writer can be flushed (``flush``: the chunk in progress is finished and written): the pipeline
  does it every few seconds, so a crash loses only what came since.
* a write or close that fails (disk full, file gone) leaves the recording ``failed`` with the reason:
  the ``.part`` file is kept as it is (readable up to its last whole chunk) and nothing more is written.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from mcap.writer import CompressionType, Writer

from services.common import codec
from services.recorder import channels
from services.recorder.channels import ChannelSpec, mavlink2_problem
from services.recorder.transcode import TranscodeError, compile_transcoder

log = logging.getLogger("skylane.recorder.writer")

COMPRESSIONS = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
DEFAULT_CHUNK_BYTES = 1024 * 1024
PART_SUFFIX = ".part"
PROFILE = "skylane"
COUNT_FIELDS = ("received", "written", "rejected", "dropped")
TOTAL_FIELDS = COUNT_FIELDS + ("seq_gaps",)
MAX_SIM_TIME_S = 9.2e9  # publish time is a uint64 of ns


def skylane_version() -> str:
    try:
        from importlib.metadata import version
        return version("skylane")
    except Exception:  # not installed as a distribution (running from a checkout)
        return "0+unknown"


@dataclass
class WriterSettings:
    """compression: zstd | lz4 | none; chunk_bytes: uncompressed chunk size (>= 1 KiB)."""

    compression: str = "zstd"
    chunk_bytes: int = DEFAULT_CHUNK_BYTES

    def __post_init__(self) -> None:
        if self.compression not in COMPRESSIONS:
            raise ValueError(f"compression: {self.compression!r} is not one of {sorted(COMPRESSIONS)}")
        if not isinstance(self.chunk_bytes, int) or self.chunk_bytes < 1024:
            raise ValueError(f"chunk_bytes: {self.chunk_bytes!r} must be an integer >= 1024")


#: ``McapRecording.write``'s ``mavlink_problem`` when the caller has not judged the payload (the writer does).
UNCHECKED: Any = object()


class RecordingFailed(RuntimeError):
    """The file could not be written (the recording is ``failed``); ``str(err)`` is the reason."""


@dataclass
class ChannelCounts:
    written: int = 0
    rejected: int = 0
    last_reason: str = ""


@dataclass
class _Channel:
    id: int
    spec: ChannelSpec
    counts: ChannelCounts
    transcode: Callable[..., tuple[bytes, float | None]] | None = None
    key_check: Callable[[dict], str | None] | None = None  # the message must not contradict its key
    mavlink: bool = False
    sequence: int = 0
    sim_publish: bool = False  # publish time = t_sim_s
    last_publish_ns: int = 0


def final_path_for(out_dir: Path, run_id: str) -> Path:
    """``out_dir/<run_id>.mcap``; if taken, ``<run_id>.1.mcap``, ``.2``, ... (never overwrite)."""
    path = out_dir / f"{run_id}.mcap"
    n = 0
    while path.exists() or path.with_name(path.name + PART_SUFFIX).exists():
        n += 1
        path = out_dir / f"{run_id}.{n}.mcap"
    return path


class McapRecording:
    """Writes one run to ``path`` (via ``path.part``); ``close`` finishes the file and renames it."""

    def __init__(self, path: Path, run_id: str, start_time_ns: int, scenario_json: str | None = None,
                 settings: WriterSettings | None = None):
        self.settings = settings or WriterSettings()
        self.path = Path(path)
        self.part_path = self.path.with_name(self.path.name + PART_SUFFIX)
        self.run_id = run_id
        self.start_time_ns = start_time_ns
        self.counts: dict[str, ChannelCounts] = {}
        self.rejects = codec.Rejects(log)  # logs the first rejection per key, then every 100th
        self._channels: dict[str, _Channel] = {}
        self._invalid: dict[str, int] = {}
        self._schemas: dict[str, int] = {}
        self._scenario_written = False
        self.closed = False
        self.failed = ""  # why the file could not be written (then nothing more is)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.part_path, "wb")
        self._writer = Writer(self._file, chunk_size=self.settings.chunk_bytes,
                              compression=COMPRESSIONS[self.settings.compression])
        self._add = self._writer.add_message
        self._writer.start(profile=PROFILE, library=f"skylane-recorder/{skylane_version()}")
        self._writer.add_metadata("skylane", {
            "version": skylane_version(),
            "run_id": run_id,
            "start_time_ns": str(start_time_ns),
            "compression": self.settings.compression,
        })
        if scenario_json:
            self.set_scenario(scenario_json)

    # -- metadata --------------------------------------------------------------------------------
    def set_scenario(self, scenario_json: str) -> bool:
        """Add the ``scenario`` metadata record once; returns False if it was already written."""
        if self._scenario_written or not scenario_json or self.failed:
            return False
        with self._file_errors():
            self._writer.add_metadata("scenario", {"scenario_json": scenario_json})
        self._scenario_written = True
        return True

    # -- channels --------------------------------------------------------------------------------
    def _schema_id(self, cls) -> int:
        name = cls.__name__
        if name not in self._schemas:
            data = json.dumps(channels.recorded_json_schema(cls), separators=(",", ":")).encode()
            self._schemas[name] = self._writer.register_schema(name, channels.JSONSCHEMA_ENCODING, data)
        return self._schemas[name]

    def _channel(self, key: str) -> _Channel:
        ch = self._channels.get(key)
        if ch is None:
            spec = channels.spec_for_key(key)
            sim_publish = spec.kind == "json" and any(f.name == "t_sim_s" for f in dataclasses.fields(spec.cls))
            if spec.kind == "json":
                cid = self._writer.register_channel(key, channels.JSON_ENCODING, self._schema_id(spec.cls),
                                                    {"skylane_wire": "msgpack",
                                                     "publish_time": "t_sim_s" if sim_publish else "log_time"})
            elif spec.kind == "mavlink":
                cid = self._writer.register_channel(key, channels.MAVLINK_ENCODING, 0,
                                                    dict(channels.MAVLINK_CHANNEL_METADATA))
            else:
                cid = self._writer.register_channel(key, channels.RAW_ENCODING, 0, {})
            counts = self.counts[key] = ChannelCounts()
            ch = self._channels[key] = _Channel(cid, spec, counts,
                                                compile_transcoder(spec.cls) if spec.kind == "json" else None,
                                                channels.key_check(spec), spec.kind == "mavlink",
                                                sim_publish=sim_publish)
        return ch

    def _invalid_channel(self, key: str, spec: ChannelSpec) -> int:
        cid = self._invalid.get(key)
        if cid is None:
            expected = spec.cls.__name__ if spec.cls else spec.kind
            cid = self._writer.register_channel(channels.invalid_topic(key), channels.RAW_ENCODING, 0,
                                                {"invalid_of": key, "expected": expected})
            self._invalid[key] = cid
        return cid

    # -- messages --------------------------------------------------------------------------------
    def write(self, key: str, payload: bytes, log_time_ns: int, mavlink_problem: Any = UNCHECKED) -> bool:
        """Write one received payload; returns False if it was rejected (stored on ``@invalid/<key>``).
        ``mavlink_problem``: on a MAVLink channel, ``channels.mavlink2_problem(payload)`` if the caller already
        has it (the pipeline does, for its sequence-gap count): the CRCs are not checked again."""
        if self.closed or self.failed:
            raise RuntimeError(f"recording {self.path} is {'closed' if self.closed else 'failed'}")
        try:  # (the per-message path: a try costs nothing, a context manager ~1 us)
            return self._write(key, payload, log_time_ns, mavlink_problem)
        except (OSError, ValueError) as exc:
            self._raise_file_error(exc)

    def _write(self, key: str, payload: bytes, log_time_ns: int, why: Any = UNCHECKED) -> bool:
        ch = self._channels.get(key) or self._channel(key)
        counts = ch.counts
        if ch.transcode is not None:  # typed msgpack channel -> JSON
            try:
                data, t_sim_s = ch.transcode(payload, ch.key_check)
            except TranscodeError as exc:
                return self._reject(key, ch, payload, log_time_ns, str(exc))
            if not ch.sim_publish:
                publish_ns = log_time_ns
            elif type(t_sim_s) is float and 0.0 <= t_sim_s < MAX_SIM_TIME_S:
                publish_ns = ch.last_publish_ns = int(t_sim_s * 1e9)
            else:
                publish_ns = ch.last_publish_ns
            self._add(ch.id, log_time_ns, data, publish_ns, ch.sequence)
        else:
            if ch.mavlink:
                if why is UNCHECKED:
                    why = mavlink2_problem(payload)
                if why is not None:
                    return self._reject(key, ch, payload, log_time_ns, why)
            self._add(ch.id, log_time_ns, payload, log_time_ns, ch.sequence)
        ch.sequence += 1
        counts.written += 1
        return True

    def _reject(self, key: str, ch: _Channel, payload: bytes, log_time_ns: int, reason: str) -> bool:
        counts = ch.counts
        counts.rejected += 1
        counts.last_reason = reason
        self.rejects.reject(key, reason)
        self._writer.add_message(self._invalid_channel(key, ch.spec), log_time_ns, bytes(payload), log_time_ns,
                                 counts.rejected - 1)
        return False

    @contextlib.contextmanager
    def _file_errors(self):
        """An error of the file (disk full, a write to the file closed under us), not of a message,
        gives the recording up: ``RecordingFailed``."""
        try:
            yield
        except (OSError, ValueError) as exc:
            self._raise_file_error(exc)

    def _raise_file_error(self, exc: OSError | ValueError) -> None:
        """Raise ``RecordingFailed`` for an error of the file (an OSError, or a ValueError of the file closed
        under us), else ``exc`` itself (a bad message)."""
        if isinstance(exc, OSError) or self._file.closed:
            raise self._broken(exc) from exc
        raise exc

    def _broken(self, exc: BaseException) -> RecordingFailed:
        """The file cannot be written: keep the ``.part`` as it is, write nothing more."""
        self.failed = f"{self.part_path}: {type(exc).__name__}: {exc}"
        try:
            self._file.close()
        except Exception:  # the close flushes the same buffer that just failed
            pass
        return RecordingFailed(self.failed)

    # -- flush and close ---------------------------------------------------------------------------
    def flush(self) -> None:
        """Finish the chunk in progress and hand everything to the OS (no fsync): what a crash loses is
        what came after. Raises ``RecordingFailed``."""
        if self.closed or self.failed:
            return
        with self._file_errors():
            self._writer.flush()

    def close(self, received: dict[str, int] | None = None, dropped: dict[str, int] | None = None,
              seq_gaps: dict[str, int] | None = None) -> Path:
        """Write the ``counts`` metadata, finish the MCAP (summary, footer) and rename ``.part`` away.
        Raises ``RecordingFailed`` (the ``.part`` is left) if the file cannot be written."""
        if self.closed:
            return self.path
        if self.failed:
            raise RecordingFailed(self.failed)
        table = count_table(self.counts, received or {}, dropped or {}, seq_gaps)
        record = {f"total_{name}": str(sum(row.get(name, 0) for row in table.values())) for name in TOTAL_FIELDS}
        record.update({key: json.dumps(row, separators=(",", ":")) for key, row in table.items()})
        with self._file_errors():
            self._writer.add_metadata("counts", record)
            self._writer.finish()
            self._file.flush()
            os.fsync(self._file.fileno())
            self._file.close()
            os.replace(self.part_path, self.path)
        self.closed = True
        return self.path


def count_table(written: dict[str, ChannelCounts], received: dict[str, int], dropped: dict[str, int],
                seq_gaps: dict[str, int] | None = None) -> dict[str, dict[str, int]]:
    """Per key: received, written, rejected, dropped (received = written + rejected + dropped), and for
    MAVLink keys seen by a live subscriber ``seq_gaps``: frames missing before the recorder."""
    seq_gaps = seq_gaps or {}
    out = {}
    for key in sorted(set(written) | set(received) | set(dropped)):
        c = written.get(key) or ChannelCounts()
        row = out[key] = {"received": received.get(key, c.written + c.rejected + dropped.get(key, 0)),
                          "written": c.written, "rejected": c.rejected, "dropped": dropped.get(key, 0)}
        if key in seq_gaps:
            row["seq_gaps"] = seq_gaps[key]
    return out
