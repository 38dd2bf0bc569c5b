"""A live MPEG-TS stream of rendered synthetic frames, to try and test live inputs without a camera.

``python -m streamcache_vggt.eval.synthetic_stream TARGET`` renders a deterministic camera path through a textured
room (`scene_renderer.make_sequence`), encodes it as intra-only MPEG-4 video in MPEG-TS and sends it at a fixed
frame rate to ``TARGET``: ``-`` (standard output, for a pipe), ``udp://HOST:PORT`` or ``tcp://HOST:PORT`` (connects
to a listener, retrying until it is there). ``--stall-after K`` sends ``K`` frames and then holds the connection
open without sending (a stalled source). It prints ``rendered N frames`` when it starts sending and
``sent N frames`` to standard error at the end.

Example (two shells)::

    streamcache-vggt reconstruct udp://127.0.0.1:5000 --model demo --out out/ --realtime
    python -m streamcache_vggt.eval.synthetic_stream udp://127.0.0.1:5000 --frames 300 --fps 30
"""

from __future__ import annotations

import argparse
import socket
import sys
import time
from collections.abc import Sequence
from typing import Any
from urllib.parse import urlsplit

import numpy as np

from .scene_renderer import make_sequence

CODEC = "mpeg4"  # MPEG-4 part 2: in every FFmpeg build, any frame rate; intra-only frames survive lost datagrams
CONNECT_RETRY_SECONDS = 0.1
#: A packet leaves as soon as it is muxed, and video PES packets carry their length, so that a reader's demuxer can
#: hand a PES over as soon as it has arrived (without the length it waits for the next one to start). FFmpeg's video
#: parser still holds the newest frame until the next start code: the last frame before a stall reaches the reader
#: when its read times out (`live.stream_source`).
MUXER_OPTIONS = {"flush_packets": "1", "omit_video_pes_length": "0"}


def render_frames(num_frames: int, width: int, height: int, seed: int = 0) -> np.ndarray:
    """``[N, H, W, 3]`` uint8 frames of one synthetic sequence."""
    return make_sequence(num_frames=num_frames, height=height, width=width, seed=seed).images


def _connect(host: str, port: int, timeout: float) -> socket.socket:
    """A TCP connection to a listener that may not be up yet: refused connections are retried until ``timeout``."""
    deadline = time.monotonic() + timeout
    while True:
        try:
            return socket.create_connection((host, port), timeout=timeout)
        except ConnectionRefusedError:
            if time.monotonic() > deadline:
                raise
            time.sleep(CONNECT_RETRY_SECONDS)


def _open_output(av, target: str, connect_timeout: float) -> tuple[Any, Any]:
    """``(container, connection)``: the MPEG-TS muxer writing to ``target`` (and the TCP socket it writes to)."""
    if target.startswith("tcp://"):
        address = urlsplit(target)
        if address.hostname is None or address.port is None:
            raise ValueError(f"expected tcp://HOST:PORT, got {target!r}")
        connection = _connect(address.hostname, address.port, connect_timeout)
        # Unbuffered, and the muxer flushes every packet: each frame leaves when it is encoded (a stall is a stall).
        output = connection.makefile("wb", buffering=0)
        return av.open(output, mode="w", format="mpegts", container_options=MUXER_OPTIONS), connection
    url, options = ("pipe:1", {}) if target == "-" else (target, {"pkt_size": "1316"})
    return av.open(url, mode="w", format="mpegts", container_options={**options, **MUXER_OPTIONS}), None


def send_stream(
    target: str,
    frames: np.ndarray,
    fps: float,
    stall_after: int | None = None,
    hold_seconds: float = 0.0,
    connect_timeout: float = 30.0,
) -> int:
    """Send ``frames`` (``[N, H, W, 3]`` uint8) to ``target`` at ``fps``; returns the number of frames sent.

    With ``stall_after``, only that many frames are sent, then the stream is held open ``hold_seconds`` without data.
    """
    import av

    count = len(frames) if stall_after is None else min(stall_after, len(frames))
    height, width = frames.shape[1:3]
    container, connection = _open_output(av, target, connect_timeout)
    with container:
        stream = container.add_stream(CODEC, rate=int(round(fps)))
        stream.width, stream.height, stream.pix_fmt = width, height, "yuv420p"
        stream.gop_size = 1  # intra only
        stream.bit_rate = 8_000_000
        started = time.perf_counter()
        for index in range(count):
            delay = started + index / fps - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            for packet in stream.encode(av.VideoFrame.from_ndarray(frames[index], format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
        if stall_after is not None:
            time.sleep(hold_seconds)  # connection open, nothing sent: the reader sees a stall
    if connection is not None:
        connection.close()
    return count


def write_y4m(path, frames: np.ndarray, fps: int = 10) -> None:
    """Write ``frames`` (``[N, H, W, 3]`` uint8 RGB, even ``H, W``) as a YUV4MPEG2 file (4:2:0, full-range BT.601).

    Chromium plays such a file as a fake camera (``--use-fake-device-for-media-stream
    --use-file-for-fake-video-capture=FILE.y4m``), which is how the web demo's live mode is tested.
    """
    count, height, width = frames.shape[:3]
    if height % 2 or width % 2:
        raise ValueError(f"y4m 4:2:0 frames need an even size, got {width}x{height}")
    rgb = frames.astype(np.float32)
    red, green, blue = rgb[..., 0], rgb[..., 1], rgb[..., 2]
    luma = 0.299 * red + 0.587 * green + 0.114 * blue
    chroma_u = -0.168736 * red - 0.331264 * green + 0.5 * blue + 128
    chroma_v = 0.5 * red - 0.418688 * green - 0.081312 * blue + 128

    def subsample(plane: np.ndarray) -> np.ndarray:  # 2x2 means: [N, H/2, W/2]
        return plane.reshape(count, height // 2, 2, width // 2, 2).mean(axis=(2, 4))

    planes = [luma, subsample(chroma_u), subsample(chroma_v)]
    planes = [np.clip(np.round(plane), 0, 255).astype(np.uint8) for plane in planes]
    with open(path, "wb") as file:
        file.write(f"YUV4MPEG2 W{width} H{height} F{fps}:1 Ip A1:1 C420jpeg\n".encode())
        for index in range(count):
            file.write(b"FRAME\n")
            for plane in planes:
                file.write(plane[index].tobytes())


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("target", help="'-' (standard output), udp://HOST:PORT or tcp://HOST:PORT")
    parser.add_argument("--frames", type=int, default=90, help="frames to send (default 90)")
    parser.add_argument("--fps", type=float, default=30.0, help="frames per second (default 30)")
    parser.add_argument("--width", type=int, default=128, help="frame width (default 128)")
    parser.add_argument("--height", type=int, default=96, help="frame height (default 96)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the synthetic scene (default 0)")
    parser.add_argument("--stall-after", type=int, help="send this many frames, then hold the stream without data")
    parser.add_argument("--hold", type=float, default=60.0, help="seconds to hold a stalled stream (default 60)")
    args = parser.parse_args(argv)
    if args.frames < 1 or args.fps <= 0 or args.width % 2 or args.height % 2:
        parser.error("--frames must be >= 1, --fps > 0, and --width / --height even numbers")
    frames = render_frames(args.frames, args.width, args.height, args.seed)
    print(f"rendered {len(frames)} frames: sending to {args.target}", file=sys.stderr, flush=True)
    sent = send_stream(args.target, frames, args.fps, args.stall_after, args.hold)
    print(f"sent {sent} frames", file=sys.stderr, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
