"""The train service: shards -> pose classes -> CNN -> model.onnx + model.json.

- ``data``: streaming reader of the shards (split, worker split, augmentation).
- ``classes``: mini-batch k-means of the oriented 3D poses (K classes).
- ``models``: the AlexNet-style and the compact network, classifier or regressor head.
- ``fit``: the training loop, checkpoints and resume.
- ``average``: one network from the mean of several runs' weights (runs of one lineage).
- ``evaluate``: 2D / 3D metrics of an ONNX model, a checkpoint or the mean-pose baseline.
- ``export`` and ``card``: the ONNX graph and its model card (contract: ``shared.modelcard``).
- ``jobs``: the same as RQ jobs on queue ``train``; ``__main__``: the CLI.
"""
