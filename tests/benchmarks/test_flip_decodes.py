import json

import numpy as np
import pytest
import torch

from benchmarks.flip_decodes import (error_rows, gaussian_prior, joint_profiles, served_zoom, sides_aligned,
                                    windowed_soft_argmax)
from shared.skeleton import FLIP_PERM, SIDE_GROUPS


def test_the_window_keeps_the_top_cells_neighbourhood_only():
    # Two equal-ish peaks on a 1 x 4 grid of 55 px cells (centres 27.5, 82.5, 137.5, 192.5): the plain
    # soft-argmax lands between them, the window of radius 1 about the top cell (1) sees cells 0 to 2.
    h = torch.tensor([[[[0.0, 5.0, 0.0, 4.9]]]])
    p = torch.softmax(torch.tensor([0.0, 5.0, 0.0]), 0)
    want = float((p * torch.tensor([27.5, 82.5, 137.5])).sum())
    got = windowed_soft_argmax(h, 1)
    assert float(got[0, 0, 0]) == pytest.approx(want, rel=1e-6)
    assert float(got[0, 0, 1]) == pytest.approx(110.0)  # one row: its centre
    assert float(windowed_soft_argmax(h, 3)[0, 0, 0]) > 120  # the whole grid again


def test_the_prior_is_a_log_gaussian_about_each_joint_on_the_cell_centres():
    pose = torch.tensor([[[27.5, 82.5]]])  # the centre of cell (row 1, column 0) of a 4 x 4 grid of 55 px
    prior = gaussian_prior(pose, 55.0, 4, 4)
    assert prior.shape == (1, 1, 4, 4)
    assert float(prior[0, 0, 1, 0]) == 0.0
    assert float(prior[0, 0, 1, 2]) == pytest.approx(-2.0)  # two cells (110 px) away: -(2 sigma)^2 / 2 sigma^2
    assert float(prior[0, 0, 2, 1]) == pytest.approx(-1.0)  # one cell along each axis


def test_the_mirrored_pass_takes_the_unmirrored_sides_of_a_group_only_where_they_disagree_by_the_margin():
    # Two photos. The unmirrored answer puts every joint at (10 j, 0). The mirrored one agrees on the
    # arms in both, and on the legs of photo 0; on photo 1 its legs are the swap of the other's.
    answer = torch.stack([torch.arange(14.0) * 10, torch.zeros(14)], dim=-1).expand(2, 14, 2)
    answer_back = answer.clone()
    legs = list(SIDE_GROUPS["legs"])
    answer_back[1, legs] = answer[1, list(FLIP_PERM[legs])]
    # Each map holds its own channel number, so the output names the channel it came from.
    scores = torch.arange(14.0)[None, :, None, None].expand(2, 14, 3, 3).clone()
    out = sides_aligned(scores, answer, answer_back, margin_px=0.0)
    assert out[0, :, 0, 0].tolist() == list(range(14))  # agreeing: as it was
    assert out[1, :, 0, 0].tolist() == [float(i) for i in [*FLIP_PERM[:6], *range(6, 14)]]  # legs traded
    # The swap fits by 2 x (50 + 30 + 10) = 180 px summed over the six: a larger margin keeps the maps.
    assert torch.equal(sides_aligned(scores, answer, answer_back, margin_px=180.0), scores)
    assert torch.equal(sides_aligned(scores, answer, answer_back, margin_px=179.0), out)


def test_error_profile_counts_the_visible_errors_of_each_joint():
    errors = np.ones((4, 14))
    errors[:, 0] = [10.0, 20.0, 50.0, 100.0]
    errors[:, 5] = [30.0, np.nan, 60.0, 90.0]  # the left ankle hidden in one photo: three errors
    swapped = np.full((4, 14), 500.0)
    swapped[3, 0] = 5.0  # the other side's joint is 95 px closer in one photo
    p = joint_profiles(errors, swapped)["r_ankle"]
    assert p == pytest.approx({"mean": 45.0, "median": 35.0, "p90": 85.0, "gross_share": 0.5,
                               "gross_error_share": 150.0 / 180.0, "swap": 0.25})
    assert joint_profiles(errors, swapped)["l_ankle"]["mean"] == pytest.approx(60.0)


def test_error_rows_give_each_half_of_the_photos_its_own_figure():
    # Four photos, every joint visible; the answer is 3 px off on the first two and 5 px off on the last two.
    gt = np.zeros((4, 14, 2))
    answer = gt + np.array([[[3.0, 0.0]]] * 2 + [[[0.0, 5.0]]] * 2)
    (row,) = error_rows({"answer": answer}, gt, np.ones((4, 14), bool)).values()
    assert (row["first_half"], row["second_half"], row["all"]) == pytest.approx((3.0, 5.0, 4.0))
    assert row["feet"] == row["head"] == pytest.approx(4.0)


def test_the_zoom_decoded_is_the_one_the_card_beside_the_weights_serves(tmp_path):
    weights = tmp_path / "weights.pt"
    assert served_zoom(weights) == 1.0  # no card: no zoom
    (tmp_path / "model.json").write_text(json.dumps({"test_time_zoom": 232 / 220}))
    assert served_zoom(weights) == 232 / 220
    (tmp_path / "model.json").write_text(json.dumps({"test_time_flip": True}))  # a card from before the zoom
    assert served_zoom(weights) == 1.0
