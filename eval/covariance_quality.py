"""Covariance quality report: does Sigma tell the truth about the match error?

    .venv/bin/python eval/covariance_quality.py [--calibration tau.yaml] [--frames 6] [--json OUT]

1. tau (anisotropic and isotropic) and the structure kind's scale are fitted (mean NEES = 2, see
   `momentba calibrate`) on TRAINING synthetic scenes, unless --calibration gives tau.
2. On HELD-OUT data — other synthetic scenes and seeds, HPatches v_graffiti (homography truth:
   keypoints of image 1 against images 2 and 3, search centred on the true position plus a uniform
   +-6 px offset, i.e. a prediction with error), and the TartanAir hospital clip (depth + pose
   truth, consecutive frames, zero-motion prediction) — per kind: NEES mean / median, the fraction
   inside the 95% ellipse (chi^2_2 5.991; target 0.95 +- 0.03), the DAC-style check (10 equal-count
   bins by lambda_max: measured RMS error along the major axis vs predicted sqrt(mean lambda_max),
   Spearman rank correlation, target >= 0.9), and for matches on 'edge' texture the error variance
   along / across the major axis next to the predicted one.
Only matches whose true position lies inside the +-20 px search window count (others are
prediction failures). Responses: plain NCC (9x9 patches, 41x41 maps) until the tracker exists.
Prints markdown tables.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch
from scipy.stats import spearmanr

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from momentba_plugin.commands.calibrate import fit_tau, match_errors  # noqa: E402
from momentba_plugin.covariance.nees import CHI2_2_95, nees  # noqa: E402
from momentba_plugin.commands.covstats import Matches, collect_matches, detect_keypoints, match_pair  # noqa: E402
from momentba_plugin.covariance import locate_peaks, make_covariance  # noqa: E402
from momentba_plugin.frontend.image import to_grey_float32  # noqa: E402
from momentba_plugin.io import load_sequence  # noqa: E402

R = 20
TRAIN = ["synthetic:room:{n}:1", "synthetic:corridor:{n}:1"]
HELD_OUT = ["synthetic:office:{n}:2", "synthetic:warehouse:{n}:2", "synthetic:boxes:{n}:2", "synthetic:street:{n}:2"]
DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
KINDS = ("anisotropic", "isotropic", "constant", "structure")


def sequence_matches(spec: str, frames: int, features: int) -> Matches:
    m = collect_matches(load_sequence(spec), max_frames=frames, features=features, search_radius=R, need_groundtruth=True)
    return m.select(m.inside_window(R))


def hpatches_matches(folder: Path, targets=(2, 3), features=500, offset=6.0, seed=0) -> Matches:
    """Keypoints of image 1 matched in image k around H_1_k x + uniform(+-offset) (truth = H_1_k x)."""
    import cv2

    rng = np.random.default_rng(seed)
    img1 = cv2.imread(str(folder / "1.ppm"))
    kp = detect_keypoints(np.rint(to_grey_float32(img1) * 255).astype(np.uint8), features)
    parts = []
    for k in targets:
        imgk = cv2.imread(str(folder / f"{k}.ppm"))
        H = np.loadtxt(folder / f"H_1_{k}")
        p = np.c_[kp, np.ones(len(kp))] @ H.T
        truth = p[:, :2] / p[:, 2:3]
        inside = (truth >= 0).all(1) & (truth[:, 0] <= imgk.shape[1] - 1) & (truth[:, 1] <= imgk.shape[0] - 1)
        centres = truth + rng.uniform(-offset, offset, truth.shape)
        resp, valid, origin = match_pair(img1, imgk, kp[inside], centres[inside], search_radius=R)
        n = int(inside.sum())
        parts.append(Matches(resp, valid, origin, kp[inside], np.full(n, -1, np.int8), truth[inside],
                             np.full(n, k), f"hpatches 1-{k}"))
    m = Matches.concat(parts)
    return m.select(m.inside_window(R))


def quality(matches: Matches, model, peaks) -> dict:
    """NEES, 95% coverage, DAC bins and the edge along/across check for one kind."""
    e, S, keep = match_errors(matches, model, peaks)
    q = nees(e, S)
    out = {"n": len(q), "nees_mean": float(q.mean()), "nees_median": float(np.median(q)),
           "in95": float((q <= CHI2_2_95).mean())}
    lam, V = np.linalg.eigh(S)  # ascending: V[:, :, 1] major axis
    along = np.einsum("ni,ni->n", e, V[:, :, 1])
    across = np.einsum("ni,ni->n", e, V[:, :, 0])
    order = np.argsort(lam[:, 1], kind="stable")
    bins = np.array_split(order, 10)
    pred = np.array([np.sqrt(lam[b, 1].mean()) for b in bins])
    meas = np.array([np.sqrt(np.mean(along[b] ** 2)) for b in bins])
    out["dac_pred_sigma"] = pred.round(3).tolist()
    out["dac_rms_error"] = meas.round(3).tolist()
    out["dac_spearman"] = float(spearmanr(pred, meas).statistic) if np.ptp(pred) > 0 else float("nan")
    edge = matches.label[keep] == 2
    if edge.sum() >= 20:
        out["edge"] = {"n": int(edge.sum()), "var_along": float(np.var(along[edge])), "var_across": float(np.var(across[edge])),
                       "pred_along": float(lam[edge, 1].mean()), "pred_across": float(lam[edge, 0].mean())}
    return out


def fit_models(train: Matches, cal: dict | None) -> dict:
    """Model per kind; tau / structure_scale fitted on `train` unless given in `cal`."""
    models = {}
    for kind in ("anisotropic", "isotropic"):
        if cal is not None:
            models[kind] = make_covariance(kind, tau=cal["tau"], sigma_w=cal.get("sigma_w", 15.0))
        else:
            tau, _, _ = fit_tau(train, lambda t, k=kind: make_covariance(k, tau=t))
            models[kind] = make_covariance(kind, tau=tau)
    models["constant"] = make_covariance("constant")
    scale, _, _ = fit_tau(train, lambda s: make_covariance("structure", structure_scale=s), bounds=(1e-5, 10.0))
    models["structure"] = make_covariance("structure", structure_scale=scale)
    return models


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--calibration", help="tau.yaml from `momentba calibrate` (default: fit on the training scenes)")
    ap.add_argument("--frames", type=int, default=6, help="frames per synthetic / TartanAir sequence")
    ap.add_argument("--features", type=int, default=400)
    ap.add_argument("--json", help="also write the numbers here")
    args = ap.parse_args(argv)
    torch.set_num_threads(2)
    cal = None
    if args.calibration:
        from momentba_plugin.commands.covstats import load_calibration

        cal = load_calibration(args.calibration)
    train = Matches.concat([sequence_matches(s.format(n=args.frames), args.frames, args.features) for s in TRAIN])
    models = fit_models(train, cal)
    datasets = {"train (synthetic room, corridor)": train}
    datasets["held-out synthetic (office, warehouse, boxes, street)"] = Matches.concat(
        [sequence_matches(s.format(n=args.frames), args.frames, args.features) for s in HELD_OUT])
    if (DATA / "hpatches_v_graffiti").is_dir():
        for k in (2, 3):
            datasets[f"HPatches v_graffiti 1-{k}"] = hpatches_matches(DATA / "hpatches_v_graffiti", targets=(k,))
    if (DATA / "tartanair_hospital_P000").is_dir():
        datasets["TartanAir hospital P000"] = sequence_matches(str(DATA / "tartanair_hospital_P000"), args.frames * 2, args.features)

    results = {}
    for name, m in datasets.items():
        with torch.inference_mode():
            peaks = locate_peaks(m.response, m.valid)
        results[name] = {k: quality(m, models[k], peaks) for k in KINDS}
    params = {k: {"tau": models[k].tau} for k in ("anisotropic", "isotropic")}
    params["structure"] = {"structure_scale": models["structure"].structure_scale}

    print(f"Fitted on the training scenes: {json.dumps(params)}\n")
    print("| data | kind | n | NEES mean | NEES median | in 95% ellipse | DAC Spearman |")
    print("| --- | --- | ---: | ---: | ---: | ---: | ---: |")
    for name, per in results.items():
        for k, r in per.items():
            print(f"| {name} | {k} | {r['n']} | {r['nees_mean']:.3g} | {r['nees_median']:.3g} | {r['in95']:.3f} | {r['dac_spearman']:.3f} |")
    print("\nDAC bins (anisotropic): predicted sigma_max (px) -> measured RMS error along the major axis (px)\n")
    print("| data | predicted | measured |")
    print("| --- | --- | --- |")
    for name, per in results.items():
        r = per["anisotropic"]
        print(f"| {name} | {' '.join(f'{v:.2f}' for v in r['dac_pred_sigma'])} | {' '.join(f'{v:.2f}' for v in r['dac_rms_error'])} |")
    print("\nEdges (synthetic 'edge' texture, anisotropic): error variance along / across the major axis (px^2)\n")
    print("| data | n | var along | var across | predicted along | predicted across |")
    print("| --- | ---: | ---: | ---: | ---: | ---: |")
    for name, per in results.items():
        ed = per["anisotropic"].get("edge")
        if ed:
            print(f"| {name} | {ed['n']} | {ed['var_along']:.3g} | {ed['var_across']:.3g} | {ed['pred_along']:.3g} | {ed['pred_across']:.3g} |")
    if args.json:
        Path(args.json).write_text(json.dumps({"parameters": params, "results": results}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
