"""PNG figures of a confidence evaluation (the paper's Figs. 3–5 and a reliability diagram)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

from confidence import metrics as cm  # noqa: E402
from confidence.coverage import coverage_map  # noqa: E402

LABELS = {"inliers": "inlier count", "confidence": "confidence γ"}


def _save(fig, path: Path, tight: bool = True):
    """Write the figure and close it; the closed figure is returned, so what was plotted can
    be read back (`fig.axes[0].lines[0].get_xydata()`). `tight=False` keeps the figure's
    own margins (tight_layout draws the figure once more to measure its text)."""
    if tight:
        fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return fig


def pr_figure(path: Path, scores: dict, labels: np.ndarray, title: str) -> Figure:
    fig, ax = plt.subplots(figsize=(4.5, 4))
    for name, score in scores.items():
        if labels.any():
            precision, recall = cm.pr_curve(score, labels)
            ax.plot(recall, precision, label=f"{LABELS.get(name, name)} "
                    f"(AUC {100 * cm.pr_auc(score, labels):.1f}%)")
    ax.set(xlabel="recall", ylabel="precision", xlim=(0, 1), ylim=(0, 1.02), title=title)
    if ax.lines:
        ax.legend(loc="lower left")
    return _save(fig, path)


HISTOGRAM_COLUMNS = 4  # the feature sets reach 17 features: rows of four stay readable


def histograms(path: Path, features: dict, labels: np.ndarray) -> Figure:
    """One histogram per feature, correct against incorrect candidates, four to a row
    (filled outlines: one polygon each, not a patch per bin), with one legend for all and
    margins set in inches: a panel's legend and tight_layout made this figure of up to 20
    panels cost half of an evaluation (3.1 against 1.6 s on this machine)."""
    columns = min(HISTOGRAM_COLUMNS, len(features))
    rows = -(-len(features) // columns)
    fig, axes = plt.subplots(rows, columns, figsize=(4 * columns, 3.2 * rows), squeeze=False)
    for ax, (name, values) in zip(axes.ravel(), features.items(), strict=False):
        bins = np.linspace(values.min(), values.max() + 1e-9, 30)
        for subset, label in ((values[labels], "correct"), (values[~labels], "incorrect")):
            ax.hist(subset, bins, alpha=0.6, density=True, label=label, histtype="stepfilled")
        ax.set(title=name, xlabel=name)
    for ax in axes.ravel()[len(features):]:
        ax.set_visible(False)
    width, height = fig.get_size_inches()
    fig.legend(*axes[0, 0].get_legend_handles_labels(), loc="upper right", ncols=2)
    fig.subplots_adjust(left=0.65 / width, right=1 - 0.2 / width, bottom=0.55 / height,
                        top=1 - 0.75 / height, wspace=0.3, hspace=0.55)
    return _save(fig, path, tight=False)


def reliability_figure(path: Path, rel: dict) -> Figure:
    fig, ax = plt.subplots(figsize=(4.5, 4))
    edges = np.array(rel["edges"])
    centers = (edges[1:] + edges[:-1]) / 2
    count = np.array(rel["count"])
    ax.bar(centers[count > 0], np.array(rel["accuracy"])[count > 0], width=0.09,
           alpha=0.7, label="observed share correct")
    ax.plot([0, 1], [0, 1], "k--", label="perfect calibration")
    ax.set(xlabel="γ", ylabel="share correct", xlim=(0, 1), ylim=(0, 1),
           title=f"reliability (ECE {rel['ece']:.3f}, Brier {rel['brier']:.3f})")
    ax.legend(loc="upper left")
    return _save(fig, path)


def coverage_figure(path: Path, image: np.ndarray, points: np.ndarray, title: str) -> Figure:
    h, w = image.shape[:2]
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.6))
    axes[0].imshow(image)
    axes[0].scatter(points[:, 0] - 0.5, points[:, 1] - 0.5, s=6, c="lime")
    axes[0].set_title(f"{len(points)} inliers")
    cov = coverage_map(points, w, h)
    axes[1].imshow(cov, cmap="gray")
    axes[1].set_title(f"coverage {100 * cov.mean():.1f}%")
    for ax in axes:
        ax.axis("off")
    fig.suptitle(title)
    return _save(fig, path)


def confidence_report(out: Path, dataset, test, scores, labels, best_rows, rel) -> None:
    pr_figure(out / "pr_extended.png", scores, labels, "extended test set")
    pr_figure(out / "pr_best.png", {k: v[best_rows] for k, v in scores.items()},
              labels[best_rows], "best candidates")
    histograms(out / "feature_histograms.png", test.features, labels)
    reliability_figure(out / "reliability.png", rel)
    if len(best_rows):
        row = int(best_rows[np.argmax(test.features["inliers"][best_rows])])
        query = str(test.query[row])
        points = test.extra["inliers_query"][row]
        coverage_figure(out / "coverage_example.png", dataset.query_image(query), points,
                        f"{query} ↔ {test.db_name[row]}")


def accuracy_figure(path: Path, by_threshold: dict) -> Figure:
    """Accuracy against the translation threshold at 10° (the paper's Fig. 7)."""
    thresholds = [float(k.split("m_")[0]) for k in by_threshold]
    fig, ax = plt.subplots(figsize=(4.5, 4))
    for name in ("oracle", "inliers", "confidence"):
        ax.plot(thresholds, [100 * by_threshold[k][name] for k in by_threshold], marker="o",
                label=LABELS.get(name, name))
    ax.set(xlabel="translation threshold (m), 10°", ylabel="accuracy (%)", ylim=(0, 100))
    ax.legend(loc="lower right")
    return _save(fig, path)


def risk_coverage_figure(path: Path, gamma: np.ndarray, correct: np.ndarray) -> Figure:
    """Precision of the accepted final poses against the share accepted, as γ0 falls."""
    share, precision = cm.risk_coverage(gamma, correct)
    fig, ax = plt.subplots(figsize=(4.5, 4))
    ax.plot(share, precision)
    ax.set(xlabel="share of queries accepted", ylabel="precision of accepted poses",
           xlim=(0, 1), ylim=(0, 1.02), title="gate: precision vs coverage")
    return _save(fig, path)


def pv_feature_figure(path: Path, pv_feature: dict) -> Figure:
    """PR-AUC with and without the PV score as a fourth feature (the paper's Fig. 6)."""
    sets = list(pv_feature)
    models = ["inliers", "full", "full+pv"]
    fig, ax = plt.subplots(figsize=(5, 3.6))
    width = 0.25
    for k, model in enumerate(models):
        values = [100 * (pv_feature[s][model] or 0.0) for s in sets]
        ax.bar(np.arange(len(sets)) + (k - 1) * width, values, width, label=model)
    ax.set_xticks(np.arange(len(sets)), sets)
    ax.set(ylabel="PR-AUC (%)", ylim=(0, 100), title="PV score as a feature")
    ax.legend()
    return _save(fig, path)


FLOOR_GAP_M = 2.0  # camera heights further apart than this are on different floors


def _top_view(up: np.ndarray) -> np.ndarray:
    """Rows: two horizontal axes (the floor, seen from above) and the vertical `up`."""
    up = np.asarray(up, float) / np.linalg.norm(up)
    helper = np.eye(3)[np.argmin(np.abs(up))]  # any axis not along up
    first = np.cross(up, helper)
    first /= np.linalg.norm(first)
    return np.stack([first, np.cross(up, first), up])


def _floors(height: np.ndarray) -> list[np.ndarray]:
    """Masks of the frames per floor: heights split where they jump by over FLOOR_GAP_M."""
    order = np.argsort(height)
    cuts = np.flatnonzero(np.diff(height[order]) > FLOOR_GAP_M) + 1
    return [np.isin(np.arange(len(height)), group) for group in np.split(order, cuts)]


def trajectory_figure(path: Path, truth: np.ndarray, fused: np.ndarray, fixes: np.ndarray,
                      accepted: np.ndarray, up: np.ndarray) -> Figure:
    """The trajectories seen from above (`up`: the world's vertical), one panel per floor:
    ground truth, the fused one (NaN rows: frames not placed) and each frame's own fix, green
    where the gate accepted it and red where it rejected it. All arrays are N×3 camera
    centres (NaN where none)."""
    view = _top_view(up)
    floors = _floors(truth @ view[2])
    fig, axes = plt.subplots(1, len(floors), figsize=(5 * len(floors), 4.5), squeeze=False)
    for k, (ax, floor) in enumerate(zip(axes.ravel(), floors, strict=True)):
        t, f, x = (np.where(floor[:, None], a, np.nan) @ view[:2].T
                   for a in (truth, fused, fixes))
        ax.plot(t[:, 0], t[:, 1], "k-", lw=1.5, label="ground truth")
        ax.plot(f[:, 0], f[:, 1], "b-", lw=1.0, label="fused")
        for mask, colour, label in ((accepted, "tab:green", "fix, accepted"),
                                    (~accepted, "tab:red", "fix, rejected")):
            ax.scatter(x[mask, 0], x[mask, 1], s=8, c=colour, label=label)
        # framed on the trajectories (1 m around them): a fix far off is counted, not drawn
        seen = np.vstack([t, f])
        low, high = np.nanmin(seen, axis=0) - 1.0, np.nanmax(seen, axis=0) + 1.0
        inside = np.all((x >= low) & (x <= high), axis=1)
        off = int((np.isfinite(x).all(axis=1) & ~inside).sum())
        ax.set(title=f"floor {k}" if len(floors) > 1 else "seen from above", aspect="equal",
               xlabel="m", ylabel="m", xlim=(low[0], high[0]), ylim=(low[1], high[1]))
        ax.legend(loc="best", fontsize=7,
                  title=f"{off} fixes over 1 m outside" if off else None, title_fontsize=7)
    return _save(fig, path)
