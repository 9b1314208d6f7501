#!/usr/bin/env python3
"""What a frame of the simulated camera costs, and whether it keeps 30 frames/s with band sync.

Runs the sim camera (default rig and scene, mock pins) in real time with the
band scheduler for ``--seconds``, three times: with correct timing (every frame
lit by one band: the pre-noised fast path) and with a half-period phase
error (every frame mixed: rows composed from the bands' renders), then correct
timing again with the switching thread at normal priority and Python's
default GIL switch interval (how often it wakes too late). Prints,
per run, the median and p90 time to make one frame, frames delivered per
second, frames lost because the simulation fell behind, and the scheduler's
counters; also the medians of ``BandScheduler.process`` (LED-log lookup +
image check) per frame. Renders are cached under ``--cache`` (the first run
at 1640x1232 renders three bands, 8-15 s each).

    python scripts/bench_camera.py [--size 1640x1232] [--seconds 5] [--json]
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "daemon"))

from gpiozero.pins.mock import MockFactory  # noqa: E402

from prismdepth.runtime.bandsync import BandScheduler  # noqa: E402
from prismdepth.runtime.leds import BandLeds  # noqa: E402
from prismdepth.sim.camera import SimCamera  # noqa: E402


def run(size: tuple[int, int], seconds: float, phase_error_ns: int, cache: Path, realtime: bool = True) -> dict:
    factory = MockFactory()
    leds = BandLeds({"red": 17, "green": 27, "blue": 22}, pin_factory=factory)
    cam = SimCamera("default", "default", leds=leds, width=size[0], height=size[1], cache_dir=cache)
    t = time.perf_counter()
    cam.prepare()
    prepare_s = time.perf_counter() - t
    sched = BandScheduler(leds, phase_error_ns=phase_error_ns, realtime_priority=10 if realtime else None,
                          switch_interval_s=0.0005 if realtime else None)
    process_s = []
    frames = 0
    with cam, sched:
        sched.start()
        cam.start()
        t_start = time.monotonic()
        while time.monotonic() - t_start < seconds:
            frame = cam.read(2.0)
            t = time.perf_counter()
            sched.process(frame)
            process_s.append(time.perf_counter() - t)
            frames += 1
        elapsed = time.monotonic() - t_start
    leds.close()
    factory.reset()
    made = sorted(cam.expose_times_s)
    return {
        "size": f"{size[0]}x{size[1]}",
        "phase_error_ns": phase_error_ns,
        "realtime": bool(sched.realtime),
        "prepare_s": round(prepare_s, 2),
        "frame_ms_median": round(1e3 * statistics.median(made), 3),
        "frame_ms_p90": round(1e3 * made[int(0.9 * (len(made) - 1))], 3),
        "frames_per_s": round(frames / elapsed, 2),
        "lost_late": cam.stats["lost_late"],
        "dropped_full": cam.stats["dropped_full"],
        "composed": cam.stats["composed"],
        "process_ms_median": round(1e3 * statistics.median(process_s), 3),
        "counters": sched.counters.as_dict(),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", default="1640x1232", help="WxH (default 1640x1232)")
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--cache", type=Path, default=ROOT / "out" / "bench" / "sim-cache")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    size = tuple(int(v) for v in args.size.lower().split("x"))
    period_ns = round(1e9 / 30)
    rows = [run(size, args.seconds, 0, args.cache), run(size, args.seconds, period_ns // 2, args.cache),
            run(size, args.seconds, 0, args.cache, realtime=False)]
    if args.json:
        print(json.dumps(rows, indent=1))
        return 0
    for r in rows:
        what = "correct timing" if r["phase_error_ns"] == 0 else "phase error 1/2 period (all mixed)"
        what += ", switching thread SCHED_FIFO" if r["realtime"] else ", switching thread normal priority"
        c = r["counters"]
        print(f"{r['size']} {what}: frame {r['frame_ms_median']} ms median, {r['frame_ms_p90']} ms p90; "
              f"{r['frames_per_s']} frames/s delivered; lost (sim late) {r['lost_late']}, dropped {r['dropped_full']}, "
              f"composed {r['composed']}; process() {r['process_ms_median']} ms median; "
              f"assigned {sum(c['assigned'].values())}, mixed {c['rejected_mixed']}, "
              f"skipped late switches {c['switches_skipped_late']}, late switches {c['switches_late']}")
    ratio = rows[1]["frame_ms_median"] / max(rows[0]["frame_ms_median"], 1e-9)
    print(f"mixed / pure frame cost: {ratio:.0f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
