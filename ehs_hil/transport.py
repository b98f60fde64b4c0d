"""Open a python-can bus the python-can way, with defaults that work on any machine.

    bus = open_bus()                                    # udp_multicast on loopback
    bus = open_bus("socketcan", "vcan0", can_filters=receive_filters(["DriveCommand"], codec))
    bus = open_bus("virtual", "test")                   # one process (tests)

Resolution, as python-can does it (`can.util.load_config`): the arguments first, then
`can.rc`, the `CAN_INTERFACE` / `CAN_CHANNEL` / `CAN_BITRATE` / `CAN_CONFIG` environment,
then the config files (`--bus-config FILE`, else python-can's `~/can.conf`,
`/etc/can.conf`, `~/.can`, `~/.canrc`). When none of them names an interface, the
default is python-can's `udp_multicast` on loopback (group DEFAULT_UDP_GROUP, port
DEFAULT_UDP_PORT).

Loopback: python-can's UdpMulticastBus joins its group on the interface of the default
route (INADDR_ANY). On a machine with only `lo` (a container, the UML guest of
tools/with-vcan0) that fails with "No such device", and where a LAN exists the frames
leave the host. `LoopbackUdpMulticastBus` is python-can's class with the socket bound to
`lo` instead (IP_MULTICAST_IF and the membership on 127.0.0.1 / the `lo` index, bound to
the group address, IP_MULTICAST_ALL off so two groups on one port never cross-talk). It
is used for `udp_multicast` unless `loopback=False` is given (argument or config key),
which gives python-can's class unchanged, e.g. for a multi-host bench over a LAN.

On SocketCAN the `can_filters` are installed in the kernel (CAN_RAW_FILTER); other
interfaces filter in python-can's `recv`.
"""

from __future__ import annotations

import argparse
import configparser
import errno
import inspect
import logging
import os
import select
import socket
import struct
from pathlib import Path
from typing import Any, Iterable

import can
from can.interfaces.udp_multicast.bus import GeneralPurposeUdpMulticastBus, UdpMulticastBus
from can.interfaces.udp_multicast.utils import is_msgpack_installed

__all__ = [
    "DEFAULT_INTERFACE",
    "DEFAULT_UDP_GROUP",
    "DEFAULT_UDP_PORT",
    "TransportError",
    "id_filters",
    "LoopbackUdpMulticastBus",
    "resolve_bus_config",
    "open_bus",
    "receive_filters",
    "recv_pending",
    "add_bus_arguments",
    "bus_kwargs_from_args",
    "describe_bus",
    "log_channel",
]

log = logging.getLogger(__name__)

DEFAULT_INTERFACE = "udp_multicast"
# Our own group, administratively scoped ("local scope", 239.255/16) and distinct from
# python-can's default group (239.74.163.2), so ehs-hil never joins another program's bus.
DEFAULT_UDP_GROUP = "239.255.74.72"
# python-can's own default port (43113 in python-can 4.x), read from the installed
# package: `python -m can.logger -i udp_multicast -c GROUP` and `can.player`, `can.viewer`
# then meet an ehs-hil bus with no extra arguments (docs/logs.md, "python-can's tools").
# Our sockets bind to their group and switch IP_MULTICAST_ALL off, so a python-can
# program on another group of this port never reaches us; a python-can socket (bound to
# the port on every address, IP_MULTICAST_ALL on) does see our frames, as a bus monitor
# should. The port is always printed with the bus (`describe_bus`).
DEFAULT_UDP_PORT = int(inspect.signature(UdpMulticastBus.__init__).parameters["port"].default)

_IP_MULTICAST_ALL = getattr(socket, "IP_MULTICAST_ALL", 49)  # Linux
_IPV6_MULTICAST_ALL = 29  # Linux
_NEEDS_CHANNEL = frozenset({"socketcan", "socketcand", "slcan", "serial", "seeedstudio", "robotell"})


class TransportError(Exception):
    """The bus cannot be opened: one line naming the interface and what to do."""


class _LoopbackMulticast(GeneralPurposeUdpMulticastBus):
    """python-can's multicast socket handler, on the loopback interface only."""

    def _create_socket(self, address_family: socket.AddressFamily) -> socket.socket:
        sock = socket.socket(address_family, socket.SOCK_DGRAM)
        try:
            hops = struct.pack("@I", self.hop_limit)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            if hasattr(socket, "SO_REUSEPORT"):
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
            try:
                sock.setsockopt(socket.SOL_SOCKET, 35, 1)  # SO_TIMESTAMPNS, as python-can
                self.timestamp_nanosecond = True
            except OSError:
                self.timestamp_nanosecond = False
            group = socket.inet_pton(address_family, self.group)
            if address_family == socket.AF_INET:
                lo = socket.inet_aton("127.0.0.1")
                sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, hops)
                sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, lo)
                sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
                try:
                    sock.setsockopt(socket.IPPROTO_IP, _IP_MULTICAST_ALL, 0)
                except OSError:  # not Linux: binding to the group below still filters
                    pass
                sock.bind((self.group, self.port))
                sock.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, group + lo)
            else:
                index = socket.if_nametoindex("lo")
                sock.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_MULTICAST_HOPS, hops)
                sock.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_MULTICAST_IF, index)
                sock.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_MULTICAST_LOOP, 1)
                try:
                    sock.setsockopt(socket.IPPROTO_IPV6, _IPV6_MULTICAST_ALL, 0)
                except OSError:
                    pass
                sock.bind(("::", self.port))
                sock.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_JOIN_GROUP, group + struct.pack("@I", index))
            return sock
        except OSError as exc:
            sock.close()
            raise can.CanInitializationError(f"cannot join multicast group {self.group} on loopback: {exc}") from exc


class LoopbackUdpMulticastBus(UdpMulticastBus):
    """python-can's `udp_multicast` bus with its socket on `lo` (module docstring).

    Like python-can's, a sender also receives its own frames (multicast loop), which the
    receive filters drop.
    """

    def __init__(
        self,
        channel: str = DEFAULT_UDP_GROUP,
        port: int = DEFAULT_UDP_PORT,
        hop_limit: int = 1,
        receive_own_messages: bool = False,
        fd: bool = True,
        **kwargs: Any,
    ) -> None:
        is_msgpack_installed()
        if receive_own_messages:
            raise can.CanInterfaceNotImplementedError("receiving own messages is not yet implemented")
        kwargs.pop("loopback", None)
        kwargs.pop("bitrate", None)  # no bit rate on UDP
        can.BusABC.__init__(self, channel, **kwargs)
        self._multicast = _LoopbackMulticast(channel, int(port), int(hop_limit))
        self._can_protocol = can.CanProtocol.CAN_FD if fd else can.CanProtocol.CAN_20
        self.channel_info = f"udp_multicast {channel}:{port} (loopback)"


def _is_true(value: Any) -> bool:
    if isinstance(value, str):
        return value.strip().lower() not in ("0", "false", "no", "off", "")
    return bool(value)


def _configured_interface(config_file: str | None, context: str | None) -> str | None:
    """The interface named by python-can's config sources (env, rc, files), if any."""
    sources = [can.rc, can.util.load_environment_config(context), can.util.load_environment_config()]
    sources += [can.util.load_file_config(config_file, context or "default"), can.util.load_file_config(config_file)]
    for cfg in sources:
        value = cfg.get("interface") or cfg.get("bustype")
        if value:
            return str(value)
    return None


def resolve_bus_config(
    interface: str | None = None,
    channel: Any = None,
    bitrate: int | None = None,
    config_file: str | os.PathLike | None = None,
    fd: bool = False,
    context: str | None = None,
    **kwargs: Any,
) -> dict[str, Any]:
    """The full bus configuration (python-can's resolution plus our default); no I/O
    besides reading the config files. Raises TransportError."""
    if config_file is not None:
        config_file = str(config_file)
        if not Path(config_file).is_file():
            raise TransportError(f"bus config file not found: {config_file}")
    given: dict[str, Any] = {k: v for k, v in kwargs.items() if v is not None}
    if interface is not None:
        given["interface"] = interface
    if channel is not None:
        given["channel"] = channel
    if bitrate is not None:
        given["bitrate"] = int(bitrate)
    if fd:
        given["fd"] = True
    defaulted = False
    try:
        configured = _configured_interface(config_file, context) if "interface" not in given else None
    except configparser.Error as exc:  # e.g. MissingSectionHeaderError: not an INI file
        where = config_file or "python-can's config file (~/can.conf, /etc/can.conf, ~/.canrc)"
        first = str(exc).splitlines()[0].rstrip(".") if str(exc) else type(exc).__name__
        raise TransportError(f"bad bus config file {where}: {first} (python-can reads an INI file with a "
                             f"[default] section: interface=, channel=, ...)") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise TransportError(f"cannot read bus config file {config_file}: {exc}") from None
    if "interface" not in given and configured is None:
        given["interface"] = DEFAULT_INTERFACE
        defaulted = True
    name = given.get("interface")
    if name is not None and name not in can.VALID_INTERFACES:
        raise TransportError(
            f"unknown CAN interface {name!r}: use one of python-can's interfaces "
            f"({', '.join(sorted(can.VALID_INTERFACES))})")
    try:
        config = dict(can.util.load_config(path=config_file, config=given, context=context))
    except (can.CanInterfaceNotImplementedError, NotImplementedError) as exc:
        raise TransportError(f"unknown CAN interface: {exc}") from None
    except (ValueError, TypeError) as exc:
        raise TransportError(f"bad bus configuration: {exc}") from None
    except configparser.Error as exc:
        raise TransportError(f"bad bus config file {config_file}: {str(exc).splitlines()[0]}") from None
    name = config["interface"]
    if name == "udp_multicast":
        if config.get("channel") is None:
            config["channel"] = DEFAULT_UDP_GROUP
            config.setdefault("port", DEFAULT_UDP_PORT)
        elif defaulted and not _is_multicast(config["channel"]):
            raise TransportError(
                f"channel {config['channel']!r} is given without an interface, and it is no "
                f"multicast group for the default udp_multicast: add -i INTERFACE (e.g. -i socketcan)")
        config["loopback"] = _is_true(config.get("loopback", True))
    elif name in _NEEDS_CHANNEL and not config.get("channel"):
        raise TransportError(f"interface {name!r} needs a channel: add -c CHANNEL (e.g. -c vcan0) or CAN_CHANNEL")
    return config


def _is_multicast(channel: Any) -> bool:
    try:
        infos = socket.getaddrinfo(str(channel), None, type=socket.SOCK_DGRAM)
    except (OSError, UnicodeError):
        return False
    for family, *_rest, address in infos:
        packed = socket.inet_pton(family, address[0])
        if (family == socket.AF_INET and 224 <= packed[0] <= 239) or (family == socket.AF_INET6 and packed[0] == 0xFF):
            return True
    return False


def log_channel(bus_kwargs: dict[str, Any]) -> str | None:
    """The channel as a CAN log names it (candump's device field, one token, at most 21
    characters for can-utils): python-can's channel of the resolved configuration, e.g.
    `vcan0`, or the multicast group `239.255.74.72` for udp_multicast (the interface and
    the port are in the log's sidecar, `bus`). None when it cannot be resolved."""
    try:
        channel = resolve_bus_config(**bus_kwargs).get("channel")
    except TransportError:
        return None
    if channel is None:
        return None
    text = "".join(str(channel).split())
    return text or None


def describe_bus(config_or_bus: dict[str, Any] | can.BusABC) -> str:
    """One line: interface and channel (and group:port for udp_multicast)."""
    if isinstance(config_or_bus, can.BusABC):
        info = getattr(config_or_bus, "channel_info", "")
        return str(info)
    config = config_or_bus
    name = config.get("interface")
    if name == "udp_multicast":
        where = f"{config.get('channel')}:{config.get('port', DEFAULT_UDP_PORT)}"
        return f"udp_multicast {where}" + (" (loopback)" if config.get("loopback") else "")
    text = f"{name} {config.get('channel')}"
    if config.get("bitrate"):
        text += f" at {int(config['bitrate'])} bit/s"
    return text


def open_bus(
    interface: str | None = None,
    channel: Any = None,
    bitrate: int | None = None,
    config_file: str | os.PathLike | None = None,
    can_filters: list[dict] | None = None,
    fd: bool = False,
    **kwargs: Any,
) -> can.BusABC:
    """Open a bus (module docstring). Raises TransportError with a one-line reason."""
    config = resolve_bus_config(interface, channel, bitrate, config_file, fd, **kwargs)
    name = config.pop("interface")
    description = describe_bus({"interface": name, **config})
    if can_filters is not None:
        config["can_filters"] = can_filters
    try:
        if name == "udp_multicast" and config.pop("loopback", True):
            bus = LoopbackUdpMulticastBus(**config)
        else:
            config.pop("loopback", None)
            bus = can.Bus(interface=name, ignore_config=True, **config)
    except can.CanInterfaceNotImplementedError as exc:
        raise TransportError(
            f"CAN interface {name!r} is not available here ({exc}): install its driver or Python "
            f"package (python-can docs, 'Hardware Interfaces') or choose another with -i") from None
    except TypeError as exc:  # a backend whose __init__ requires arguments we lack
        if config.get("channel") is None:
            raise TransportError(f"interface {name!r} needs a channel: add -c CHANNEL or CAN_CHANNEL") from None
        raise TransportError(f"cannot open {name} channel {config.get('channel')!r}: {exc}") from None
    except (can.CanError, OSError, ValueError, ImportError) as exc:
        raise TransportError(_open_error(name, config.get("channel"), exc)) from None
    if not getattr(bus, "channel_info", None) or bus.channel_info == "unknown":
        bus.channel_info = description
    log.debug("opened %s (%s)", description, type(bus).__name__)
    return bus


def _open_error(name: str, channel: Any, exc: BaseException) -> str:
    cause = exc.__cause__ or exc.__context__
    err = getattr(exc, "errno", None) or getattr(cause, "errno", None)
    detail = str(exc) + (f": {cause}" if cause is not None and str(cause) not in str(exc) else "")
    where = f"{name} channel {channel!r}"
    if name == "socketcan":
        if err == errno.EAFNOSUPPORT:
            return (f"cannot open {where}: this kernel has no SocketCAN (errno 97); run under "
                    f"tools/with-vcan0 or use the default udp_multicast")
        if err == errno.ENODEV:
            return (f"cannot open {where}: no such network interface; create it (sudo tools/setup-vcan0) "
                    f"or run under tools/with-vcan0")
    if name == "udp_multicast":
        return f"cannot open {where}: {detail}; try another group/port (-c GROUP, port= in --bus-config)"
    return f"cannot open {where}: {detail} (is its driver/library installed? choose another interface with -i)"


def recv_pending(bus: can.BusABC):
    """Every frame already waiting, without blocking.

    `bus.recv(0)` alone is not enough with python-can's software filters (udp_multicast,
    virtual): a waiting frame that the filters drop (e.g. our own frame looped back) ends
    that call with None although more frames are queued behind it. So the socket is
    asked again (select on `bus.fileno()`, where the interface has one).
    """
    try:
        fd = bus.fileno()
    except (NotImplementedError, AttributeError, OSError):
        fd = -1
    while True:
        msg = bus.recv(timeout=0.0)
        if msg is not None:
            yield msg
            continue
        if fd is None or fd < 0 or not select.select([fd], [], [], 0.0)[0]:
            return


def receive_filters(names: Iterable[str], codec) -> list[dict]:
    """Exact-ID receive filters for the named messages (11-bit, kernel filters on SocketCAN)."""
    return id_filters(codec.frame_id(n) for n in names)


def id_filters(ids: Iterable[int]) -> list[dict]:
    """Exact-ID receive filters for 11-bit ids (a drive link's `receive_ids()`)."""
    return [{"can_id": int(i), "can_mask": 0x7FF, "extended": False} for i in ids]


def add_bus_arguments(parser: argparse.ArgumentParser) -> None:
    """-i/--interface, -c/--channel, -b/--bitrate, --bus-config FILE, --fd."""
    group = parser.add_argument_group("bus (python-can; default: udp_multicast on loopback)")
    group.add_argument("-i", "--interface", default=None,
                       help="python-can interface, e.g. socketcan, udp_multicast, virtual, pcan "
                            "(default: CAN_INTERFACE / python-can config, else udp_multicast)")
    group.add_argument("-c", "--channel", default=None,
                       help=f"channel, e.g. vcan0; for udp_multicast a multicast group (default {DEFAULT_UDP_GROUP})")
    group.add_argument("-b", "--bitrate", type=int, default=None, help="bit rate in bit/s where the interface sets one")
    group.add_argument("--bus-config", metavar="FILE", default=None,
                       help="python-can config file ([default] section: interface=, channel=, port=, ...)")
    group.add_argument("--fd", action="store_true", help="open the bus in CAN FD mode (ehs-hil frames stay classic)")


def bus_kwargs_from_args(args: argparse.Namespace) -> dict[str, Any]:
    return {
        "interface": args.interface,
        "channel": args.channel,
        "bitrate": args.bitrate,
        "config_file": args.bus_config,
        "fd": args.fd,
    }
