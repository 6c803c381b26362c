"""Averaging checkpoints: known answers on small real checkpoint files."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from services.train.fit import CHECKPOINT_FORMAT, load_checkpoint
from shared.errors import InvalidInputError
from scripts.average_weights import average_checkpoints, main


def checkpoint(fill: float, steps: int, means_3d: np.ndarray | None = None, width: int = 3) -> dict:
    """A checkpoint in the trainer's format around a Linear + BatchNorm network whose every float is ``fill``."""
    net = torch.nn.Sequential(torch.nn.Linear(2, width), torch.nn.BatchNorm1d(width))
    state = {k: torch.full_like(v, fill) if v.is_floating_point() else torch.tensor(steps)
             for k, v in net.state_dict().items()}
    return {"format": CHECKPOINT_FORMAT, "step": steps, "model": state, "optimizer": {"lr": 1.0},
            "classes": {"means_3d": np.zeros((4, 14, 3)) if means_3d is None else means_3d}}


def test_the_mean_of_every_float_tensor_and_the_first_inputs_counts(tmp_path):
    paths = []
    for i, (fill, steps) in enumerate([(1.0, 5), (3.0, 7), (8.0, 9)]):
        paths.append(tmp_path / f"in{i}.pt")
        torch.save(checkpoint(fill, steps), paths[-1])
    main([str(tmp_path / "out" / "avg.pt"), *map(str, paths)])
    avg = load_checkpoint(tmp_path / "out" / "avg.pt")
    assert set(avg["model"]) == set(checkpoint(0, 0)["model"])
    for key, value in avg["model"].items():
        expected = 4.0 if value.is_floating_point() else 5  # (1 + 3 + 8) / 3; the first's step count
        assert torch.equal(value, torch.full_like(value, expected)), key
    assert "optimizer" not in avg  # weights only: it cannot be resumed
    assert avg["step"] == 5 and avg["averaged_from"] == [str(p) for p in paths]


def test_one_checkpoint_averages_to_itself():
    ckpt = checkpoint(2.5, 3)
    avg = average_checkpoints([ckpt])
    assert all(torch.equal(avg["model"][k], v) for k, v in ckpt["model"].items())


@pytest.mark.parametrize("other", [checkpoint(1.0, 1, width=4), checkpoint(1.0, 1, means_3d=np.ones((4, 14, 3)))],
                         ids=["another network", "other classes"])
def test_checkpoints_that_do_not_match_are_refused(other):
    with pytest.raises(InvalidInputError):
        average_checkpoints([checkpoint(1.0, 1), other])
    with pytest.raises(InvalidInputError):
        average_checkpoints([])
