"""Experiment: what a found car's score is made of, the class probability and the centerness, per 10 m band.

A camera detection's box score (perception.detection.decode_detections, Sparse4D's decoder) is sigmoid(class logit) x
sigmoid(centerness logit), and the centerness is trained towards exp(-centre error in m), so a box found 0.6 m off
scores at most about half its class probability. SparseDrive's planner reads the class probability alone. For each
visible GT car within 30 m of a checkpoint's test frames (the memory carried, as `gamead eval` runs them), the query
of the car class nearest to it within 4 m among the frame's 50 best boxes is "found"; per band the script reports the
found share and the medians of the found queries' class probability, centerness, their product and centre error.

Duplicates: one-to-one matching trains one query per car positive and its neighbours negative, so k queries a
classifier cannot tell apart would each settle near 1/k. Per found car the script also counts the car-class queries
(all of them, not only the 50 best) whose centre lies within DUP_RADIUS of the GT with class probability >= DUP_FLOOR,
and sums their class probabilities, and (when the model seeds queries from its 2D heatmap) how many of the frame's
seed anchors (dense_heads.lift_peaks, before decoding) lie within DUP_RADIUS of it.

    OMP_NUM_THREADS=1 .venv/bin/python -m experiments.camera.score_parts --ckpt RUN/checkpoint.pt --data STORE \
        --scenes city-000042 intersection-000042 ... [--out results/camera_score_parts]
"""

from __future__ import annotations

import argparse
import time
from typing import Any

import numpy as np
import torch

from gamead.checkpoint import model_from_checkpoint
from gamead.evaluate import run_model
from gamead.io import checkout_commit, write_results
from gamead.perception import sparse_perception
from gamead.perception.detection import QualityIndex
from gamead.types import AGENT_CLASSES, BoxIndex

BANDS = ((0.0, 10.0), (10.0, 20.0), (20.0, 30.0))
CAR = AGENT_CLASSES.index("car")
TOP = 50
RADIUS = 4.0
DUP_RADIUS = 2.0
DUP_FLOOR = 0.05


class Parts:
    """Per band: the found cars' (class probability, centerness, product, centre error, duplicates, their summed class
    probability), and the GT count."""

    def __init__(self) -> None:
        self.found: dict[int, list[tuple[float, ...]]] = {b: [] for b in range(len(BANDS))}
        self.seeds: list[torch.Tensor] = []  # the seed anchors (B, S, D) of the batch being scored, when seeding
        self.gt = dict.fromkeys(range(len(BANDS)), 0)

    def add(self, batch: Any, out: Any, keep: list[int]) -> None:
        last = out.perception.detection.last
        cls = last.cls_logits.sigmoid()  # (B, Q, K)
        centre = last.quality[..., QualityIndex.CENTERNESS].sigmoid()  # (B, Q)
        for i in keep:
            prob, label = cls[i].max(-1)  # (Q,)
            product = prob * centre[i]
            best = torch.topk(product, min(TOP, len(product))).indices
            cars = best[label[best] == CAR]
            xy = last.anchor[i, cars, :2].numpy()  # (n, 2)
            every = torch.nonzero((label == CAR) & (prob >= DUP_FLOOR)).flatten()
            every_xy, every_p = last.anchor[i, every, :2].numpy(), prob[every].numpy()
            seed_xy = self.seeds[-1][i, :, :2].numpy() if self.seeds else np.zeros((0, 2))
            seen = batch.agent_mask[i] & (batch.agent_num_points[i] >= 1) & (batch.agent_class[i] == CAR)
            for g in torch.nonzero(seen).flatten().tolist():
                gt_xy = batch.agent_boxes[i, g, [BoxIndex.X, BoxIndex.Y]].numpy()
                band = next((b for b, (lo, hi) in enumerate(BANDS) if lo <= np.linalg.norm(gt_xy) < hi), None)
                if band is None:
                    continue
                self.gt[band] += 1
                dist = np.linalg.norm(xy - gt_xy, axis=-1) if len(xy) else np.zeros(0)
                if len(dist) and dist.min() < RADIUS:
                    q = int(cars[int(np.argmin(dist))])
                    near = np.linalg.norm(every_xy - gt_xy, axis=-1) < DUP_RADIUS
                    seeds = float((np.linalg.norm(seed_xy - gt_xy, axis=-1) < DUP_RADIUS).sum())
                    row = (cls[i, q, CAR], centre[i, q], product[q], dist.min(), near.sum(), every_p[near].sum(), seeds)
                    self.found[band].append(tuple(float(v) for v in row))

    def table(self) -> list[dict[str, Any]]:
        rows = []
        for b, (lo, hi) in enumerate(BANDS):
            found = np.asarray(self.found[b]).reshape(-1, 7)
            med = np.median(found, 0) if len(found) else np.full(7, np.nan)
            prob_half, score_half = (float((found[:, col] >= 0.5).mean()) if len(found) else None for col in (0, 2))
            rows.append({"band": [lo, hi], "gt": self.gt[b], "found": len(found) / self.gt[b] if self.gt[b] else None,
                         "class_prob": float(med[0]), "centerness": float(med[1]), "score": float(med[2]),
                         "centre_error_m": float(med[3]), "duplicates": float(med[4]),
                         "duplicate_prob_sum": float(med[5]), "seeds_near": float(med[6]),
                         "class_prob_at_least_half": prob_half,
                         "score_at_least_half": score_half})  # fmt: skip
        return rows


def _pct(value: float | None) -> str:
    return "-" if value is None else f"{100 * value:.0f} %"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ckpt", required=True)
    parser.add_argument("--data", required=True)
    parser.add_argument("--scenes", nargs="+", required=True)
    parser.add_argument("--out", default=None, help="write OUT.json and OUT.md")
    args = parser.parse_args()
    torch.set_num_threads(1)
    model, _, state = model_from_checkpoint(args.ckpt)
    parts = Parts()
    lift = sparse_perception.lift_peaks

    def recording_lift(*a: Any, **k: Any) -> torch.Tensor:
        parts.seeds[:] = [lift(*a, **k)]  # the batch's seeds, read by parts.add after the forward
        return parts.seeds[0]

    sparse_perception.lift_peaks = recording_lift  # type: ignore[assignment]
    start = time.perf_counter()
    with torch.no_grad():
        run_model(model, args.data, args.scenes, 4, "cpu", False, parts.add)
    rows = parts.table()
    lines = [f"# What a found car's score is made of: {args.ckpt} (step {state['step']})", "",
             f"Commit `{checkout_commit(__file__)}`, {len(args.scenes)} scenes ({' '.join(args.scenes)}), "
             f"{time.perf_counter() - start:.0f} s. Found: the nearest car-class query within {RADIUS:g} m among the "
             f"frame's {TOP} best boxes; medians over the found. Duplicates: car-class queries within {DUP_RADIUS:g} m "
             f"of the GT with class probability >= {DUP_FLOOR:g}, and their summed class probability; seeds: the "
             f"frame's seed anchors (2D peaks lifted, before decoding) within {DUP_RADIUS:g} m of the GT.", "",
             "| band m | GT cars | found | class probability | centerness | box score (product) | centre error m | "
             "duplicates | their class p sum | seeds | class p >= 0.5 | score >= 0.5 |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for r in rows:
        found = "-" if r["found"] is None else f"{100 * r['found']:.0f} %"
        lines.append(f"| {r['band'][0]:.0f}-{r['band'][1]:.0f} | {r['gt']} | {found} | {r['class_prob']:.3f} | "
                     f"{r['centerness']:.3f} | {r['score']:.3f} | {r['centre_error_m']:.2f} | {r['duplicates']:.0f} | "
                     f"{r['duplicate_prob_sum']:.2f} | {r['seeds_near']:.0f} | "
                     f"{_pct(r['class_prob_at_least_half'])} | {_pct(r['score_at_least_half'])} |")  # fmt: skip
    result = {"checkpoint": args.ckpt, "step": int(state["step"]), "scenes": args.scenes, "rows": rows}
    if args.out:
        write_results(args.out, result, lines)
    else:
        print("\n".join(lines))


if __name__ == "__main__":
    main()
