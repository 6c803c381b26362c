"""Weight averaging: one network whose weights are the mean of several runs' of the same network.

Runs in one lineage (a run fine-tuned from another, the next from it, ...) end in points of one basin
of the loss, and the mean of such points tends to lie lower in it than the points themselves (the end
points of the cycles of a cyclical learning rate, averaged: stochastic weight averaging, Izmailov et
al. 2018). The recipe's ``extend`` steps are such cycles: each starts from the last with a
new warm-up and cosine, on the same pose classes.

Only networks that are one network can be averaged: the same architecture, head, K, grown parts and
tensors, and the same pose classes (the classifier's row k must mean class k in every run). The
BatchNorm statistics are averaged like the weights (they are not re-estimated on the training
images: that was no better on the held-out photos, docs/training.md).
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
import torch

from shared.errors import InvalidInputError
from services.train.fit import checkpoint_parts, weights_only

#: The checkpoint fields that make two runs one network (with the tensors' names and shapes).
SAME_NETWORK = ("arch", "head", "num_classes")


def average_checkpoints(ckpts: Sequence[dict]) -> dict:
    """The checkpoint of the mean of ``ckpts``' weights (checkpoint dicts as ``fit`` writes them).

    Each floating-point tensor of the state dict (parameters, BatchNorm running means and variances)
    is the element-wise mean over the runs, computed in float64 and stored in its own dtype; integer
    tensors (the BatchNorm batch counts, which nothing reads at test time) are the first run's.
    Every other field (settings, classes, mean pose, commands, step, history) is the first run's,
    without its resume state (it cannot be resumed, as ``fit.weights_only``), plus ``averaged_with``:
    for each other run, its ``step``, ``commands`` and ``init_from``.
    Raises InvalidInputError for fewer than two checkpoints, or ones that are not one network
    (SAME_NETWORK fields, grown parts, tensor names and shapes, pose classes).
    """
    if len(ckpts) < 2:
        raise InvalidInputError(f"averaging needs two checkpoints or more, got {len(ckpts)}")
    first = ckpts[0]

    def shapes(ckpt: dict) -> dict[str, tuple[int, ...]]:
        return {k: tuple(v.shape) for k, v in ckpt["model"].items()}

    for i, other in enumerate(ckpts[1:], start=1):
        differ = [k for k in SAME_NETWORK if other[k] != first[k]]
        differ += [] if checkpoint_parts(other) == checkpoint_parts(first) else ["grown parts"]
        differ += [] if shapes(other) == shapes(first) else ["tensors"]
        differ += [] if same_classes(first.get("classes"), other.get("classes")) else ["classes"]
        if differ:
            raise InvalidInputError(f"checkpoint {i} is not the same network as checkpoint 0: its {differ} differ",
                                    fields=differ)
    state = {}
    for name, tensor in first["model"].items():
        if tensor.is_floating_point():
            total = sum(c["model"][name].to(torch.float64) for c in ckpts)
            state[name] = (total / len(ckpts)).to(tensor.dtype)
        else:
            state[name] = tensor.clone()
    return {**weights_only(first), "model": state,
            "averaged_with": [{"step": c["step"], "commands": c["commands"], "init_from": c.get("init_from")}
                              for c in ckpts[1:]]}


def same_classes(a: dict | None, b: dict | None) -> bool:
    """Whether two checkpoints' pose classes (``classes`` fields: means_3d, means_2d, counts) are one set."""
    if a is None or b is None:
        return a is b
    return all(np.array_equal(np.asarray(a[k]), np.asarray(b[k])) for k in ("means_3d", "means_2d", "counts"))
