"""The `stereo-distance` command line: the parser of every command group, and `main`.

Each group (`pipeline.cli.run`, `bench`, `calib`, `cloud`, `batch`, `detect`, `track`, `record`, `repair`) adds its
parsers with `register(sub)`, each parser naming its command function (`func`). Errors the user
can fix (bad files, sizes, options) print one line, `stereo-distance: error: …`, and exit 2; an
interrupted command exits 130.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys

from pipeline.cli.options import EXIT_ERROR, EXIT_INTERRUPTED, SYNC_ADVICE
from pipeline.core.errors import StereoDistanceError, SyncError
from pipeline.runtime.native import before_threads


def build_parser() -> argparse.ArgumentParser:
    # the groups load numpy (whose BLAS starts threads): after `before_threads`, so imported here
    from pipeline.cli import batch, bench, calib, cloud, detect, record, repair, run, track

    parser = argparse.ArgumentParser(prog="stereo-distance", description="How far people are from a stereo camera.")
    parser.add_argument("-v", "--verbose", action="store_true", help="log details (and tracebacks)")
    sub = parser.add_subparsers(dest="command", required=True)
    for group in (run, bench, calib, cloud, batch, detect, track, record, repair):
        group.register(sub)
    return parser


def error_line(e: StereoDistanceError) -> str:
    """The one line an error gets; where the library names settings, the command line's options."""
    if isinstance(e, SyncError):
        return f"{e.reason}; {SYNC_ADVICE}"
    return str(e)


def _quiet_decoders(verbose: bool) -> None:
    """FFmpeg's own log lines would break the one-line error promise; -v keeps them."""
    if not verbose:
        os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")  # AV_LOG_QUIET; read when FFmpeg loads
        os.environ.setdefault("OPENCV_LOG_LEVEL", "ERROR")
        # the rerun SDK's own log lines (e.g. its file writer on a full disk) would too; the
        # error they lead to is reported once, by name
        os.environ.setdefault("RUST_LOG", "off")


def main(argv: list[str] | None = None) -> int:
    before_threads()
    parser = build_parser()
    args = parser.parse_args(argv)
    _quiet_decoders(args.verbose)
    logging.basicConfig(
        level=logging.INFO if args.verbose else logging.WARNING,
        format="stereo-distance: %(levelname)s: %(message)s",
    )
    try:
        code: int = args.func(args)
        return code
    except StereoDistanceError as e:
        if args.verbose:
            logging.exception("details")
        print(f"stereo-distance: error: {error_line(e)}", file=sys.stderr)
        return EXIT_ERROR
    except KeyboardInterrupt:
        print("stereo-distance: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
