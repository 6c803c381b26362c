import numpy as np
import pytest
import torch

from services.train.__main__ import main as train_main
from services.train.average import average_checkpoints
from services.train.checkpoint import load_checkpoint, model_from_checkpoint, save_atomic
from services.train.export import export_model
from shared.errors import InvalidInputError


def scaled(ckpt: dict, factor: float, step: int) -> dict:
    """``ckpt`` with each floating-point tensor times ``factor``, as if another run had ended at ``step``."""
    model = {k: v * factor if v.is_floating_point() else v + 5 for k, v in ckpt["model"].items()}
    return {**ckpt, "model": model, "step": step, "commands": [f"run to {step}"]}


def test_the_average_is_the_mean_of_each_weight_and_the_first_runs_everything_else(trained_run):
    first = load_checkpoint(trained_run[0].checkpoint)
    # Weights w, 2w and 6w average to 3w (by hand: (1 + 2 + 6) / 3 = 3), each tensor in its own dtype.
    averaged = average_checkpoints([first, scaled(first, 2.0, 40), scaled(first, 6.0, 50)])
    for name, tensor in first["model"].items():
        expected = tensor * 3.0 if tensor.is_floating_point() else tensor  # batch counts: the first run's
        assert averaged["model"][name].dtype == tensor.dtype
        torch.testing.assert_close(averaged["model"][name], expected, rtol=1e-6, atol=1e-6, msg=name)
    assert averaged["settings"] == first["settings"] and averaged["step"] == first["step"]
    assert averaged["commands"] == first["commands"]
    np.testing.assert_array_equal(averaged["classes"]["means_3d"], first["classes"]["means_3d"])
    assert [(a["step"], a["commands"]) for a in averaged["averaged_with"]] == [(40, ["run to 40"]),
                                                                              (50, ["run to 50"])]
    assert "optimizer" not in averaged and "rng" not in averaged  # it starts runs; it cannot be resumed
    model_from_checkpoint(averaged)  # loads into the network as it is


def test_two_halves_of_a_difference_meet_in_the_middle(trained_run):
    first = load_checkpoint(trained_run[0].checkpoint)
    name = next(k for k, v in first["model"].items() if v.is_floating_point() and v.ndim == 4)
    a, b = ({**first, "model": {**first["model"], name: torch.full_like(first["model"][name], v)}} for v in (1., 4.))
    assert torch.all(average_checkpoints([a, b])["model"][name] == 2.5)


def test_runs_that_are_not_one_network_are_refused(trained_run):
    first = load_checkpoint(trained_run[0].checkpoint)
    classes = {**first["classes"], "means_3d": np.asarray(first["classes"]["means_3d"]) + 1.0}
    with pytest.raises(InvalidInputError, match=r"\['classes'\]"):
        average_checkpoints([first, {**first, "classes": classes}])
    with pytest.raises(InvalidInputError, match="num_classes"):
        average_checkpoints([first, {**first, "num_classes": first["num_classes"] + 1}])
    with pytest.raises(InvalidInputError, match="grown parts"):
        average_checkpoints([first, {**first, "context_blocks": 3}])
    name = next(iter(first["model"]))
    with pytest.raises(InvalidInputError, match="tensors"):
        average_checkpoints([first, {**first, "model": {**first["model"], name: torch.zeros(1)}}])
    with pytest.raises(InvalidInputError, match="two checkpoints or more"):
        average_checkpoints([first])


def test_the_cli_writes_an_average_that_exports_with_its_provenance(trained_run, tmp_path):
    first = load_checkpoint(trained_run[0].checkpoint)
    save_atomic(scaled(first, 0.5, 7), tmp_path / "other.pt")
    out = tmp_path / "avg" / "averaged.pt"
    assert train_main(["average", "--checkpoints", str(trained_run[0].run_dir), str(tmp_path / "other.pt"),
                       "--out", str(out)]) == 0
    averaged = load_checkpoint(out)
    name = next(k for k, v in first["model"].items() if v.is_floating_point())
    torch.testing.assert_close(averaged["model"][name], first["model"][name] * 0.75)
    card = export_model(out, tmp_path / "model")
    assert card["training"]["averaged_with"][0]["step"] == 7
    assert train_main(["average", "--checkpoints", str(out), "--out", str(tmp_path / "x.pt")]) == 2  # one: refused
