"""Device URIs: how a device is named (``sim?script=palpate``, ``udp://127.0.0.1:9000``,
``serial:///dev/ttyACM0?baud=921600``, ``replay://run.tchi``), and the transport protocol.

`DeviceURI` is a parsed URI; `tchi_web.devices.registry` checks one against the schemes it
knows and opens its device. A `Transport` carries protocol v1.1's frames to one peer.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Protocol
from urllib.parse import urlparse

from tchi_web.core import TchiError
from tchi_web.devices.protocol import Frame, LinkStats

if TYPE_CHECKING:
    from tchi_web.devices.device import HapticDevice
    from tchi_web.haptics.scene import Scene

__all__ = ["DeviceError", "DeviceOpener", "DeviceURI", "Transport", "TransportClass"]


class DeviceError(TchiError):
    """A device URI or option that cannot be used, or a device that cannot be opened."""


@dataclass(frozen=True)
class DeviceURI:
    """A parsed device URI.

    Attributes:
        text: the URI as given.
        scheme: ``sim``, ``udp``, ``serial``, ``replay`` or a registered one.
        address: what follows ``scheme://`` up to the query ("" for ``sim``).
        options: the query's ``key=value`` pairs (the last value of a repeated key).
    """

    text: str
    scheme: str
    address: str
    options: dict[str, str] = field(default_factory=dict)

    def fail(self, problem: str) -> DeviceError:
        """A `DeviceError` naming this URI."""
        return DeviceError(f"device URI {self.text!r}: {problem}")

    def number(self, key: str, default: float, unit: str) -> float:
        """Option ``key`` as a number (``unit`` for the message), or ``default``."""
        try:
            return float(self.options.get(key, default))
        except ValueError:
            raise self.fail(f"{key} must be a number ({unit})") from None

    def whole(self, key: str, default: int) -> int:
        """Option ``key`` as a whole number, or ``default``."""
        try:
            return int(self.options.get(key, default))
        except ValueError:
            raise self.fail(f"{key} must be a whole number") from None

    def host_port(self) -> tuple[str, int]:
        """``HOST:PORT`` of the address (port 0 allowed, for listening on any free port)."""
        parsed = urlparse(f"//{self.address}")
        try:
            port = parsed.port
        except ValueError:
            port = None
        if not parsed.hostname or port is None:
            raise self.fail(f"{self.scheme} needs HOST:PORT, e.g. {self.scheme}://127.0.0.1:9000")
        return parsed.hostname, port


class Transport(Protocol):
    """Frames to and from one peer (protocol v1.1, see ``docs/protocol.md``).

    Attributes:
        name: the scheme.
        stats: the receiving end's counters.
        error: "" while the transport works; what failed once its I/O has failed for good
            (a serial port unplugged), which `LinkDevice` reports as a lost link.
    """

    name: str
    stats: LinkStats
    error: str

    def send(self, data: bytes) -> None:
        """Send one frame's bytes (never blocks; a full buffer drops it)."""
        ...

    def receive(self) -> list[Frame]:
        """Every intact frame that has arrived since the last call (never blocks)."""
        ...

    def close(self) -> None: ...


class TransportClass(Protocol):
    """What `register_transport` needs of a transport class."""

    def connect(self, uri: DeviceURI) -> Transport:
        """The host side: a transport to the device at ``uri``."""
        ...

    def listen(self, uri: DeviceURI) -> tuple[Transport, str]:
        """The device side (the emulator): a transport and the URI a host should use."""
        ...


DeviceOpener = Callable[["DeviceURI", "Scene", float], "HapticDevice"]
