"""``python -m recorder``: the continuous recorder's command line (:mod:`recorder.service`).

    python -m recorder --loop NAME [--runs DIR] [--rotate-mb N] [--rotate-s S]
        [--listen ENDPOINTS] [--connect ENDPOINTS] [--zmode peer|client]
    python -m recorder --site FILE [--group NAME | --loops A,B] [--runs DIR]
        [--rotate-mb N] [--rotate-s S] [zenoh options]

Exit codes: 0 stopped by SIGTERM/SIGINT (the files closed properly), 1 a runtime failure
(Zenoh refused, the disk failed), 2 unusable arguments.
"""
from __future__ import annotations

import sys

from runtime import session
from runtime.cli import (CliError, add_site_arguments, loop_name, Parser, positive,
                         run_main, site_loops, site_settings, Usage, stop_on_signals,
                         service_session)
from schemas import keys

from .service import CHANNEL, Recorder, say, run_recorders

PROG = "python -m recorder"


def build_parser() -> Parser:
    p = Parser(prog=PROG, description="Record everything published on one loop "
                "(ddc/<loop>/**) into rotated continuous MCAP files.")
    p.add_argument("--loop", type=loop_name,
                   help="loop name: 1-64 of A-Z a-z 0-9 _ - (required without --site)")
    p.add_argument("--runs", default="runs", metavar="DIR",
                   help="runs directory; files go to DIR/<loop>/continuous (default runs)")
    p.add_argument("--rotate-mb", type=positive, default=64.0, metavar="N",
                   help="rotate when a file reaches N MB, 10^6 bytes (default 64)")
    p.add_argument("--rotate-s", type=positive, default=3600.0, metavar="S",
                   help="rotate a file open S wall s (default 3600)")
    session.add_arguments(p, role="connect")
    add_site_arguments(p)
    return p


def _error(text: str) -> None:
    print(f"{PROG}: error: {text}", file=sys.stderr)


def _loops(args) -> tuple[list[str], object]:
    """The loop names to record and the Zenoh settings (Usage if unusable)."""
    site = None
    if args.site:
        # The runs directory and rotation are the recorder's own, not per loop.
        site, loops = site_loops(args, "recorder", build_parser,
                                 allow=("runs", "rotate_mb", "rotate_s"))
        names = [ns.loop for _, ns in loops]
    elif not args.loop:
        raise Usage("--loop is required (or --site FILE)")
    else:
        names = [args.loop]
    try:
        return names, site_settings(args, site) if site else session.settings_from_args(args)
    except ValueError as e:
        raise Usage(str(e)) from None


def _open_files(recs: list[Recorder]) -> bool:
    """Open each recorder's first file; on a disk error close those opened, say so and
    return False."""
    opened = []
    for rec in recs:
        try:
            rec.open()
        except OSError as e:
            _error(f"cannot write in {rec.dir}: {e.strerror}")
            for r in opened:
                r.close()
            return False
        opened.append(rec)
    return True


def _record(zs, recs, args, zsettings, stop, pairs, tokens) -> int:
    """Subscribe each loop, declare its liveliness and record until ``stop``."""
    import zenoh
    try:
        for rec in recs:
            sub = zs.declare_subscriber(keys.loop_all(rec.loop),
                                        zenoh.handlers.FifoChannel(CHANNEL))
            pairs.append((rec, sub))
            # The token after the subscriber: alive means recording.
            tokens.append(zs.liveliness().declare_token(keys.alive(rec.loop, "recorder")))
            say(f"loop {rec.loop} -> {rec.dir} (rotate at {args.rotate_mb:g} MB or "
                 f"{args.rotate_s:g} s); opened {rec.log.path}")
        say(f"{len(recs)} loop(s), zenoh {zsettings.mode} connect {zsettings.connect}")
        run_recorders(pairs, stop)
    except OSError as e:
        _error(f"writing: {e.strerror or e}")
        return 1
    return 0


def _close(recs, pairs, tokens, code: int) -> int:
    """Undeclare, drain what arrived before the stop and close every file, each loop on
    its own: one loop's failure must not leave the others' files without their summary
    and footer."""
    session.undeclare(*tokens)
    subs = dict(pairs)
    for rec in recs:
        try:
            sub = subs.get(rec)
            if sub is not None:
                if code == 0:
                    rec.drain(sub, CHANNEL)
                sub.undeclare()
        except Exception as e:
            _error(f"loop {rec.loop}: draining: {e}")
            code = 1
        try:
            closed = rec.close()
            say(f"{rec.loop}: stopped: {rec.summary()}; closed {closed}")
        except OSError as e:
            _error(f"loop {rec.loop}: closing: {e.strerror or e}")
            code = 1
    return code


def run(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    names, zsettings = _loops(args)
    # Handlers first: a SIGTERM during start-up still ends cleanly.
    stop = stop_on_signals()
    recs = [Recorder(n, args.runs, args.rotate_mb * 1e6, args.rotate_s) for n in names]
    if not _open_files(recs):
        return 1
    try:
        zs = service_session(zsettings)
    except CliError:
        for rec in recs:
            rec.close()
        raise
    pairs, tokens = [], []
    code = 1
    try:
        code = _record(zs, recs, args, zsettings, stop, pairs, tokens)
    finally:
        code = _close(recs, pairs, tokens, code)
        zs.close()
    return code


def main(argv: list[str] | None = None) -> int:
    return run_main(PROG, run, argv)


if __name__ == "__main__":
    sys.exit(main())
