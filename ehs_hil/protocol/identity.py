"""Protocol identity: a fingerprint of what a node means by the frames it sends and reads.

Each side of a session announces one (`SessionRequest` / `SessionAnswer`); a mismatch is
refused before anything is armed, so a controller whose DBC scales Position twice as
coarse cannot drive a normal target to a wrong result.

    identity = dbc_identity(codec.database, source="dbc/ehs_hil.dbc")
    identity.text          # "dbc:1a2b3c4d"
    identity.wire          # (identity_kind, fingerprint) as sent on the bus

The fingerprint is CRC-32 (zlib) of a canonical text of the layout, not of a file's bytes:
messages by frame ID with name, length, ID format and senders; their signals by start bit
with name, length, byte order, sign, float flag, scale, offset, minimum, maximum, unit and
value table; the E2E data ID. Comments, cycle times, node lists, attribute definitions,
the order of lines in the file and its whitespace do not enter, so two DBC files that
frame and scale every signal alike give the same fingerprint.

Other kinds of drive link (a CANopen axis file, a user DBC mapping) announce their own
identity the same way: register a kind (`register_identity_kind`, a 4-bit code on the
wire) and build a `ProtocolIdentity` from their own canonical text (`identity_from_text`).
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass

__all__ = [
    "IDENTITY_KINDS",
    "ProtocolIdentity",
    "register_identity_kind",
    "identity_kind_name",
    "identity_from_text",
    "canonical_dbc",
    "dbc_identity",
    "describe_wire_identity",
]

# kind name -> 4-bit code on the wire (SessionRequest/SessionAnswer.IdentityKind); 0 is
# never sent (a frame of zeros is no identity)
IDENTITY_KINDS: dict[str, int] = {"dbc": 1}


def register_identity_kind(name: str, code: int) -> None:
    """Add a kind of protocol identity (e.g. "canopen-eds", "dbc-mapping")."""
    if not 1 <= code <= 15:
        raise ValueError(f"identity kind code must be in 1..15, got {code!r}")
    for other, used in IDENTITY_KINDS.items():
        if used == code and other != name:
            raise ValueError(f"identity kind code {code} is already {other!r}")
    IDENTITY_KINDS[name] = code


def identity_kind_name(code: int) -> str:
    for name, used in IDENTITY_KINDS.items():
        if used == code:
            return name
    return f"kind{code}"


@dataclass(frozen=True, slots=True)
class ProtocolIdentity:
    kind: str
    fingerprint: int  # CRC-32 of the canonical text
    source: str = ""  # where it came from (a file name), for messages only

    @property
    def code(self) -> int:
        return IDENTITY_KINDS[self.kind]

    @property
    def text(self) -> str:
        return f"{self.kind}:{self.fingerprint:08x}"

    @property
    def wire(self) -> tuple[int, int]:
        return self.code, self.fingerprint

    def matches(self, identity_kind: int, fingerprint: int) -> bool:
        return identity_kind == self.code and fingerprint == self.fingerprint

    def to_dict(self) -> dict:
        return {"kind": self.kind, "fingerprint": f"{self.fingerprint:08x}", "text": self.text,
                "source": self.source}


def describe_wire_identity(identity_kind: int, fingerprint: int) -> str:
    return f"{identity_kind_name(identity_kind)}:{fingerprint:08x}"


def identity_from_text(kind: str, canonical: str, source: str = "") -> ProtocolIdentity:
    if kind not in IDENTITY_KINDS:
        raise ValueError(f"unknown identity kind {kind!r}: register it first")
    return ProtocolIdentity(kind, zlib.crc32(canonical.encode("utf-8")) & 0xFFFFFFFF, source)


def _num(value) -> str:
    if value is None:
        return "-"
    return repr(float(value))


def canonical_dbc(database) -> str:
    """The canonical text of a cantools database's message layouts (module docstring)."""
    lines = []
    for message in sorted(database.messages, key=lambda m: (m.frame_id, m.name)):
        data_id = None
        if message.dbc is not None:
            attribute = message.dbc.attributes.get("E2EDataID")
            data_id = None if attribute is None else int(attribute.value)
        lines.append(f"M {message.frame_id:#x} {message.name} len={message.length} "
                     f"ext={int(message.is_extended_frame)} senders={','.join(sorted(message.senders))} "
                     f"e2e={data_id}")
        for signal in sorted(message.signals, key=lambda s: (s.start, s.name)):
            choices = ""
            if signal.choices:
                choices = ";".join(f"{int(k)}={v}" for k, v in sorted(signal.choices.items(), key=lambda kv: int(kv[0])))
            conversion = signal.conversion
            lines.append(
                f"S {signal.name} {signal.start}|{signal.length} {signal.byte_order} "
                f"signed={int(signal.is_signed)} float={int(signal.is_float)} "
                f"scale={_num(conversion.scale)} offset={_num(conversion.offset)} "
                f"min={_num(signal.minimum)} max={_num(signal.maximum)} unit={signal.unit or ''} "
                f"mux={signal.multiplexer_ids or ''} choices={choices}")
    return "\n".join(lines) + "\n"


def dbc_identity(database, source: str = "") -> ProtocolIdentity:
    return identity_from_text("dbc", canonical_dbc(database), source)
