"""Drive a device with raw protocol frames and check, item by item, what docs/protocol.md requires
of it: samples, DEVICE_INFO, ENABLE, commands, clamping and SATURATED in float32, BAD_COMMAND,
the sequence window, DISABLE, the watchdog and garbage. Exit 0 when every item passes, 1 when
one fails.
"""

from __future__ import annotations

import argparse
import dataclasses
import json

from tchi_web.cli.common import (
    UsageError,
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--device", required=True, help="udp://HOST:PORT or serial://PATH")
    p.add_argument("--json", action="store_true", help="print one JSON object")


def run(args: argparse.Namespace) -> int:
    from tchi_web.devices.conformance import run_checks
    from tchi_web.devices.registry import DeviceError, connect_transport

    try:
        transport = connect_transport(args.device)
    except DeviceError as exc:
        raise UsageError(f"tchi-web conformance: --device: {exc}") from None
    try:
        results = run_checks(transport)
    finally:
        transport.close()
    failed = [r for r in results if not r.passed]
    if args.json:
        print(
            json.dumps(
                {
                    "device": args.device,
                    "passed": not failed,
                    "checks": [dataclasses.asdict(r) for r in results],
                }
            )
        )
    else:
        for r in results:
            print(f"{'PASS' if r.passed else 'FAIL'}  {r.name}: {r.detail}")
        print(
            f"{len(results) - len(failed)} of {len(results)} checks passed"
            + (f"; failed: {', '.join(r.name for r in failed)}" if failed else "")
        )
    return 1 if failed else 0
