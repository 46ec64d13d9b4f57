"""Seeds and mutators shared by the fuzz tests (``tests/test_fuzz.py``) and ``bench/fuzz.py``.

Mutation starts from valid inputs, so most cases get past the first check and reach the
parsers' deeper branches: bytes flipped, inserted, deleted, repeated or cut; interesting values
spliced in; a scene's tree edited key by key and written back as TOML.
"""

from __future__ import annotations

import json
import math
import random
import tomllib

from conftest import ROOT

from tchi_web.devices.protocol import (
    Command,
    DeviceInfo,
    Fault,
    MessageType,
    Sample,
    Status,
    encode,
)

FRAME_SEEDS: list[bytes] = [
    encode(MessageType.SAMPLE, 7, 10**6, Sample((120, -45, 3), (0.22, 1.5, 2.0), 800,
                                                Status.ENABLED, Fault.NONE).pack()),
    encode(MessageType.COMMAND, 42, 2 * 10**6, Command((0.22, 1.5, 2.0)).pack()),
    encode(MessageType.COMMAND, 43, 2 * 10**6, Command((math.nan, 1.0, 1.0)).pack()),
    encode(MessageType.ENABLE, 1, 0),
    encode(MessageType.DISABLE, 2, 0),
    encode(MessageType.HEARTBEAT, 3, 0),
    encode(MessageType.DEVICE_INFO, 8, 0, DeviceInfo(
        home_lengths_m=(0.4, 0.6, 1.0), counts_per_turn=2000, gear_ratio=5.9,
        pulley_radius_m=0.01, t_min=0.22, t_max=16.6, firmware="seed").pack()),
    encode(99, 4, 0, b"\x01\x02"),
]  # fmt: skip
"""One valid frame of each message type, and two odd ones (a NaN command, an unknown type)."""

SCENE_SEEDS: list[str] = [
    p.read_text() for p in sorted((ROOT / "scenes").glob("*.toml")) if p.name != "back.toml"
]
"""The bundled scenes but the back (whose assets take half a second to load)."""

_INTERESTING = [b"\x00", b"\xff", b"\x7f", b"\x80", b"\x00\x00\x80\x7f", b"\x00\x00\xc0\x7f",
                b"TC", b"TC\x01", b"\xff\xff\xff\xff", b"\n", b"=", b"[", b"]", b'"']  # fmt: skip


def mutate(data: bytes, rng: random.Random) -> bytes:
    """``data`` with 1-8 random edits."""
    out = bytearray(data)
    for _ in range(rng.randint(1, 8)):
        op = rng.randrange(7)
        at = rng.randint(0, len(out))
        if op == 0 and out:
            i = rng.randrange(len(out))
            out[i] ^= 1 << rng.randrange(8)
        elif op == 1 and out:
            out[rng.randrange(len(out))] = rng.randrange(256)
        elif op == 2:
            out[at:at] = bytes(rng.randrange(256) for _ in range(rng.randint(1, 16)))
        elif op == 3 and out:
            del out[at : at + rng.randint(1, 16)]
        elif op == 4 and out:
            a = rng.randrange(len(out))
            out[at:at] = out[a : a + rng.randint(1, 32)]
        elif op == 5:
            del out[at:]
        else:
            out[at:at] = rng.choice(_INTERESTING)
    return bytes(out)


def _value(rng: random.Random, depth: int = 0):
    pick = rng.randrange(9 if depth < 2 else 6)
    return [
        lambda: rng.choice([0, 1, -1, 2**63 - 1, -(2**63)]),
        lambda: rng.choice([0.0, -0.0, 1e-300, 1e300, -1e300, math.nan, math.inf, -math.inf,
                            rng.uniform(-10, 10)]),
        lambda: rng.choice(["", "x", "plane", "corner", "mesh", "nearest", "T6", "../x.stl",
                            "\u00e9\u4e2d", "a" * 300]),
        lambda: rng.random() < 0.5,
        lambda: [rng.uniform(-2, 2) for _ in range(rng.randint(0, 5))],
        lambda: [rng.choice(["a", "b"]) for _ in range(rng.randint(0, 3))],
        lambda: {"k": _value(rng, depth + 1)},
        lambda: [{"type": rng.choice(["plane", "corner", "mesh", "?"]), "x": _value(rng, 2)}],
        lambda: [_value(rng, depth + 1), _value(rng, depth + 1)],
    ][pick]()  # fmt: skip


def scene_variant(text: str, rng: random.Random) -> dict:
    """A scene's tree with 1-4 random edits: a value replaced, a key removed, an unknown key
    added, at any depth."""
    tree = tomllib.loads(text)
    for _ in range(rng.randint(1, 4)):
        node = tree
        while True:
            keys = list(node)
            if not keys or rng.random() < 0.4:
                break
            key = rng.choice(keys)
            child = node[key]
            if isinstance(child, dict):
                node = child
            elif isinstance(child, list) and (tables := [c for c in child if isinstance(c, dict)]):
                node = rng.choice(tables)
            else:
                break
        keys = list(node)
        op = rng.randrange(3)
        if op == 0 and keys:
            node[rng.choice(keys)] = _value(rng)
        elif op == 1 and keys:
            del node[rng.choice(keys)]
        else:
            node[rng.choice(["extra", "lx", "t_max", "stiffness", "crease_angle_deg"])] = _value(
                rng
            )
    return tree


def _scalar(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return (
            "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf") if math.isinf(v) else repr(v)
        )
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(_scalar(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{json.dumps(k)} = {_scalar(x)}" for k, x in v.items()) + "}"
    raise TypeError(v)


def toml_text(tree: dict, prefix: str = "") -> str:
    """``tree`` written as TOML: scalars, then tables, then arrays of tables."""
    lines, tables = [], []
    for key, value in tree.items():
        name = f"{prefix}.{json.dumps(key)}" if prefix else json.dumps(key)
        if isinstance(value, dict):
            tables.append(f"\n[{name}]\n" + toml_text(value, name))
        elif isinstance(value, list) and value and all(isinstance(v, dict) for v in value):
            tables.extend(f"\n[[{name}]]\n" + toml_text(v, name) for v in value)
        else:
            lines.append(f"{json.dumps(key)} = {_scalar(value)}")
    return "\n".join(lines) + "".join(tables) + "\n"
