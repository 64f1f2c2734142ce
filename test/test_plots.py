"""The evaluation figures: which matches the sheet shows, and that every figure is written.

The choice of examples is checked against a hand-made case whose decisions are written out
here; the figures are read back as images.
"""

import cv2
import numpy as np

from fmap_vpr.plots import (
    decisions,
    figure_paths,
    pick_examples,
    plot_match_sheet,
    write_match_figures,
)

# 6 queries, 10 references, the true references of query q are q and q + 1.
GT = np.zeros((6, 10), bool)
for q in range(6):
    GT[q, q:q + 2] = True
BEST = np.array([0, 1, 7, 3, 9, 5])
QUALITY = np.array([0.05, 0.2, 0.05, 0.05, 0.3, 0.05])
# accepted (quality <= 0.1): 0, 2, 3, 5; correct (best in GT): 0, 1, 3, 5
SIM = np.random.default_rng(0).random((10, 6))
SIM[3, 2], SIM[2, 2] = 0.99, 0.1  # query 2's most similar true reference is 3


def test_decisions_and_the_examples_shown():
    d = decisions(BEST, QUALITY, GT, 0.1)
    np.testing.assert_array_equal(d['accepted'], [1, 0, 1, 1, 0, 1])
    np.testing.assert_array_equal(d['correct'], [1, 1, 0, 1, 0, 1])
    examples = pick_examples(BEST, QUALITY, GT, SIM, 0.1, count=2)
    # correct: accepted ones first, spread (0 and 5 of 0, 3, 5); wrong: the accepted
    # error 2 first, then the rejected 4
    assert [(q, c, a) for q, _, _, c, a in examples] == [
        (0, True, True), (5, True, True), (2, False, True), (4, False, False)]
    by_query = {q: (m, t) for q, m, t, _, _ in examples}
    assert by_query[2] == (7, 3)
    for q, (matched, true_ref) in by_query.items():
        assert matched == BEST[q] and GT[q, true_ref]
        assert SIM[true_ref, q] == SIM[GT[q], q].max()
    # a query without a true reference is never shown
    no_truth = GT.copy()
    no_truth[2] = False
    assert 2 not in [e[0] for e in pick_examples(BEST, QUALITY, no_truth, SIM, 0.1, 2)]


def test_figures_are_written_beside_the_pr_curves(tmp_path):
    plot = tmp_path / 'gp.png'
    assert figure_paths(plot) == {'pr': plot, 'similarity': tmp_path / 'gp_similarity.png',
                                  'matches': tmp_path / 'gp_matches.jpg'}
    def image(i):  # grey panels: any strongly red pixel is a frame
        return np.full((36, 64, 3), 100 + 10 * i, np.uint8)

    written = write_match_figures({'baseline': (SIM, BEST, QUALITY),
                                   'filtered': (SIM, BEST, QUALITY)}, GT, 0.1, plot,
                                  image, image, np.arange(50, 56), 'test')
    assert written == {k: v for k, v in figure_paths(plot).items() if k != 'pr'}
    matrix = cv2.imread(str(written['similarity']))
    sheet = cv2.imread(str(written['matches']))
    assert matrix is not None and matrix.shape[1] > matrix.shape[0]  # two panels
    assert sheet is not None and sheet.shape[0] > sheet.shape[1]  # six rows of three
    # a wrong match is framed red: strongly red pixels exist on the sheet
    b, g, r = (sheet[..., i].astype(int) for i in range(3))
    assert ((r > 200) & (g < 60) & (b < 60)).sum() > 100
    plot_match_sheet([], image, image, tmp_path / 'empty.jpg')
    assert cv2.imread(str(tmp_path / 'empty.jpg')) is not None
