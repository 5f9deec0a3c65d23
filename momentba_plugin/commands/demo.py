"""`momentba demo [--out DIR]`: render a synthetic sequence with edges and repetitive texture (the
'hospital' scene: blank walls, door frames, tiled floor), run the VO with constant, isotropic and
anisotropic covariances on the same frames, print the RPE table (t_rel m/frame, r_rel deg/frame,
Sim(3) alignment, delta 1) and write a trajectory plot (DIR/trajectories.png) and DIR/results.json.
"""
from __future__ import annotations

MODES = ("constant", "isotropic", "anisotropic")


def add_arguments(parser):
    parser.add_argument("--out", default="demo_out", help="output folder (default demo_out)")
    parser.add_argument("--scene", default="hospital", help="synthetic scene (default hospital)")
    parser.add_argument("--frames", type=int, default=60, help="frames to render (default 60)")
    parser.add_argument("--seed", type=int, default=0, help="scene / trajectory seed (default 0)")
    parser.add_argument("--frontend", choices=("ncc", "learned", "orb"), default="ncc",
                        help="front-end (default ncc)")
    parser.add_argument("--features", type=int, default=300, help="features tracked (default 300)")


def rendered_sequence(scene: str, frames: int, seed: int, quiet: bool):
    """The synthetic sequence with every frame rendered once, so that all runs read the same images."""
    from tqdm import tqdm

    from momentba_plugin.io.synthetic import sequence_from_render
    from momentba_plugin.synth import render_sequence

    seq = sequence_from_render(render_sequence(scene, frames, seed=seed), f"synthetic:{scene}:{frames}:{seed}")
    cached = [seq.loader(i) for i in tqdm(range(frames), desc="rendering", disable=quiet, unit="frame")]
    seq.loader = cached.__getitem__
    return seq


def format_table(rows: dict) -> str:
    """Markdown table of {mode: evaluate_run result}."""
    lines = ["| covariance | frames tracked | t_rel (m/frame) | r_rel (deg/frame) | ATE (m) | fps |",
             "| --- | --- | --- | --- | --- | --- |"]
    for mode, r in rows.items():
        def fmt(v, spec):
            return "n/a" if v is None else format(v, spec)
        lines.append(f"| {mode} | {r['frames_tracked']}/{r['frames_total']} | {fmt(r['t_rel'], '.5f')} | "
                     f"{fmt(r['r_rel'], '.4f')} | {fmt(r['ate'], '.4f')} | {fmt(r['fps'], '.1f')} |")
    return "\n".join(lines)


def plot_trajectories(sequence, out_dir, modes, path) -> None:
    """Top view (world x-y) of the ground truth and each run, Sim(3)-aligned to the ground truth."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from momentba_plugin.metrics import align_trajectory
    from momentba_plugin.vo.evaluation import load_run

    fig, ax = plt.subplots(figsize=(6, 5))
    gt = sequence.groundtruth
    ax.plot(gt[:, 0, 3], gt[:, 1, 3], "k-", lw=2, label="ground truth")
    for mode in modes:
        _, T, idx = load_run(out_dir / mode)
        if len(idx) < 3:
            continue
        aligned, _, _, _ = align_trajectory(gt[idx], T, "sim3")
        ax.plot(aligned[:, 0, 3], aligned[:, 1, 3], "-", lw=1, label=mode)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend()
    ax.set_title(f"{sequence.name}: Sim(3)-aligned trajectories")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def run(args) -> int:
    import json
    from pathlib import Path

    from momentba_plugin.errors import ConfigError
    from momentba_plugin.vo.config import VOConfig, config_from_dict
    from momentba_plugin.vo.evaluation import evaluate_run
    from momentba_plugin.vo.runner import run_sequence

    if args.frames < 10:
        raise ConfigError(f"--frames: expected at least 10 frames for a meaningful run, got {args.frames}")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    seq = rendered_sequence(args.scene, args.frames, args.seed, args.quiet)
    base = config_from_dict({"frontend": {"kind": args.frontend, "num_features": args.features}})
    rows = {}
    for mode in MODES:
        cfg: VOConfig = base.with_frontend(None, mode)
        run_sequence(seq, out / mode, cfg, quiet=args.quiet,
                     settings={"sequence": seq.name, "frontend": args.frontend, "covariance": mode})
        rows[mode] = evaluate_run(seq, out / mode)
    table = format_table(rows)
    print(f"\n{seq.name}, front-end {args.frontend}, {args.features} features; RPE delta 1, Sim(3) aligned\n")
    print(table)
    plot_trajectories(seq, out, MODES, out / "trajectories.png")
    (out / "results.json").write_text(json.dumps({"sequence": seq.name, "frontend": args.frontend, "rows": rows},
                                                 indent=1, default=float))
    print(f"\nwrote {out / 'trajectories.png'} and {out / 'results.json'}")
    return 0
