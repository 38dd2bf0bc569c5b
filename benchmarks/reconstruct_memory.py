"""Host memory of ``streamcache-vggt reconstruct`` does not grow with the video: peak RSS at 300, 1,000, 3,000 frames.

Each size runs ``reconstruct`` in its own process (a tiny model, every export on, a bounded cache) on a synthetic
video of a moving texture, and the process's peak resident set size (``ru_maxrss`` from ``wait4``) and wall time are
measured. Prints a Markdown table and the 3,000 / 300 peak-RSS ratio; exits with status 1 when it exceeds
``--max-ratio`` (default 1.10).

What stays in memory whatever the length: the model, the bounded KV cache, one frame, and at the end the point
caps of the whole-scene exports (``--max-points`` for PLY / GLB, 100,000 for COLMAP) plus the cameras (a few hundred
bytes per frame). The caps must be reached at every size for the comparison to show that nothing else grows: with
the tiny model's 56 x 42 frames (about 1,200 confident points per frame) ``--max-points 100000`` is reached after
~85 frames; with real 518 x 392 frames the default cap (1,000,000) is reached after ~10 frames.

    nice -n 10 env OMP_NUM_THREADS=1 python benchmarks/reconstruct_memory.py            # 300 / 1,000 / 3,000
    python benchmarks/reconstruct_memory.py --frames 100 300 --max-points 1000000        # other sizes / caps
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from _common import moving_texture_stream, tiny_model

HEIGHT, WIDTH = 42, 56  # the tiny model's img_size is 56: crop mode keeps 56 x 42


def well_posed_cameras(model, fov: float = 1.0):
    """The fixture model with a camera head that predicts ``fov`` radians for every frame.

    The random fixture weights predict fields of view above pi, which the COLMAP export refuses; zeroing the fov
    rows of the last pose layer (one delta per refinement iteration) makes every export succeed.
    """
    last_layer = model.camera_head.pose_branch.fc2
    with torch.no_grad():
        last_layer.weight[7:9] = 0.0
        last_layer.bias[7:9] = fov / model.config.camera_iterations
    return model


def write_video(path: Path, num_frames: int) -> None:
    import av

    with av.open(str(path), mode="w") as container:
        stream = container.add_stream("mpeg4", rate=30)
        stream.width, stream.height, stream.pix_fmt = WIDTH, HEIGHT, "yuv420p"
        for frame in moving_texture_stream(num_frames, HEIGHT, WIDTH):
            pixels = (frame[0].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
            for packet in stream.encode(av.VideoFrame.from_ndarray(pixels, format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)


def measure(video: Path, model_dir: Path, out: Path, args) -> dict:
    """One ``reconstruct`` process: its exit status, wall time (start-up and model loading included), peak RSS."""
    command = [sys.executable, "-m", "streamcache_vggt.cli.main", "reconstruct", str(video)]
    command += ["--model", str(model_dir), "--out", str(out), "--export", args.export, "--no-progress"]
    command += ["--compressor", args.compressor, "--budget", str(args.budget), "--max-points", str(args.max_points)]
    env = {**os.environ, "OMP_NUM_THREADS": str(args.threads), "MKL_NUM_THREADS": str(args.threads)}
    with tempfile.TemporaryFile("w+") as stdout, tempfile.TemporaryFile("w+") as stderr:
        started = time.perf_counter()
        process = subprocess.Popen(command, env=env, stdout=stdout, stderr=stderr, text=True)
        _, status, usage = os.wait4(process.pid, 0)  # this child's own rusage (ru_maxrss in KiB on Linux)
        elapsed = time.perf_counter() - started
        process.returncode = os.waitstatus_to_exitcode(status)
        stdout.seek(0)
        stderr.seek(0)
        return {
            "code": process.returncode,
            "seconds": elapsed,
            "rss": usage.ru_maxrss * 1024,
            "stdout": stdout.read(),
            "stderr": stderr.read(),
        }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, nargs="+", default=[300, 1000, 3000])
    parser.add_argument("--compressor", default="evict")
    parser.add_argument("--budget", type=int, default=2000, help="cache budget in tokens (about 29 frames per layer)")
    parser.add_argument("--max-points", type=int, default=100_000, help="PLY / GLB point cap passed to reconstruct")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--export", default="all", help="formats passed to reconstruct (default all)")
    parser.add_argument("--max-ratio", type=float, default=1.10, help="largest / smallest size peak-RSS ratio allowed")
    parser.add_argument("--workdir", help="keep the videos and outputs here (default: a temporary folder)")
    args = parser.parse_args(argv)

    with tempfile.TemporaryDirectory() as temporary:
        root = Path(args.workdir or temporary)
        root.mkdir(parents=True, exist_ok=True)
        model_dir = root / "model"
        well_posed_cameras(tiny_model()).save_pretrained(model_dir)
        rows = []
        for frames in sorted(args.frames):
            video = root / f"texture_{frames}.mp4"
            write_video(video, frames)
            result = measure(video, model_dir, root / f"out_{frames}", args)
            if result["code"] != 0:
                print(result["stdout"], result["stderr"], sep="\n", file=sys.stderr)
                raise SystemExit(f"reconstruct failed at {frames} frames with exit status {result['code']}")
            files = sum(1 for path in (root / f"out_{frames}").rglob("*") if path.is_file())
            rows.append((frames, result["seconds"], result["rss"], files))
            print(f"{frames} frames: {result['seconds']:.1f} s, peak RSS {result['rss'] / 2**20:.1f} MiB", flush=True)

    smallest_rss = rows[0][2]
    print()
    print(
        f"reconstruct, tiny model, {WIDTH}x{HEIGHT} video, --export {args.export}, --compressor {args.compressor} "
        f"--budget {args.budget}, --max-points {args.max_points}, {args.threads} thread(s), torch {torch.__version__}"
    )
    print()
    print("| frames | wall time (s) | frames/s (overall) | peak RSS (MiB) | RSS / RSS at first size | output files |")
    print("|---:|---:|---:|---:|---:|---:|")
    for frames, seconds, rss, files in rows:
        print(
            f"| {frames:,} | {seconds:.1f} | {frames / seconds:.1f} | {rss / 2**20:.1f} | {rss / smallest_rss:.3f} "
            f"| {files:,} |"
        )
    ratio = rows[-1][2] / smallest_rss
    print()
    print(f"peak RSS ratio {rows[-1][0]:,} / {rows[0][0]:,} frames: {ratio:.3f} (allowed <= {args.max_ratio})")
    return 0 if ratio <= args.max_ratio else 1


if __name__ == "__main__":
    sys.exit(main())
