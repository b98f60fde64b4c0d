#!/usr/bin/env python3
"""Fuzz every frame receive path; prints one JSON report and exits 1 on a finding.

    python3 tools/fuzz.py                        # 1,000,000 frames (about 40 s)
    python3 tools/fuzz.py --frames 100000 --seed 7 --json out/fuzz.json
    python3 tools/fuzz.py --logs 200              # also 200 mutated log files through the decoder

Frames go straight into the pure cores (Codec.decode with and without a checker,
ControllerSession.on_frame, DriveNode.on_frame; hil_testkit/fuzz.py says how they are made and
checked). A finding is an exception escaping a receive path, or a frame that fails the
independent oracle (bitwise CRC-8, the receiver rules of docs/protocol.md) being accepted
or acted on. `pytest -m fuzz` runs the same at one million frames.
"""
from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=1_000_000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--codec-share", type=float, default=0.3,
                    help="share of the frames through the codec alone (60 %% of them mutated); the rest go "
                         "through the two nodes (10 %% mutated or random, so the pairs reach every phase)")
    ap.add_argument("--logs", type=int, default=0, help="mutated log files through the log decoder")
    ap.add_argument("--json", metavar="OUT", help="also write the report here")
    args = ap.parse_args(argv)
    logging.disable(logging.WARNING)  # the drive logs every fault it enters
    from hil_testkit.fuzz import fuzz_all, fuzz_logs

    t0 = time.perf_counter()
    report = fuzz_all(args.frames, args.seed, codec_share=args.codec_share)
    if args.logs:
        report["logs"] = fuzz_logs(args.logs, args.seed)
        report["invalid_acted_on"] += report["logs"]["invalid_accepted"]
        report["exceptions"] += report["logs"]["exceptions"]
    report["wall_s"] = time.perf_counter() - t0
    text = json.dumps(report, indent=2)
    print(text)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(text + "\n")
    bad = report["invalid_acted_on"] or report["exceptions"] or report["accepted_invalid"]
    print(f"fuzz: {report['frames']} frames ({report['mutated_or_random']} mutated or random), "
          f"{report['acted_on']} acted on, {report['invalid_acted_on']} invalid "
          f"acted on, {report['accepted_invalid']} invalid accepted, {report['exceptions']} exceptions "
          f"({report['wall_s']:.0f} s)", file=sys.stderr)
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
