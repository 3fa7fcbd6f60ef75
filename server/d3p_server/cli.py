"""``d3p-server``: gRPC, HTTP (and optionally the openpi websocket) over one engine.

    d3p-server                                   # the bundled policies on :50051 (gRPC) and :8000 (HTTP)
    d3p-server --policy lift=checkpoints/lift-bc --policy square=checkpoints/square-bc --max-batch-size 32
    d3p-server --engine inprocess                # one robot at the edge: the engine on a thread here

By default the transports run in this process (the frontend, which never imports torch) and the
engine (scheduler, networks, torch) in a process of its own, talking over a Unix socket pair;
``--engine inprocess`` runs the engine on a thread of this process instead, and ``--frontends N``
runs N frontend processes over one engine process (``supervisor``).

Start-up loads every checkpoint, warms the networks up, then reports ready (gRPC health SERVING,
HTTP /readyz 200). SIGTERM (or SIGINT), to this process or to its whole process group: readiness
turns false, new requests get UNAVAILABLE / 503, in-flight requests finish (up to
``--drain-timeout-s``), then the process exits 0. If the engine dies, in-flight requests fail with
UNAVAILABLE at once, readiness turns false and the server exits with status 1 (a supervisor
restarts it; a half-alive server is never left running).
"""

from __future__ import annotations

import argparse
import logging
import sys

from pydantic import ValidationError

from .launch import drain_on_signals, run, start_server
from .settings import ServerSettings, describe_validation_error


def parse_args(argv: list[str] | None = None) -> ServerSettings:
    defaults = ServerSettings()
    p = argparse.ArgumentParser(prog="d3p-server", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument(
        "--policy",
        dest="policies",
        action="append",
        help=f"NAME=CHECKPOINT_DIR, repeatable (env D3P_POLICIES, comma-separated; default {defaults.policies})",
    )
    for name, f in ServerSettings.model_fields.items():
        if name == "policies":
            continue
        flag = "--" + name.replace("_", "-")
        text = f"{f.description} (env D3P_{name.upper()}, default {getattr(defaults, name)!r})"
        p.add_argument(flag, dest=name, default=None, help=text)
    args = p.parse_args(argv)
    overrides = {k: v for k, v in vars(args).items() if v is not None}
    return ServerSettings(**overrides)  # flags over D3P_* environment variables over defaults


async def serve(settings: ServerSettings) -> int:
    server = await start_server(settings)
    drain_on_signals(server)
    print(f"d3p-server ready: grpc :{server.grpc_port}  http :{server.http_port}  engine pid {server.engine.pid}", flush=True)
    await server.wait_stopped()
    return server.exit_code


def main(argv: list[str] | None = None) -> int:
    """Serve until SIGTERM. A configuration problem is one line on stderr and exit status 2."""
    try:
        settings = parse_args(argv)  # checkpoints and the device are the engine's to check
    except ValidationError as e:
        print(f"d3p-server: {describe_validation_error(e)}", file=sys.stderr)
        return 2
    except ValueError as e:
        print(f"d3p-server: {e}", file=sys.stderr)
        return 2
    logging.basicConfig(level=settings.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        if settings.frontends > 1:
            from .supervisor import supervise

            return supervise(settings)
        return run(serve(settings))
    except (ValueError, OSError) as e:
        print(f"d3p-server: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
