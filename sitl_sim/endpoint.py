"""One simulated vehicle's MAVLink endpoint: ArduCopter on the wire, the autopilot behind it.

API
---
    config = LinkConfig(gps_epoch_unix=launch_unix_s, host="127.0.0.1",
                        tcp_port=tcp_port_for_instance(i), udp_out=(("127.0.0.1", 14550),))
    async with VehicleLink(autopilot, params, clock, config) as link:
        while flying:                                 # the simulation loop, 50-100 Hz of sim time
            ...                                       # step physics and the autopilot
            link.tick(t_sim, autopilot.status(), telemetry)
            await asyncio.sleep(...)                  # inbound messages are handled meanwhile

`LinkConfig` (frozen, validated): `gps_epoch_unix` the unix time at sim time 0 (SYSTEM_TIME and
signing timestamps: pass the launch wall time, as ArduPilot SITL does); `host` every socket binds
to; `tcp_port` a TCP server (ArduPilot SITL: 5760 + 10 * instance, 0 = ephemeral, None = none),
any number of clients, each its own link; `udp_out` (host, port) targets, like `--serial0
udpclient:HOST:PORT`: sent to from an ephemeral local socket that accepts the replies (what a
MAVProxy or MAVSDK `udpin` listener sends back); `signing_key` 32 bytes: sign everything sent,
accept only correctly signed frames (and unsigned RADIO_STATUS, as ArduPilot);
`params_per_tick` pacing of PARAM_REQUEST_LIST answers; `max_tcp_clients`; `max_tx_backlog`
bytes queued on a link before its messages are dropped.

`VehicleLink(autopilot, params, clock, config)`: `clock()` is the sim time in seconds since boot;
every autopilot call from an inbound message gets it. Methods and properties: `start()` /
`aclose()` (what `async with` does), `tick(t_sim, status, telemetry)`, `counters`, `tcp_port`
(the bound port), `udp_local_addresses`, `peer_count`, `sysid`. Call everything from the event
loop thread that started the link.

`tick` sends, at sim time `t_sim`: STATUSTEXTs from `autopilot.drain_texts()` to every link; a
HEARTBEAT to every link when `status.custom_mode` changed; HOME_POSITION / GPS_GLOBAL_ORIGIN to
every link when home / the EKF origin is set or moves (as ArduPilot does); on each link the
messages whose interval elapsed in sim time (HEARTBEAT 1 Hz, everything else off until asked
for) and the next `params_per_tick` PARAM_VALUEs of a pending PARAM_REQUEST_LIST.

Inbound, through a message-type -> handler table (`_handlers`); messages whose target_system is
neither 0 nor ours, or whose target_component is neither 0 nor 1, are dropped as not_for_us:
  HEARTBEAT                      autopilot.gcs_heartbeat for GCS/companion senders (autopilot INVALID)
  COMMAND_LONG / COMMAND_INT     SET/GET_MESSAGE_INTERVAL (511/510), REQUEST_MESSAGE (512),
                                 GET_HOME_POSITION (410), REQUEST_AUTOPILOT_CAPABILITIES (520) here;
                                 the rest autopilot.command; its STATUSTEXTs, then exactly one
                                 COMMAND_ACK to the sender (UNSUPPORTED if the autopilot raises)
  SET_MODE                       autopilot.set_mode, no ACK
  SET_POSITION_TARGET_LOCAL_NED  autopilot.position_target, only if target_system is ours exactly
  PARAM_REQUEST_LIST/READ, SET   the ParamTable; PARAM_VALUE with count and index
  MISSION_REQUEST_LIST, _COUNT, _CLEAR_ALL   an empty mission, fence and rally
  FILE_TRANSFER_PROTOCOL         a NAK at once (FileNotFound / Fail): MAVProxy falls back to params
  TIMESYNC                       tc1 = sim time in ns, ts1 echoed
  REQUEST_DATA_STREAM            group rates on the link it arrived on, no ACK
Counters: those of mavlink_codec (parsed, bad_crc, unsigned, ...) plus loopback, not_for_us,
unhandled, handler_error, autopilot_error, param_unknown, tx, tx_dropped, tx_error,
udp_refused, tcp_refused, build_error.
"""

from __future__ import annotations

import asyncio
import logging
import math
import socket
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from sitl_sim import streams
from sitl_sim.autopilot_api import Autopilot, Command, Home, PositionTargetLocal, Source, Status
from sitl_sim.mavlink_codec import FtpHeader, LinkCodec, Message, ftp_nak_payload, statustext_messages
from sitl_sim.netns import socket_in
from sitl_sim.parameters import ParamTable
from sitl_sim.streams import Sample, StreamGroup, StreamSchedule, Telemetry

logger = logging.getLogger(__name__)

__all__ = ["EndpointError", "LinkConfig", "Telemetry", "VehicleLink", "tcp_port_for_instance"]

COMPID = 1  # MAV_COMP_ID_AUTOPILOT1
M = mavlink2
MAV_RESULT_ACCEPTED, MAV_RESULT_DENIED, MAV_RESULT_UNSUPPORTED, MAV_RESULT_FAILED = 0, 2, 3, 4
MAV_AUTOPILOT_INVALID = 8
MAV_TYPE_GCS, MAV_TYPE_ONBOARD_CONTROLLER = 6, 18
MAV_MISSION_ACCEPTED, MAV_MISSION_UNSUPPORTED = 0, 3
MISSION_TYPES = (0, 1, 2)  # mission, fence, rally
MISSION_TYPE_ALL = 255
CMD_GET_HOME_POSITION = 410
CMD_GET_MESSAGE_INTERVAL = 510
CMD_SET_MESSAGE_INTERVAL = 511
CMD_REQUEST_MESSAGE = 512
CMD_REQUEST_AUTOPILOT_CAPABILITIES = 520

Handler = Callable[["_Peer", Message], None]


def tcp_port_for_instance(instance: int) -> int:
    """ArduPilot SITL's TCP port for instance I (`-I I`): 5760 + 10 * I."""
    return 5760 + 10 * instance


class EndpointError(Exception):
    """A socket of the endpoint could not be opened."""


@dataclass(frozen=True)
class LinkConfig:
    gps_epoch_unix: float
    host: str = "127.0.0.1"
    tcp_port: int | None = None
    udp_out: tuple[tuple[str, int], ...] = ()
    signing_key: bytes | None = None
    params_per_tick: int = 10
    max_tcp_clients: int = 8
    max_tx_backlog: int = 256 * 1024
    netns: str | None = None  # the network namespace the sockets live in (sitl_sim.netns); None: this one

    def __post_init__(self) -> None:
        if not self.host:
            raise ValueError("LinkConfig.host must name the address to bind")
        if self.tcp_port is not None and not 0 <= self.tcp_port <= 65535:
            raise ValueError(f"LinkConfig.tcp_port {self.tcp_port} out of range")
        for host, port in self.udp_out:
            if not host or not 1 <= port <= 65535:
                raise ValueError(f"LinkConfig.udp_out target {host}:{port} is invalid")
        if self.signing_key is not None and len(self.signing_key) != 32:
            raise ValueError("LinkConfig.signing_key must be 32 bytes")
        if self.params_per_tick < 1 or self.max_tcp_clients < 1 or self.max_tx_backlog < 1:
            raise ValueError("LinkConfig.params_per_tick, max_tcp_clients and max_tx_backlog must be positive")
        if not math.isfinite(self.gps_epoch_unix) or self.gps_epoch_unix < 0:
            raise ValueError("LinkConfig.gps_epoch_unix must be a unix time")


class _Peer:
    """One MAVLink peer: a TCP connection or a UDP target, with its own codec and stream rates."""

    def __init__(
        self, name: str, transport: asyncio.BaseTransport, is_datagram: bool, codec: LinkCodec, hub: VehicleLink
    ) -> None:
        self.name = name
        self.transport = transport
        self.codec = codec
        # Told, not inferred: CPython's UDP transport does not subclass asyncio.DatagramTransport.
        self.is_datagram = is_datagram
        self.schedule = StreamSchedule()
        self.param_queue: deque[int] = deque()
        self._hub = hub

    def feed(self, data: bytes) -> list[Message]:
        return self.codec.feed_datagram(data) if self.is_datagram else self.codec.feed_stream(data)

    def send(self, msg: Message) -> None:
        counters = self._hub.counters
        if self.transport.is_closing():
            return
        backlog = getattr(self.transport, "get_write_buffer_size", lambda: 0)()
        if backlog > self._hub.config.max_tx_backlog:
            counters["tx_dropped"] += 1  # a peer that stopped reading must not grow our memory
            return
        try:
            frame = self.codec.encode(msg)
        except Exception:
            counters["tx_error"] += 1
            logger.exception("%s: cannot encode %s", self.name, msg.get_type())
            return
        if self.is_datagram:
            self.transport.sendto(frame)  # type: ignore[attr-defined]
        else:
            self.transport.write(frame)  # type: ignore[attr-defined]
        counters["tx"] += 1


class _TcpProtocol(asyncio.Protocol):
    def __init__(self, hub: VehicleLink) -> None:
        self._hub = hub
        self._peer: _Peer | None = None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self._peer = self._hub._add_peer("tcp", transport)

    def data_received(self, data: bytes) -> None:
        if self._peer is not None:
            self._hub._receive(self._peer, data)

    def connection_lost(self, exc: Exception | None) -> None:
        if self._peer is not None:
            self._hub._remove_peer(self._peer)


class _UdpOutProtocol(asyncio.DatagramProtocol):
    def __init__(self, hub: VehicleLink) -> None:
        self._hub = hub
        self.peer: _Peer | None = None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.peer = self._hub._add_peer("udp", transport)

    def datagram_received(self, data: bytes, addr: tuple) -> None:
        if self.peer is not None:
            self._hub._receive(self.peer, data)

    def error_received(self, exc: Exception) -> None:
        # ICMP port unreachable while nobody listens yet: keep sending, the listener may start later.
        self._hub.counters["udp_refused" if isinstance(exc, ConnectionRefusedError) else "udp_error"] += 1

    def connection_lost(self, exc: Exception | None) -> None:
        if self.peer is not None:
            self._hub._remove_peer(self.peer)


class VehicleLink:
    """The MAVLink endpoint of one vehicle (see the module docstring)."""

    def __init__(
        self, autopilot: Autopilot, params: ParamTable, clock: Callable[[], float], config: LinkConfig
    ) -> None:
        if not 1 <= autopilot.sysid <= 255:
            raise ValueError(f"sysid {autopilot.sysid} out of range")
        self.config = config
        self.counters: Counter[str] = Counter()
        self._autopilot = autopilot
        self._params = params
        self._clock = clock
        self._peers: list[_Peer] = []
        self._server: asyncio.Server | None = None
        self._udp_transports: list[asyncio.BaseTransport] = []
        self._next_link_id = 0
        self._signing_streams: dict[tuple[int, int, int], int] = {}
        self._sample: Sample | None = None
        self._gps_time_known = False
        self._last_mode: int | None = None
        self._last_home: Home | None = None
        self._last_origin: Home | None = None
        self._text_chunk_id = 0
        self._build_errors_logged: set[int] = set()
        self._handlers: dict[int, Handler] = {
            M.MAVLINK_MSG_ID_HEARTBEAT: self._on_heartbeat,
            M.MAVLINK_MSG_ID_COMMAND_LONG: self._on_command,
            M.MAVLINK_MSG_ID_COMMAND_INT: self._on_command,
            M.MAVLINK_MSG_ID_SET_MODE: self._on_set_mode,
            M.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED: self._on_position_target,
            M.MAVLINK_MSG_ID_PARAM_REQUEST_LIST: self._on_param_request_list,
            M.MAVLINK_MSG_ID_PARAM_REQUEST_READ: self._on_param_request_read,
            M.MAVLINK_MSG_ID_PARAM_SET: self._on_param_set,
            M.MAVLINK_MSG_ID_MISSION_REQUEST_LIST: self._on_mission_request_list,
            M.MAVLINK_MSG_ID_MISSION_COUNT: self._on_mission_count,
            M.MAVLINK_MSG_ID_MISSION_CLEAR_ALL: self._on_mission_clear_all,
            M.MAVLINK_MSG_ID_FILE_TRANSFER_PROTOCOL: self._on_ftp,
            M.MAVLINK_MSG_ID_TIMESYNC: self._on_timesync,
            M.MAVLINK_MSG_ID_REQUEST_DATA_STREAM: self._on_request_data_stream,
        }
        self._local_commands: dict[int, Callable[[_Peer, Command], int]] = {
            CMD_SET_MESSAGE_INTERVAL: self._cmd_set_message_interval,
            CMD_GET_MESSAGE_INTERVAL: self._cmd_get_message_interval,
            CMD_REQUEST_MESSAGE: self._cmd_request_message,
            CMD_GET_HOME_POSITION: self._cmd_get_home_position,
            CMD_REQUEST_AUTOPILOT_CAPABILITIES: self._cmd_request_capabilities,
        }

    # --- lifecycle ---------------------------------------------------------------------------

    async def __aenter__(self) -> VehicleLink:
        await self.start()
        return self

    async def __aexit__(self, *exc_info: object) -> None:
        await self.aclose()

    async def start(self) -> None:
        loop = asyncio.get_running_loop()
        try:
            if self.config.tcp_port is not None:
                self._server = await loop.create_server(lambda: _TcpProtocol(self), sock=self._listening_socket())
            for host, port in self.config.udp_out:
                await self._open_udp_out(loop, host, port)
        except OSError as exc:
            await self.aclose()
            raise EndpointError(f"vehicle {self.sysid}: cannot open its MAVLink sockets on {self.config.host}") from exc

    async def _open_udp_out(self, loop: asyncio.AbstractEventLoop, host: str, port: int) -> None:
        # A connected UDP socket: it accepts datagrams from the target only, like ArduPilot's udpclient.
        sock = socket_in(self.config.netns, socket.SOCK_DGRAM)
        try:
            sock.setblocking(False)
            sock.bind((self.config.host, 0))
            sock.connect((host, port))
        except OSError:
            sock.close()
            raise
        transport, _ = await loop.create_datagram_endpoint(lambda: _UdpOutProtocol(self), sock=sock)
        self._udp_transports.append(transport)

    def _listening_socket(self) -> socket.socket:
        # Made here rather than by create_server so that it can live in the vehicle's own namespace.
        sock = socket_in(self.config.netns, socket.SOCK_STREAM)
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            sock.setblocking(False)
            sock.bind((self.config.host, self.config.tcp_port))
            sock.listen(100)
        except OSError:
            sock.close()
            raise
        return sock

    async def aclose(self) -> None:
        if self._server is not None:
            self._server.close()
        for peer in list(self._peers):
            peer.transport.close()
        for transport in self._udp_transports:
            transport.close()
        if self._server is not None:
            await self._server.wait_closed()
            self._server = None
        self._udp_transports.clear()
        self._peers.clear()
        await asyncio.sleep(0)  # let the transports' connection_lost callbacks run before the loop ends

    @property
    def sysid(self) -> int:
        return self._autopilot.sysid

    @property
    def tcp_port(self) -> int | None:
        if self._server is None or not self._server.sockets:
            return None
        return int(self._server.sockets[0].getsockname()[1])

    @property
    def udp_local_addresses(self) -> list[tuple[str, int]]:
        return [t.get_extra_info("sockname")[:2] for t in self._udp_transports]

    @property
    def peer_count(self) -> int:
        return len(self._peers)

    def _add_peer(self, kind: str, transport: asyncio.BaseTransport) -> _Peer | None:
        is_tcp = kind == "tcp"
        if is_tcp and sum(not p.is_datagram for p in self._peers) >= self.config.max_tcp_clients:
            self.counters["tcp_refused"] += 1
            transport.close()
            return None
        remote = transport.get_extra_info("peername") or ("?", 0)
        codec = LinkCodec(
            self.sysid,
            COMPID,
            self.counters,
            signing_key=self.config.signing_key,
            link_id=self._next_link_id,
            signing_unix_s=self.config.gps_epoch_unix + self._clock(),
            stream_timestamps=self._signing_streams,
        )
        self._next_link_id = (self._next_link_id + 1) % 256
        peer = _Peer(f"{kind}:{remote[0]}:{remote[1]}", transport, not is_tcp, codec, self)
        self._peers.append(peer)
        logger.info("vehicle %d: link %s up", self.sysid, peer.name)
        return peer

    def _remove_peer(self, peer: _Peer) -> None:
        if peer in self._peers:
            self._peers.remove(peer)
            logger.info("vehicle %d: link %s down", self.sysid, peer.name)

    # --- outbound ----------------------------------------------------------------------------

    def tick(self, t_sim: float, status: Status, telemetry: Telemetry) -> None:
        """Send what is due at sim time `t_sim` (see the module docstring)."""
        if status.gps_fix >= 3:
            self._gps_time_known = True  # like an RTC, the time stays known once the GPS gave it
        self._sample = self._make_sample(t_sim, status, telemetry)
        for peer in self._peers:
            peer.codec.advance_signing_clock(self.config.gps_epoch_unix + t_sim)
        self._send_autopilot_texts()
        self._send_events(self._sample)
        built: dict[int, Message | None] = {}
        for peer in list(self._peers):
            for msg_id in peer.schedule.due(t_sim):
                if msg_id not in built:
                    built[msg_id] = self._build(msg_id, self._sample)
                msg = built[msg_id]
                if msg is not None:
                    peer.send(msg)
            self._send_param_batch(peer)

    def _make_sample(self, t: float, status: Status, telemetry: Telemetry) -> Sample:
        unix_usec = round((self.config.gps_epoch_unix + t) * 1e6) if self._gps_time_known else 0
        return Sample(t=t, sysid=self.sysid, status=status, telemetry=telemetry, time_unix_usec=unix_usec)

    def _current_sample(self) -> Sample:
        if self._sample is None:  # a request before the first tick: the autopilot's word, no motion yet
            self._sample = self._make_sample(self._clock(), self._autopilot.status(), Telemetry())
        return self._sample

    def _build(self, msg_id: int, sample: Sample) -> Message | None:
        try:
            return streams.build(msg_id, sample)
        except Exception:
            self.counters["build_error"] += 1
            if msg_id not in self._build_errors_logged:  # once per message: a stream runs at 50 Hz
                self._build_errors_logged.add(msg_id)
                logger.exception("vehicle %d: cannot build message %d", self.sysid, msg_id)
            return None

    def _broadcast(self, msg: Message | None) -> None:
        if msg is not None:
            for peer in list(self._peers):
                peer.send(msg)

    def _send_text(self, severity: int, text: str) -> None:
        self._text_chunk_id = self._text_chunk_id % 65535 + 1
        for msg in statustext_messages(severity, text, self._text_chunk_id):
            self._broadcast(msg)

    def _send_autopilot_texts(self) -> None:
        try:
            texts = self._autopilot.drain_texts()
        except Exception:
            self.counters["autopilot_error"] += 1
            logger.exception("vehicle %d: drain_texts failed", self.sysid)
            return
        for severity, text in texts:
            self._send_text(severity, text)

    def _send_events(self, sample: Sample) -> None:
        status = sample.status
        if self._last_mode is not None and status.custom_mode != self._last_mode:
            self._broadcast(self._build(M.MAVLINK_MSG_ID_HEARTBEAT, sample))  # Copter announces a new mode at once
        self._last_mode = status.custom_mode
        home = status.home if status.home_set else None
        if home is not None and home != self._last_home:
            self._broadcast(self._build(M.MAVLINK_MSG_ID_HOME_POSITION, sample))
        self._last_home = home
        origin = status.origin if status.ekf_origin_set else None
        if origin is not None and origin != self._last_origin:
            self._broadcast(self._build(M.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN, sample))
        self._last_origin = origin

    def _send_param_batch(self, peer: _Peer) -> None:
        # Paced per tick: a burst of hundreds of PARAM_VALUEs overflows a slow UDP reader.
        for _ in range(min(len(peer.param_queue), self.config.params_per_tick)):
            peer.send(self._param_value(peer.param_queue.popleft()))

    def _param_value(self, index: int) -> Message:
        name = self._params.name_at(index)
        return M.MAVLink_param_value_message(
            name.encode("ascii")[:16], self._params[name], self._params.spec(name).ptype, len(self._params), index
        )

    # --- inbound -----------------------------------------------------------------------------

    def _receive(self, peer: _Peer, data: bytes) -> None:
        """Every received chunk; nothing raises out of here into asyncio."""
        try:
            for msg in peer.feed(data):
                self._dispatch(peer, msg)
        except Exception:
            self.counters["handler_error"] += 1
            logger.exception("vehicle %d: receive path failed on %s", self.sysid, peer.name)

    def _dispatch(self, peer: _Peer, msg: Message) -> None:
        if msg.get_srcSystem() == self.sysid and msg.get_srcComponent() == COMPID:
            self.counters["loopback"] += 1  # our own ids echoed back (ArduPilot drops these too)
            return
        if not self._addressed_to_us(msg):
            self.counters["not_for_us"] += 1
            return
        handler = self._handlers.get(msg.get_msgId())
        if handler is None:
            self.counters["unhandled"] += 1
            return
        try:
            handler(peer, msg)
        except Exception:
            self.counters["handler_error"] += 1
            logger.exception("vehicle %d: handler failed on %s from %s", self.sysid, msg, peer.name)

    def _addressed_to_us(self, msg: Message) -> bool:
        # ArduPilot's routing: process locally when system and component match ours or are broadcast (0).
        return getattr(msg, "target_system", 0) in (0, self.sysid) and getattr(msg, "target_component", 0) in (
            0,
            COMPID,
        )

    def _on_heartbeat(self, peer: _Peer, msg: Message) -> None:
        if msg.autopilot == MAV_AUTOPILOT_INVALID or msg.type in (MAV_TYPE_GCS, MAV_TYPE_ONBOARD_CONTROLLER):
            self._autopilot.gcs_heartbeat(self._clock(), _source(msg), msg.type)

    def _on_command(self, peer: _Peer, msg: Message) -> None:
        cmd = _decode_command(msg)
        local = self._local_commands.get(cmd.command)
        texts: tuple[tuple[int, str], ...] = ()
        if local is not None:
            result = self._run_local_command(local, peer, cmd)
        else:
            result, texts = self._ask_autopilot(cmd)
        for severity, text in texts:
            self._send_text(severity, text)
        peer.send(M.MAVLink_command_ack_message(cmd.command, result, 0, 0, cmd.source.sysid, cmd.source.compid))

    def _run_local_command(self, handler: Callable[[_Peer, Command], int], peer: _Peer, cmd: Command) -> int:
        try:
            return handler(peer, cmd)
        except Exception:
            self.counters["handler_error"] += 1
            logger.exception("vehicle %d: command %d failed", self.sysid, cmd.command)
            return MAV_RESULT_FAILED

    def _ask_autopilot(self, cmd: Command) -> tuple[int, tuple[tuple[int, str], ...]]:
        try:
            outcome = self._autopilot.command(self._clock(), cmd)
            result = int(outcome.result)
            if not 0 <= result <= 255:
                raise ValueError(f"MAV_RESULT {result} does not fit COMMAND_ACK.result")
            # Checked here so a malformed outcome cannot fail between its texts and the one ACK.
            return result, tuple((int(severity), str(text)) for severity, text in outcome.texts)
        except Exception:
            self.counters["autopilot_error"] += 1
            logger.exception("vehicle %d: autopilot.command failed on %s", self.sysid, cmd)
            return MAV_RESULT_UNSUPPORTED, ()

    def _cmd_set_message_interval(self, peer: _Peer, cmd: Command) -> int:
        msg_id = _message_id(cmd.params[0])
        if msg_id is None or not streams.can_produce(msg_id) or math.isnan(cmd.params[1]):
            return MAV_RESULT_DENIED
        peer.schedule.set_interval_us(msg_id, cmd.params[1])
        return MAV_RESULT_ACCEPTED

    def _cmd_get_message_interval(self, peer: _Peer, cmd: Command) -> int:
        msg_id = _message_id(cmd.params[0])
        if msg_id is None or not streams.can_produce(msg_id):
            return MAV_RESULT_DENIED
        interval = peer.schedule.interval_s(msg_id)
        interval_us = -1 if interval is None else round(interval * 1e6)
        peer.send(M.MAVLink_message_interval_message(msg_id, interval_us))
        return MAV_RESULT_ACCEPTED

    def _cmd_request_message(self, peer: _Peer, cmd: Command) -> int:
        msg_id = _message_id(cmd.params[0])
        if msg_id is None or not streams.can_produce(msg_id):
            return MAV_RESULT_FAILED
        # Like ArduPilot: ACCEPTED even when the message cannot be sent yet (HOME_POSITION before
        # home); MAVSDK asks again until it gets one.
        msg = self._build(msg_id, self._current_sample())
        if msg is not None:
            peer.send(msg)
        return MAV_RESULT_ACCEPTED

    def _cmd_get_home_position(self, peer: _Peer, cmd: Command) -> int:
        sample = self._current_sample()
        home = self._build(M.MAVLINK_MSG_ID_HOME_POSITION, sample)
        if home is None:
            return MAV_RESULT_FAILED
        peer.send(home)
        origin = self._build(M.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN, sample)
        if origin is not None:
            peer.send(origin)
        return MAV_RESULT_ACCEPTED

    def _cmd_request_capabilities(self, peer: _Peer, cmd: Command) -> int:
        peer.send(streams.autopilot_version(self._current_sample()))
        return MAV_RESULT_ACCEPTED

    def _on_set_mode(self, peer: _Peer, msg: Message) -> None:
        result = self._autopilot.set_mode(self._clock(), msg.base_mode, msg.custom_mode)
        logger.debug("vehicle %d: SET_MODE %d from %s -> %s", self.sysid, msg.custom_mode, peer.name, result)

    def _on_position_target(self, peer: _Peer, msg: Message) -> None:
        if msg.target_system != self.sysid:  # never a broadcast setpoint to a whole fleet
            self.counters["not_for_us"] += 1
            return
        fields = {name: getattr(msg, name) for name in _POSITION_TARGET_FIELDS}
        self._autopilot.position_target(self._clock(), PositionTargetLocal(**fields))

    def _on_param_request_list(self, peer: _Peer, msg: Message) -> None:
        peer.param_queue = deque(range(len(self._params)))  # a new request restarts from index 0

    def _on_param_request_read(self, peer: _Peer, msg: Message) -> None:
        index = self._param_index(msg.param_id, msg.param_index)
        if index is None:
            self.counters["param_unknown"] += 1
            return
        peer.send(self._param_value(index))

    def _on_param_set(self, peer: _Peer, msg: Message) -> None:
        index = self._param_index(msg.param_id, -1)
        if index is None:
            self.counters["param_unknown"] += 1  # ArduPilot ignores unknown names silently
            return
        name = self._params.name_at(index)
        if not self._params.set(name, float(msg.param_value)):
            logger.info("vehicle %d: PARAM_SET %s=%s refused (range)", self.sysid, name, msg.param_value)
        self._broadcast(self._param_value(index))  # every GCS learns the value now held

    def _param_index(self, raw_name: str | bytes, index: int) -> int | None:
        if index >= 0:
            return index if index < len(self._params) else None
        name = _text(raw_name)
        return self._params.index(name) if name in self._params else None

    def _on_mission_request_list(self, peer: _Peer, msg: Message) -> None:
        src = _source(msg)
        if msg.mission_type in MISSION_TYPES:
            peer.send(M.MAVLink_mission_count_message(src.sysid, src.compid, 0, msg.mission_type))
        else:
            peer.send(M.MAVLink_mission_ack_message(src.sysid, src.compid, MAV_MISSION_UNSUPPORTED, msg.mission_type))

    def _on_mission_count(self, peer: _Peer, msg: Message) -> None:
        # An upload: this vehicle stores no items, so only an empty list is accepted.
        result = MAV_MISSION_ACCEPTED if msg.count == 0 else MAV_MISSION_UNSUPPORTED
        src = _source(msg)
        peer.send(M.MAVLink_mission_ack_message(src.sysid, src.compid, result, msg.mission_type))

    def _on_mission_clear_all(self, peer: _Peer, msg: Message) -> None:
        ok = msg.mission_type in MISSION_TYPES or msg.mission_type == MISSION_TYPE_ALL
        src = _source(msg)
        result = MAV_MISSION_ACCEPTED if ok else MAV_MISSION_UNSUPPORTED
        peer.send(M.MAVLink_mission_ack_message(src.sysid, src.compid, result, msg.mission_type))

    def _on_ftp(self, peer: _Peer, msg: Message) -> None:
        request = FtpHeader.unpack(msg.payload)
        src = _source(msg)
        peer.send(M.MAVLink_file_transfer_protocol_message(0, src.sysid, src.compid, ftp_nak_payload(request)))

    def _on_timesync(self, peer: _Peer, msg: Message) -> None:
        if msg.tc1 == 0:  # a request; tc1 != 0 would be a reply to a request we never make
            peer.send(M.MAVLink_timesync_message(max(0, round(self._clock() * 1e9)), msg.ts1))

    def _on_request_data_stream(self, peer: _Peer, msg: Message) -> None:
        try:
            group = StreamGroup(msg.req_stream_id)
        except ValueError:
            return  # ArduPilot ignores groups it does not know
        if msg.start_stop in (0, 1):
            peer.schedule.set_group_rate(group, float(msg.req_message_rate) if msg.start_stop == 1 else 0.0)


_POSITION_TARGET_FIELDS = tuple(PositionTargetLocal.__dataclass_fields__)


def _source(msg: Message) -> Source:
    return Source(msg.get_srcSystem(), msg.get_srcComponent())


def _text(raw: str | bytes) -> str:
    return (raw.decode("ascii", errors="replace") if isinstance(raw, bytes) else raw).rstrip("\0")


def _message_id(value: float) -> int | None:
    """A command's message-id parameter, None unless it is a whole number (floats carry it)."""
    if not math.isfinite(value) or value != int(value) or value < 0:
        return None
    return int(value)


def _decode_command(msg: Message) -> Command:
    if msg.get_msgId() == M.MAVLINK_MSG_ID_COMMAND_INT:
        # x, y stay degrees * 1e7 (integers carried exactly by a float), as autopilot_api documents.
        params = (msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x), float(msg.y), msg.z)
        return Command(msg.command, params, _source(msg), is_int=True, frame=msg.frame)
    params = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
    return Command(msg.command, params, _source(msg))
