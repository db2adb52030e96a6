"""An episode's video as a small looping GIF, for a page or the README.

    python clients/eval.py --env Walker2d-v5 --steps 1 --episodes 1 --record-video runs/video
    python -m tools.episode_gif runs/video/rl-video-episode-0.mp4 --out docs/figures/walker2d.gif

Takes the first ``--seconds`` of the video at ``--fps`` frames per second, scaled to
``--width`` pixels wide, and writes the GIF whole or not at all (a temporary file renamed
over ``--out``). (``clients/eval.py`` renders headless with ``MUJOCO_GL=egl`` by default.)
"""

from __future__ import annotations

import argparse
import io
import sys
from pathlib import Path

from envs import UsageError
from training.run.files import atomic_write_bytes

# Bounds of a GIF for a page: an episode is 8-20 s, a page wants a few hundred pixels.
MAX_SECONDS, MAX_FPS, MAX_WIDTH = 600.0, 60, 4096


def episode_gif(video: Path, seconds: float, fps: int, width: int) -> tuple[bytes, int]:
    """The GIF's bytes and its number of frames: the video's first ``seconds`` at ``fps``,
    ``width`` pixels wide (the height keeps the aspect ratio)."""
    from moviepy import VideoFileClip
    from PIL import Image

    if not video.is_file():
        raise UsageError(f"{video}: no such video file")
    try:
        clip = VideoFileClip(str(video), audio=False)
    except (OSError, KeyError, IndexError) as exc:  # moviepy's errors for a file that is not a video
        lines = [line.strip() for line in str(exc).splitlines() if line.strip().strip(")")]
        raise UsageError(f"{video}: not a readable video ({lines[-1] if lines else type(exc).__name__})") from None
    with clip:
        end = min(seconds, clip.duration)
        frames = []
        for frame in clip.subclipped(0, end).iter_frames(fps=fps):
            image = Image.fromarray(frame)
            height = max(1, round(image.height * width / image.width))
            frames.append(image.resize((width, height), Image.LANCZOS))
    if not frames:
        raise UsageError(f"{video}: no frame in its first {seconds:g} s")
    out = io.BytesIO()
    frames[0].save(out, format="GIF", save_all=True, append_images=frames[1:], duration=round(1000 / fps), loop=0)
    return out.getvalue(), len(frames)


def main(argv: list[str] | None = None) -> int:
    """Entry point: a missing or unreadable video, or a bad flag, prints one line and exits 2."""
    p = argparse.ArgumentParser(prog="python -m tools.episode_gif", description=__doc__.split("\n\n")[0])
    p.add_argument("video", type=Path, help="an episode's video (mp4), as clients/eval.py --record-video writes")
    p.add_argument("--out", type=Path, required=True, help="the GIF to write")
    p.add_argument("--seconds", type=float, default=8.0, help="the first this many seconds of the video")
    p.add_argument("--fps", type=int, default=15, help="frames per second of the GIF")
    p.add_argument("--width", type=int, default=240, help="width in pixels (the height follows)")
    args = p.parse_args(argv)
    try:
        if not (0 < args.seconds <= MAX_SECONDS and 1 <= args.fps <= MAX_FPS and 16 <= args.width <= MAX_WIDTH):
            bounds = f"--seconds must be in (0, {MAX_SECONDS:g}], --fps from 1 to {MAX_FPS}"
            raise UsageError(f"{bounds} and --width from 16 to {MAX_WIDTH}")
        if not args.out.parent.is_dir():
            raise UsageError(f"--out {args.out}: the folder {args.out.parent} does not exist")
        if args.out.is_dir():
            raise UsageError(f"--out {args.out} is a folder; name the GIF file")
        data, frames = episode_gif(args.video, args.seconds, args.fps, args.width)
        try:
            atomic_write_bytes(args.out, data)
        except OSError as exc:
            raise UsageError(f"cannot write {args.out}: {exc.strerror or exc}") from None
    except UsageError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {args.out}: {frames} frames at {args.fps} fps, {len(data) / 1e6:.2f} MB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
