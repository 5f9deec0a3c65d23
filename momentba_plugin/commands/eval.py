"""`momentba eval CONFIG --out DIR [--workers N | --backend pool|ray [--address A]] [--root DIR]
[--repeats N] [--rotation-unit deg|rad] [--dry-run] [--force] [--no-report]`: run an experiment and
write its tables and report.

CONFIG is an experiment YAML (see `momentba_plugin.evaluation.experiment`; presets in
eval/experiments/: euroc.yaml, tartanair_hard.yaml, kitti.yaml, kitti_ablation.yaml, whose dataset
root comes from an environment variable or --root). A sequence that is not under the root is listed
and skipped. Writes DIR/<sequence>/<frontend>_<covariance>[_r<k>]/ (as `momentba run`),
DIR/results.{md,tex,csv,json}, results_tables.tex and report.html, and prints the Markdown tables:
methods as rows, each sequence's t_rel (m/frame) and r_rel (deg/frame) as columns, then Avg; the
frames tracked; the anisotropic-vs-constant change with its paired bootstrap interval. A finished
run folder (same settings) is reused unless --force. Exit status 130 when a run was interrupted.
"""
from __future__ import annotations

from pathlib import Path


def add_arguments(parser):
    parser.add_argument("config", metavar="CONFIG", help="experiment YAML (see eval/experiments/example.yaml)")
    parser.add_argument("--out", required=True, help="output folder (created)")
    parser.add_argument("--workers", type=int, default=None,
                        help="pool: run jobs in N processes (default 1: in this process); "
                             "ray: CPUs of the local Ray (default: all)")
    parser.add_argument("--backend", choices=("pool", "ray"), default="pool",
                        help="where jobs run: a local process pool (default) or Ray (extra [distributed])")
    parser.add_argument("--address", default=None,
                        help="ray: address of an existing cluster (HOST:6379 or auto; default: start a local one)")
    parser.add_argument("--root", default=None, help="dataset root the sequence paths are taken from "
                                                     "(overrides the file's 'root' and its environment variable)")
    parser.add_argument("--repeats", type=int, default=None, help="runs per cell (overrides the file's 'repeats')")
    parser.add_argument("--rotation-unit", choices=("deg", "rad"), default=None,
                        help="r_rel in deg/frame (default, the paper's) or rad/frame")
    parser.add_argument("--dry-run", action="store_true", help="print the job matrix and exit")
    parser.add_argument("--force", action="store_true", help="re-run finished run folders too")
    parser.add_argument("--no-report", action="store_true", help="write the tables only, not report.html")


def run(args) -> int:
    from momentba_plugin.errors import ConfigError
    from momentba_plugin.evaluation.experiment import load_experiment
    from momentba_plugin.evaluation.pipeline import job_matrix, run_experiment
    from momentba_plugin.evaluation.results import markdown_document, write_results

    exp = load_experiment(args.config, root=args.root)
    if args.repeats is not None:
        if args.repeats < 1:
            raise ConfigError(f"--repeats: expected an integer >= 1, got {args.repeats}")
        exp.repeats = args.repeats
    if args.rotation_unit:
        exp.rotation_unit = args.rotation_unit
    if args.dry_run:
        print(job_matrix(exp, args.out))
        return 0
    rows = run_experiment(exp, args.out, backend=args.backend, workers=args.workers, address=args.address,
                          force=args.force, quiet=args.quiet)
    rows, tables = write_results(rows, exp, args.out)
    print(markdown_document(tables))
    if not args.no_report:
        from momentba_plugin.evaluation.report import write_report

        print(f"\nreport: {write_report(Path(args.out), rows, tables)}")
    return 0 if all(r["status"] == "finished" for r in rows) else 130
