"""Who is on a router under a prefix: the launcher's look before it starts anything on ``--connect``.

    python -m orchestration.probe --connect tcp/HOST:7447 --prefix rt [--zenoh-config FILE]

Opens a client session (for ``--open-timeout`` seconds at most), asks for the liveliness
tokens under ``{prefix}/alive/**`` and prints them as JSON (``{"tokens": ["rt/alive/robot/0",
...]}``), exit code 0. A session that cannot be opened (nothing answers as a Zenoh router there)
is one line on stderr, exit code 1; options Zenoh refuses, exit code 2.

It is a process of its own because the launcher never opens a session before it has started
its nodes (a process that forks after zenoh's threads exist is not safe: DESIGN.md).
"""

from __future__ import annotations

import argparse
import json
import sys

from common.transport.cli import OneLineParser, add_zenoh_args, zenoh_options

#: seconds the probe waits for the tokens once its session is open
QUERY_TIMEOUT = 1.0


def tokens(opts) -> list[str]:
    """The liveliness tokens under ``{opts.prefix}/alive/**`` on the router ``opts`` reaches."""
    from common.transport.zenoh_transport import open_session  # zenoh only once we run

    session = open_session(opts)
    try:
        found = []
        for reply in session.liveliness().get(f"{opts.prefix}/alive/**", timeout=QUERY_TIMEOUT):
            if reply.ok is not None:
                found.append(str(reply.ok.key_expr))
        return sorted(found)
    finally:
        session.close()


def main(argv: list[str] | None = None) -> int:
    p = OneLineParser(prog="python -m orchestration.probe", description=__doc__,
                      formatter_class=argparse.RawDescriptionHelpFormatter)
    add_zenoh_args(p)
    args = p.parse_args(argv)
    try:
        found = tokens(zenoh_options(args))
    except ValueError as exc:
        print(f"probe: bad configuration: {exc}", file=sys.stderr)
        return 2
    except ConnectionError as exc:
        print(" ".join(str(exc).split()), file=sys.stderr)
        return 1
    print(json.dumps({"tokens": found}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
