"""`momentba info SEQUENCE`: format, frames, resolution, camera and ground truth of a sequence.

Reads only the index files and the first image (no frame is decoded otherwise). Ground-truth
numbers cover the frames that have a pose: their count, the time between the first and last of
them (s), and the length of the path through their camera positions (m).
"""
from __future__ import annotations

FORMAT_CHOICES = ("auto", "euroc", "tartanair", "kitti", "tum", "folder", "synthetic")


def add_arguments(parser):
    parser.add_argument("sequence", metavar="SEQUENCE",
                        help="dataset folder (format detected from its layout) or synthetic:SCENE[:frames]")
    parser.add_argument("--format", choices=FORMAT_CHOICES, default="auto", help="dataset format (default: detect)")
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of text")


def sequence_info(seq) -> dict:
    """Summary of a loaded `Sequence` as plain Python values (the `--json` object)."""
    import numpy as np

    cam = seq.camera
    valid = seq.groundtruth_valid
    groundtruth = None
    if valid.any():
        t_gt = seq.timestamps[valid]
        positions = seq.groundtruth[valid][:, :3, 3]
        groundtruth = {
            "count": int(valid.sum()),
            "span_s": float(t_gt[-1] - t_gt[0]),
            "path_length_m": float(np.linalg.norm(np.diff(positions, axis=0), axis=1).sum()),
        }
    return {
        "format": seq.format,
        "name": seq.name,
        "frames": len(seq),
        "width": int(cam.width),
        "height": int(cam.height),
        "camera": {"model": cam.model, "fx": cam.fx, "fy": cam.fy, "cx": cam.cx, "cy": cam.cy,
                   "distortion": list(cam.dist)},
        "groundtruth": groundtruth,
        "timestamps": {"first": float(seq.timestamps[0]), "last": float(seq.timestamps[-1])},
        "sources": {key: seq.extra.get(key) for key in ("camera_source", "gt_source", "timestamps_source")
                    if seq.extra.get(key) is not None},
    }


def format_info(info: dict) -> str:
    """The text form of `sequence_info`."""
    cam = info["camera"]
    dist = ", ".join(f"{d:.6g}" for d in cam["distortion"]) or "none"
    gt = info["groundtruth"]
    lines = [
        f"format            {info['format']}",
        f"name              {info['name']}",
        f"frames            {info['frames']}",
        f"resolution        {info['width']}x{info['height']}",
        f"camera            {cam['model']}  fx={cam['fx']:.6g} fy={cam['fy']:.6g} cx={cam['cx']:.6g} cy={cam['cy']:.6g}",
        f"distortion        {dist}",
        f"timestamps        {info['timestamps']['first']:.6f} .. {info['timestamps']['last']:.6f} s",
        "ground truth      " + ("none" if gt is None else
                            f"{gt['count']} of {info['frames']} frames, span {gt['span_s']:.3f} s, "
                            f"path {gt['path_length_m']:.3f} m"),
    ]
    lines += [f"{key.replace('_source', '') + ' from':18s}{value}" for key, value in info["sources"].items()]
    return "\n".join(lines)


def run(args) -> int:
    import json

    from momentba_plugin.io import load_sequence

    info = sequence_info(load_sequence(args.sequence, format=args.format))
    print(json.dumps(info, indent=2) if args.json else format_info(info))
    return 0
