"""Byte transports for protocol v1.1: UDP datagrams and serial lines (a USB port or a pty).

Each is a class with ``connect`` (the host's side, for `tchi_web.devices.link.LinkDevice`) and
``listen`` (the device's side, for `tchi_web.devices.emulator.DeviceEmulator`), registered for
its URI scheme by `tchi_web.devices.registry`. A new transport is one such class (see the
README's "Adding a transport").
"""

from __future__ import annotations

import contextlib
import os
import socket
import tty
from typing import Any

from tchi_web.devices.protocol import Frame, FrameError, LinkStats, StreamDecoder, decode
from tchi_web.devices.uri import DeviceURI

__all__ = [
    "SERIAL_BAUD",
    "SerialTransport",
    "UdpTransport",
    "check_serial",
    "check_udp",
    "open_pty",
]

SERIAL_BAUD = 921600
"""Default serial line rate, baud: a 40-byte frame each way every 1 ms needs about 800 kbaud."""


def check_udp(uri: DeviceURI) -> None:
    """A ``udp`` URI needs HOST:PORT."""
    uri.host_port()


class UdpTransport:
    """One frame per datagram to a fixed peer (host side) or to whoever spoke last (device).

    A port-unreachable answer (the peer not listening) is skipped; any other receive error
    (the socket closed under it, say) ends the transport: `error` says what failed and
    `LinkDevice` reports the link lost, instead of retrying forever."""

    name = "udp"

    def __init__(self, sock: socket.socket, peer: tuple[str, int] | None = None):
        self.sock = sock
        self.sock.setblocking(False)
        self.peer = peer
        self.stats = LinkStats()
        self.error = ""

    @classmethod
    def connect(cls, uri: DeviceURI) -> UdpTransport:
        host, port = uri.host_port()
        try:
            peer = (socket.gethostbyname(host), port)
        except OSError as exc:
            raise uri.fail(f"cannot resolve {host} ({exc})") from None
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.bind(("127.0.0.1" if peer[0].startswith("127.") else "0.0.0.0", 0))
        return cls(sock, peer)

    @classmethod
    def listen(cls, uri: DeviceURI) -> tuple[UdpTransport, str]:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.bind(uri.host_port())
        except OSError as exc:
            sock.close()
            raise uri.fail(f"cannot listen ({exc})") from None
        host, port = sock.getsockname()
        return cls(sock), f"udp://{host}:{port}"

    def send(self, data: bytes) -> None:
        if self.peer is None:
            return
        with contextlib.suppress(OSError):  # peer gone or buffer full: the watchdog handles it
            self.sock.sendto(data, self.peer)

    def receive(self) -> list[Frame]:
        frames = []
        while True:
            try:
                data, sender = self.sock.recvfrom(2048)
            except (BlockingIOError, InterruptedError):
                break
            except ConnectionRefusedError:  # ICMP port unreachable from a dead peer: one each
                continue
            except OSError as exc:  # a socket that cannot receive again: the link ends
                self.error = f"receiving failed ({exc.strerror or exc})"
                break
            try:
                frames.append(decode(data))
            except FrameError:
                self.stats.corrupt += 1
                continue
            if self.peer is None or sender != self.peer:
                self.peer = sender  # the device answers whoever commands it
        return frames

    def close(self) -> None:
        self.sock.close()


def check_serial(uri: DeviceURI) -> None:
    """A ``serial`` URI's baud option is a whole number."""
    uri.whole("baud", SERIAL_BAUD)


class SerialTransport:
    """Frames on a byte stream: a USB serial port (pyserial) or a pseudo-terminal fd.

    A full output buffer drops the frame (the watchdog covers it); any other I/O error ends the
    transport: `error` says what failed and `LinkDevice` reports the link lost.
    """

    name = "serial"

    def __init__(self, *, port: Any = None, fd: int | None = None):
        self.port, self.fd = port, fd
        self.decoder = StreamDecoder()
        self.stats = LinkStats()
        self.error = ""

    @classmethod
    def connect(cls, uri: DeviceURI) -> SerialTransport:
        import serial  # pyserial, only needed for serial devices

        try:
            port = serial.Serial(
                uri.address, uri.whole("baud", SERIAL_BAUD), timeout=0, write_timeout=0
            )
        except (serial.SerialException, OSError) as exc:
            raise uri.fail(f"cannot open {uri.address} ({exc})") from None
        return cls(port=port)

    @classmethod
    def listen(cls, uri: DeviceURI) -> tuple[SerialTransport, str]:
        if uri.address != "pty":
            raise uri.fail("the emulator listens on serial://pty (a pseudo-terminal) only")
        master, path = open_pty()
        return cls(fd=master), f"serial://{path}"

    def _failed(self, exc: OSError) -> None:
        if not self.error:
            self.error = f"serial I/O failed ({exc})"

    def send(self, data: bytes) -> None:
        if self.error:
            return
        if self.port is not None:
            import serial

            try:
                self.port.write(data)
            except serial.SerialTimeoutException:  # a full output buffer: drop this frame
                pass
            except (serial.SerialException, OSError) as exc:
                self._failed(exc)
            return
        try:
            os.write(self.fd, data)  # type: ignore[arg-type]
        except BlockingIOError:  # a full pty buffer: drop this frame
            pass
        except OSError as exc:
            self._failed(exc)

    def receive(self) -> list[Frame]:
        if self.error:
            return []
        try:
            if self.port is not None:
                data = self.port.read(self.port.in_waiting or 1)
            else:
                data = os.read(self.fd, 65536)  # type: ignore[arg-type]
        except (BlockingIOError, InterruptedError):
            data = b""
        except OSError as exc:  # pyserial's SerialException is an OSError too
            self._failed(exc)
            data = b""
        frames = self.decoder.feed(data) if data else []
        self.stats.corrupt = self.decoder.corrupt
        return frames

    def close(self) -> None:
        if self.port is not None:
            self.port.close()
        elif self.fd is not None:
            os.close(self.fd)


def open_pty() -> tuple[int, str]:
    """A raw pseudo-terminal pair: (master fd, slave path) for a serial emulator."""
    master, slave = os.openpty()
    tty.setraw(slave)
    tty.setraw(master)
    os.set_blocking(master, False)
    path = os.ttyname(slave)
    return master, path
