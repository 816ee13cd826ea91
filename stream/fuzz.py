"""Hostile input for the daemon, reproducible from a seed: what the suite's
bounded fuzz test and ``tools/fuzz_daemon.py`` send.

``zmq_messages`` yields encoded wire messages (bytes): garbage, truncated
msgpack, wrong types, deeply nested and huge values, hostile skeletons,
extreme times and sequence numbers, and foreign ``end`` / ``frame`` /
``hello`` messages aimed at a victim stream id. ``osc_packets`` and
``vmc_packets`` yield UDP datagrams for the OSC and VMC inputs.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import msgpack
import numpy as np

from . import codec
from . import protocol as P

HOSTILE_TIMES = (1.7e18, 2.0**64 - 1, 1e30, 1e300, -1e300, 1e6, -1.0, 0.0, 5e-324)
HOSTILE_INTS = (0, -1, 2**63 - 1, -(2**63), 2**64 - 1, 1 << 40)


def _nested(depth: int) -> Any:
    v: Any = 0
    for _ in range(depth):
        v = [v]
    return v


def _pack(obj: Any) -> bytes:
    try:
        return msgpack.packb(obj, use_bin_type=True, default=codec._default)  # noqa: SLF001 - the codec's numpy hook
    except (ValueError, TypeError, OverflowError):  # too deep or not packable: send garbage instead
        return b"\xc1"


def _random_value(rng: np.random.Generator) -> Any:
    k = int(rng.integers(12))
    return [
        None,
        True,
        int(rng.choice(HOSTILE_INTS)),
        float(rng.choice(HOSTILE_TIMES)),
        float("nan"),
        "x" * int(rng.integers(0, 5000)),
        b"\x00" * int(rng.integers(0, 100)),
        [],
        {},
        _nested(int(rng.integers(1, 500))),
        {"a": [1, 2, {"b": None}]},
        list(rng.normal(size=int(rng.integers(0, 40)))),
    ][k]


def zmq_messages(rng: np.random.Generator, n: int, hello: dict, frame: dict, victim: str) -> Iterator[bytes]:
    """``n`` hostile encoded messages. ``hello`` / ``frame``: a legitimate
    hello and frame (dicts) to mutate; ``victim``: a stream id to attack."""
    # an attacker does not know the victim's session token (stream.ownership)
    hello = {k: v for k, v in hello.items() if k != "session"}
    frame = {k: v for k, v in frame.items() if k != "session"}
    fields = (
        "v",
        "type",
        "stream",
        "seq",
        "t",
        "channels",
        "root_pos",
        "rotations",
        "positions",
        "skeleton",
        "session",
    )
    for i in range(n):
        kind = int(rng.integers(10))
        sid = victim if rng.random() < 0.3 else f"fz{int(rng.integers(0, 1 << 30))}"
        if kind == 0:  # raw garbage, truncated msgpack
            good = _pack(frame)
            yield bytes(rng.integers(0, 256, size=int(rng.integers(0, 200)), dtype=np.uint8)) if rng.random() < 0.5 \
                else good[: int(rng.integers(0, len(good)))]  # fmt: skip
        elif kind == 1:  # a field replaced by a hostile value
            m = dict(rng.choice([hello, frame]))
            m[fields[int(rng.integers(len(fields)))]] = _random_value(rng)
            yield _pack(m)
        elif kind == 2:  # foreign messages aimed at the victim
            k = int(rng.integers(4))
            if k == 0:
                yield _pack(P.end_message(victim))
            elif k == 1:
                yield _pack(
                    {
                        **frame,
                        "stream": victim,
                        "seq": int(rng.choice(HOSTILE_INTS)),
                        "t": float(rng.choice(HOSTILE_TIMES)),
                    }
                )
            elif k == 2:
                yield _pack({**hello, "stream": victim, "length_unit_m": float(rng.uniform(0.001, 10))})
            else:
                yield _pack({**frame, "stream": victim, "session": "guessed"})
        elif kind == 3:  # hostile skeletons
            sk = dict(hello["skeleton"])
            j = len(sk["names"])
            k = int(rng.integers(5))
            if k == 0:
                sk["parents"] = [int(p) for p in rng.integers(-3, j + 3, size=j)]
            elif k == 1:
                sk["names"] = [f"j{x}" for x in range(int(rng.integers(1000, 3000)))]
            elif k == 2:
                sk["offsets"] = np.asarray(rng.choice([1e300, -1e300, 0.0]) * np.ones((j, 3)))
            elif k == 3:
                sk["channels"] = [["Qrotation"]] * j
            else:
                sk["names"] = ["same"] * j
            yield _pack({**hello, "stream": sid, "skeleton": sk})
        elif kind == 4:  # extreme times and values in a frame of a stream that may be open
            m = {**frame, "stream": sid, "seq": int(rng.choice(HOSTILE_INTS)), "t": float(rng.choice(HOSTILE_TIMES))}
            if rng.random() < 0.5:
                m["root_pos"] = np.asarray(rng.choice([1e300, 1e200, -1e30, 1e5]) * np.ones(3))
            yield _pack(m)
        elif kind == 5:  # hello + frames of fresh streams never ended (open-stream pressure)
            yield _pack({**hello, "stream": sid})
        elif kind == 6:  # deep nesting in the envelope
            yield _pack({"v": _nested(int(rng.integers(10, 1000))), "type": "frame", "stream": sid})
        elif kind == 7:  # huge strings
            yield _pack(
                {"v": 1, "type": "x" * int(rng.integers(1000, 200_000)), "stream": "y" * int(rng.integers(1, 200_000))}
            )
        elif kind == 8:  # a wrong-shaped pose
            m = {**frame, "stream": sid, "seq": i, "t": float(i)}
            m["rotations"] = np.asarray(rng.normal(size=int(rng.integers(0, 200))))
            yield _pack(m)
        else:  # a random map
            yield _pack({str(_random_value(rng))[:50]: _random_value(rng) for _ in range(int(rng.integers(0, 6)))})


def _osc(address: str, args: list) -> bytes:
    from pythonosc.osc_message_builder import OscMessageBuilder

    b = OscMessageBuilder(address=address)
    for a in args:
        b.add_arg(a)
    return b.build().dgram


def _osc_arg(rng: np.random.Generator) -> Any:
    k = int(rng.integers(6))
    return [
        float(rng.choice([1e30, -1e30, 0.5, float("inf"), float("nan")])),
        int(rng.integers(-(2**31), 2**31 - 1)),
        "s" * int(rng.integers(0, 300)),
        b"\x00\x01" * int(rng.integers(0, 50)),
        True,
        float(rng.normal()),
    ][k]


def osc_packets(rng: np.random.Generator, n: int) -> Iterator[bytes]:
    """``n`` hostile datagrams for the ``--osc-in`` port."""
    addresses = ("/torquematch/hello", "/torquematch/frame", "/torquematch/frame_q", "/torquematch/end", "/other")
    for _ in range(n):
        if rng.random() < 0.2:
            yield bytes(rng.integers(0, 256, size=int(rng.integers(1, 300)), dtype=np.uint8))
            continue
        addr = addresses[int(rng.integers(len(addresses)))]
        args: list = [f"fz{int(rng.integers(0, 50))}"] + [_osc_arg(rng) for _ in range(int(rng.integers(0, 60)))]
        if addr == "/torquematch/hello" and rng.random() < 0.5:
            args = [args[0], _pack({"v": 1, "type": "hello", "stream": args[0], "skeleton": _random_value(rng)})]
        try:
            yield _osc(addr, args)
        except Exception:  # python-osc refuses some values: garbage then
            yield b"/x\x00\x00,\x00\x00\x00"


def vmc_packets(rng: np.random.Generator, n: int, bones: list[tuple[str, list[float]]]) -> Iterator[bytes]:
    """``n`` hostile VMC datagrams; ``bones``: (HumanBodyBones name, 7 floats
    px py pz qx qy qz qw) of a plausible pose to start from."""
    for _ in range(n):
        k = int(rng.integers(4))
        if k == 0:
            yield bytes(rng.integers(0, 256, size=int(rng.integers(1, 2000)), dtype=np.uint8))
            continue
        try:
            yield _vmc_bundle(rng, k, bones)
        except Exception:  # a value python-osc cannot pack (float32 overflow): garbage then
            yield b"#bundle\x00" + bytes(8)


def _vmc_bundle(rng: np.random.Generator, k: int, bones: list[tuple[str, list[float]]]) -> bytes:
    from pythonosc.osc_bundle_builder import IMMEDIATELY, OscBundleBuilder
    from pythonosc.osc_message_builder import OscMessageBuilder

    bb = OscBundleBuilder(IMMEDIATELY)
    for name, vals in bones:
        vals = list(vals)
        if rng.random() < 0.1:
            vals[int(rng.integers(7))] = float(rng.choice([1e30, -1e30, float("nan"), 1e5]))
        m = OscMessageBuilder(address="/VMC/Ext/Bone/Pos")
        for a in [name if rng.random() > 0.05 else "x" * 500, *vals]:
            m.add_arg(a)
        bb.add_content(m.build())
    t = OscMessageBuilder(address="/VMC/Ext/T")
    t.add_arg(float(rng.choice(HOSTILE_TIMES)) if k == 1 else float(rng.uniform(0, 100)))
    bb.add_content(t.build())
    return bb.build().dgram
