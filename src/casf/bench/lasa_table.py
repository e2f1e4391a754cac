"""The LASA results as the paper's Table II: a block per metric, a row per method, a column per shape, with reference lines."""

from __future__ import annotations

import numpy as np

TABLE_METRICS = (
    ("masked_frechet", "masked F.D. vs unshaped SFP"),
    ("masked_frechet_gt", "masked F.D. vs ground truth"),
    ("mpd", "M.P.D."),
    ("int_violation", "IntViolation (Δt = 10 × LASA dt, s)"),
    ("min_clearance", "min clearance"),
    ("goal_distance", "final distance to goal"),
    ("success", "success rate over the starts"),
    ("masked_frechet_std", "masked F.D. vs unshaped, std over the starts"),
    ("starts_below_cbf", "starts whose masked F.D. is below the CBF-QP's from the same start (paired)"),
    ("frechet_gt", "Fréchet to the held-out demo, unshaped row = tracking without shaping; below: the training demos moved to each start"),
    ("early_at_goal", "rollouts at the goal before 0.9 x the demo's length (the prototype rejects them)"),
)


# Lines printed under a metric's block, from per-shape quantities every row carries: (label, row key).
REFERENCE_LINES = {
    "masked_frechet": (("(geometry floor)", "masked_frechet_floor"),),  # the unshaped rollouts pressed onto the boundary
    "frechet_gt": (("(demos' mean)", "tracking_reference_mean"), ("(best demo, oracle)", "tracking_reference_best")),
}


def format_table(rows: list[dict]) -> str:
    """The paper's Table II layout: one block per metric, a row per method, a column per shape (and the mean).

    Several rows of one (shape, method) — leave-one-out folds — are averaged. Cells are means over the
    rollouts from every start, except M.P.D. and min clearance (the worst start). Under the masked F.D. a line
    "(geometry floor)": the unshaped rollouts pressed onto the obstacles' boundary (:func:`pressed_onto_boundary`);
    under the Fréchet distance to the held-out demonstration the training demonstrations moved to each start, their
    mean and the nearest in hindsight (:func:`tracking_references`). Where the CBF-QP ran, each method's starts whose
    masked F.D. is below the CBF-QP's from the same start: a mean can be decided by a few starts that went the other
    way round.
    """
    shapes = list(dict.fromkeys(r["task"] for r in rows))
    methods = list(dict.fromkeys(r["method"] for r in rows))
    width = max(10, *(len(s) for s in shapes))
    lines = []
    for key, title in TABLE_METRICS:
        if not all(key in r for r in rows):  # a paired count needs the CBF-QP among the methods
            continue
        lines.append(f"{title}")
        lines.append(f"  {'method':<17}" + "".join(f"{s[:width]:>{width + 1}}" for s in shapes) + f"{'mean':>{width + 1}}")
        for m in methods:
            values = [float(np.mean([float(r[key]) for r in rows if r["task"] == s and r["method"] == m])) for s in shapes]
            mean = np.nanmean(values) if not all(np.isnan(values)) else float("nan")
            lines.append(f"  {m:<17}" + "".join(f"{v:>{width + 1}.4f}" for v in [*values, mean]))
        for label, reference in REFERENCE_LINES.get(key, ()):
            if all(reference in r for r in rows):
                values = [float(np.mean([r[reference] for r in rows if r["task"] == s])) for s in shapes]
                lines.append(f"  {label:<17}" + "".join(f"{v:>{width + 1}.4f}" for v in [*values, np.nanmean(values)]))
        lines.append("")
    return "\n".join(lines)

