"""``skylane recorder``: record every key of a run to ``OUT_DIR/<run_id>.mcap``.

Follows run announcements: a new run id (starting/running) closes the file and opens
``OUT_DIR/<new run id>.mcap``; "stopped" closes it. SIGINT/SIGTERM closes the file properly.
"""

from __future__ import annotations

import argparse
import logging
import os
import time
from dataclasses import dataclass
from pathlib import Path

import zenoh

from services.common import keys, runtime
from services.common.scenario import ScenarioError, load_scenario
from services.common.zenoh_settings import SettingsError, ZenohSettings
from services.recorder.adapter import RecorderAdapter
from services.recorder.pipeline import DEFAULT_QUEUE_MESSAGES, Pipeline, open_in_dir
from services.recorder.writer import COMPRESSIONS, DEFAULT_CHUNK_BYTES, WriterSettings

log = logging.getLogger("skylane.recorder")


@dataclass
class RecorderSettings:
    """run: run id recorded from the start (None: wait for a run announcement).
    out_dir: directory of the MCAP files. scenario_json: scenario metadata known at start.
    queue_messages: bound of the callback -> writer queue (full: drop and count).
    follow_announce: rebind on RunAnnounce."""

    run: str | None
    out_dir: Path
    writer: WriterSettings
    scenario_json: str | None = None
    queue_messages: int = DEFAULT_QUEUE_MESSAGES
    follow_announce: bool = True

    def __post_init__(self) -> None:
        if self.run is not None:
            try:
                keys.check_chunk(self.run, "run")
            except keys.KeyError_ as exc:
                raise ValueError(f"run: {exc}") from None
        if self.out_dir.exists() and not self.out_dir.is_dir():
            raise ValueError(f"out_dir: {self.out_dir} exists and is not a directory")
        try:
            self.out_dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise ValueError(f"out_dir: cannot create {self.out_dir}: {exc.strerror}") from None
        if not os.access(self.out_dir, os.W_OK):
            raise ValueError(f"out_dir: {self.out_dir} is not writable")
        if not isinstance(self.queue_messages, int) or self.queue_messages < 1:
            raise ValueError(f"queue_messages: {self.queue_messages!r} must be >= 1")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="skylane recorder", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--run", default=None,
                   help=f"run id to record from the start (default {keys.DEFAULT_RUN}; "
                        "'none' waits for a run announcement)")
    p.add_argument("--out-dir", required=True, type=Path, help="directory for <run_id>.mcap files")
    p.add_argument("--scenario", default=None, help="scenario (built-in name or file) for the metadata")
    p.add_argument("--compression", choices=sorted(COMPRESSIONS), default="zstd")
    p.add_argument("--chunk-bytes", type=int, default=DEFAULT_CHUNK_BYTES)
    p.add_argument("--queue-messages", type=int, default=DEFAULT_QUEUE_MESSAGES,
                   help="callback -> writer queue bound; when full, messages are dropped and counted")
    p.add_argument("--no-follow-announce", action="store_true", help="ignore run announcements")
    p.add_argument("--log-level", default="INFO")
    ZenohSettings.add_arguments(p)
    return p


def settings_from_args(args: argparse.Namespace) -> RecorderSettings:
    run = args.run if args.run is not None else keys.DEFAULT_RUN
    scenario_json = load_scenario(args.scenario).to_json() if args.scenario else None
    return RecorderSettings(run=None if run == "none" else run, out_dir=args.out_dir,
                            writer=WriterSettings(args.compression, args.chunk_bytes), scenario_json=scenario_json,
                            queue_messages=args.queue_messages, follow_announce=not args.no_follow_announce)


def main(argv: list[str]) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    runtime.setup_logging(args.log_level)
    try:
        settings = settings_from_args(args)
        zsettings = ZenohSettings.from_args(args)
    except (ValueError, SettingsError, ScenarioError) as exc:
        log.error("bad configuration: %s", exc)
        return 2
    stop = runtime.shutdown_event()
    pipeline = Pipeline(open_in_dir(settings.out_dir, time.time_ns, settings.writer), settings.queue_messages)
    try:
        with runtime.session_scope(zsettings) as session:
            adapter = RecorderAdapter(session, pipeline, settings.run, settings.scenario_json,
                                      settings.follow_announce)
            try:
                with runtime.liveliness(session, "recorder", "main"):
                    log.info("recorder up: out dir %s, run %s", settings.out_dir, settings.run or "(from announce)")
                    if settings.follow_announce:
                        adapter.query_current_run()
                    adapter.run(stop)
            finally:
                adapter.close()
    except zenoh.ZError as exc:
        log.error("zenoh: %s (connect %s)", exc, ", ".join(zsettings.connect))
        return 1
    finally:
        pipeline.stop()
    for f in pipeline.closed_files:
        log.info("wrote %s", f.path)
    return 0 if not pipeline.errors else 1
