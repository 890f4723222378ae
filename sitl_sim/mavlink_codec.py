"""MAVLink 2 framing for the vehicle endpoint: one codec per link, every drop counted by reason.

pymavlink only encodes and decodes here; the sockets belong to asyncio (endpoint.py). Each link
owns one `LinkCodec` wrapping its own pymavlink `MAVLink` object from the ardupilotmega dialect,
so parser state, sequence numbers and signing state never leak between links, and nothing
touches pymavlink's process-wide MAVLink 1/2 switch.

Drop reasons (keys of the shared counters): bad_prefix (bytes that start no frame), bad_crc,
bad_length, bad_flags (unknown incompat flags), unsigned, bad_signature (wrong key or a replayed
timestamp), truncated (a datagram ending inside a frame), unknown_type (a message id outside the
dialect), invalid (anything else pymavlink refuses). Good frames count as parsed.
"""

from __future__ import annotations

import hashlib
import hmac
import logging
import struct
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

logger = logging.getLogger(__name__)

Message = mavlink2.MAVLink_message

SIGNING_EPOCH_UNIX = 1_420_070_400  # 2015-01-01 UTC: MAVLink 2 signing timestamps count from here
# ArduPilot's accept-unsigned list (GCS_Signing.cpp): radios that cannot sign their status reports.
UNSIGNED_ALLOWED = frozenset({mavlink2.MAVLINK_MSG_ID_RADIO_STATUS, mavlink2.MAVLINK_MSG_ID_RADIO})
STATUSTEXT_CHUNK = 50  # chars in one STATUSTEXT.text


def signing_timestamp(unix_s: float) -> int:
    """A MAVLink 2 signing timestamp: 10 us units since 2015-01-01."""
    return max(0, int((unix_s - SIGNING_EPOCH_UNIX) * 100_000))


def _allow_unsigned(_mav: mavlink2.MAVLink, msg_id: int) -> bool:
    return msg_id in UNSIGNED_ALLOWED


class _SignatureFirst(mavlink2.MAVLink):
    """pymavlink records a frame's timestamp before it checks the signature, so one forged
    frame with a future timestamp locks the real sender out. Check the signature first, as
    the MAVLink C library (and ArduPilot) does."""

    def check_signature(self, msgbuf: bytearray, srcSystem: int, srcComponent: int) -> bool:
        signing = self.signing
        digest = hashlib.sha256(signing.secret_key + bytes(msgbuf[:-6])).digest()[:6]
        if not hmac.compare_digest(digest, bytes(msgbuf[-6:])):
            return False
        tlow, thigh = self.mav_sign_unpacker.unpack(msgbuf[-12:-6])
        timestamp = tlow + (thigh << 32)
        key = (msgbuf[-13], srcSystem, srcComponent)
        last = signing.stream_timestamps.get(key)
        if last is not None and timestamp <= last:
            return False  # a replay
        if last is None and timestamp + 6000 * 1000 < signing.timestamp:
            return False  # a new stream more than a minute behind
        signing.stream_timestamps[key] = timestamp
        signing.timestamp = max(signing.timestamp, timestamp)
        return True


class LinkCodec:
    """Encoder and decoder of one link (one TCP connection or one UDP target)."""

    def __init__(
        self,
        sysid: int,
        compid: int,
        counters: Counter[str],
        *,
        signing_key: bytes | None = None,
        link_id: int = 0,
        signing_unix_s: float = 0.0,
        stream_timestamps: dict[tuple[int, int, int], int] | None = None,
    ) -> None:
        self._mav = _SignatureFirst(None, srcSystem=sysid, srcComponent=compid)
        # Robust parsing hands bad frames back as BAD_DATA with a reason instead of raising,
        # so one bad frame never costs the good frames after it in the same buffer.
        self._mav.robust_parsing = True
        self._counters = counters
        if signing_key is not None:
            if len(signing_key) != 32:
                raise ValueError("a MAVLink 2 signing key is 32 bytes")
            signing = self._mav.signing
            signing.secret_key = bytes(signing_key)
            signing.sign_outgoing = True
            signing.link_id = link_id & 0xFF
            signing.timestamp = signing_timestamp(signing_unix_s)
            signing.allow_unsigned_callback = _allow_unsigned
            if stream_timestamps is not None:
                # One replay table for every link of the vehicle, as ArduPilot shares
                # signing_streams across channels: a frame heard on one link cannot be replayed on another.
                signing.stream_timestamps = stream_timestamps

    @property
    def signed(self) -> bool:
        return self._mav.signing.secret_key is not None

    def advance_signing_clock(self, unix_s: float) -> None:
        """Keep outgoing signing timestamps at least at the vehicle's (GPS) time."""
        if self.signed:
            self._mav.signing.timestamp = max(self._mav.signing.timestamp, signing_timestamp(unix_s))

    def encode(self, msg: Message) -> bytes:
        """One frame, MAVLink 2, signed when a key is set; advances this link's sequence number."""
        frame = msg.pack(self._mav)
        self._mav.seq = (self._mav.seq + 1) % 256
        return frame

    def feed_stream(self, data: bytes) -> list[Message]:
        """Bytes from a stream (TCP): a frame may span several reads."""
        return self._drain(data)

    def feed_datagram(self, data: bytes) -> list[Message]:
        """One UDP datagram: frames never span datagrams, so what is left is a truncated frame
        and is dropped rather than glued onto the start of the next datagram."""
        msgs = self._drain(data)
        if self._mav.buf_len() > 0:
            self._counters["truncated"] += 1
            self._reset_parser()
        return msgs

    def _drain(self, data: bytes) -> list[Message]:
        out: list[Message] = []
        try:
            msg = self._mav.parse_char(data)
            while msg is not None:
                if self._accept(msg):
                    out.append(msg)
                msg = self._mav.parse_char(b"")
        except Exception:  # pymavlink raising past robust parsing: drop the buffer, keep the link
            self._counters["invalid"] += 1
            logger.debug("parser error, buffer dropped", exc_info=True)
            self._reset_parser()
        return out

    def _reset_parser(self) -> None:
        # pymavlink has no reset call; these are the attributes its parser starts from.
        self._mav.buf = bytearray()
        self._mav.buf_index = 0
        self._mav.expected_length = mavlink2.HEADER_LEN_V1 + 2
        self._mav.have_prefix_error = False

    def _accept(self, msg: Message) -> bool:
        kind = msg.get_type()
        if kind == "BAD_DATA":
            self._counters[_bad_data_reason(msg)] += 1
            return False
        if kind.startswith("UNKNOWN_"):
            self._counters["unknown_type"] += 1
            return False
        self._counters["parsed"] += 1
        return True


def _bad_data_reason(msg: Message) -> str:
    reason = str(getattr(msg, "reason", ""))
    data = bytes(getattr(msg, "data", b""))
    if reason.startswith("Bad prefix"):
        return "bad_prefix"
    if "CRC" in reason:
        return "bad_crc"
    if reason.startswith("Invalid signature"):
        is_signed = len(data) > 2 and data[0] == mavlink2.PROTOCOL_MARKER_V2 and data[2] & mavlink2.MAVLINK_IFLAG_SIGNED
        return "bad_signature" if is_signed else "unsigned"
    if "message length" in reason:
        return "bad_length"
    if "incompat_flags" in reason:
        return "bad_flags"
    return "invalid"


def statustext_messages(severity: int, text: str, chunk_id: int) -> list[Message]:
    """STATUSTEXT frames for one text: one frame up to 50 chars, else MAVLink 2 chunks sharing
    `chunk_id` (1..65535) with a NUL-terminated last chunk."""
    raw = text.encode("ascii", errors="replace")
    severity = min(7, max(0, int(severity)))
    if len(raw) <= STATUSTEXT_CHUNK:
        return [mavlink2.MAVLink_statustext_message(severity, raw, 0, 0)]
    chunks = [raw[i : i + STATUSTEXT_CHUNK] for i in range(0, len(raw), STATUSTEXT_CHUNK)]
    if len(chunks[-1]) == STATUSTEXT_CHUNK:
        chunks.append(b"")  # the reader needs a chunk with a NUL to know the text has ended
    return [mavlink2.MAVLink_statustext_message(severity, c, chunk_id, seq) for seq, c in enumerate(chunks[:256])]


# MAVLink FTP (https://mavlink.io/en/services/ftp.html): the header inside FILE_TRANSFER_PROTOCOL.payload.
FTP_OP_OPEN_FILE_RO = 4
FTP_OP_LIST_DIRECTORY = 3
FTP_OP_CALC_FILE_CRC32 = 14
FTP_OP_ACK = 128
FTP_OP_NAK = 129
FTP_ERR_FAIL = 1
FTP_ERR_FILE_NOT_FOUND = 10
FTP_PAYLOAD_LEN = 251
_FTP_HEADER = struct.Struct("<HBBBBBBI")
# Requests that name a path: "not found" is the answer that sends MAVProxy to PARAM_REQUEST_LIST.
_FTP_PATH_LOOKUPS = frozenset({FTP_OP_LIST_DIRECTORY, FTP_OP_OPEN_FILE_RO, FTP_OP_CALC_FILE_CRC32})


@dataclass(frozen=True)
class FtpHeader:
    seq: int
    session: int
    opcode: int
    size: int
    req_opcode: int
    burst_complete: int
    offset: int

    @classmethod
    def unpack(cls, payload: Sequence[int]) -> FtpHeader:
        seq, session, opcode, size, req_opcode, burst, _pad, offset = _FTP_HEADER.unpack(
            bytes(payload[: _FTP_HEADER.size]).ljust(_FTP_HEADER.size, b"\0")
        )
        return cls(seq, session, opcode, size, req_opcode, burst, offset)

    def pack(self, data: bytes = b"") -> list[int]:
        head = _FTP_HEADER.pack(
            self.seq, self.session, self.opcode, self.size, self.req_opcode, self.burst_complete, 0, self.offset
        )
        return list((head + data).ljust(FTP_PAYLOAD_LEN, b"\0")[:FTP_PAYLOAD_LEN])


def ftp_nak_payload(request: FtpHeader) -> list[int]:
    """The NAK this vehicle gives every FTP request: it serves no files."""
    error = FTP_ERR_FILE_NOT_FOUND if request.opcode in _FTP_PATH_LOOKUPS else FTP_ERR_FAIL
    reply = FtpHeader(
        seq=(request.seq + 1) % 65536,  # a reply carries the request's sequence number + 1
        session=request.session,
        opcode=FTP_OP_NAK,
        size=1,
        req_opcode=request.opcode,
        burst_complete=0,
        offset=request.offset,
    )
    return reply.pack(bytes([error]))
