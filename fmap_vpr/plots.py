"""Figures of evaluation results (matplotlib, no display needed).

PR curves; similarity matrices with each query's decision marked; a sheet of correct and
wrong matches (query | matched | true reference), as VPR_Tutorial shows them.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import matplotlib

matplotlib.use('Agg')
import matplotlib.pyplot as plt  # after choosing the non-interactive backend
import numpy as np

from fmap_vpr.metrics import PRCurve


def plot_pr_curves(curves: dict[str, PRCurve], path: str | Path, title: str = '') -> None:
    """Save PR curves ({label: PRCurve}) as a PNG."""
    fig, ax = plt.subplots(figsize=(5, 4), dpi=120)
    for label, curve in curves.items():
        order = np.argsort(curve.recall, kind='stable')
        ax.plot(curve.recall[order], curve.precision[order],
                label=f'{label} (max F1 {curve.max_f1:.2f})')
    ax.set_xlabel('recall')
    ax.set_ylabel('precision')
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1.02)
    ax.grid(alpha=0.3)
    ax.legend(loc='lower left')
    if title:
        ax.set_title(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def decisions(best: np.ndarray, quality: np.ndarray, gt_rows: np.ndarray,
              threshold: float) -> dict[str, np.ndarray]:
    """Split queries by what was decided: ``accepted`` (quality <= threshold), ``correct``.

    ``gt_rows`` (M, N) is the hard ground truth of the M queries; a query without a true
    reference is never correct.
    """
    best = np.asarray(best, dtype=np.int64)
    gt_rows = np.asarray(gt_rows, dtype=bool)
    return {'accepted': np.asarray(quality) <= threshold,
            'correct': gt_rows[np.arange(best.size), best]}


def plot_similarity_matrix(panels: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]],
                           gt_rows: np.ndarray, threshold: float, path: str | Path,
                           query_indices: np.ndarray | None = None, title: str = '') -> None:
    """Save similarity matrices with the decisions marked, one panel per configuration.

    ``panels``: {label: (S, best, quality)} with S (references x queries, higher = more
    similar) as in VPR_Tutorial; ``gt_rows`` (queries x references) the hard ground truth,
    drawn as a white outline. On each matrix the best match of every query is marked: a
    green circle accepted and correct, a red cross accepted and wrong (what a robot would
    act on wrongly), a small grey dot rejected (quality > ``threshold``). ``query_indices``
    label the x axis with the queries' own indices. The panel title gives the accepted
    matches' precision.
    """
    gt_rows = np.asarray(gt_rows, dtype=bool)
    fig, axes = plt.subplots(1, len(panels), figsize=(4.6 * len(panels), 4.4), dpi=120,
                             squeeze=False)
    queries = (np.arange(gt_rows.shape[0]) if query_indices is None
               else np.asarray(query_indices))
    extent = (queries[0] - 0.5, queries[-1] + 0.5, gt_rows.shape[1] - 0.5, -0.5)
    for ax, (label, (sim, best, quality)) in zip(axes[0], panels.items()):
        d = decisions(best, quality, gt_rows, threshold)
        image = ax.imshow(sim, aspect='auto', interpolation='nearest', cmap='viridis',
                          extent=extent)
        ax.contour(queries, np.arange(gt_rows.shape[1]), gt_rows.T.astype(float), [0.5],
                   colors='white', linewidths=0.6)
        for keep, style in (((~d['accepted']), dict(marker='.', s=6, c='0.7', lw=0)),
                            ((d['accepted'] & d['correct']),
                             dict(marker='o', s=7, facecolors='none', edgecolors='lime',
                                  lw=0.5)),
                            ((d['accepted'] & ~d['correct']),
                             dict(marker='x', s=16, c='red', lw=1.0))):
            ax.scatter(queries[keep], np.asarray(best)[keep], **style)
        accepted = int(d['accepted'].sum())
        precision = (f'{d["correct"][d["accepted"]].mean():.2f}' if accepted else '-')
        ax.set_title(f'{label}: {accepted}/{d["accepted"].size} accepted, precision '
                     f'{precision}', fontsize=8)
        ax.set_xlabel('query')
        ax.set_ylabel('reference')
        fig.colorbar(image, ax=ax, fraction=0.046, pad=0.02, label='similarity')
    fig.suptitle((title + '\n' if title else '') + f'o accepted correct, x accepted wrong, '
                 f'. rejected (quality > {threshold:g}); white: ground truth', fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def pick_examples(best: np.ndarray, quality: np.ndarray, gt_rows: np.ndarray,
                  sim: np.ndarray, threshold: float, count: int = 3
                  ) -> list[tuple[int, int, int, bool, bool]]:
    """Choose queries to show: up to ``count`` correct and ``count`` wrong matches.

    Wrong matches that were accepted come first (the errors a robot would act on), then
    rejected ones; correct ones are accepted ones first. Each kind is spread evenly over the
    sequence. Returns ``(query row, matched reference, true reference, correct, accepted)``
    with the true reference the most similar of the query's ground-truth references;
    queries without a true reference are left out.
    """
    d = decisions(best, quality, gt_rows, threshold)
    gt_rows = np.asarray(gt_rows, dtype=bool)
    has_truth = gt_rows.any(axis=1)
    out = []
    for correct in (True, False):
        chosen: list[int] = []
        for accepted in (True, False):
            rows = np.flatnonzero((d['correct'] == correct) & (d['accepted'] == accepted)
                                  & has_truth)
            take = min(count - len(chosen), rows.size)
            if take > 0:
                chosen += [int(r) for r in rows[np.linspace(0, rows.size - 1, take)
                                                .round().astype(int)]]
        for q in chosen:
            truth = np.flatnonzero(gt_rows[q])
            true_ref = int(truth[np.argmax(np.asarray(sim)[truth, q])])
            out.append((q, int(best[q]), true_ref, correct, bool(d['accepted'][q])))
    return out


def plot_match_sheet(examples: list[tuple[int, int, int, bool, bool]],
                     query_image: Callable[[int], np.ndarray | None],
                     reference_image: Callable[[int], np.ndarray | None], path: str | Path,
                     query_labels: np.ndarray | None = None, title: str = '') -> None:
    """Save a sheet of matches (JPEG): per row query | matched reference | true reference.

    ``examples`` from :func:`pick_examples`; ``query_image(row)`` and
    ``reference_image(index)`` return RGB images (None: a blank panel). The matched
    reference is framed green when correct, red when wrong (as VPR_Tutorial's true and
    false positives); its caption says whether it was accepted.
    """
    if not examples:
        examples = []
    rows = max(1, len(examples))
    fig, axes = plt.subplots(rows, 3, figsize=(8.4, 1.9 * rows + 0.4), dpi=110,
                             squeeze=False)
    for ax in axes.ravel():
        ax.set_xticks([])
        ax.set_yticks([])
    for (q, matched, true_ref, correct, accepted), row in zip(examples, axes):
        label = q if query_labels is None else int(query_labels[q])
        panels = ((query_image(q), f'query {label}', 'black'),
                  (reference_image(matched), f'matched {matched}: '
                   f'{"correct" if correct else "WRONG"}, '
                   f'{"accepted" if accepted else "rejected"}',
                   'limegreen' if correct else 'red'),
                  (reference_image(true_ref), f'true reference {true_ref}', 'black'))
        for ax, (image, caption, colour) in zip(row, panels):
            if image is not None:
                ax.imshow(image)
            ax.set_title(caption, fontsize=8, color='red' if colour == 'red' else 'black')
            for spine in ax.spines.values():
                spine.set_edgecolor(colour)
                spine.set_linewidth(3 if colour != 'black' else 0.5)
    if not examples:
        axes[0, 1].set_title('no query with a ground-truth reference', fontsize=8)
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, pil_kwargs={'quality': 90})  # photographs: JPEG, a tenth of a PNG
    plt.close(fig)


def figure_paths(plot: str | Path) -> dict[str, Path]:
    """Return where the figures of ``--plot PATH`` go: PR curves, matrix, match sheet.

    ``pr.png`` -> ``pr.png``, ``pr_similarity.png``, ``pr_matches.jpg``.
    """
    plot = Path(plot)
    stem = plot.with_suffix('')
    return {'pr': plot, 'similarity': Path(f'{stem}_similarity.png'),
            'matches': Path(f'{stem}_matches.jpg')}


def write_match_figures(runs: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]],
                        gt_rows: np.ndarray, threshold: float, plot: str | Path,
                        query_image: Callable[[int], np.ndarray | None],
                        reference_image: Callable[[int], np.ndarray | None],
                        query_indices: np.ndarray | None = None, title: str = ''
                        ) -> dict[str, Path]:
    """Write the similarity matrices and the match sheet beside ``plot`` (the PR curves).

    ``runs``: {label: (S, best, quality)}, the last one is the one whose matches the sheet
    shows (the filtered run). ``query_image(row)`` gets the row among the scored queries.
    Returns the paths written (:func:`figure_paths`, without the PR curves).
    """
    paths = figure_paths(plot)
    plot_similarity_matrix(runs, gt_rows, threshold, paths['similarity'], query_indices,
                           title)
    label, (sim, best, quality) = list(runs.items())[-1]
    examples = pick_examples(best, quality, gt_rows, sim, threshold)
    wrong = sum(not correct for *_, correct, _ in examples)
    plot_match_sheet(examples, query_image, reference_image, paths['matches'],
                     query_indices, f'{title}{": " if title else ""}{label} matches '
                     f'(threshold {threshold:g})' + ('' if wrong else '; no wrong match'))
    return {k: v for k, v in paths.items() if k != 'pr'}
