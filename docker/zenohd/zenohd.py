"""A stand-in for ``zenohd`` (the eclipse/zenoh router image) where that image cannot be pulled.

Why: the compose routers run the official image; a machine that reaches PyPI but no container
registry (as the development machines here) still has to run the router profile for real.
This opens a Zenoh session in router mode with the eclipse-zenoh wheel, which routes like
zenohd, and takes the subset of zenohd's flags that docker/compose.yaml passes, so the
services run unchanged with ``CSP_ZENOH_IMAGE`` naming this image. SIGTERM closes it.
"""

from __future__ import annotations

import argparse
import json
import signal
import threading

import zenoh


def build_config(args: argparse.Namespace) -> zenoh.Config:
    """zenohd's precedence: the config file, then the command line's endpoints and flags."""
    cfg = zenoh.Config.from_file(args.config) if args.config else zenoh.Config()
    cfg.insert_json5("mode", json.dumps("router"))
    if args.listen:
        cfg.insert_json5("listen/endpoints", json.dumps(args.listen))
    if args.connect:
        cfg.insert_json5("connect/endpoints", json.dumps(args.connect))
    if args.no_multicast_scouting:
        cfg.insert_json5("scouting/multicast/enabled", "false")
    return cfg


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser("zenohd", description=__doc__.splitlines()[0])
    p.add_argument("-c", "--config", help="JSON5 configuration file")
    p.add_argument("-l", "--listen", action="append", default=[], help="endpoint to listen on")
    p.add_argument("-e", "--connect", action="append", default=[], help="endpoint to connect to")
    p.add_argument("--no-multicast-scouting", action="store_true")
    return p


def main() -> None:
    args = build_parser().parse_args()
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    with zenoh.open(build_config(args)) as session:
        print(f"zenohd stand-in {session.zid()} routing; connect {args.connect}", flush=True)
        stop.wait()


if __name__ == "__main__":
    main()
