#!/usr/bin/env python3
"""Watch a DSCP run with the official Zenoh Python client (pip install eclipse-zenoh).

    python3 tools/watch.py [--connect tcp/127.0.0.1:7447] [--key 'dscp/paper/**'] [--count N]

Prints one line per message: the key and its JSON payload (schema version, run, sender, msg).
"""
import argparse
import json
import sys
import threading
import time

import zenoh


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--connect", default="tcp/127.0.0.1:7447")
    ap.add_argument("--key", default="dscp/paper/**")
    ap.add_argument("--count", type=int, default=0, help="stop after this many messages (0: never)")
    ap.add_argument("--timeout", type=float, default=600.0)
    a = ap.parse_args()
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([a.connect]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    done = threading.Event()
    seen = [0]

    def on_sample(sample):
        text = sample.payload.to_string()
        print(f"{sample.key_expr} {text}", flush=True)
        seen[0] += 1
        if a.count and seen[0] >= a.count:
            done.set()

    # The router may not be up yet: retry for a bounded time.
    deadline = time.monotonic() + 20.0
    while True:
        try:
            session = zenoh.open(conf)
            break
        except Exception as e:  # zenoh raises a ZError when it cannot connect
            if time.monotonic() > deadline:
                sys.exit(f"watch.py: cannot connect to {a.connect}: {e}")
            time.sleep(0.2)
    with session:
        session.declare_subscriber(a.key, on_sample)
        print(f"watch.py: subscribed to {a.key} via {a.connect}", file=sys.stderr, flush=True)
        if not done.wait(a.timeout):
            print("watch.py: timeout", file=sys.stderr)


if __name__ == "__main__":
    main()
