"""The default configuration's figures on Gardens Point, pinned.

``fmap-vpr evaluate`` with every default (backbone, layer, runtime, cut-off) on the real
day_right -> night_right frames, calibration 0:50, test 50:200, tolerance 2 frames, window
10: the figures docs/results.md reports for the default (the protocol of `make results`).
An accidental change of the default network or layer, the preprocessing, the weights, the
calibration or the metrics moves them and fails here. When a change is meant to move them,
regenerate docs/results.md (`make results`) and update the pins with the reason.
"""

import json

import pytest

from fmap_vpr.cli import main

# In-process ROS graphs, node processes or real data: not in the fast tier.
pytestmark = pytest.mark.slow

#: The default backbone and layer (chosen by the protocol in docs/results.md).
DEFAULT = ('efficientnet_lite0', '_blocks.9._act1')
#: The pinned figures: (paper max F1, paper R@1, standard single-match AUC-PR, strict
#: standard R@1) for all maps and for the filtered descriptor, and the maps kept.
PINNED = {'baseline': (0.9547, 0.9133, 0.9619, 0.9133),
          'filtered': (0.9655, 0.9333, 0.9771, 0.9333),
          # the default re-ranks single frames (evaluate --rerank auto, as the nodes)
          'reranked': (0.9865, 0.9733, 1.0, 0.9733)}
PINNED_KEPT = 655
#: Standard R@1 in VPR_Tutorial's convention (soft ground truth +-8, 4 x the tolerance).
PINNED_STANDARD_R1 = {'baseline': 0.9667, 'filtered': 0.9733, 'reranked': 0.9933}
#: One query of 150 moves R@1 by 0.0067; runtimes agree to 1e-4 relative.
TOLERANCE = 0.007


def test_default_configuration_on_gardens_point(shared_datasets, tmp_path, capsys):
    gp = shared_datasets / 'gardens_point'
    out = tmp_path / 'report.json'
    assert main(['evaluate', '--reference', str(gp / 'day_right'), '--query',
                 str(gp / 'night_right'), '--tolerance-frames', '2', '--calibration', '0:50',
                 '--test', '50:', '--window', '10', '--json', str(out), '--quiet']) == 0
    report = json.loads(out.read_text())
    print(capsys.readouterr().out)
    assert (report['backbone'], report['layer']) == DEFAULT
    for part, (max_f1, r1, auc_single, std_r1) in PINNED.items():
        figures = report[part]
        got = (figures['max_f1'], figures['recall_at_1'],
               figures['standard']['auc_pr_single'], figures['standard']['recall_at_1_strict'])
        assert got == pytest.approx((max_f1, r1, auc_single, std_r1), abs=TOLERANCE), part
        assert figures['standard']['recall_at_1'] == pytest.approx(PINNED_STANDARD_R1[part],
                                                                   abs=TOLERANCE), part
    assert abs(report['maps_kept'] - PINNED_KEPT) <= 2
    assert report['reranked']['layer'] == '_blocks.9' and report['reranked']['k'] == 10
