"""Fault injection on CAN frames: a pure schedule, a python-can bus wrapper and a bridge.

    from ehs_hil.faults import FaultInjector, FaultyBus, parse_faults

    specs = parse_faults(["drop:rate=0.01", "bitflip:dir=to_drive,after_s=2,frames=3"])
    inj = FaultInjector(specs, seed=1)               # pure: time comes in as an argument
    inj.push("to_drive", 0x100, data, now_s)         # a frame enters
    for direction, arbitration_id, data in inj.poll(now_s):
        ...                                           # frames due now, in delivery order

    bus = FaultyBus(open_bus(...), specs, role="controller", seed=1)   # a python-can bus
    ehs-hil faultbridge -A 239.255.1.1 -B 239.255.1.2 --fault drop:rate=0.01 --seed 3

Directions: `to_drive` (controller -> drive) and `to_controller` (drive -> controller).

`FaultInjector` is the whole fault logic and owns no clock, socket or thread: each frame
is pushed with its time, and `poll(now)` returns what is due (delayed frames, held frames,
injected frames). The same seed, specs and input give the same output. `FaultyBus` wraps a
python-can bus for one node (its sends go one direction, its receives come the other);
`run_bridge` forwards between two buses (the controller's and the drive's) through one
injector, for process-level tests.

Fault kinds (`FaultSpec.kind`), applied to the frames that match `direction` and `ids`
inside the spec's window, each with probability `rate` per frame (default 1):

| kind | what it does | parameters |
|---|---|---|
| drop | the frame is lost; with `burst` N, N frames in a row | rate, burst |
| silence | every matching frame is lost (drop with rate 1) | |
| delay | the frame is delivered `delay_s` (+ uniform `jitter_s`) later; later frames of its ID wait behind it (per-ID order is kept) | delay_s, jitter_s |
| duplicate | `copies` extra copies right after it | copies |
| reorder | the frame is held and delivered right after the next matching frame (at most `delay_s`, default 5 ms, later) | delay_s |
| bitflip | `bits` distinct bits flipped; the CRC-8 catches every 1- and 2-bit error of a frame (198 of the 41664 3-bit patterns pass it: counted as `undetectable`) | bits |
| freeze_counter | the alive counter stays at the first frame's value; the CRC is recomputed, so only the counter check can catch it | |
| stale | an earlier frame of the same ID (`age` frames back) is replayed after it (`replace`: instead of it) | age, replace |
| wrong_dlc | the frame is cut or zero-padded to `dlc` bytes | dlc |
| unknown_id | a frame with ID `inject_id` (default 0x555, not in the DBC) and random data is injected after it | inject_id |
| flood | a babbling node: frames with ID `inject_id` (default 0x000, the highest priority) at `rate_hz`; with `block` (default) no other frame gets through, as on a real bus | rate_hz, block, inject_id |

Windows: `after_s` / `for_s` in seconds from the injector's start (its first frame, or
`t0_s`), and inside that `after_frames` / `frames` counted over the frames the spec
matches (`after_s=2,frames=3`: the first three matching frames from 2 s on). A
text form for the command line: `kind[:key=value,...]`, e.g.
`drop:rate=0.02,burst=3,dir=to_controller,id=PositionFeedback+PressureFeedback`,
`flood:after_s=1,for_s=0.05,rate_hz=20000`.

Each spec has its own random generator (seeded from the injector's seed and the spec's
index), so adding a spec does not change what the others do.

Accounting (`stats`): per direction the frames in / out, dropped, blocked, and the
delivered frames a receiver must reject, by kind (`invalid`, and per ID in
`invalid_by_id`): `crc` (bit flips), `length` (wrong DLC), `counter` (frozen counter),
`repeated` (duplicates), `stale` (replays), `unknown_id`, `flood`. A bit flip that still
passes the CRC (possible from 3 bits on) counts as `undetectable`, not as invalid.
tools/soak.py compares these with the receivers' rejection counts.
"""

from __future__ import annotations

import heapq
import logging
import math
import random
import select
import time
from collections import deque
from dataclasses import dataclass, fields
from typing import Any, Iterable

import can

__all__ = [
    "DIRECTIONS",
    "FAULT_KINDS",
    "FaultError",
    "FaultSpec",
    "FaultInjector",
    "FaultyBus",
    "parse_fault",
    "parse_faults",
    "run_bridge",
    "LIGHT_FAULTS",
]

log = logging.getLogger(__name__)

DIRECTIONS = ("to_drive", "to_controller")
# processing order of the kinds for one frame (a frame is first lost or kept, then changed,
# then copied, then held back or delayed)
FAULT_KINDS = ("drop", "silence", "stale", "freeze_counter", "bitflip", "wrong_dlc", "duplicate",
               "unknown_id", "reorder", "delay", "flood")
_STAGE = {kind: i for i, kind in enumerate(FAULT_KINDS)}
# what a receiver must do with a delivered frame of each kind (one tag per frame, the
# strongest wins: a bit-flipped duplicate fails its CRC)
INVALID_TAGS = ("length", "crc", "counter", "stale", "repeated", "unknown_id", "flood")
_TAG_RANK = {tag: i for i, tag in enumerate(INVALID_TAGS)}
DEFAULT_UNKNOWN_ID = 0x555
DEFAULT_FLOOD_ID = 0x000
DEFAULT_REORDER_HOLD_S = 5e-3
MAX_INJECT_PER_POLL = 5000

# Light random faults for soak runs: isolated frames, none of which may end a run.
# (A stale replay costs the receiver two frames, the replay and the next genuine one, so
# the rare ones are rarest: a replay next to another bad frame of its ID is three in a row.)
LIGHT_FAULTS = (
    "drop:rate=0.0005",
    "bitflip:rate=0.0002",
    "duplicate:rate=0.0002",
    "wrong_dlc:rate=0.0001,dlc=7",
    "stale:rate=0.00005,age=5",
    "unknown_id:rate=0.0005",
    "reorder:rate=0.0001",
    "delay:rate=0.0005,delay_s=0.0002",
)


class FaultError(ValueError):
    """A fault specification is wrong (one line naming the spec and the key)."""


@dataclass(frozen=True)
class FaultSpec:
    kind: str
    direction: str = "both"  # to_drive | to_controller | both
    ids: frozenset[int] | None = None  # None: every frame
    after_s: float = 0.0
    for_s: float = math.inf
    after_frames: int = 0
    frames: float = math.inf
    rate: float = 1.0
    burst: int = 1
    delay_s: float = 0.0
    jitter_s: float = 0.0
    copies: int = 1
    bits: int = 1
    age: int = 5
    replace: bool = False
    dlc: int = 7
    inject_id: int | None = None
    rate_hz: float = 10000.0
    block: bool = True

    def __post_init__(self) -> None:
        kind = self.kind
        if kind not in _STAGE:
            raise FaultError(f"unknown fault kind {kind!r}: use one of {', '.join(FAULT_KINDS)}")
        if self.direction not in DIRECTIONS + ("both",):
            raise FaultError(f"{kind}: dir must be to_drive, to_controller or both, not {self.direction!r}")
        if not 0.0 <= self.rate <= 1.0:
            raise FaultError(f"{kind}: rate must be in [0, 1], got {self.rate!r}")
        for name in ("after_s", "for_s", "delay_s", "jitter_s"):
            value = getattr(self, name)
            if not value >= 0.0:
                raise FaultError(f"{kind}: {name} must be >= 0, got {value!r}")
        for name, lo in (("burst", 1), ("copies", 1), ("bits", 1), ("age", 1), ("after_frames", 0)):
            value = getattr(self, name)
            if int(value) != value or value < lo:
                raise FaultError(f"{kind}: {name} must be an integer >= {lo}, got {value!r}")
        if not (self.frames >= 0):
            raise FaultError(f"{kind}: frames must be >= 0, got {self.frames!r}")
        if not 0 <= self.dlc <= 64:
            raise FaultError(f"{kind}: dlc must be in 0..64, got {self.dlc!r}")
        if kind == "flood" and not self.rate_hz > 0:
            raise FaultError(f"flood: rate_hz must be > 0, got {self.rate_hz!r}")
        if self.inject_id is not None and not 0 <= self.inject_id <= 0x1FFFFFFF:
            raise FaultError(f"{kind}: inject_id {self.inject_id!r} is not a CAN ID")

    def applies_to(self, direction: str) -> bool:
        return self.direction == "both" or self.direction == direction

    def describe(self) -> str:
        """The text form (what parse_fault reads back)."""
        parts = []
        defaults = FaultSpec(self.kind)
        for f in fields(self):
            if f.name == "kind":
                continue
            value = getattr(self, f.name)
            if value == getattr(defaults, f.name):
                continue
            key = {"direction": "dir", "ids": "id"}.get(f.name, f.name)
            if f.name == "ids":
                value = "+".join(f"0x{i:X}" for i in sorted(value))
            elif isinstance(value, bool):
                value = "1" if value else "0"
            elif f.name == "inject_id":
                value = f"0x{value:X}"
            parts.append(f"{key}={value:g}" if isinstance(value, float) else f"{key}={value}")
        return self.kind + (":" + ",".join(parts) if parts else "")


_FLOAT_KEYS = {"after_s", "for_s", "rate", "delay_s", "jitter_s", "rate_hz", "frames"}
_INT_KEYS = {"after_frames", "burst", "copies", "bits", "age", "dlc"}
_BOOL_KEYS = {"replace", "block"}


def _parse_id(text: str, codec) -> int:
    text = text.strip()
    try:
        return int(text, 0)
    except ValueError:
        pass
    if codec is None:
        from .protocol import Codec

        codec = Codec()
    try:
        return codec.frame_id(text)
    except KeyError:
        raise FaultError(f"unknown message {text!r}: use a DBC message name or an ID like 0x100") from None


def parse_fault(text: str, codec=None) -> FaultSpec:
    """'kind[:key=value,...]' -> FaultSpec (module docstring)."""
    kind, _, rest = text.strip().partition(":")
    values: dict[str, Any] = {}
    for item in filter(None, (p.strip() for p in rest.split(","))):
        key, sep, value = item.partition("=")
        key, value = key.strip(), value.strip()
        if not sep:
            raise FaultError(f"{text!r}: expected key=value, got {item!r}")
        try:
            if key == "dir":
                values["direction"] = value
            elif key in ("id", "ids"):
                values["ids"] = frozenset(_parse_id(v, codec) for v in value.split("+"))
            elif key == "inject_id":
                values["inject_id"] = _parse_id(value, codec)
            elif key in _FLOAT_KEYS:
                values[key] = float(value)
            elif key in _INT_KEYS:
                values[key] = int(value, 0)
            elif key in _BOOL_KEYS:
                values[key] = value.lower() in ("1", "true", "yes", "on")
            else:
                raise FaultError(f"{text!r}: unknown key {key!r}")
        except ValueError as exc:
            if isinstance(exc, FaultError):
                raise
            raise FaultError(f"{text!r}: {key}={value!r} is not a number") from None
    try:
        return FaultSpec(kind.strip(), **values)
    except FaultError as exc:
        raise FaultError(f"{text!r}: {exc}") from None


def parse_faults(texts: Iterable[str | FaultSpec], codec=None) -> list[FaultSpec]:
    """Specs from text (or FaultSpec) items; 'light' expands to LIGHT_FAULTS."""
    out: list[FaultSpec] = []
    for item in texts:
        if isinstance(item, FaultSpec):
            out.append(item)
        elif item.strip() == "light":
            out += [parse_fault(t, codec) for t in LIGHT_FAULTS]
        elif item.strip() in ("", "none"):
            continue
        else:
            out.append(parse_fault(item, codec))
    return out


class _Runtime:
    """Per-spec state: random generator, frame count, burst, frozen counters, held frame."""

    __slots__ = ("spec", "index", "direction", "rng", "seen", "burst_left", "frozen", "held", "emitted",
                 "affected", "t_start")

    def __init__(self, spec: FaultSpec, index: int, seed: int, direction: str) -> None:
        self.spec = spec
        self.index = index
        self.direction = direction
        self.rng = random.Random((seed * 1_000_003 + index * 7919 + 1) & 0xFFFFFFFFFFFF)
        self.seen = 0
        self.burst_left = 0
        self.frozen: dict[int, int] = {}
        self.held: tuple[float, int, bytes, str | None] | None = None
        self.emitted = 0
        self.affected = 0
        self.t_start: float | None = None


def _empty_stats() -> dict[str, Any]:
    return {"in": 0, "out": 0, "dropped": 0, "blocked": 0, "delayed": 0, "reordered": 0,
            "injected": 0, "undetectable": 0, "invalid": dict.fromkeys(INVALID_TAGS, 0), "invalid_by_id": {}}


class FaultInjector:
    """The pure fault schedule (module docstring)."""

    def __init__(self, specs: Iterable[FaultSpec | str] = (), seed: int = 0, codec=None,
                 t0_s: float | None = None) -> None:
        self.specs = parse_faults(list(specs), codec)
        self.seed = int(seed)
        self._codec = codec
        self._data_ids: dict[int, int] | None = None
        self._t0 = t0_s
        # one runtime per spec and direction: a "both" spec acts on each direction on its own
        runtimes = [_Runtime(s, i, self.seed * 2 + k, d) for i, s in enumerate(self.specs)
                    for k, d in enumerate(DIRECTIONS) if s.applies_to(d)]
        order = sorted(runtimes, key=lambda r: (_STAGE[r.spec.kind], r.index))
        self._per_direction = {d: [r for r in order if r.direction == d and r.spec.kind != "flood"]
                               for d in DIRECTIONS}
        self._floods = {d: [r for r in order if r.direction == d and r.spec.kind == "flood"] for d in DIRECTIONS}
        self._runtimes = runtimes
        self._history: dict[str, dict[int, deque]] = {d: {} for d in DIRECTIONS}
        self._queue: list[tuple] = []
        self._fifo: dict[tuple[str, int], float] = {}  # (direction, ID) -> latest release
        self._seq = 0
        self._t_in = 0.0
        self.stats: dict[str, dict[str, Any]] = {d: _empty_stats() for d in DIRECTIONS}
        self._rng = random.Random(self.seed ^ 0x5EED)

    # -- time ---------------------------------------------------------------------

    @property
    def t0_s(self) -> float | None:
        return self._t0

    def start(self, t0_s: float) -> None:
        """Set the time origin of the windows (default: the first push or poll)."""
        if self._t0 is None:
            self._t0 = float(t0_s)

    def _in_time(self, spec: FaultSpec, now_s: float) -> bool:
        t = now_s - self._t0
        return spec.after_s <= t < spec.after_s + spec.for_s

    # -- input --------------------------------------------------------------------

    def push(self, direction: str, arbitration_id: int, data, now_s: float, t_in: float | None = None) -> None:
        """A frame enters in `direction` at `now_s` (`t_in`: its arrival stamp, for
        `poll(with_times=True)`; default `now_s`)."""
        if direction not in self.stats:
            raise ValueError(f"direction must be one of {', '.join(DIRECTIONS)}, not {direction!r}")
        self.start(now_s)
        data = bytes(data)
        st = self.stats[direction]
        st["in"] += 1
        history = self._history[direction].get(arbitration_id)
        if history is None:
            history = self._history[direction][arbitration_id] = deque(maxlen=64)
        if self._blocked(direction, now_s):
            st["blocked"] += 1
            history.append(data)
            return
        self._t_in = now_s if t_in is None else t_in
        # items: [release_s, arbitration_id, data, tag]; while `genuine`, item 0 is the frame itself
        items: list[list] = [[now_s, arbitration_id, data, None]]
        genuine = True
        held_now = False
        release_after: list[_Runtime] = []
        for rt in self._per_direction[direction]:
            spec = rt.spec
            if spec.ids is not None and arbitration_id not in spec.ids:
                continue
            kind = spec.kind
            if kind == "drop" and rt.burst_left > 0:
                rt.burst_left -= 1
                rt.affected += 1
                items, genuine = [], False
                break
            if kind == "reorder" and rt.held is not None:
                release_after.append(rt)  # the held frame goes out right after this one
                continue
            if not self._in_time(spec, now_s):
                continue
            n = rt.seen  # frames counted inside the time window
            rt.seen += 1
            if not spec.after_frames <= n < spec.after_frames + spec.frames:
                continue
            if kind == "freeze_counter":  # every frame of the window; the first one keeps its counter
                if genuine:
                    items[0][2], changed = self._freeze(rt, arbitration_id, items[0][2])
                    if changed:
                        rt.affected += 1
                        if rt.t_start is None:
                            rt.t_start = now_s
                        items[0][3] = _strongest(items[0][3], "counter")
                continue
            if spec.rate < 1.0 and rt.rng.random() >= spec.rate:
                continue
            if rt.t_start is None:
                rt.t_start = now_s
            if kind in ("drop", "silence"):
                rt.affected += 1
                if kind == "drop":
                    rt.burst_left = spec.burst - 1
                items, genuine = [], False
                break
            if kind == "stale":
                if len(history) >= spec.age:
                    rt.affected += 1
                    stale = [now_s, arbitration_id, history[-spec.age], "stale"]
                    if spec.replace and genuine:
                        items[0], genuine = stale, False
                    else:
                        items.append(stale)
            elif kind == "bitflip":
                if genuine and items[0][2]:
                    flipped = items[0][2] = _flip(rt.rng, items[0][2], spec.bits)
                    rt.affected += 1
                    if self._crc_passes(arbitration_id, flipped):
                        st["undetectable"] += 1  # a receiver cannot tell: not counted as invalid
                    else:
                        items[0][3] = _strongest(items[0][3], "crc")
            elif kind == "wrong_dlc":
                if genuine and len(items[0][2]) != spec.dlc:
                    d = items[0][2]
                    items[0][2] = d[: spec.dlc] if spec.dlc < len(d) else d + bytes(spec.dlc - len(d))
                    items[0][3] = _strongest(items[0][3], "length")
                    rt.affected += 1
            elif kind == "duplicate":
                if genuine:
                    _, aid, d, tag = items[0]
                    items[1:1] = [[now_s, aid, d, _strongest(tag, "repeated")] for _ in range(spec.copies)]
                    rt.affected += spec.copies
            elif kind == "unknown_id":
                inject_id = DEFAULT_UNKNOWN_ID if spec.inject_id is None else spec.inject_id
                items.append([now_s, inject_id, rt.rng.randbytes(8), "unknown_id"])
                rt.affected += 1
                st["injected"] += 1
            elif kind == "reorder":
                if genuine:
                    _, aid, d, tag = items.pop(0)
                    rt.held = (self._t_in, aid, d, tag)
                    genuine, held_now = False, True
                    rt.affected += 1
                    st["reordered"] += 1
            elif kind == "delay":
                for item in items:
                    item[0] += spec.delay_s + (rt.rng.uniform(0.0, spec.jitter_s) if spec.jitter_s else 0.0)
                rt.affected += 1
                st["delayed"] += len(items)
        if not items and not held_now:
            st["dropped"] += 1
        history.append(data)
        last = now_s
        fifo = self._fifo
        for item in items:
            # frames of one ID keep their order (a node's transmit queue): a delayed frame
            # holds back the later ones of its ID instead of being overtaken (reorder does that)
            key = (direction, item[1])
            if item[0] < fifo.get(key, -math.inf):
                item[0] = fifo[key]
            fifo[key] = item[0]
            self._enqueue(direction, *item)
            last = max(last, item[0])
        for rt in release_after:
            _held_at, aid, d, tag = rt.held
            t_in, rt.held = rt.held[0], None
            self._enqueue(direction, last, aid, d, tag, t_in)

    def _enqueue(self, direction: str, release_s: float, arbitration_id: int, data: bytes, tag: str | None,
                 t_in: float | None = None) -> None:
        self._seq += 1
        t_in = self._t_in if t_in is None else t_in
        heapq.heappush(self._queue, (release_s, self._seq, direction, arbitration_id, data, tag, t_in))

    def _blocked(self, direction: str, now_s: float) -> bool:
        for rt in self._floods[direction]:
            if rt.spec.block and self._in_time(rt.spec, now_s):
                return True
        return False

    def _freeze(self, rt: _Runtime, arbitration_id: int, data: bytes) -> tuple[bytes, bool]:
        if len(data) < 2:
            return data, False
        data_id = self._data_id(arbitration_id)
        if data_id is None:
            return data, False
        counter = data[1] & 0x0F
        keep = rt.frozen.setdefault(arbitration_id, counter)
        if keep == counter:
            return data, False
        from .protocol.e2e import e2e_crc

        frame = bytearray(data)
        frame[1] = (frame[1] & 0xF0) | keep
        if len(frame) == 8:
            frame[0] = e2e_crc(data_id, frame)
        return bytes(frame), True

    def _crc_passes(self, arbitration_id: int, frame: bytes) -> bool:
        data_id = self._data_id(arbitration_id)
        if data_id is None or len(frame) != 8:
            return False
        from .protocol.e2e import e2e_crc

        return e2e_crc(data_id, frame) == frame[0]

    def _data_id(self, arbitration_id: int) -> int | None:
        if self._data_ids is None:
            codec = self._codec
            if codec is None:
                from .protocol import Codec

                codec = self._codec = Codec()
            self._data_ids = {codec.frame_id(n): codec.data_id(n) for n in codec.message_names}
        return self._data_ids.get(arbitration_id)

    # -- output -------------------------------------------------------------------

    def poll(self, now_s: float, with_times: bool = False) -> list[tuple]:
        """Frames due at `now_s` (delayed, held, injected), in delivery order, as
        (direction, arbitration_id, data), with `with_times` plus the frame's `t_in`."""
        self.start(now_s)
        self._t_in = now_s
        for direction in DIRECTIONS:
            for rt in self._floods[direction]:
                self._flood(rt, direction, now_s)
            for rt in self._per_direction[direction]:
                if rt.spec.kind == "reorder" and rt.held is not None:
                    hold = rt.spec.delay_s or DEFAULT_REORDER_HOLD_S
                    if now_s - rt.held[0] >= hold:
                        held_at, aid, d, tag = rt.held
                        rt.held = None
                        self._enqueue(direction, held_at + hold, aid, d, tag, held_at)
        out = []
        queue = self._queue
        while queue and queue[0][0] <= now_s:
            _release, _seq, direction, aid, data, tag, t_in = heapq.heappop(queue)
            st = self.stats[direction]
            st["out"] += 1
            if tag is not None:
                st["invalid"][tag] += 1
                by_id = st["invalid_by_id"].setdefault(f"0x{aid:03X}", {})
                by_id[tag] = by_id.get(tag, 0) + 1
            out.append((direction, aid, data, t_in) if with_times else (direction, aid, data))
        return out

    def process(self, direction: str, arbitration_id: int, data, now_s: float) -> list[tuple[str, int, bytes]]:
        """push + poll: what leaves now (in either direction)."""
        self.push(direction, arbitration_id, data, now_s)
        return self.poll(now_s)

    def _flood(self, rt: _Runtime, direction: str, now_s: float) -> None:
        """Frames at `rate_hz` over the window; a late poll catches up (at most
        MAX_INJECT_PER_POLL at once), but never beyond the window's end."""
        spec = rt.spec
        begin = self._t0 + spec.after_s
        if now_s < begin:
            return
        end = begin + spec.for_s
        if now_s < end:
            total = int((now_s - begin) * spec.rate_hz) + 1
        else:
            total = math.ceil(spec.for_s * spec.rate_hz)
        due = min(total - rt.emitted, MAX_INJECT_PER_POLL)
        if due <= 0:
            return
        if rt.t_start is None:
            rt.t_start = now_s
        inject_id = DEFAULT_FLOOD_ID if spec.inject_id is None else spec.inject_id
        payload = bytes(8)
        for _ in range(due):
            self._enqueue(direction, now_s, inject_id, payload, "flood", now_s)
        rt.emitted += due
        rt.affected += due
        self.stats[direction]["injected"] += due

    def next_event_s(self) -> float | None:
        """When `poll` has something to do next (None: only when a frame is pushed)."""
        times = []
        if self._queue:
            times.append(self._queue[0][0])
        if self._t0 is not None:
            for direction in DIRECTIONS:
                for rt in self._floods[direction]:
                    spec = rt.spec
                    begin = self._t0 + spec.after_s
                    end = begin + spec.for_s
                    t_next = begin + rt.emitted / spec.rate_hz
                    if t_next < end:
                        times.append(t_next)
                for rt in self._per_direction[direction]:
                    if rt.spec.kind == "reorder" and rt.held is not None:
                        times.append(rt.held[0] + (rt.spec.delay_s or DEFAULT_REORDER_HOLD_S))
        return min(times) if times else None

    def pending(self) -> int:
        return len(self._queue) + sum(1 for r in self._runtimes if r.held is not None)

    def summary(self) -> dict[str, Any]:
        """JSON-ready: the specs, per-spec counts and the per-direction stats."""
        return {
            "seed": self.seed,
            "faults": [{"spec": r.spec.describe(), "direction": r.direction, "matched": r.seen, "affected": r.affected,
                        "first_s": None if r.t_start is None or self._t0 is None else r.t_start - self._t0}
                       for r in self._runtimes],
            "directions": {d: {**{k: v for k, v in s.items() if k not in ("invalid", "invalid_by_id")},
                               "invalid": dict(s["invalid"]),
                               "invalid_by_id": {i: dict(t) for i, t in sorted(s["invalid_by_id"].items())}}
                           for d, s in self.stats.items()},
        }


def _strongest(tag: str | None, new: str) -> str:
    if tag is None:
        return new
    return tag if _TAG_RANK[tag] <= _TAG_RANK[new] else new


def _flip(rng: random.Random, data: bytes, bits: int) -> bytes:
    frame = bytearray(data)
    n = len(frame) * 8
    for bit in rng.sample(range(n), min(bits, n)):
        frame[bit // 8] ^= 1 << (bit % 8)
    return bytes(frame)


# ---------------------------------------------------------------------------------------
# Shells
# ---------------------------------------------------------------------------------------


class FaultyBus(can.BusABC):
    """A python-can bus that passes every frame through a FaultInjector.

    One node's view: with `role="controller"` its sends go `to_drive` and what it
    receives comes `to_controller` (`role="drive"`: the other way round). Receive
    filters are applied here (and handed to the inner bus, so SocketCAN still filters
    in the kernel), so `recv(timeout=0)` returns None only when nothing is waiting.
    Delayed sends go out on a later `send` or `recv` call (a control loop calls `recv`
    at least once a period). Received frames carry the time they were delivered.
    """

    def __init__(self, bus, faults: Iterable[FaultSpec | str] = (), *, role: str = "controller",
                 seed: int = 0, codec=None, clock=time.time, injector: FaultInjector | None = None,
                 **kwargs) -> None:
        if role not in ("controller", "drive"):
            raise ValueError(f"role must be controller or drive, not {role!r}")
        self._bus = bus
        self._clock = clock
        self.injector = injector or FaultInjector(faults, seed=seed, codec=codec)
        self.role = role
        self._send_dir = "to_drive" if role == "controller" else "to_controller"
        self._recv_dir = "to_controller" if role == "controller" else "to_drive"
        self._ready: deque = deque()
        self.channel_info = f"{getattr(bus, 'channel_info', '') or type(bus).__name__} + faults"
        self.channel = getattr(bus, "channel", None)
        super().__init__(channel=self.channel, **kwargs)

    def _apply_filters(self, filters) -> None:
        try:
            self._bus.set_filters(filters)
        except Exception:  # the inner bus may not take them; we filter here anyway
            pass

    def send(self, msg, timeout: float | None = None) -> None:
        if msg.is_error_frame or msg.is_remote_frame:
            self._bus.send(msg, timeout)
            return
        now = self._clock()
        self.injector.push(self._send_dir, msg.arbitration_id, msg.data, now)
        self._flush(now)

    def _flush(self, now: float) -> None:
        for direction, aid, data in self.injector.poll(now):
            if direction == self._send_dir:
                self._bus.send(_message(aid, data, now, is_rx=False))
            else:
                self._ready.append(_message(aid, data, now, is_rx=True, channel=self.channel))

    def _pull(self) -> None:
        from .transport import recv_pending

        for msg in recv_pending(self._bus):
            if msg.is_error_frame or msg.is_remote_frame:
                self._ready.append(msg)
            else:
                self.injector.push(self._recv_dir, msg.arbitration_id, msg.data, self._clock())

    def _recv_internal(self, timeout: float | None):
        clock = self._clock
        end = None if timeout is None else clock() + timeout
        while True:
            self._pull()
            now = clock()
            self._flush(now)
            while self._ready:
                msg = self._ready.popleft()
                if self._matches_filters(msg):
                    return msg, True
            now = clock()
            wait = 0.05 if end is None else end - now
            nxt = self.injector.next_event_s()
            if nxt is not None:
                wait = min(wait, max(0.0, nxt - now))
            if end is not None and end - now <= 0.0:
                return None, True
            msg = self._bus.recv(timeout=max(0.0, wait))
            if msg is not None:
                if msg.is_error_frame or msg.is_remote_frame:
                    self._ready.append(msg)
                else:
                    self.injector.push(self._recv_dir, msg.arbitration_id, msg.data, clock())

    def fileno(self) -> int:
        return -1  # recv(0) drains everything itself (see class docstring)

    def shutdown(self) -> None:
        if getattr(self, "_is_shutdown", False):
            return
        super().shutdown()
        self._bus.shutdown()

    @property
    def state(self):
        return self._bus.state


def _message(aid: int, data: bytes, timestamp: float, is_rx: bool, channel=None):
    return can.Message(timestamp=timestamp, arbitration_id=aid, data=data, is_extended_id=aid > 0x7FF,
                       is_fd=len(data) > 8, is_rx=is_rx, channel=channel)


def run_bridge(bus_controller, bus_drive, injector: FaultInjector, *, stop=None, duration_s: float | None = None,
               clock=time.time) -> dict[str, Any]:
    """Forward frames between the controller's bus and the drive's bus through `injector`
    until `stop()` is true or `duration_s` passed; returns forwarding statistics.

    Only frames the other side receives are forwarded (DriveCommand and diagnostics from
    the controller's bus, sensors and status from the drive's): the bridge's own frames,
    which udp_multicast loops back to it, are never forwarded again. Set the buses' receive
    filters accordingly (`bridge_filters`).
    """
    from .transport import recv_pending

    end = math.inf if duration_s is None else clock() + duration_s
    buses = {"to_drive": bus_drive, "to_controller": bus_controller}
    fds = []
    for bus in (bus_controller, bus_drive):
        try:
            fd = bus.fileno()
        except (NotImplementedError, AttributeError, OSError):
            fd = -1
        fds.append(fd if isinstance(fd, int) and fd >= 0 else -1)
    stats = {"forwarded": {d: 0 for d in DIRECTIONS}, "send_errors": 0, "bridge_latency_us": {}}
    from .session import StreamStats

    latency = StreamStats()  # frame's arrival stamp to its forwarding send, us

    def forward(now: float) -> None:
        for direction, aid, data, t_in in injector.poll(now, with_times=True):
            try:
                buses[direction].send(_message(aid, data, now, is_rx=False))
            except can.CanError as exc:
                stats["send_errors"] += 1
                if stats["send_errors"] == 1:
                    log.warning("bridge send failed: %s", exc)
                continue
            stats["forwarded"][direction] += 1
            us = (clock() - t_in) * 1e6
            latency.add(us, us)

    while (stop is None or not stop()) and clock() < end:
        got = False
        for direction, bus in (("to_drive", bus_controller), ("to_controller", bus_drive)):
            for msg in recv_pending(bus):
                got = True
                if msg.is_error_frame or msg.is_remote_frame:
                    continue
                now = clock()
                stamp = msg.timestamp if abs(msg.timestamp - now) < 1.0 else now
                injector.push(direction, msg.arbitration_id, msg.data, now, t_in=stamp)
        now = clock()
        forward(now)
        if got:
            continue
        nxt = injector.next_event_s()
        timeout = 0.01 if nxt is None else min(0.01, max(0.0, nxt - clock()))
        if fds[0] >= 0 and fds[1] >= 0:
            select.select(fds, [], [], timeout)
        else:  # a bus without a file descriptor (virtual): poll
            msg = bus_drive.recv(timeout=min(timeout, 0.0005))
            if msg is not None and not (msg.is_error_frame or msg.is_remote_frame):
                injector.push("to_controller", msg.arbitration_id, msg.data, clock())
    forward(clock())
    if latency.n:
        stats["bridge_latency_us"] = {"p50": latency.percentile(50), "p99": latency.percentile(99),
                                      "p999": latency.percentile(99.9), "max": latency.max, "frames": latency.n}
    return stats


def bridge_filters(codec) -> tuple[list[dict], list[dict]]:
    """Receive filters of the bridge: (controller's bus, drive's bus)."""
    from .protocol import CONTROLLER_SENDS, DRIVE_SENDS
    from .transport import receive_filters

    return receive_filters(CONTROLLER_SENDS, codec), receive_filters(DRIVE_SENDS, codec)
