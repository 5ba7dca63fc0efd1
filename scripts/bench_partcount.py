#!/usr/bin/env python
"""Benchmark of the automatic part count (``fit(parts="auto")``, :mod:`artiseg.core.partcount`).

    python scripts/bench_partcount.py                      # the table: counts, accuracies, times
    python scripts/bench_partcount.py --json pc.json --cases arm32x31 chain4
    python scripts/bench_partcount.py --statistics         # the merge statistics on cut links vs true joints
    python scripts/bench_partcount.py --scores --counts 2 6  # whole-fit scores of every candidate count

For every case: the true part count; the count the volumes can tell apart (a true part counts when most of its
voxels are decided, ``artiseg.metrics.evidence_margin`` under the true motions >= 1 voxel^2, against every other
part); the count ``parts="auto"`` chose and the counts it tried; the accuracy (all voxels, and the decided ones) of
auto and of a fit given the true count; and the seconds of each fit. One thread (``torch.set_num_threads(1)``).

``--statistics`` measures, on each case, the merge statistics of :mod:`artiseg.core.confidence` for pairs of
touching parts of two fits: one started from the true labels with every link cut in two along its length (the
pieces of a link, "cut", against the true joints), and one over-segmented from the automatic start
(``max_parts`` parts; a pair is a cut when both parts' majority true label agree, and only parts at least 90 %
pure are kept). It prints, for each statistic, the largest on a cut, the smallest on a joint and how many pairs
the best single threshold misjudges.

``--scores`` measures the candidate scores of a whole fit (issue 20) on a fit with K parts from the automatic start,
for every K of ``--counts``: the accuracy; the expected log-likelihood with the frames weighed as the fit weighs
them (``model.evidence_frames``), for a penalised (BIC) choice; the share of decided voxels (margin >= 1 voxel^2),
of all labelled voxels and of the least-decided part, with the margins summed over frames as they are and weighed
as the fit weighs frames; and a held-out score, a fit on the even frames whose poses, interpolated to the odd frames
(``interp``) or refitted there with the labels fixed (``refit``), leave a mean squared residual (voxel^2) on the odd
frames.
"""

from __future__ import annotations

import argparse
import json
import time
import warnings

import torch

import artiseg
from artiseg.metrics import evidence_margin


def _cases() -> dict:
    from artiseg.scenes import make_robot, make_tree

    return {
        "arm24x9": (lambda: artiseg.make_arm(frames=9, grid=24), 6),
        "arm32x31": (lambda: artiseg.make_arm(frames=31, grid=32), 8),
        "arm48x61": (lambda: artiseg.make_arm(frames=61, grid=48), 8),
        "chain4": (lambda: make_tree("chain", links=4, frames=21, grid=40, seed=0), 8),
        "chain3s1": (lambda: make_tree("chain", links=3, frames=25, grid=36, seed=1), 8),
        "quadruped7": (lambda: make_tree("quadruped", links=7, frames=21, grid=48, seed=0), 10),
        "hexapod7": (lambda: make_tree("hexapod", links=7, frames=15, grid=44, seed=0), 12),
        "xarm6": (lambda: make_robot("xarm6", frames=41, grid=48), 12),
        "hexapod7s1": (lambda: make_tree("hexapod", links=7, frames=15, grid=44, seed=1), 12),
        "hand16": (lambda: make_tree("hand", links=16, frames=21, grid=40, seed=0), 20),
    }


# --statistics: the measurement behind parts.merge_ratio (the candidates of issue 20) -------------------------------
import math  # noqa: E402

import artiseg.core.fit as F  # noqa: E402
from artiseg.core.confidence import _frame_sample, merge_costs, neighbour_parts  # noqa: E402
from artiseg.core.mstep import PoseProblem, optimize_poses, pack_points  # noqa: E402

CAP = {}
orig = F.settle_parts


def grab(state, problem, final, flat, shape, config, **kw):
    CAP.update(state=state, problem=problem, final=final, flat=flat, shape=shape, voxel=kw["voxel"])
    return orig(state, problem, final, flat, shape, config, **kw)


def per_frame_sse(problem, rot, trans, mask, voxel):
    index, w = pack_points(mask, 0.5)
    res = problem.residuals(rot, trans, index)  # (F,K,P')
    return ((res.double() / voxel).square() * w.double()).sum(2)  # (F,K)


def fit_on(problem, rot, trans, mask, voxel, its=8):
    r, t, _ = optimize_poses(problem, rot, trans, mask, iterations=its, damping=1e-3, tol=1e-3 * voxel)
    return r, t


def rotvec_angle(Rm):
    c = ((Rm.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1, 1)
    return torch.acos(c)


def stats(block=4):
    st, fin, flat, shape, voxel = CAP["state"], CAP["final"], CAP["flat"], CAP["shape"], CAP["voxel"]
    own = st.posterior.argmax(0)
    R = st.posterior.shape[0] - 1
    grid = own.new_zeros(shape[0] * shape[1] * shape[2])
    grid[flat] = own
    touch = neighbour_parts(grid.reshape(shape), R)
    pairs = torch.nonzero(torch.triu(touch, 1))
    later = fin.frames(slice(1, None))
    rot, trans = st.rotation[1:], st.translation[1:]
    sample = _frame_sample(later.fields.shape[0], 32, own.device)
    sub = later.frames(sample)
    rot, trans = rot[sample], trans[sample]
    Fr = len(sample)
    c_abs = merge_costs(sub, rot, trans, own, st.squares, pairs, voxel)
    # coordinates in voxels
    D, H, W = shape
    z = flat // (H * W)
    y = (flat // W) % H
    x = flat % W
    parity = ((z // block) + (y // block) + (x // block)) % 2
    sizes = torch.bincount(own, minlength=R + 1)[1:]
    vox = torch.stack([z, y, x], 1).double()
    dt = sub.points.dtype
    null = {}
    for p in range(R):
        m = own == p + 1
        if int(m.sum()) < 4:
            null[p] = float("inf")
            continue
        pts = vox[m]
        c0 = pts.mean(0)
        u = torch.linalg.svd(pts - c0, full_matrices=False).Vh[0]
        sc = (pts - c0) @ u
        half = torch.zeros_like(m)
        half[m] = sc > sc.median()
        other = m & ~half
        m3 = torch.stack([half, other, m]).to(dt)
        rs = rot[:, [p, p, p]]
        ts = trans[:, [p, p, p]]
        hr, ht = fit_on(sub, rs[:, :2], ts[:, :2], m3[:2], voxel)
        e_h = per_frame_sse(sub, hr, ht, m3[:2], voxel).sum(0)
        e_p = per_frame_sse(sub, rot[:, [p]], trans[:, [p]], m3[2:], voxel).sum(0)
        nmin = int(min(half.sum(), other.sum()))
        null[p] = float((e_p[0] - e_h[0] - e_h[1]) / (Fr * nmin))
    out = []
    for k, (i, j) in enumerate(pairs.tolist()):
        mi, mj = own == i + 1, own == j + 1
        big = i if sizes[i] >= sizes[j] else j
        dt = sub.points.dtype
        both = mi | mj
        # full fits: union and own, per frame
        ur, ut = fit_on(sub, rot[:, [big]], trans[:, [big]], both[None].to(dt), voxel)
        su = per_frame_sse(sub, ur, ut, both[None].to(dt), voxel)[:, 0]
        si = per_frame_sse(sub, rot[:, [i]], trans[:, [i]], mi[None].to(dt), voxel)[:, 0]
        sj = per_frame_sse(sub, rot[:, [j]], trans[:, [j]], mj[None].to(dt), voxel)[:, 0]
        ns = int(min(sizes[i], sizes[j]))
        n = int(sizes[i] + sizes[j])
        gain = su - si - sj  # (F,)
        rel = float(gain.sum() / (si + sj).sum())
        noise = float((si + sj).sum() / (Fr * n))
        # CV: spatial blocks
        held_u = held_s = 0.0
        dec_n = dec_d = 0
        scale = (later.fields.shape[0]) / Fr
        for fold in (0, 1):
            A = parity == fold
            B = ~A
            m3 = torch.stack([mi & A, mj & A, both & A]).to(dt)
            rs = torch.cat([rot[:, [i]], rot[:, [j]], rot[:, [big]]], 1)
            ts = torch.cat([trans[:, [i]], trans[:, [j]], trans[:, [big]]], 1)
            fr, ft = fit_on(sub, rs, ts, m3, voxel)
            mb = torch.stack([mi & B, mj & B, both & B]).to(dt)
            e = per_frame_sse(sub, fr, ft, mb, voxel).sum(0)
            held_s += float(e[0] + e[1])
            held_u += float(e[2])
            # held-out margins: voxels of i in B under j's motion vs i's, and vice versa
            for a, b, ma in ((0, 1, mi & B), (1, 0, mj & B)):
                idx = torch.nonzero(ma).flatten()
                if len(idx) == 0:
                    continue
                res = sub.residuals(fr[:, [a, b]], ft[:, [a, b]], torch.stack([idx, idx]))
                sq = (res.double() / voxel).square().sum(0) * scale
                mar = sq[1] - sq[0]
                dec_n += int((mar >= 1.0).sum())
                dec_d += len(idx)
        cv = (held_u - held_s) / held_s
        # relative rotation of the own motions
        rr = rot[:, i].transpose(-1, -2) @ rot[:, j]
        ang = rotvec_angle(rr.double()) * 180 / math.pi
        # per-frame test: frames where union's increase exceeds x times the own noise of that frame
        pf = float(((gain / (si + sj).clamp(min=1e-12)) > 0.1).double().mean())
        out.append(
            dict(
                i=i + 1,
                j=j + 1,
                n_small=ns,
                c_abs=float(c_abs[k]),
                rel=rel,
                noise=noise,
                c_over_noise=float(c_abs[k]) / noise,
                cv=cv,
                ang95=float(torch.quantile(ang, 0.95)),
                pf=pf,
                nmax=float(c_abs[k]) / max(null[i], null[j], 1e-9),
                nmin=float(c_abs[k]) / max(min(null[i], null[j]), 1e-9),
                nulli=null[i],
                nullj=null[j],
                dec_cv=dec_n / max(dec_d, 1),
            )
        )
    return own, out


def classify(own, flat, truth):
    t = truth.flatten()[flat]
    R = int(own.max())
    maj, pur = {}, {}
    for p in range(1, R + 1):
        m = own == p
        if int(m.sum()) == 0:
            maj[p] = 0
            pur[p] = 0
            continue
        cnt = torch.bincount(t[m], minlength=int(truth.max()) + 1)
        maj[p] = int(cnt.argmax())
        pur[p] = float(cnt.max() / cnt.sum())
    return maj, pur


def cut_labels(labels, poses):
    """Cut each true link in two along its length: (labels with 2R parts, start poses)."""
    R = poses.shape[1]
    new = labels.clone()
    src = list(range(R))
    nxt = R + 1
    for p in range(1, R + 1):
        m = labels == p
        pts = torch.nonzero(m).double()
        if len(pts) < 40:
            continue
        c = pts.mean(0)
        u = torch.linalg.svd(pts - c, full_matrices=False).Vh[0]
        s = (pts - c) @ u
        far = s > s.median()
        idx = pts[far].long()
        new[idx[:, 0], idx[:, 1], idx[:, 2]] = nxt
        src.append(p - 1)
        nxt += 1
    return new, poses[:, src]


STATS = ("c_abs", "c_over_noise", "rel", "cv", "dec_cv", "nmax", "ang95")
NAMES = {
    "c_abs": "merge cost (voxel^2)",
    "c_over_noise": "cost / own noise",
    "rel": "merge ratio",
    "cv": "held-out ratio (4^3 blocks)",
    "dec_cv": "held-out decided share",
    "nmax": "cost / own half-cut cost",
    "ang95": "relative rotation (deg)",
}


def statistics(names: list[str], cases: dict) -> list[dict]:
    """Every pair's statistics (module docstring) on the cases ``names``; prints the separation of each."""
    rows = []
    for name in names:
        make, top = cases[name]
        sc = make()
        for mode in ("cut", "over"):
            if mode == "cut":
                lab, ps = cut_labels(sc.labels, sc.poses)
                _fit(sc, ps.shape[1], init_labels=lab, init_poses=ps)
            else:
                _fit(sc, top)
            own, found = stats()
            maj, pur = classify(own, CAP["flat"], sc.labels)
            for r in found:
                r.update(kind="cut" if maj[r["i"]] == maj[r["j"]] else "joint", pur=min(pur[r["i"]], pur[r["j"]]),
                         case=name, mode=mode)  # fmt: skip
                if r["pur"] >= (0.85 if mode == "cut" else 0.9):
                    rows.append(r)
    cuts = [r for r in rows if r["kind"] == "cut"]
    joints = [r for r in rows if r["kind"] == "joint"]
    print(f"{len(rows)} pairs: {len(cuts)} cuts of one link, {len(joints)} true joints")
    for key in STATS:
        c, j = sorted(r[key] for r in cuts), sorted(r[key] for r in joints)
        if not c or not j:
            continue
        wrong, at = min((sum(x >= t for x in c) + sum(x < t for x in j), t) for t in c + j)
        print(f"{NAMES[key]:28s} cuts up to {c[-1]:8.3f}, joints from {j[0]:8.3f}: best threshold {at:.3f} "
              f"misjudges {wrong} of {len(rows)}")  # fmt: skip
    return rows


DEFAULT = ["arm24x9", "arm32x31", "arm48x61", "chain4", "hexapod7"]


def _fit(scene, parts, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        tic = time.perf_counter()
        r = artiseg.fit(scene.volumes, parts, spacing=scene.spacing, origin=scene.origin, **kw)
    return r, time.perf_counter() - tic


# --scores: whole-fit scores of each candidate count (issue 20) -----------------------------------------------------
def _sub(p: PoseProblem, idx) -> PoseProblem:
    return p.frames(torch.as_tensor(idx, dtype=torch.long))


def _squares_of(problem, rot, trans, part, voxel):
    """(F, P) squared residual (voxels) of every voxel under its part's (0-based ``part``) motion."""
    out = []
    for f in range(problem.fields.shape[0]):
        res = _sub(problem, [f]).residuals(rot[f : f + 1], trans[f : f + 1])[0]  # (R, P)
        out.append((res.double() / voxel).square().gather(0, part[None])[0])
    return torch.stack(out)


def scores(name: str, counts: list[int], held_out: bool = True) -> dict:
    """The whole-fit scores (module docstring) of fits of every count in ``counts`` on case ``name``."""
    from artiseg.config.fit import FitConfig
    from artiseg.core.confidence import voxel_margins
    from artiseg.core.em import run_em
    from artiseg.core.poses import interpolate_poses

    cfg = FitConfig()
    sc = _cases()[name][0]()
    vol, sp, _ = F._inputs(sc.volumes, sc.spacing, sc.origin)
    occ = vol[0] != 0
    problem, final, flat = F._problems(vol, occ, sp, cfg)
    shape, voxel, T = tuple(occ.shape), float(sp.min()), vol.shape[0]
    weight = cfg.model.evidence_frames / (T - 1)
    even, odd = torch.arange(0, T, 2), torch.arange(1, T, 2)
    if int(even[-1]) != T - 1:  # interpolation needs the last frame: extrapolate it as the last even one's
        known = torch.cat([even, torch.tensor([T - 1])])
    else:
        known = even
    out = {"case": name, "T": T, "P": int(flat.numel()), "true": int(sc.poses.shape[1]), "K": {}}
    for K in counts:
        tic = time.perf_counter()
        st = run_em(problem, flat, shape, K, cfg, voxel=voxel, final_problem=final, timings={})
        seconds = time.perf_counter() - tic
        own = st.posterior.argmax(0)
        lab = own > 0
        m = voxel_margins(st.squares, own)
        sizes = torch.bincount(own, minlength=K + 1)[1:]
        share = {}
        for key, scale in (("raw", 1.0), ("weighed", weight)):
            per = [float((m[own == p + 1] * scale >= 1).double().mean()) if int(sizes[p]) else 0.0 for p in range(K)]
            share[key] = (float((m[lab] * scale >= 1).double().mean()), min(per), per)
        g = own.new_zeros(shape[0] * shape[1] * shape[2])
        g[flat] = own
        row = {"seconds": seconds, "accuracy": artiseg.evaluate(g.reshape(shape), sc.labels).accuracy,
               "sizes": sizes.tolist(), "labelled": int(lab.sum()),
               "loglik_weighed": float(st.loglik.double().sum()) * weight,
               "decided": share["raw"][0], "least_decided": share["raw"][1],
               "decided_weighed": share["weighed"][0], "least_decided_weighed": share["weighed"][1],
               "part_decided_weighed": share["weighed"][2]}  # fmt: skip
        if held_out:
            se = run_em(_sub(problem, even), flat, shape, K, cfg, voxel=voxel, final_problem=_sub(final, even),
                        timings={})  # fmt: skip
            part = se.posterior[1:].argmax(0)
            rot = se.rotation if known is even else torch.cat([se.rotation, se.rotation[-1:]])
            trans = se.translation if known is even else torch.cat([se.translation, se.translation[-1:]])
            ir, it = interpolate_poses(known, rot, trans, T)
            fo = _sub(final, odd)
            w = torch.nn.functional.one_hot(part, K).T.to(fo.points.dtype)
            rr, tt, _ = optimize_poses(fo, ir[odd], it[odd], w, iterations=8, tol=1e-3 * voxel)
            row["held_out_interp"] = float(_squares_of(fo, ir[odd], it[odd], part, voxel).mean())
            row["held_out_refit"] = float(_squares_of(fo, rr, tt, part, voxel).mean())
        out["K"][K] = row
        print(f"{name:10s} K={K} acc {row['accuracy']:.3f} loglik(w) {row['loglik_weighed']:9.1f} decided "
              f"{row['decided']:.3f} least {row['least_decided']:.3f} | weighed {row['decided_weighed']:.3f} least "
              f"{row['least_decided_weighed']:.3f}"
              + (f" | held-out interp {row['held_out_interp']:.4f} refit {row['held_out_refit']:.4f}" if held_out
                 else "") + f"  {seconds:.1f} s", flush=True)  # fmt: skip
    return out


def run_case(name: str) -> dict:
    make, top = _cases()[name]
    scene = make()
    truth = scene.poses.shape[1]
    margin = evidence_margin(scene.volumes, scene.labels, scene.poses, spacing=scene.spacing, origin=scene.origin)
    decided = [float((margin[scene.labels == p] >= 1.0).double().mean()) for p in range(1, truth + 1)]
    row = {"case": name, "true": truth, "tellable": sum(d > 0.5 for d in decided), "decided": decided}
    for key, parts, kw in (("auto", "auto", {"max_parts": top}), ("given", truth, {})):
        r, wall = _fit(scene, parts, **kw)
        s = artiseg.evaluate(r.labels, scene.labels, margin=margin)
        row[key] = {"parts": r.parts, "accuracy": s.accuracy, "decided_accuracy": s.decidable_accuracy,
                    "seconds": wall, "identified": int(r.confidence.identified.sum())}  # fmt: skip
        if key == "auto":
            row[key]["tried"] = [list(t) for t in r.part_count.tried]
    return row


def print_table(rows: list[dict], header: bool = True) -> None:
    head = f"{'case':10s} {'true':>4s} {'tell':>4s} {'auto':>4s}  {'acc':>6s} {'acc(dec)':>8s} {'s':>6s}  " \
           f"{'given acc':>9s} {'acc(dec)':>8s} {'s':>6s}  tried"  # fmt: skip
    if header:
        print(head)
    for r in rows:
        a, g = r["auto"], r["given"]
        print(f"{r['case']:10s} {r['true']:4d} {r['tellable']:4d} {a['parts']:4d}  {a['accuracy']:6.3f} "
              f"{a['decided_accuracy']:8.3f} {a['seconds']:6.1f}  {g['accuracy']:9.3f} {g['decided_accuracy']:8.3f} "
              f"{g['seconds']:6.1f}  {a['tried']}")  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cases", nargs="+", default=DEFAULT, choices=sorted(_cases()))
    ap.add_argument("--json", help="also write the rows here")
    ap.add_argument("--statistics", action="store_true", help="the merge statistics on cut links vs true joints")
    ap.add_argument("--scores", action="store_true", help="whole-fit scores of fits with every count of --counts")
    ap.add_argument("--counts", nargs=2, type=int, default=[2, 6], metavar=("FROM", "TO"))
    ap.add_argument("--no-held-out", action="store_true", help="--scores without the held-out fits (half the time)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    if args.statistics:
        F.settle_parts = grab  # capture each fit's state for the measurement
        rows = statistics(args.cases, _cases())
    elif args.scores:
        ks = list(range(args.counts[0], args.counts[1] + 1))
        rows = [scores(name, ks, held_out=not args.no_held_out) for name in args.cases]
    else:
        rows = []
        for name in args.cases:
            rows.append(run_case(name))
            print_table(rows[-1:], header=len(rows) == 1)
        print()
        print_table(rows)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(rows, fh, indent=1)


if __name__ == "__main__":
    main()
