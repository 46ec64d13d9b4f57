"""Type stub of the compiled servo tick (``_servo.c``); see `tchi_web.devices.compiled`."""

from collections.abc import Sequence
from typing import Any

from tchi_web.core import Vec3

PYTHON: int
HELD: int
SAFE: int
ROW_SIZE: int

class Link:
    """The host side of protocol v1.1 on a UDP socket, compiled (see `LinkDevice.wire`)."""

    received: int
    lost: int
    duplicated: int
    reordered: int
    late: int
    corrupt: int
    jumped: int
    seq_out: int
    last_arrival: float
    error: str
    def __init__(
        self,
        fd: int,
        peer_host: str,
        peer_port: int,
        max_gap: int,
        late_after_us: int,
        info_size: int,
        directions_at: int,
        /,
    ) -> None: ...
    def receive(self) -> tuple[float, list[bytes]]: ...
    def sample(
        self,
    ) -> tuple[float, int, tuple[int, int, int], Vec3, int, int, int] | None: ...
    def send(self, type_: int, payload: bytes, /) -> None: ...
    def command(self, t1: float, t2: float, t3: float, /) -> None: ...

class Tick:
    """One device's servo tick, compiled (see `tchi_web.devices.compiled.CompiledTick`)."""

    def __init__(
        self,
        link: Link | None,
        row: Any,
        constants: tuple[float, ...],
        patterns: Sequence[tuple[int, ...]],
        objects: Sequence[tuple[Any, ...]],
        /,
    ) -> None: ...
    def run(self, t: float, /) -> int: ...
    def step(self, t: float, x: Vec3, /) -> int: ...
    def configure(self, *settings: Any) -> None: ...
    def set_regions(self, i: int, regions: Sequence[tuple[float, ...]], /) -> None: ...
    def get_state(self) -> tuple[Any, ...]: ...
    def set_state(self, state: tuple[Any, ...], /) -> None: ...

def crc32(data: bytes, /) -> int: ...
def clearances(
    bases: Sequence[Any], tips: Sequence[Vec3 | None], radius: float, /
) -> tuple[list[float], float, tuple[int, int, int, int]]: ...
