"""``python -m kbr.eval.synth {clips,clip,corridor} OUT``: write the rendered demo inputs."""

from __future__ import annotations

import argparse
from pathlib import Path


def main(argv: list[str] | None = None) -> None:
    """Parse the command line and write what it asks for; prints the written manifest or clip path.

    Args:
        argv: arguments without the program name (default: ``sys.argv[1:]``).
    """
    parser = argparse.ArgumentParser(prog="python -m kbr.eval.synth",
                                     description="Write the rendered inputs of the bundled demo.")
    sub = parser.add_subparsers(dest="cmd", required=True)
    clips = sub.add_parser("clips", help="write the demo clips, a tour and their manifests (demo.csv, "
                           "cribstv_demo.csv)")
    clips.add_argument("out", type=Path)
    clip = sub.add_parser("clip", help="render one clip")
    clip.add_argument("out", type=Path)
    clip.add_argument("--fps", type=float, default=30)
    clip.add_argument("--duration", type=float, default=60)
    clip.add_argument("--size", default="1280x720")
    corridor = sub.add_parser("corridor", help="write the corridor clip with exact depth and corridor.csv")
    corridor.add_argument("out", type=Path)
    corridor.add_argument("--frames", type=int, default=300)
    args = parser.parse_args(argv)
    if args.cmd == "clips":
        from kbr.eval.synth.clips import write_demo

        print(write_demo(args.out))
    elif args.cmd == "clip":
        from kbr.eval.synth.clips import render_video

        w, h = (int(v) for v in args.size.split("x"))
        print(render_video(args.out, fps=args.fps, duration_s=args.duration, size=(w, h), gop=60).path)
    else:
        from kbr.eval.synth.corridor import write_fixture

        print(write_fixture(args.out, args.frames)[0])


if __name__ == "__main__":
    main()
