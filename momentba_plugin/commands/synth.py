"""`momentba synth`: render a synthetic sequence with ground truth (poses, depth, labels) to a folder."""
from __future__ import annotations

import sys


def add_arguments(parser) -> None:
    parser.add_argument("--list", action="store_true", help="print the scene names, one a line, and exit")
    parser.add_argument("--scene", help="scene name (see --list)")
    parser.add_argument("--frames", type=int, help="number of frames")
    parser.add_argument("--out", help="output folder (images/, depth/, labels/, groundtruth.txt, camera.yaml)")
    parser.add_argument("--seed", type=int, default=0, help="seed of textures, layout, trajectory and noise")
    parser.add_argument("--motion", choices=("handheld", "aggressive", "car"), help="default: the scene's own")
    parser.add_argument("--blur", type=int, default=0, help="motion-blur sub-frame samples (0: no blur)")
    parser.add_argument("--rgb", action="store_true", help="colour images (default grey)")
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--height", type=int, default=480)
    parser.add_argument("--noise", type=float, default=1.0, help="sensor noise std in grey levels")


def run(args) -> int:
    from momentba_plugin.errors import ConfigError
    from momentba_plugin.io.synthetic import write_synthetic
    from momentba_plugin.synth import render_sequence, scene_names

    if args.list:
        print("\n".join(scene_names()))
        return 0
    missing = [f"--{name}" for name in ("scene", "frames", "out") if getattr(args, name) is None]
    if missing:
        raise ConfigError(f"missing {', '.join(missing)} (or use --list)")
    render = render_sequence(args.scene, args.frames, seed=args.seed, motion=args.motion, blur=args.blur,
                             rgb=args.rgb, width=args.width, height=args.height, noise_sigma=args.noise)
    out = write_synthetic(render, args.out, progress=not args.quiet and sys.stderr.isatty())
    if not args.quiet:
        print(f"{len(render)} frames of '{args.scene}' ({render.trajectory.motion}) written to {out}")
    return 0
