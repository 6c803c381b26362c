"""The train service: shards -> pose classes -> CNN -> model.onnx + model.json.

- ``data``: streaming reader of the shards (split, worker split, augmentation).
- ``classes``: mini-batch k-means of the oriented 3D poses (K classes).
- ``models``: the AlexNet-style and the compact network, classifier or regressor head.
- ``fit``: the training loop, in named stages; ``losses``: its losses; ``runtime``: device,
  precision, process group, RNG states and SIGTERM.
- ``checkpoint``: save, load, resume, fine-tune from, and the servable graph of a checkpoint.
- ``average``: one network from the mean of several runs' weights (one lineage).
- ``predictors``: the ONNX model, a torch graph, the mean pose and MediaPipe BlazePose.
- ``evaluation``: 2D / 3D metrics and their tables; ``evaluate``: the ``eval`` command.
- ``lift``: shards of real photos labelled by a trained model.
- ``export`` and ``card``: the ONNX graph and its model card (contract: ``shared.modelcard``).
- ``jobs``: the same as RQ jobs on queue ``train``; ``__main__``: the CLI (``mocap-train``).
"""
