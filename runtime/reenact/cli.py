"""``dwg-reenact``: put an avatar in place of the person tracked in a video (CPU).

    dwg-reenact AVATAR.usdz VIDEO TRACK -o out.mp4 [--background CLEAN.mp4] [--masks MASKS]
                [--person auto|N] [--layer out_rgba/] [--start S --end E] [--clip NAME]

TRACK: a dwg track .npz, a Motion-X ReEnact motion JSON (or the zip with --clip), a SMPLer-X
output folder or a TRAM output folder (its masks.npy is used as --masks when present). The output
keeps the video's frame rate and audio; an odd frame size is padded by one pixel for H.264 (said in
a note). --start/--end: the video frames [S, E) the track covers (track frame k = video frame S + k);
only those are written. Bad input ends with one line on stderr and exit status 2; no output is left.
Decoding and encoding run on threads of their own (``--ahead`` frames queued each way, through
``dwg.runtime.pipeline``), overlapping posing, splatting and compositing on the calling thread.
This module parses and opens the inputs; ``dwg.runtime.reenact.reenact`` does the work.
"""
from __future__ import annotations

import os
import sys
import time
from fractions import Fraction

from dwg.usd.cli import ArgumentParser, run_cli
from dwg.usd.errors import DwgError
from dwg.usd.files import check_output


class ReenactError(DwgError):
    """A command-line option or input is unusable (the message names it and the fix)."""


def build_parser() -> ArgumentParser:
    p = ArgumentParser(prog="dwg-reenact", description="Put a dwg avatar into a video in place of a tracked person.")
    p.add_argument("avatar", help="avatar .usdz")
    p.add_argument("video", help="the source video")
    p.add_argument("track", help="dwg track .npz, Motion-X ReEnact JSON/zip, SMPLer-X or TRAM output folder")
    p.add_argument("-o", "--output", required=True, help="output .mp4 (H.264, the source's audio copied)")
    p.add_argument("--background", default=None, help="a person-free video of the same frames (clean plate)")
    p.add_argument("--masks", default=None, help="person masks: a PNG folder, a mask video or TRAM's masks.npy")
    p.add_argument("--person", default="auto", help="SMPLer-X box id / TRAM track number to follow (default auto)")
    p.add_argument("--clip", default=None, help="Motion-X ReEnact zip: the clip (category/name)")
    p.add_argument("--layer", default=None, help="also write the avatar alone as straight-alpha RGBA PNGs here")
    p.add_argument("--start", type=int, default=None, help="first video frame the track covers")
    p.add_argument("--end", type=int, default=None, help="video frame after the last one the track covers")
    p.add_argument("--chunk", type=int, default=8, help="frames posed per graph call")
    p.add_argument("--threads", type=int, default=None, help="onnxruntime intra-op threads")
    p.add_argument("--ahead", type=int, default=2,
                   help="frames decoded and encoded ahead, each on a thread of its own (0: one thread does all)")
    p.add_argument("--quiet", action="store_true", help="no notes")
    return p


def _mask_source(path, width, height):
    from dwg.runtime.reenact.removal import read_mask_folder, read_mask_video
    from dwg.runtime.reenact.rle import read_rle_masks

    if os.path.isdir(path):
        return read_mask_folder(path, width, height)
    if not os.path.isfile(path):
        raise ReenactError.at(path, "--masks", "does not exist", "pass a PNG folder, a mask video or TRAM's masks.npy")
    with open(path, "rb") as f:
        magic = f.read(6)
    if magic == b"\x93NUMPY":
        return read_rle_masks(path, width, height)
    return read_mask_video(path, width, height)


def _skip(it, n):
    it = iter(it)
    for _ in range(n):
        next(it, None)
    return it


def _count_frames(path, what):
    """Frames of a video whose container does not say, by demuxing (no decode)."""
    import av
    with av.open(path) as c:
        return sum(1 for p in c.demux(c.streams.video[0]) if p.size)


def run(args, out=sys.stderr) -> dict:
    """Run ``dwg-reenact`` for parsed ``args``; return per-stage seconds and the frame count."""
    from dwg.runtime.avatar import Avatar
    from dwg.runtime.pipeline import SinkThread, prefetched
    from dwg.runtime.player import to_sinks
    from dwg.runtime.reenact.composite import RgbaPngWriter
    from dwg.runtime.reenact.readers import load_track, tram_masks
    from dwg.runtime.reenact.reenact import _timed, reenact
    from dwg.runtime.reenact.videoio import AudioMp4Writer, VideoReader, even_size, fit_even

    inputs = [args.avatar, args.video, args.track, args.background, args.masks]
    check_output(args.output, field="-o/--output", inputs=inputs, error=ReenactError)
    if args.layer:
        check_output(args.layer, field="--layer", inputs=inputs, folder=True, error=ReenactError)
    if args.chunk <= 0:
        raise ReenactError.at("dwg-reenact", "--chunk", f"{args.chunk} is not positive", "pass a positive number")
    if args.ahead < 0:
        raise ReenactError.at("dwg-reenact", "--ahead", f"{args.ahead} is negative", "pass 0 or more frames")
    person = args.person if args.person == "auto" else _int(args.person, "--person")
    track = load_track(args.track, clip=args.clip, person=person)
    notes = list(track.notes)
    masks_path = args.masks
    if args.background and masks_path:  # the clean plate is shown as is: no removal, no masks
        notes.append("--masks: not read, --background shows the clean plate where the person stood")
        masks_path = None
    if masks_path is None and not args.background and os.path.isdir(args.track) and tram_masks(args.track):
        masks_path = tram_masks(args.track)
        notes.append(f"masks: using TRAM's {masks_path}")
    with VideoReader(args.video) as r:
        W, H, fps, start_time = r.width, r.height, r.fps, r.start_time
        total = r.num_frames
    total = total or _count_frames(args.video, "VIDEO")
    S = 0 if args.start is None else args.start
    E = total if args.end is None else args.end
    if not 0 <= S < E <= total:
        raise ReenactError.at(args.video, "--start/--end", f"[{S}, {E}) is not a range of its {total} frames",
                              f"pass 0 <= S < E <= {total}")
    n = E - S
    track.check_video(n, "VIDEO" if (S, E) == (0, total) else f"VIDEO frames [{S}, {E})")
    if args.background:
        with VideoReader(args.background, what="--background") as b:
            if (b.width, b.height) != (W, H):
                raise ReenactError.at(args.background, "--background", f"frame size {b.width}x{b.height} differs "
                                      f"from the video's {W}x{H}", "pass the clean plate of the same video")
            bn = b.num_frames or _count_frames(args.background, "--background")
        if bn < E:
            raise ReenactError.at(args.background, "--background", f"{bn} frames, the video needs {E}",
                                  "pass a frame-aligned clean plate of the whole video")
    avatar = Avatar.load(args.avatar, threads=args.threads)
    W2, H2, size_note = even_size(W, H)
    if size_note:
        notes.append(size_note)

    timings = {}

    def decoded(path, what):
        """Frames [S, E) of a video, decoded on a thread of their own with --ahead (its seconds:
        timings["decode_thread"]; timings["decode"] is then the time the loop waited for them)."""
        if not args.ahead:
            return _frames(path, what, S, n)
        return prefetched(_timed(_frames(path, what, S, n), timings, "decode_thread"), args.ahead)

    def frames():
        return decoded(args.video, "VIDEO")

    backgrounds = decoded(args.background, "--background") if args.background else None
    masks = _skip(_mask_source(masks_path, W, H), S) if masks_path else None
    sinks = []
    layer_thread = None
    t0 = time.perf_counter()
    try:
        writer = AudioMp4Writer(args.output, W2, H2, fps, audio_from=args.video,
                                audio_start=start_time + float(S / Fraction(fps)))
        sinks.append(writer)
        layer = RgbaPngWriter(args.layer) if args.layer else None
        if layer is not None:
            sinks.append(layer)
            if args.ahead:  # the layer's PNGs are written on a thread of their own too
                layer_thread = SinkThread([layer], args.ahead)
        layer_sink = _Queued(layer_thread) if layer_thread is not None else layer

        def composited():
            for frame in reenact(avatar, track, frames, (W, H), num_frames=n, backgrounds=backgrounds,
                                 masks=masks, layer=layer_sink, chunk=args.chunk, timings=timings, notes=notes):
                yield fit_even(frame)

        # the encoder on its own thread with --ahead; the writer closed (published) at the end
        timings["encode"], count = to_sinks(composited, [writer], encode_ahead=args.ahead)
        t = time.perf_counter()
        if layer_thread is not None:
            layer_thread.finish()
        elif layer is not None:
            layer.close()
        timings["layer"] = (time.perf_counter() - t) + (layer_thread.encode if layer_thread is not None else 0.0)
    except BaseException as e:  # nothing half-written is left: the outputs are aborted, then the error goes on
        if layer_thread is not None:
            layer_thread.abandon()
        for s in sinks:
            s.abort()
        if isinstance(e, ValueError) and not isinstance(e, DwgError):
            raise ReenactError(f"{args.video}: {e}") from None
        raise
    if not args.quiet:
        for note in notes:
            print(f"dwg-reenact: note: {note}", file=out)
    timings.update({k: avatar.timings[k] for k in ("deformation", "skinning", "splat")}, frames=count,
                   wall=time.perf_counter() - t0)
    return timings


class _Queued:
    """A sink whose write() queues the item for a :class:`~dwg.runtime.pipeline.SinkThread`."""

    def __init__(self, thread):
        self.write = thread.put


def _int(value, flag):
    try:
        return int(value)
    except ValueError:
        raise ReenactError.at("dwg-reenact", flag, f"{value!r} is neither auto nor a number", "pass auto or N") from None


def _frames(path, what, start, n):
    """Frames [start, start + n) of a video, decoded as they are taken (a VideoError when it has fewer)."""
    from dwg.runtime.reenact.videoio import VideoReader
    from dwg.runtime.video import VideoError

    with VideoReader(path, what=what) as r:
        k = 0
        for i, f in enumerate(r):
            if i < start:
                continue
            if k == n:
                return
            yield f
            k += 1
    if k < n:
        raise VideoError(f"{path}: {what}: decoded only {start + k} frames, {start + n} needed; re-encode the video")


def main(argv=None) -> int:
    """``dwg-reenact``: exit 0, or 2 with one line for bad input (see :func:`dwg.usd.cli.run_cli`)."""
    return run_cli("dwg-reenact", lambda a: run(build_parser().parse_args(a)) and None, argv)

if __name__ == "__main__":
    sys.exit(main())
