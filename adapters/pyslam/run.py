"""Run pyslam's monocular SLAM headless on a dataset folder, with MomentBA's front-end and local BA
(``--frontend ncc|learned``) or pyslam's own ORB2 (``--frontend orb2``), and write a TUM trajectory.

    source $PYSLAM_HOME/env.sh          # pyslam's venv, its stubs on PYTHONPATH, PYSLAM_USE_CPP=false
    python -m adapters.pyslam.run --dataset ../shared/data/kitti_odometry --frontend ncc --out OUT

pyslam is imported, never copied: this is the part of its ``main_slam.py`` that a headless run
needs (a ``Config``, its dataset reader, ``Slam``, ``slam.track`` per image,
``slam.get_final_trajectory``), with loop closing, semantics and viewers off.

The dataset is read twice: by MomentBA's loader (`momentba_plugin.io.load_sequence`: format,
camera, timestamps, ground truth) and by pyslam's own reader, for which ``OUT/pyslam/`` receives a
``config.yaml`` and a camera settings file written from that camera. KITTI odometry (``pyslam``'s
reader wants ``sequences/NAME/times.txt``, which the folder may lack: a staging folder of links
plus that file is made under ``OUT/pyslam/``) and TartanAir (``image_left/``, ``pose_left.txt``)
are supported.

Written to OUT: ``trajectory.txt`` (TUM, ``T_wc``, the frames pyslam tracked, stamped with the
dataset's timestamps), ``groundtruth.txt`` (TUM, same stamps, where the dataset has ground
truth), ``run.json`` (settings, frames with a pose, the first one, frames after it without a pose,
calls of the adapted local BA / pose optimisation, seconds, RPE delta 1 with Sim(3) alignment).
It runs under ``python -O`` as pyslam's scripts do (their shebang; some of pyslam's asserts fail
in ordinary runs, e.g. ``MapPoint.remove_frame_view`` after ``Frame.clean_outlier_map_points``
cleared the match), re-executing itself with ``-O`` when started without it.
An uncaught exception inside pyslam leaves its threads alive, so the process ends with
``os._exit`` in every case, after ``--timeout`` seconds at the latest (exit status 124 then).
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import threading
import time
import traceback
from pathlib import Path

import numpy as np
import yaml

from momentba_plugin.errors import ConfigError, DatasetError, MomentBAError

log = logging.getLogger("adapters.pyslam.run")

FRONTENDS = {"ncc": "MOMENTBA_NCC", "learned": "MOMENTBA_LEARNED", "orb2": "ORB2"}
COVARIANCES = ("anisotropic", "isotropic", "constant", "structure")
PYSLAM_DATASETS = {"kitti": ("KITTI_DATASET", "kitti"), "tartanair": ("TARTANAIR_DATASET", "tartanair")}
EXIT_TIMEOUT = 124
#: pyslam Parameters set for every run: monocular SLAM without loop closing (the adapters' scope)
GLOBAL_PARAMETERS = {"kUseLoopClosing": False}
#: --config for weakly textured wide-angle clips (pyslam initializer Parameters, detector floors)
WEAK_TEXTURE_CONFIG = Path(__file__).with_name("weak_texture.yaml")


def parse_args(argv=None):
    p = argparse.ArgumentParser(prog="python -m adapters.pyslam.run", description=__doc__.split("\n\n")[0])
    p.add_argument("--dataset", required=True, help="dataset folder (KITTI odometry or TartanAir layout)")
    p.add_argument("--out", required=True, help="output folder (created)")
    p.add_argument("--frontend", choices=sorted(FRONTENDS), default="ncc",
                   help="ncc / learned: MomentBA tracker + local BA via adapters.pyslam.install(); orb2: pyslam's own")
    p.add_argument("--cov", choices=COVARIANCES, default="anisotropic",
                   help="MomentBA covariance mode (ncc / learned only; default anisotropic)")
    p.add_argument("--num-features", type=int, default=2000,
                   help="features per frame (pyslam doubles it until initialised; default 2000, pyslam's KITTI value)")
    p.add_argument("--max-frames", type=int, default=None, help="only the first N frames")
    p.add_argument("--config", default=None,
                   help="optional YAML with GLOBAL_PARAMETERS (pyslam Parameters to set; kUseLoopClosing stays "
                        "False) and TRACKER_OPTIONS (MomentBA tracker settings, ncc / learned only), e.g. "
                        "adapters/pyslam/weak_texture.yaml")
    p.add_argument("--timeout", type=float, default=1800.0, help="seconds before the run is ended (exit 124)")
    p.add_argument("--pyslam-root", default=None,
                   help="pyslam's repository (default: where `import pyslam` finds it)")
    args = p.parse_args(argv)
    if args.num_features < 1:
        p.error(f"--num-features: expected >= 1, got {args.num_features}")
    if args.max_frames is not None and args.max_frames < 2:
        p.error(f"--max-frames: expected >= 2, got {args.max_frames}")
    if args.timeout <= 0:
        p.error(f"--timeout: expected > 0 s, got {args.timeout}")
    if args.frontend == "orb2" and args.cov != "anisotropic":
        p.error("--cov applies to the MomentBA front-ends (ncc, learned), not to orb2")
    return args


def read_run_config(path) -> tuple[dict, dict]:
    """(GLOBAL_PARAMETERS, TRACKER_OPTIONS) of the --config YAML (({}, {}) without one).
    kUseLoopClosing may not be turned on; TRACKER_OPTIONS values must be numbers, strings or
    booleans (the tracker checks names and ranges when it is built)."""
    if path is None:
        return {}, {}
    try:
        data = yaml.safe_load(Path(path).read_text()) or {}
    except (OSError, yaml.YAMLError) as exc:
        raise ConfigError(f"--config {path}: cannot read it as YAML ({exc})") from exc
    sections = ("GLOBAL_PARAMETERS", "TRACKER_OPTIONS")
    unknown = sorted(set(data) - set(sections)) if isinstance(data, dict) else ["(not a mapping)"]
    if unknown:
        raise ConfigError(f"--config {path}: expected a mapping with only {' / '.join(sections)}, got keys {unknown}")
    params, options = (data.get(name) or {} for name in sections)
    if not isinstance(params, dict) or not isinstance(options, dict):
        raise ConfigError(f"--config {path}: GLOBAL_PARAMETERS and TRACKER_OPTIONS must be mappings")
    if params.get("kUseLoopClosing", False):
        raise ConfigError(f"--config {path}: kUseLoopClosing: True is not supported (loop closing keeps pyslam's "
                          "g2o code and octave weights; the adapters are monocular without loop closing)")
    bad = sorted(k for k, v in options.items() if not isinstance(v, (int, float, str, bool)))
    if bad:
        raise ConfigError(f"--config {path}: TRACKER_OPTIONS {bad}: expected single values "
                          "(write floats with a dot, e.g. 1.0e-5: YAML reads 1e-5 as a string)")
    return params, options


def pyslam_dataset(seq, dataset: Path, work: Path, n_frames: int) -> dict:
    """The pyslam config section (``KITTI_DATASET`` / ``TARTANAIR_DATASET``) for this dataset, with
    a staging folder under ``work`` where pyslam's reader needs files the dataset lacks."""
    if seq.format not in PYSLAM_DATASETS:
        raise DatasetError(f"--dataset {dataset}: format {seq.format!r}; the launcher drives pyslam's KITTI and "
                           "TartanAir readers only")
    section, kind = PYSLAM_DATASETS[seq.format]
    if kind == "kitti":
        seq_dir = Path(seq.root)
        staged = work / "dataset" / "sequences" / seq_dir.name
        staged.mkdir(parents=True, exist_ok=True)
        link = staged / "image_0"
        if not link.exists():
            link.symlink_to((seq_dir / "image_0").resolve(), target_is_directory=True)
        np.savetxt(staged / "times.txt", np.asarray(seq.timestamps[:n_frames], dtype=np.float64), fmt="%.6f")
        return {section: dict(type="kitti", sensor_type="mono", base_path=str(work / "dataset"), name=seq_dir.name,
                              settings=str(work / "settings.yaml"), is_color=False, groundtruth_file="auto")}
    root = Path(seq.root).resolve()
    return {section: dict(type="tartanair", sensor_type="mono", base_path=str(root.parent), name=root.name,
                          settings=str(work / "settings.yaml"), groundtruth_file="auto",
                          environment_type="indoor")}


def camera_settings(camera, num_features: int, fps: float) -> dict:
    """pyslam's camera settings (``Camera.*``) for a MomentBA camera; radtan or no distortion."""
    if camera.model not in ("none", "radtan"):
        raise ConfigError(f"camera model {camera.model!r}: pyslam's PinholeCamera takes radtan (k1 k2 p1 p2 [k3]) "
                          "or no distortion")
    d = list(camera.dist) + [0.0] * (5 - len(camera.dist))
    return {"Viewer.on": 0, "Camera.fx": camera.fx, "Camera.fy": camera.fy, "Camera.cx": camera.cx,
            "Camera.cy": camera.cy, "Camera.k1": d[0], "Camera.k2": d[1], "Camera.p1": d[2], "Camera.p2": d[3],
            "Camera.k3": d[4], "Camera.width": camera.width, "Camera.height": camera.height,
            "Camera.fps": float(fps), "Camera.bf": 0.0, "Camera.RGB": 0, "ThDepth": 40.0,
            "FeatureTrackerConfig.nFeatures": int(num_features)}


def write_pyslam_config(seq, args, work: Path, n_frames: int, params: dict) -> Path:
    """``work/config.yaml`` and ``work/settings.yaml`` for pyslam's ``Config``; returns the config path."""
    work.mkdir(parents=True, exist_ok=True)
    section = pyslam_dataset(seq, Path(args.dataset), work, n_frames)
    dt = np.diff(seq.timestamps[: max(n_frames, 2)])
    fps = 1.0 / float(np.median(dt)) if len(dt) and np.median(dt) > 0 else 10.0
    (work / "settings.yaml").write_text(yaml.safe_dump(camera_settings(seq.camera, args.num_features, fps)))
    config = dict(DATASET=dict(type=next(iter(section))), **section,
                  SYSTEM_STATE=dict(load_state=False, folder_path=str(work / "state")),
                  SAVE_TRAJECTORY=dict(save_trajectory=False, format_type="tum", output_folder=str(work / "metrics"),
                                       basename="trajectory"),
                  GLOBAL_PARAMETERS=dict(params, **GLOBAL_PARAMETERS))
    path = work / "config.yaml"
    path.write_text(yaml.safe_dump(config, sort_keys=False))
    return path


def frames_report(ids, n_frames: int) -> dict:
    """Which frames got a pose: count, the first, and the frames after it without one."""
    ids = sorted(set(int(i) for i in ids))
    first = ids[0] if ids else None
    missing = [] if first is None else sorted(set(range(first, n_frames)) - set(ids))
    return {"frames": n_frames, "frames_with_pose": len(ids), "first_pose_frame": first,
            "missing_after_first": missing}


def evaluate(seq, ids, T_wc) -> dict | None:
    """RPE (delta 1 frame, Sim(3) alignment, as ``momentba rpe``) and ATE against the dataset's ground truth."""
    from momentba_plugin.metrics import ate, rpe

    if seq.groundtruth is None or len(ids) < 3:
        return None
    gt = seq.groundtruth[ids]
    ok = np.isfinite(gt).all(axis=(1, 2))
    if ok.sum() < 3:
        return None
    r = rpe(gt[ok], T_wc[ok], delta=1, align="sim3")
    a = ate(gt[ok], T_wc[ok], align="sim3")
    return {"r_rel_rmse_deg": r["r_rel"]["rmse"], "t_rel_rmse": r["t_rel"]["rmse"], "ate_rmse": a["rmse"],
            "pairs": r["pairs"]}


def run_pyslam(args, seq, n_frames: int, config_path: Path, pyslam_root: Path, tracker_options: dict) -> dict:
    """Build pyslam's Slam (after `install()` for MomentBA, with ``tracker_options`` added to its
    tracker config) and track every image; returns the report. ``tracker_options`` are not used
    for orb2 (pyslam's own tracker)."""
    import adapters.pyslam as momentba_pyslam
    from adapters.pyslam import optimizer

    momentba_pyslam._import("pyslam.config")  # first: puts pyslam's native modules on sys.path
    if args.frontend != "orb2":
        momentba_pyslam.install()
    config_mod = momentba_pyslam._import("pyslam.config")
    dataset_factory = momentba_pyslam._import("pyslam.io.dataset_factory").dataset_factory
    slam_mod = momentba_pyslam._import("pyslam.slam.slam")
    camera_cls = momentba_pyslam._import("pyslam.slam").PinholeCamera
    configs = momentba_pyslam._import("pyslam.local_features.feature_tracker_configs").FeatureTrackerConfigs

    config = config_mod.Config(str(config_path), root_folder=str(pyslam_root))
    dataset = dataset_factory(config)
    camera = camera_cls(config)
    tracker_config = dict(getattr(configs, FRONTENDS[args.frontend]))
    tracker_config["num_features"] = args.num_features
    if args.frontend != "orb2":
        tracker_config["covariance"] = args.cov
        tracker_config.update(tracker_options)
    config.feature_tracker_config = tracker_config
    config.loop_detection_config = None
    config.semantic_mapping_config = None
    slam = slam_mod.Slam(camera, tracker_config, None, None, dataset.sensorType(),
                         environment_type=dataset.environmentType(), config=config, headless=True)
    t0 = time.perf_counter()
    states = []
    try:
        for img_id in range(n_frames):
            img = dataset.getImageColor(img_id)
            if img is None:
                raise DatasetError(f"--dataset {args.dataset}: pyslam's reader returned no image for frame {img_id}")
            slam.track(img, None, None, img_id, dataset.getTimestamp())
            states.append(slam.tracking.state.name)
        # pyslam's get_final_trajectory() fails (IndexError) when it never initialised: no pose then
        poses, _, ids = slam.get_final_trajectory() if slam.map.num_keyframes() > 0 else ([], [], [])
    finally:
        slam.quit()
    seconds = time.perf_counter() - t0
    ids = np.asarray(ids, dtype=np.int64)
    T_wc = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
    report = {"frontend": args.frontend, "tracker_config": FRONTENDS[args.frontend],
              "covariance": args.cov if args.frontend != "orb2" else None, "num_features": args.num_features,
              "tracker_options": tracker_options if args.frontend != "orb2" else {},
              "global_parameters": dict(getattr(config, "global_parameters", None) or {}),
              "dataset": str(args.dataset), "format": seq.format, "pyslam_commit": momentba_pyslam.PYSLAM_COMMIT,
              "pyslam_root": str(pyslam_root), "seconds": seconds, "states": states,
              "adapted_calls": dict(optimizer.CALLS), **frames_report(ids, n_frames)}
    out = Path(args.out)
    from momentba_plugin.io.trajectory import write_tum

    stamps = np.asarray(seq.timestamps, dtype=np.float64)[ids]
    if len(ids):
        write_tum(out / "trajectory.txt", stamps, T_wc)
    if seq.groundtruth is not None:
        gt_ok = np.isfinite(seq.groundtruth[:n_frames]).all(axis=(1, 2))
        write_tum(out / "groundtruth.txt", np.asarray(seq.timestamps[:n_frames])[gt_ok], seq.groundtruth[:n_frames][gt_ok])
    report["rpe"] = evaluate(seq, ids, T_wc)
    return report


def find_pyslam_root(explicit) -> Path:
    """pyslam's repository: --pyslam-root, else the folder above the importable ``pyslam`` package."""
    import importlib.util

    if explicit is not None:
        root = Path(explicit)
    else:
        spec = importlib.util.find_spec("pyslam")
        if spec is None or not spec.submodule_search_locations:
            raise ConfigError("pyslam is not importable: `source $PYSLAM_HOME/env.sh` (shared/pyslam/build.sh) or "
                              "pass --pyslam-root and put it on PYTHONPATH")
        root = Path(list(spec.submodule_search_locations)[0]).parent
    if not (root / "config_libs.yaml").is_file():
        raise ConfigError(f"--pyslam-root {root}: no config_libs.yaml there; expected pyslam's repository root")
    return root


def main(argv=None) -> int:
    args = parse_args(argv)
    if __debug__:  # pyslam runs with `python3 -O` (main_slam.py's shebang): some of its asserts do not hold
        os.execv(sys.executable, [sys.executable, "-O", "-m", "adapters.pyslam.run",
                                  *(sys.argv[1:] if argv is None else argv)])
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    # absolute: pyslam's Config joins relative paths with its own repository root
    args.out, args.dataset = str(Path(args.out).resolve()), str(Path(args.dataset).resolve())
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    def on_timeout():
        sys.stderr.write(f"adapters.pyslam.run: ended after --timeout {args.timeout:g} s\n")
        sys.stderr.flush()
        os._exit(EXIT_TIMEOUT)

    timer = threading.Timer(args.timeout, on_timeout)
    timer.daemon = True
    timer.start()
    status = 1
    try:
        from momentba_plugin.io import load_sequence

        os.environ.setdefault("PYSLAM_USE_CPP", "false")
        seq = load_sequence(args.dataset)
        n_frames = len(seq) if args.max_frames is None else min(len(seq), args.max_frames)
        root = find_pyslam_root(args.pyslam_root)
        params, tracker_options = read_run_config(args.config)
        config_path = write_pyslam_config(seq, args, out / "pyslam", n_frames, params)
        report = run_pyslam(args, seq, n_frames, config_path, root, tracker_options)
        (out / "run.json").write_text(json.dumps(report, indent=2))
        rpe = report["rpe"] or {}
        print(f"pyslam {args.frontend}{'' if args.frontend == 'orb2' else ' ' + args.cov}: "
              f"{report['frames_with_pose']}/{report['frames']} frames with a pose from frame "
              f"{report['first_pose_frame']}, {len(report['missing_after_first'])} missing after it; "
              f"r_rel rmse {rpe.get('r_rel_rmse_deg', float('nan')):.4f} deg, "
              f"t_rel rmse {rpe.get('t_rel_rmse', float('nan')):.4f}, {report['seconds']:.1f} s", flush=True)
        status = 0
    except MomentBAError as exc:
        print(f"adapters.pyslam.run: {exc}", file=sys.stderr, flush=True)
        status = 2
    except BaseException:  # pyslam's own failures: report them, then end its threads with the process
        traceback.print_exc()
        sys.stderr.flush()
        (out / "error.txt").write_text(traceback.format_exc())
    sys.stdout.flush()
    os._exit(status)


if __name__ == "__main__":
    main()
