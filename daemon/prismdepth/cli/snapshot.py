"""``prismdepth snapshot``: ask a running daemon for its info and one fused cycle, and save them."""


from __future__ import annotations

import json
import math
import queue
from pathlib import Path
from typing import Any

import zenoh

from ..errors import ZenohError
from ..formats.wire import decode_points
from ..runtime.outlet import Keys, ZenohSettings, open_session
from .echo import draw_points

__all__ = ["snapshot"]

def _query_info(session: zenoh.Session, key: str, timeout_s: float) -> dict[str, Any] | None:
    """The first ``info`` reply that is a JSON object, or None."""
    for reply in session.get(key, timeout=timeout_s):
        if reply.ok is None:
            continue
        try:
            info = json.loads(reply.ok.payload.to_bytes())
        except ValueError:
            continue
        if isinstance(info, dict):
            return info
    return None


def _frame_size(info: dict[str, Any] | None) -> tuple[int, int] | None:
    """``tables.image`` (width, height) of an ``info`` reply, or None."""
    try:
        image = info["tables"]["image"]
        return int(image["width"]), int(image["height"])
    except (KeyError, TypeError, ValueError):
        return None


def _calibrated_z_range(info: dict[str, Any]) -> tuple[float, float] | None:
    """The tables' calibrated distances from an ``info`` reply, or None.

    ``tables.json`` stores ``z_mm`` as ``{"min": ..., "max": ..., "values": [...]}``
    (what ``info`` forwards); a bare list of distances is accepted too.
    """
    z_cal = (info.get("tables") or {}).get("z_mm") if isinstance(info, dict) else None
    try:
        if isinstance(z_cal, dict):
            lo, hi = z_cal.get("min"), z_cal.get("max")
            if lo is None or hi is None:
                values = [float(v) for v in z_cal.get("values") or []]
                lo, hi = (min(values), max(values)) if values else (None, None)
        elif isinstance(z_cal, list) and z_cal:
            lo, hi = min(map(float, z_cal)), max(map(float, z_cal))
        else:
            return None
        lo, hi = float(lo), float(hi)
    except (TypeError, ValueError):
        return None
    return (lo, hi) if math.isfinite(lo) and math.isfinite(hi) and hi > lo else None


def snapshot(settings: ZenohSettings, out: str | Path, *, device: str = "*", size: tuple[int, int] | None = None,
             z_range_mm: tuple[float, float] | None = None, timeout_s: float = 5.0) -> dict[str, Any]:
    """Wait for the next fused points message and draw it to the PNG ``out``; returns what was drawn.

    The frame size comes from ``size`` or else from the device's ``info``
    (``tables.image``); the colour scale from ``z_range_mm``, else the
    tables' calibrated distances, else the points' own range.
    """
    import cv2

    out = Path(out)
    if out.suffix.lower() != ".png":
        raise ZenohError(f"--out {out}: expected a file name ending in .png")
    keys = Keys(settings.prefix, device)
    inbox: queue.SimpleQueue = queue.SimpleQueue()
    session = open_session(settings)
    try:
        sub = session.declare_subscriber(keys.points(), lambda s: inbox.put((str(s.key_expr), s.payload.to_bytes())))
        try:
            key, data = inbox.get(timeout=timeout_s)
        except queue.Empty:
            raise ZenohError(f"no points message on {keys.points()} within {timeout_s:g} s; is the daemon running "
                             "and reachable (--connect/--listen, --device), and is it publishing?") from None
        while True:  # the latest one, if more came meanwhile
            try:
                key, data = inbox.get_nowait()
            except queue.Empty:
                break
        sub.undeclare()
        msg = decode_points(data)
        dev = keys.device_of(key)
        info_key = Keys(settings.prefix, dev).info
        # The info gives the frame size and the colour scale: asked for unless both were given.
        info = _query_info(session, info_key, min(timeout_s, 3.0)) if size is None or z_range_mm is None else None
        frame = size if size is not None else _frame_size(info)
    finally:
        session.close()
    if frame is None:
        raise ZenohError(f"the frame size is not known: no usable reply from {info_key} (expected "
                         "tables.image.width/height); pass --size WIDTHxHEIGHT")
    if z_range_mm is None and info is not None:
        z_range_mm = _calibrated_z_range(info)
    title = f"{dev}  seq {msg.seq}  {msg.count} points  {'fused' if msg.fused else msg.band}"
    img = draw_points(msg, frame[0], frame[1], z_range_mm, title)
    try:
        written = cv2.imwrite(str(out), img)
    except cv2.error:
        written = False
    if not written:
        raise ZenohError(f"{out}: could not write the PNG; does its folder exist and is it writable?")
    return {"out": str(out), "key": key, "device": dev, "seq": msg.seq, "count": msg.count,
            "frame": frame, "z_range_mm": z_range_mm}
