#!/usr/bin/env python3
"""Check a pumpbench MCAP recording with the independent Python `mcap` reader.

Lists every topic with its message count, schema name, schema encoding and
message encoding, the metadata record names, and checks that JSON messages
decode. Exits non-zero when an expectation fails.

Usage:
    tools/check_mcap.py FILE [--expect-topic T ...] [--min-count N] [--allow-truncated]

    --expect-topic T   the topic must be present (repeatable)
    --min-count N      every expected topic (or, with none given, every topic
                       but those a healthy run leaves empty: /link/gap,
                       /unit/fault, and /plan/segment, /plan/result, /setpoint
                       outside a plan or setpoint run) must hold at least N messages; an empty
                       topic of those is said as info, not as a failure
    --allow-truncated  read linearly with the streaming reader (no summary
                       needed), stopping at the first damaged/partial record;
                       for recordings of a killed process

Exit codes: 0 all checks passed; 1 a check failed (missing topic, too few
messages, undecodable message, channel without schema, file not finished);
2 the file cannot be read at all. Needs `pip install mcap` (and `zstandard`,
which it pulls in).
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass, field

try:
    from mcap.reader import make_reader
    from mcap.records import Channel, Message, Metadata, Schema
    from mcap.stream_reader import StreamReader
except ImportError:  # pragma: no cover - depends on the environment
    print("error: the Python `mcap` package is missing (pip install mcap)", file=sys.stderr)
    sys.exit(2)


# Topics a healthy run leaves empty (no link gap, no unit fault): without --expect-topic,
# an empty one is said as info; named with --expect-topic, it is checked like any other.
# /plan/segment, /plan/result and /setpoint hold messages only in a run with --plan or
# --target-q-ul-s.
NORMALLY_EMPTY = ("/link/gap", "/unit/fault", "/plan/segment", "/plan/result", "/setpoint")


@dataclass
class TopicInfo:
    schema_name: str = ""
    schema_encoding: str = ""
    message_encoding: str = ""
    count: int = 0
    undecodable: int = 0
    first_log_time_ns: int | None = None
    last_log_time_ns: int | None = None


@dataclass
class Report:
    topics: dict[str, TopicInfo] = field(default_factory=dict)
    metadata: list[str] = field(default_factory=list)
    complete: bool = False
    end_note: str = ""


def _note_message(info: TopicInfo, log_time: int, data: bytes) -> None:
    info.count += 1
    if info.first_log_time_ns is None:
        info.first_log_time_ns = log_time
    info.last_log_time_ns = log_time
    if info.message_encoding == "json":
        try:
            json.loads(data)
        except ValueError:
            info.undecodable += 1


def read_complete(path: str) -> Report:
    """Uses the summary section and its indexes; fails on unfinished files."""
    report = Report()
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        if summary is None:
            raise ValueError("no summary section: the file was not finished "
                             "(use --allow-truncated for a killed recording)")
        for channel in summary.channels.values():
            schema = summary.schemas.get(channel.schema_id)
            report.topics[channel.topic] = TopicInfo(
                schema_name=schema.name if schema else "",
                schema_encoding=schema.encoding if schema else "",
                message_encoding=channel.message_encoding,
            )
        for _schema, channel, message in reader.iter_messages(log_time_order=False):
            _note_message(report.topics[channel.topic], message.log_time, message.data)
        report.metadata = [m.name for m in reader.iter_metadata()]
        report.complete = True
        report.end_note = "complete (summary and footer present)"
    return report


def read_streaming(path: str) -> Report:
    """Reads linearly, tolerating a truncated tail."""
    report = Report()
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    with open(path, "rb") as f:
        try:
            for record in StreamReader(f, validate_crcs=True).records:
                if isinstance(record, Schema):
                    schemas[record.id] = record
                elif isinstance(record, Channel):
                    channels[record.id] = record
                    schema = schemas.get(record.schema_id)
                    report.topics.setdefault(record.topic, TopicInfo(
                        schema_name=schema.name if schema else "",
                        schema_encoding=schema.encoding if schema else "",
                        message_encoding=record.message_encoding,
                    ))
                elif isinstance(record, Message):
                    channel = channels.get(record.channel_id)
                    if channel is None:
                        raise ValueError(f"message on unknown channel {record.channel_id}")
                    _note_message(report.topics[channel.topic], record.log_time, record.data)
                elif isinstance(record, Metadata):
                    report.metadata.append(record.name)
            report.complete = True
            report.end_note = "complete (read to the end magic)"
        except Exception as err:  # noqa: BLE001 - any damage ends the usable part
            report.end_note = (f"truncated at byte {f.tell()}: "
                               f"{type(err).__name__}: {str(err) or 'end of file'}")
    return report


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("file")
    parser.add_argument("--expect-topic", action="append", default=[], metavar="T")
    parser.add_argument("--min-count", type=int, default=1, metavar="N")
    parser.add_argument("--allow-truncated", action="store_true")
    args = parser.parse_args(argv)

    try:
        report = read_streaming(args.file) if args.allow_truncated else read_complete(args.file)
    except (OSError, ValueError, Exception) as err:  # noqa: BLE001
        print(f"error: cannot read {args.file}: {type(err).__name__}: {err}", file=sys.stderr)
        return 2 if isinstance(err, OSError) else 1

    print(f"file: {args.file}")
    print(f"reader: {'streaming (truncation tolerated)' if args.allow_truncated else 'indexed'}")
    print(f"end: {report.end_note}")
    width = max([len(t) for t in report.topics] + [5])
    print(f"{'topic':<{width}}  {'count':>8}  {'schema':<26} {'schema enc':<11} {'msg enc':<8} span_s")
    for topic in sorted(report.topics):
        info = report.topics[topic]
        span = ""
        if info.first_log_time_ns is not None and info.last_log_time_ns is not None:
            span = f"{(info.last_log_time_ns - info.first_log_time_ns) / 1e9:.3f}"
        print(f"{topic:<{width}}  {info.count:>8}  {info.schema_name:<26} "
              f"{info.schema_encoding or '-':<11} {info.message_encoding:<8} {span}")
    print(f"metadata: {', '.join(report.metadata) or '(none)'}")

    failures = []
    for topic in args.expect_topic:
        if topic not in report.topics:
            failures.append(f"expected topic {topic} is missing")
    checked = args.expect_topic or [t for t in sorted(report.topics) if t not in NORMALLY_EMPTY]
    for topic in checked:
        info = report.topics.get(topic)
        if info is not None and info.count < args.min_count:
            failures.append(f"{topic} has {info.count} messages, fewer than {args.min_count}")
    for topic in NORMALLY_EMPTY:
        info = report.topics.get(topic)
        if topic not in checked and info is not None and info.count == 0:
            print(f"info: {topic} has no messages (a healthy run may leave it empty)")
    for topic, info in sorted(report.topics.items()):
        if info.undecodable:
            failures.append(f"{topic}: {info.undecodable} messages are not valid JSON")
        if not info.schema_encoding:
            failures.append(f"{topic}: channel has no schema")
    if not report.complete and not args.allow_truncated:
        failures.append("file is not complete")
    for failure in failures:
        print(f"FAIL: {failure}", file=sys.stderr)
    print("OK" if not failures else f"{len(failures)} check(s) failed")
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
