"""Why does one covariance mode beat another in the VO? A diagnostic run of `VisualOdometry` on a
sequence with depth and ground-truth poses (TartanAir, synthetic) that records, per frame:

- the relative rotation error of the emitted pose (deg, delta 1; independent of the Sim(3) alignment);
- every frame-to-frame match of the live tracks with its covariance (px²) and its ground-truth
  position (`geometry.correspondence.true_correspondences` from the previous frame's depth and the
  poses), so NEES = eᵀ Σ⁻¹ e can be split by keypoint origin (detector score vs Shi-Tomasi fill-in),
  covariance trace and anisotropy;
- what the pose-only step and the local BA keep or reject (true inliers rejected, true outliers kept).

It can also swap the information matrices that the pose-only step or the local BA see for 1 px² I
(``--pose-info constant`` / ``--ba-info constant``) to find which stage makes the modes differ.
``--fit`` runs the anisotropic mode without calibration on the given sequences and prints the
covariance calibration (`measurements.calibrated_covariance`, VO config ``frontend.calibration``)
fitted on their pooled matches.

    python eval/vo_diagnostics.py ../shared/data/tartanair_hospital_P000 --frontend learned \
        --modes constant anisotropic --out runs/diag
    python eval/vo_diagnostics.py synthetic:hospital:60:0 synthetic:room:60:0 synthetic:corridor:60:0 \
        --frontend learned --features 300 --fit
"""
from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

import numpy as np

import momentba_plugin.ba.lm as lm_module  # the local BA calls lm.solve_ba through vo.mapping_worker.run_solver
import momentba_plugin.vo.odometry as odo_module
from momentba_plugin.commands.demo import rendered_sequence
from momentba_plugin.geometry.correspondence import true_correspondences
from momentba_plugin.geometry.lie import se3_inverse
from momentba_plugin.io import load_sequence
from momentba_plugin.vo.config import CALIBRATION_KEYS, config_from_dict
from momentba_plugin.covariance.nees import CHI2_2_95 as CHI2_2DOF
from momentba_plugin.covariance.nees import nees
from momentba_plugin.vo.measurements import calibrated_covariance, fit_calibration
from momentba_plugin.vo.odometry import VisualOdometry

#: a match farther than this (px) from its true position counts as an outlier
OUTLIER_PX = 3.0


def _rotation_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))))


class RecordingVO(VisualOdometry):
    """VisualOdometry that keeps, per tracker call, the matches and the origin of each track."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.fill_of_track: dict = {}
        self.matches: list = []   # (prev index, cur index, track ids, ref uv_d, TrackedFrame, has_point)
        self.current = -1

    def process(self, frame):
        self.current = int(frame.index)
        return super().process(frame)

    def _new_tracks(self, image, limit):
        ids = super()._new_tracks(image, limit)
        if len(ids):
            inner = self.tracker
            saved = inner.fill_texture
            inner.fill_texture = np.inf
            try:
                score_kps = inner.detect(image, mask=None)
            finally:
                inner.fill_texture = saved
            rows = np.searchsorted(self.tracks.track_id, ids)
            key = {(float(u), float(v)) for u, v in np.asarray(score_kps)}
            for tid, (u, v) in zip(ids, self.tracks.uv_d[rows]):
                self.fill_of_track[int(tid)] = (float(u), float(v)) not in key
        return ids

    def _track_live(self, cur, T_pred, T_last, median_depth):
        ref_uv_d = self.tracks.uv_d.copy()
        ids = self.tracks.track_id.copy()
        tf, idx, has_point = super()._track_live(cur, T_pred, T_last, median_depth)
        self.matches.append((self._prev.index, cur.index, ids, ref_uv_d, tf, has_point.copy()))
        return tf, idx, has_point


def _patch_stages(pose_info: str, ba_info: str, log_pose: list, log_ba: list, vo_ref: list):
    """Wrap the pose-only and local-BA solvers: record what they reject, optionally feed 1 px² I."""
    orig_pose = odo_module.optimise_pose
    orig_ba = lm_module.solve_ba

    def pose(T_init, xyz, uv, info, K, **kw):
        if pose_info == "constant":
            info = np.broadcast_to(np.eye(2), info.shape).copy()
        T, inl = orig_pose(T_init, xyz, uv, info, K, **kw)
        log_pose.append((vo_ref[0].current, np.asarray(uv).copy(), inl.copy()))
        return T, inl

    def ba(T_cw, points, cam_idx, pt_idx, uv, info, K, **kw):
        if ba_info == "constant":
            info = np.broadcast_to(np.eye(2), info.shape).copy()
        res = orig_ba(T_cw, points, cam_idx, pt_idx, uv, info, K, **kw)
        log_ba.append((vo_ref[0].current, len(uv), int((~np.asarray(res.inliers, bool)).sum())))
        return res

    odo_module.optimise_pose = pose
    lm_module.solve_ba = ba
    return lambda: (setattr(odo_module, "optimise_pose", orig_pose), setattr(lm_module, "solve_ba", orig_ba))


def run_one(seq, mode: str, frontend: str, features: int, pose_info: str, ba_info: str, options: dict,
            max_frames=None, overrides: dict | None = None):
    """Run the VO over `seq` (``overrides``: {section: {key: value}} of the VO config); returns
    (RecordingVO, pose-only log, local-BA log)."""
    sections = {k: dict(v) for k, v in (overrides or {}).items()}
    sections["frontend"] = {"kind": frontend, "covariance": mode, "num_features": features, "options": options,
                            **sections.get("frontend", {})}
    cfg = config_from_dict(sections)
    log_pose, log_ba, ref = [], [], []
    restore = _patch_stages(pose_info, ba_info, log_pose, log_ba, ref)
    try:
        vo = RecordingVO(seq.camera, cfg)
        ref.append(vo)
        n = len(seq) if max_frames is None else min(len(seq), max_frames)
        for i in range(n):
            vo.process(seq[i])
    finally:
        restore()
    return vo, log_pose, log_ba


def frame_rotation_errors(seq, vo) -> dict:
    """{frame index: relative rotation error (deg) of the step from the previous emitted frame}."""
    _, T, idx = vo.trajectory
    gt = seq.groundtruth
    out = {}
    for k in range(1, len(idx)):
        i, j = idx[k - 1], idx[k]
        E = se3_inverse(se3_inverse(gt[i]) @ gt[j]) @ (se3_inverse(T[k - 1]) @ T[k])
        out[int(j)] = _rotation_deg(E[:3, :3])
    return out


def match_truth(seq, vo) -> list:
    """For every recorded match set with a valid track: (cur frame, track ids, TrackedFrame, has_point,
    ok (valid tracks), true positions of the ok tracks (from the previous frame's depth + poses),
    visible (of the ok tracks)). Computed once and shared by `match_table` and `pose_gating`."""
    out = []
    for prev, cur, ids, ref_uv_d, tf, has_point in vo.matches:
        ok = tf.ok
        if not ok.any():
            continue
        true, vis = true_correspondences(ref_uv_d[ok], np.asarray(seq[prev].depth, np.float64), seq.groundtruth[prev],
                                         seq.groundtruth[cur], seq.camera, depth_b=np.asarray(seq[cur].depth, np.float64))
        out.append((cur, ids, tf, has_point, ok, true, vis))
    return out


def match_table(truth: list, vo):
    """Arrays over every recorded match with ground truth (`match_truth`): error (N, 2) px, cov (N, 2, 2),
    fill (N,), mapped (N,), frame (N,), track id (N,)."""
    rows = {k: [] for k in ("err", "cov", "fill", "mapped", "frame", "tid")}
    for cur, ids, tf, has_point, ok, true, vis in truth:
        rows["err"].append((tf.uv_d[ok] - true)[vis])
        rows["cov"].append(tf.cov[ok][vis])
        rows["fill"].append(np.array([vo.fill_of_track.get(int(t), False) for t in ids[ok][vis]], bool))
        rows["mapped"].append(has_point[ok][vis])
        rows["frame"].append(np.full(int(vis.sum()), cur))
        rows["tid"].append(ids[ok][vis])
    return {k: np.concatenate(v) if v else np.zeros(0) for k, v in rows.items()}


def summarise_matches(t: dict, label: str) -> list:
    """Lines: NEES statistics of the matches in groups."""
    e = np.linalg.norm(t["err"], axis=1)
    q = nees(t["err"], t["cov"])
    tr = np.trace(t["cov"], axis1=1, axis2=2)
    w = np.linalg.eigvalsh(t["cov"])
    an = np.sqrt(w[:, 1] / np.maximum(w[:, 0], 1e-12))
    inl = e <= OUTLIER_PX
    groups = {"all": np.ones(len(e), bool), "score kps": ~t["fill"], "fill-in kps": t["fill"],
              "mapped": t["mapped"].astype(bool),
              "trace <= 1 px²": tr <= 1.0, "trace 1-4 px²": (tr > 1.0) & (tr <= 4.0), "trace > 4 px²": tr > 4.0,
              "anisotropy < 2": an < 2, "anisotropy 2-5": (an >= 2) & (an < 5), "anisotropy >= 5": an >= 5}
    lines = [f"{label}: matches with ground truth, NEES = e' Sigma^-1 e (2 dof: mean 2, 5% above 5.99)",
             "| group | n | outliers >3px | median err px | mean NEES inliers | median NEES | NEES > 5.99 | "
             "mean trace px² |", "|---|---|---|---|---|---|---|---|"]
    for name, g in groups.items():
        if not g.any():
            continue
        gi = g & inl
        lines.append(f"| {name} | {int(g.sum())} | {1 - inl[g].mean():.3f} | {np.median(e[g]):.2f} | "
                     f"{q[gi].mean() if gi.any() else float('nan'):.2f} | {np.median(q[g]):.2f} | "
                     f"{(q[g] > CHI2_2DOF).mean():.3f} | {tr[g].mean():.2f} |")
    return lines


def pose_gating(match_truths: list, log_pose):
    """(true inliers, of them rejected, true outliers (> OUTLIER_PX), of them kept) over the
    pose-only steps of a pinhole sequence (undistorted = distorted pixels); match_truths: `match_truth`."""
    truth = {}
    for cur, _, tf, _, ok, true, vis in match_truths:
        bad = np.linalg.norm(tf.uv_d[ok] - true, axis=1) > OUTLIER_PX
        truth[int(cur)] = {tuple(np.round(p, 6)): b for p, b in zip(tf.uv[ok][vis], bad[vis])}
    n_in = rej_in = n_out = kept_out = 0
    for frame, uv, inl in log_pose:
        table = truth.get(frame, {})
        for p, ok in zip(uv, inl):
            bad = table.get(tuple(np.round(p, 6)))
            if bad is None:
                continue
            n_out += bool(bad)
            kept_out += bool(bad and ok)
            n_in += not bad
            rej_in += bool(not bad and not ok)
    return n_in, rej_in, n_out, kept_out


def _sequence(name: str):
    if name.startswith("synthetic:"):
        _, scene, frames, seed = (name.split(":") + ["60", "0"])[:4]
        return rendered_sequence(scene, int(frames), int(seed), quiet=True)
    return load_sequence(name)


def report(seq, args, options, overrides) -> dict:
    """Print the per-mode diagnostics of one sequence; returns {mode: {frame: r_rel deg}}."""
    per_frame = {}
    n_frames = min(len(seq), args.max_frames or len(seq))
    for mode in args.modes:
        vo, log_pose, log_ba = run_one(seq, mode, args.frontend, args.features, args.pose_info, args.ba_info,
                                       options, args.max_frames, overrides)
        rot = frame_rotation_errors(seq, vo)
        per_frame[mode] = rot
        errs = np.array(list(rot.values()) or [np.nan])
        truth = match_truth(seq, vo)
        t = match_table(truth, vo)
        print(f"\n## {mode}: {len(vo.frame_indices)}/{n_frames} frames, mean r_rel {errs.mean():.4f} deg/frame, "
              f"median {np.median(errs):.4f}, maps {len(vo.maps)}, keyframes {vo.counters['keyframes']}")
        print("\n".join(summarise_matches(t, mode)))
        if args.out:
            np.savez(Path(args.out) / f"matches_{mode}.npz", **t)
        n_in, rej_in, n_out, kept_out = pose_gating(truth, log_pose)
        used = sum(len(p[1]) for p in log_pose)
        rejected = sum(int((~p[2]).sum()) for p in log_pose)
        ba_obs, ba_rej = sum(b[1] for b in log_ba), sum(b[2] for b in log_ba)
        print(f"\npose-only: {used} observations, {rejected} rejected ({rejected / max(used, 1):.3f}); true inliers "
              f"rejected {rej_in}/{n_in} ({rej_in / max(n_in, 1):.3f}), true outliers (> {OUTLIER_PX:g} px) kept "
              f"{kept_out}/{n_out} ({kept_out / max(n_out, 1):.3f})")
        print(f"local BA: {len(log_ba)} runs, {ba_obs} observations, {ba_rej} outliers removed "
              f"({ba_rej / max(ba_obs, 1):.3f})")
    if len(args.modes) >= 2:
        a, b = args.modes[0], args.modes[-1]
        common = sorted(set(per_frame[a]) & set(per_frame[b]))
        da = np.array([per_frame[a][f] for f in common])
        db = np.array([per_frame[b][f] for f in common])
        order = np.argsort(-(db - da))
        print(f"\ncommon frames {len(common)}: mean r_rel {a} {da.mean():.4f}, {b} {db.mean():.4f}; "
              f"frames where {b} loses most (frame: {a} / {b} deg):")
        print(", ".join(f"{common[i]}: {da[i]:.3f}/{db[i]:.3f}" for i in order[:12]))
        worst, total = (db[order[:10]] - da[order[:10]]).sum(), (db - da).sum()
        if total > 0:
            print(f"share of the mean difference from those 10 frames: {worst / total:.2f}")
        else:
            print(f"{b} is better on the mean ({total / len(common):+.4f} deg/frame); those 10 frames add "
                  f"{worst / len(common):+.4f} deg/frame to its mean")
    return per_frame


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("sequences", nargs="+", help="dataset folder(s) with depth and ground truth, or "
                                                  "synthetic:SCENE:frames:seed")
    ap.add_argument("--frontend", default="learned", choices=("learned", "ncc"))
    ap.add_argument("--modes", nargs="+", default=["constant", "anisotropic"])
    ap.add_argument("--features", type=int, default=1000)
    ap.add_argument("--pose-info", default="mode", choices=("mode", "constant"))
    ap.add_argument("--ba-info", default="mode", choices=("mode", "constant"))
    ap.add_argument("--option", action="append", default=[], metavar="NAME=VALUE",
                    help="tracker option (float), e.g. eig_min=0.25")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                    help="VO config value (float), e.g. initializer.min_parallax_deg=2")
    ap.add_argument("--raw", action="store_true", help="no covariance calibration (frontend.calibration off)")
    ap.add_argument("--fit", action="store_true", help="fit frontend.calibration on the sequences' matches")
    ap.add_argument("--max-frames", type=int, default=None)
    ap.add_argument("--out", default=None, help="folder for per-frame errors (JSON) and matches (npz)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    options = {k: float(v) for k, v in (o.split("=", 1) for o in args.option)}
    overrides: dict = {}
    for item in args.set:
        key, value = item.split("=", 1)
        section, name = key.split(".", 1)
        overrides.setdefault(section, {})[name] = float(value)
    if args.raw or args.fit:
        overrides.setdefault("frontend", {})["calibration"] = {k: 1.0 for k in CALIBRATION_KEYS}
    if args.out:
        Path(args.out).mkdir(parents=True, exist_ok=True)
    if args.fit:
        tables = []
        for name in args.sequences:
            seq = _sequence(name)
            vo, _, _ = run_one(seq, "anisotropic", args.frontend, args.features, "mode", "mode", options,
                               args.max_frames, overrides)
            tables.append(match_table(match_truth(seq, vo), vo))
            print(f"{name}: {len(vo.frame_indices)}/{len(seq)} frames tracked, {len(tables[-1]['err'])} matches "
                  "with ground truth")
        err = np.concatenate([t["err"] for t in tables])
        cov = np.concatenate([t["cov"] for t in tables])
        a, b, ref = fit_calibration(err, cov)
        print(f"\nfrontend.calibration for {args.frontend}: magnitude_exponent {a:.2f}, anisotropy_exponent {b:.2f}, "
              f"reference_px2 {ref:.3f}")
        pooled = {"err": err, "cov": calibrated_covariance(cov, a, b, ref), "fill": np.concatenate(
            [t["fill"] for t in tables]), "mapped": np.concatenate([t["mapped"] for t in tables])}
        print("\n".join(summarise_matches({**pooled, "cov": cov}, "raw moments")))
        print("\n".join(summarise_matches(pooled, "calibrated")))
        return 0
    for name in args.sequences:
        per_frame = report(_sequence(name), args, options, overrides)
        if args.out:
            (Path(args.out) / "per_frame.json").write_text(json.dumps(per_frame, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
