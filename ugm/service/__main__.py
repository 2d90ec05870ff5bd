"""``python -m ugm.service [--config FILE] [--host H] [--port P]``: the same server as ``ugm serve``.

Used by the tests and ``ugm bench service`` to start a real server process they can signal and kill.
"""

from __future__ import annotations

import argparse
import sys


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m ugm.service")
    ap.add_argument("--config", default=None, help="YAML config file")
    ap.add_argument("--host", default=None)
    ap.add_argument("--port", type=int, default=None)
    args = ap.parse_args(argv)
    from geometry import UgmError
    from ugm.config import load_config

    from .server import serve

    overrides = {k: v for k, v in (("host", args.host), ("port", args.port)) if v is not None}
    try:
        cfg = load_config(args.config, overrides={"service": overrides} if overrides else None)
        serve(cfg)
    except UgmError as e:
        print(f"error: {type(e).__name__}: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
