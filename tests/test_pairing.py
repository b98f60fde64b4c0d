"""One sample pairing (issue 12): link `ehs` and the log trace pair the same frames into the
same samples through `ehs_hil.links.pairing`, with the same counters."""

from __future__ import annotations

import can
import pytest

from ehs_hil.links import DriveSample, LinkConfig
from ehs_hil.links.ehs import EhsLink
from ehs_hil.links.pairing import SamplePairer, index_advance
from ehs_hil.logs.decode import decode_frames
from ehs_hil.logs.trace import trace_from_log
from ehs_hil.protocol import (
    Codec,
    Command,
    DriveCommand,
    DriveState,
    DriveStatus,
    E2ESession,
    PlantState,
    PositionFeedback,
    PressureFeedback,
    SessionAnswer,
    SessionResult,
    control_word,
    sample_echo_for,
)

SESSION = 7
T0 = 1700000000.0


def _pos(i: int) -> PositionFeedback:
    return PositionFeedback(position_m=i * 1e-4, sample_index=i)


def _press(i: int) -> PressureFeedback:
    return PressureFeedback(p1_pa=1e6 + i * 1e4, p2_pa=2e6 - i * 1e4, ps_pa=2.1e7)


# The drive's frames after the session opened: samples 1..3; sample 3 re-sent (a repeat,
# stale); sample 4's PressureFeedback lost; sample 6 out of order (pressure before
# position); 7 and 8 normal. By the rule: samples 1, 2, 3, 5, 7, 8; stale 1; lost 2
# (4 and 6); unpaired 3 (position 4, the early pressure 6, position 6).
SEQUENCE = [_pos(1), _press(1), _pos(2), _press(2), _pos(3), _press(3), _pos(3), _press(3),
            _pos(4), _pos(5), _press(5), _press(6), _pos(6), _pos(7), _press(7), _pos(8), _press(8)]
EXPECTED = [1, 2, 3, 5, 7, 8]


def _frames(sequence=SEQUENCE, corrupt=()):
    """(arbitration id, data, t, is_rx) as the controller's log holds them, and the link;
    the frames of `sequence` at the positions in `corrupt` with a wrong CRC."""
    codec = Codec()
    link = EhsLink(LinkConfig(1e-3, "lockstep", session_id=SESSION), codec)
    drive = E2ESession.drive(codec)
    ctrl = E2ESession.controller(codec)
    kind, fingerprint = link.identity.wire
    link.session_request(T0)  # the link asked (its frame is not needed here)
    status = DriveStatus(0, 0, DriveState.ACTIVE, 0.0, 0, SESSION)
    head = [SessionAnswer(SESSION, SessionResult.ACCEPTED, PlantState.FRESH, fingerprint, kind), status]
    out = []
    t = T0
    for n, rec in enumerate(head + list(sequence)):
        t += 1e-4
        aid, data = drive.encode(rec)
        if n - len(head) in corrupt:
            data = bytes([data[0] ^ 0xFF]) + data[1:]
        out.append((aid, data, t, True))
        if isinstance(rec, PressureFeedback):  # the controller answers every sample
            t += 1e-4
            cmd = DriveCommand(control_word(Command.ENABLE_ACTIVE), 0.0, sample_echo_for(1), SESSION)
            out.append((*ctrl.encode(cmd), t, False))
    return link, out


def _both_paths(frames, link):
    """The link path (the link's DriveSamples, then the session's new-index rule) and the
    log path (the same frames in a log, decoded, traced)."""
    samples = [ev for aid, data, t, rx in frames if rx for ev in link.on_frame(aid, data, t)
               if isinstance(ev, DriveSample)]
    sequence = SamplePairer()
    new = [s for s in samples if sequence.advance(s.index) is not None]
    msgs = [can.Message(timestamp=t, arbitration_id=aid, data=data, is_extended_id=False, is_rx=rx,
                        channel="vcan0") for aid, data, t, rx in frames]
    return samples, sequence, new, trace_from_log(decode_frames(msgs), t0_sample_index=1)


def test_the_link_and_the_log_pair_the_same_samples():
    link, frames = _frames()
    samples, sequence, new, tr = _both_paths(frames, link)
    assert len(samples) == 7  # the re-send is paired too; the session calls it stale

    assert [s.index for s in new] == EXPECTED
    assert [int(i) for i in tr.columns["sample_index"]] == EXPECTED
    for s, x, p1, p2 in zip(new, tr.columns["position_m"], tr.columns["p1_pa"], tr.columns["p2_pa"]):
        assert (s.position_m, s.p1_pa, s.p2_pa) == (x, p1, p2)
        assert s.p1_pa == pytest.approx(1e6 + s.index * 1e4)  # paired with its own pressure
    assert link.counters()["unpaired_frames"] == tr.counters["unpaired_frames"] == 3
    assert (sequence.stale_samples, sequence.lost_samples) == (tr.counters["stale_samples"],
                                                               tr.counters["lost_samples"]) == (1, 2)


def test_a_rejected_pressure_feedback_drops_the_waiting_position_on_both_paths():
    seq = [_pos(1), _press(1), _pos(2), _press(2), _pos(3), _press(3), _pos(4), _press(4)]
    link, frames = _frames(seq, corrupt={3})  # sample 2's PressureFeedback fails its CRC
    samples, sequence, new, tr = _both_paths(frames, link)
    assert [s.index for s in new] == [int(i) for i in tr.columns["sample_index"]] == [1, 3, 4]
    assert link.counters()["rejected_frames"] == 1
    # position 2 was dropped with its pressure, not left waiting to be counted unpaired
    assert link.counters()["unpaired_frames"] == tr.counters["unpaired_frames"] == 0
    assert sequence.lost_samples == tr.counters["lost_samples"] == 1


def test_pairer_rules():
    p: SamplePairer[str, str] = SamplePairer()
    assert p.pressure("q0") is None and p.unpaired_frames == 1
    p.position("a", 1.0)
    p.position("b", 2.0)  # replaces a
    got = p.pressure("q", 3.0)
    assert (got.position, got.pressure, got.position_arrival_s, got.pressure_arrival_s) == ("b", "q", 2.0, 3.0)
    assert p.unpaired_frames == 2 and not p.waiting
    p.position("c")
    p.pressure_rejected()  # the sample is not received
    assert not p.waiting and p.pressure("r") is None and p.unpaired_frames == 3
    assert index_advance(None, 5) == 1
    assert index_advance(65535, 0) == 1 and index_advance(65535, 2) == 3  # wraps at 16 bits
    assert index_advance(5, 5) is None and index_advance(5, 4) is None
    assert index_advance(0, 32768) == 32768 and index_advance(0, 32769) is None
    assert p.advance(10) == 1 and p.advance(13, count_lost=False) == 3 and p.lost_samples == 0
    assert p.advance(15) == 2 and p.lost_samples == 1 and p.advance(15) is None and p.stale_samples == 1
    p.reset()
    assert p.last_index is None and p.advance(3) == 1
