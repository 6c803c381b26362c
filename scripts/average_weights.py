"""The uniform average of several trainings of one network, as a weights-only checkpoint ("model soup").

    python -m scripts.average_weights OUT CHECKPOINT [CHECKPOINT ...]

Each CHECKPOINT is a ``fit`` checkpoint, its run directory or an exported ``weights.pt``; all must be
the same network (the same parameter names and shapes) over the same pose classes, such as the
attempts of one ``extend`` round, which start from the same weights. Every floating-point tensor of the
state dict (weights and BatchNorm running statistics) becomes the mean of the inputs'; the others
(BatchNorm step counts) are the first input's, as is the rest of the checkpoint (classes, settings,
history), plus ``averaged_from`` (the inputs' paths). OUT is then a start for ``services.train export``
(and ``eval``). An experiment, not a recipe step: the README gives what it measured.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from shared.errors import InvalidInputError
from services.train.fit import load_checkpoint, save_atomic, weights_only


def average_checkpoints(ckpts: list[dict]) -> dict:
    """The weights-only checkpoint whose state dict is the mean of ``ckpts``' (module docstring).

    InvalidInputError when there are none, or when they differ in parameter names, shapes or classes.
    """
    if not ckpts:
        raise InvalidInputError("no checkpoints to average")
    first = ckpts[0]

    def shapes(ckpt: dict) -> dict[str, tuple[int, ...]]:
        return {k: tuple(v.shape) for k, v in ckpt["model"].items()}

    first_shapes, first_means = shapes(first), np.asarray(first["classes"]["means_3d"])
    for other in ckpts[1:]:
        if shapes(other) != first_shapes:
            raise InvalidInputError("the checkpoints are not the same network (parameter names or shapes differ)")
        if not np.array_equal(np.asarray(other["classes"]["means_3d"]), first_means):
            raise InvalidInputError("the checkpoints have different pose classes")
    state = {k: torch.stack([c["model"][k].float() for c in ckpts]).mean(0).to(v.dtype)
             if v.is_floating_point() else v.clone() for k, v in first["model"].items()}
    return {**weights_only(first), "model": state}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path, help="the averaged weights-only checkpoint to write")
    parser.add_argument("checkpoints", type=Path, nargs="+", help="fit checkpoints, run directories or weights.pt")
    args = parser.parse_args(argv)
    averaged = average_checkpoints([load_checkpoint(p) for p in args.checkpoints])
    averaged["averaged_from"] = [str(p) for p in args.checkpoints]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    save_atomic(averaged, args.out)
    print(f"averaged {len(args.checkpoints)} checkpoints into {args.out}")


if __name__ == "__main__":
    main()
