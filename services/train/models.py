"""The networks: two backbones, two heads, one interface (``build_model``).

Every model takes ``image`` (B, 3, 220, 220) float32, RGB, values 0..255, and
normalises it inside (``IMAGE_MEAN``/``IMAGE_STD``, stored in the model card),
so that the exported graph needs no preprocessing beyond resizing.

Backbones (``arch``):
- ``alexnet``: the paper's network (section 3, after DeepPose): the AlexNet
  convolution stack (96-256-384-384-256, with local response normalisation and
  max pooling), two 4096-wide fully connected layers with dropout, trained
  from scratch. About 47 M parameters before the output layer; at 220 x 220 the
  last feature map is 256 x 5 x 5.
- ``compact``: a faster network for CPU training and serving. The input is
  average-pooled to 110 x 110 inside the net, then seven 3x3 convolutions with
  batch norm and ReLU (four of them strided) reach 192 x 7 x 7; a 1x1
  convolution to 64 channels keeps the spatial layout (where the limbs are)
  for one 256-wide fully connected layer. About 1.5 M parameters before the
  output layer (2.8 M in all at K = 5000) and 0.15 GFLOP per image.

``backbone_blocks`` > 0 deepens either backbone: that many residual blocks
(``Residual``: two 3x3 convolutions with batch norm, added to their input)
after each tapped layer (``TAPS``: for ``compact`` at 28, 14 and 7 cells; per
block about 33 M multiply-adds at each grid, as channels double where cells
halve, and 0.04, 0.17 and 0.66 M parameters). The last batch
norm of each block starts at zero gain, so a block starts as the identity: a
trained network can grow them, or more of them after those it has, and carry
on from where it was (``fit``'s ``init_from``), as with the context path below.

Heads (``head``):
- ``classifier``: K logits over the pose classes (softmax, cross-entropy).
- ``hybrid``: the classifier plus a 2D joint branch, beyond the paper. The
  branch taps the backbone at three depths (``TAPS``), sums 1x1 projections
  of them at the shallowest tap's grid (28 x 28 for ``compact``), and turns
  two 3x3 convolutions into 14 heatmaps; a spatial softmax and the expected
  cell centre give each joint's position in px of the 220 box (integral
  regression, differentiable, trained with an L1 loss on the visible
  joints). The output is K logits followed by the 28 numbers of the 2D pose.
  ``context_blocks`` > 0 adds a context path at the middle tap's grid (14 x 14
  for ``compact``): that many dilated 3x3 convolutions (dilation 1, 2, 4,
  1, ...) over the middle and deep projections, then a 1x1 convolution whose
  weights start at zero, upsampled and added before the two 3x3
  convolutions. It widens what each heatmap cell sees (a foot's from the
  whole leg, left from right) at a fraction of the cost at 28 x 28, and since
  it starts as an exact zero, a trained branch can grow it and carry on from
  where it was (``fit``'s ``init_from``).
  ``global_context`` = 1 lets the branch read the backbone's embedding (the
  vector the class logits come from, which knows the whole body's pose and
  which way it faces): a linear map of it, added to every cell before the
  two 3x3 convolutions, its weights starting at zero like the context path's
  output, so a trained branch can grow it too. A wrist's heatmap cell sees a
  patch; whether the person faces the camera, and so which wrist is the
  left, is a question about the whole image.
  ``refine_blocks`` > 0 adds a second stage after the heatmaps (as the
  stages of a convolutional pose machine, Wei et al. 2016): a 1x1
  convolution over the branch's mixed features and its 14 heatmap scores,
  that many dilated 3x3 convolutions at the shallowest grid (dilation 2, 4,
  8, ...: three see about the whole 28 x 28 grid), and a 1x1 convolution to
  14 maps whose weights start at zero, added to the scores. Each joint's
  scores can then follow where the others' lie (an ankle's from its knee's,
  a left wrist's from the right one's), and since its output starts at zero
  a trained branch can grow it too.
  Why: a class mean is a coarse answer (the nearest of K=1000 classes lies
  27.5 px from a held-out LSPET pose on average), while the branch learns
  the 2D pose from the real photos' own annotations.
- ``regressor``: the paper's holistic baseline, 70 numbers: the 3D pose and
  the 2D pose concatenated, each normalised to about [-1, 1]
  (``encode_regression_targets``): 3D in metres divided by
  ``POSE_3D_RANGE_M`` (1.2 m: a torso-centred joint rarely lies further from
  the torso centre along one axis), 2D as (u / 220) * 2 - 1. The output is
  linear (no clipping), trained with a mean squared error.

``ExportGraph`` wraps a trained model with what the served ONNX graph adds:
softmax, top-k and the gather of the class-mean poses (or the regression
de-normalisation), producing the four outputs of the model-card contract.
For ``hybrid`` every hypothesis answers the branch's 2D pose, and its 3D pose
is its class mean moved across the image plane onto that 2D pose at the
class's weak-perspective scale (``shared.camera.place_on_image``; depths
from the class): the 2D pose is what the image shows, the hypotheses differ
in depth. ``refine=False`` serves the class means instead, as ``classifier``
does, for comparison. ``flip=True`` (class heads) also runs the network on
the mirrored image and averages: the class probabilities with those of each
class's mirror (``shared.clustering.mirror_classes``), and for the hybrid the
2D branch's heatmap scores with the mirrored image's, mirrored back
(``unmirror_heatmaps``), before the soft-argmax (test-time flip; twice the
compute). Averaging the scores multiplies the two spatial distributions
(their geometric mean): where one pass hesitates between two places, a left
and a right ankle say, the other's vote decides, where averaging the two
answers would land between them (the same weights on the held-out LSPET
photos: 23.25 -> 22.96 px, the head, feet and hands gaining most).
``zoom`` > 1 runs the network on the crop's centre enlarged that many times
(``zoom_centre``: the DESIGN box made tighter, 1.4 / zoom times the joints'
extent) and maps the answered 2D pose back into the crop (``unzoom``): a
slightly larger person, at no extra network compute (session 39, the same
weights on the held-out LSPET photos: 21.49 -> 21.11 px at 1.055; docs/accuracy.md,
"Test-time zoom"; a blur of the crop instead gained nothing in session 40, so
the gain is one of scale, not of the resample's softness). The class means answer as they are: they live in the
pose's own box, the crop.
"""

from __future__ import annotations

import torch
from torch import nn

from shared.camera import CROP_SIZE, weak_perspective_fit
from shared.clustering import mirror_classes
from shared.skeleton import FLIP_PERM, NUM_JOINTS, TORSO_JOINTS

ARCHS = ("alexnet", "compact")
HEADS = ("classifier", "regressor", "hybrid")
#: Heads whose answer is a set of pose classes.
CLASS_HEADS = ("classifier", "hybrid")
#: Per-channel RGB statistics (0..255 scale) the graph normalises with (ImageNet's).
IMAGE_MEAN = (123.675, 116.28, 103.53)
IMAGE_STD = (58.395, 57.12, 57.375)
#: The 3D normalisation constant of the regressor: metres / POSE_3D_RANGE_M.
POSE_3D_RANGE_M = 1.2
REGRESSION_DIM = NUM_JOINTS * 3 + NUM_JOINTS * 2
OUTPUT_NAMES = ("scores", "class_ids", "poses_3d", "poses_2d")
#: Where the hybrid head's 2D branch taps each backbone: (index in ``features``, channels), shallow to deep.
TAPS = {"compact": ((3, 48), (5, 96), (7, 192)), "alexnet": ((3, 96), (7, 256), (13, 256))}
JOINT_BRANCH_WIDTH = 64
#: Dilations of the hybrid branch's context path, repeated as blocks are added.
CONTEXT_DILATIONS = (1, 2, 4)
#: Dilations of the hybrid branch's refinement stage (at the shallowest grid), repeated likewise.
REFINE_DILATIONS = (2, 4, 8)
#: The parts a run may grow onto a network without them (``fit``'s ``init_from``): the setting that
#: sizes each (a count; 0: none) and its state-dict prefix.
GROWABLE = {"context_blocks": "joints.context.", "backbone_blocks": "blocks.", "global_context": "joints.embedding.",
            "refine_blocks": "joints.refine."}
#: The growable parts a run may also lengthen: a new residual block goes after those there, at its
#: identity start. (The context path and the refinement stage may not: their zero-start output
#: convolutions come last.)
APPENDABLE = ("backbone_blocks",)


class Normalise(nn.Module):
    """(x - mean) / std per channel, for (B, 3, H, W) input in 0..255."""

    def __init__(self, mean: tuple[float, ...] = IMAGE_MEAN, std: tuple[float, ...] = IMAGE_STD) -> None:
        super().__init__()
        self.register_buffer("mean", torch.tensor(mean, dtype=torch.float32).view(1, 3, 1, 1))
        self.register_buffer("std", torch.tensor(std, dtype=torch.float32).view(1, 3, 1, 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.mean) / self.std


def _alexnet_features() -> tuple[nn.Module, int]:
    features = nn.Sequential(
        nn.Conv2d(3, 96, 11, stride=4, padding=2), nn.ReLU(inplace=True),
        nn.LocalResponseNorm(5, alpha=1e-4, beta=0.75, k=2.0), nn.MaxPool2d(3, 2),
        nn.Conv2d(96, 256, 5, padding=2), nn.ReLU(inplace=True),
        nn.LocalResponseNorm(5, alpha=1e-4, beta=0.75, k=2.0), nn.MaxPool2d(3, 2),
        nn.Conv2d(256, 384, 3, padding=1), nn.ReLU(inplace=True),
        nn.Conv2d(384, 384, 3, padding=1), nn.ReLU(inplace=True),
        nn.Conv2d(384, 256, 3, padding=1), nn.ReLU(inplace=True),
        nn.MaxPool2d(3, 2),
        nn.Flatten(),
        nn.Dropout(0.5), nn.Linear(256 * 5 * 5, 4096), nn.ReLU(inplace=True),
        nn.Dropout(0.5), nn.Linear(4096, 4096), nn.ReLU(inplace=True),
    )
    return features, 4096


def _conv_bn(cin: int, cout: int, stride: int = 1, kernel: int = 3, dilation: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, kernel, stride, dilation * (kernel // 2), dilation, bias=False),
                         nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class Residual(nn.Module):
    """relu(x + BN(conv(relu(BN(conv(x)))))) with 3x3 convolutions; (B, C, h, w) -> (B, C, h, w).

    The last batch norm's gain starts at zero: for input after a ReLU (x >= 0)
    the block starts as the exact identity.
    """

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.body = nn.Sequential(_conv_bn(channels, channels),
                                  nn.Conv2d(channels, channels, 3, padding=1, bias=False), nn.BatchNorm2d(channels))
        nn.init.zeros_(self.body[-1].weight)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.relu(x + self.body(x))


def _compact_features() -> tuple[nn.Module, int]:
    features = nn.Sequential(
        nn.AvgPool2d(2),                       # 220 -> 110
        _conv_bn(3, 24, 2),                    # 55
        _conv_bn(24, 48, 2), _conv_bn(48, 48),     # 28
        _conv_bn(48, 96, 2), _conv_bn(96, 96),     # 14
        _conv_bn(96, 192, 2), _conv_bn(192, 192),  # 7
        _conv_bn(192, 64, 1, kernel=1),
        nn.Flatten(),
        nn.Linear(64 * 7 * 7, 256, bias=False), nn.BatchNorm1d(256), nn.ReLU(inplace=True),
        nn.Dropout(0.2),
    )
    return features, 256


def zoomed_size(zoom: float, size: int = CROP_SIZE) -> int:
    """The side (px) that a ``size`` crop is resized to before its centre ``size`` x ``size`` is cut out, for
    ``zoom`` (>= 1): ``size * zoom`` rounded to a whole number of ``size``'s parity (1.1: 242), so the cut
    is centred to the pixel; the zoom served is that side / ``size``. Raises ValueError for ``zoom`` < 1."""
    if not zoom >= 1.0:
        raise ValueError(f"zoom {zoom}: needs zoom >= 1 (the network sees the crop's centre enlarged)")
    return size + 2 * round(size * (zoom - 1.0) / 2.0)


def zoom_centre(image: torch.Tensor, side: int) -> torch.Tensor:
    """(B, C, n, n) -> (B, C, n, n): the image resized to side x side (bilinear), its centre n x n cut out.

    The same as ``shared.camera.zoom_affine(n, n, side / n)`` under a bilinear warp: output pixel j samples
    the input at (n - 1) / 2 + (j - (n - 1) / 2) * n / side, about the centre pixel (``unzoom`` inverts it).
    """
    n = image.shape[-1]
    big = nn.functional.interpolate(image, size=(side, side), mode="bilinear", align_corners=False)
    cut = (side - n) // 2
    return big[:, :, cut:cut + n, cut:cut + n]


def unzoom(points: torch.Tensor, zoom: float, size: int = CROP_SIZE) -> torch.Tensor:
    """(..., 2) px in a ``zoom_centre``d crop -> the same points in the crop (pixel centres at whole px);
    ``zoom`` 1: the points themselves."""
    if zoom == 1.0:
        return points
    centre = (size - 1) / 2.0
    return centre + (points - centre) / zoom


def cell_centres(n: int, size: float = CROP_SIZE, like: torch.Tensor | None = None) -> torch.Tensor:
    """(n,) px: the centres of n cells tiling ``size`` px, (i + 0.5) * size / n (dtype and device of ``like``)."""
    kind = {} if like is None else {"dtype": like.dtype, "device": like.device}
    return (torch.arange(n, **kind) + 0.5) * (size / n)


def soft_argmax(logits: torch.Tensor, size: float = CROP_SIZE) -> torch.Tensor:
    """Expected position under a spatial softmax.

    logits: (B, J, h, w) heatmap scores over a grid of cells that tile a
    ``size`` x ``size`` px square. Returns (B, J, 2) px (u, v): the softmax
    weighted mean of the cell centres ((i + 0.5) * size / w).
    """
    if logits.dtype != torch.float32:  # under autocast: px need float32 (bf16 steps by 1 px at 220)
        logits = logits.float()
    b, j, h, w = logits.shape
    prob = torch.softmax(logits.reshape(b, j, h * w), dim=-1).reshape(b, j, h, w)
    us, vs = cell_centres(w, size, logits), cell_centres(h, size, logits)
    return torch.stack([(prob.sum(dim=2) * us).sum(dim=-1), (prob.sum(dim=3) * vs).sum(dim=-1)], dim=-1)


def unmirror_heatmaps(heatmaps: torch.Tensor) -> torch.Tensor:
    """The 2D branch's scores for a mirrored image, in the frame of the image itself.

    heatmaps: (B, 14, h, w) scores of ``torch.flip(image, dims=[3])``.
    Returns (B, 14, h, w): columns reversed and the joints' sides swapped
    (``skeleton.FLIP_PERM``). The cell grid mirrors as u -> 220 - u, half a
    px from the pixel grid's u -> 219 - u (``shared.sources.mirror_pose``):
    ``FLIP_SHIFT_PX``.
    """
    return torch.flip(heatmaps[:, list(FLIP_PERM)], dims=[3])


#: What moves the soft-argmax of scores averaged with ``unmirror_heatmaps``' into the pixel grid's
#: frame (px, u then v): an image that is its own mirror answers u = 109.5, the pixel grid's middle,
#: and the mirrored image's answer is the mirror of the image's (``shared.sources.mirror_pose``).
FLIP_SHIFT_PX = (-0.5, 0.0)


def _zero_start(layer: nn.Module) -> nn.Module:
    """``layer`` (a convolution or a linear map) with its weights and bias at zero: the output of a part
    grown onto a trained branch, so that the grown network starts as exactly the one it grew from."""
    nn.init.zeros_(layer.weight)
    nn.init.zeros_(layer.bias)
    return layer


def _dilated(width: int, n: int, dilations: tuple[int, ...]) -> list[nn.Module]:
    """n 3x3 convolutions ``width`` -> ``width`` with batch norm and ReLU, dilated by ``dilations`` in turn."""
    return [_conv_bn(width, width, dilation=dilations[i % len(dilations)]) for i in range(n)]


class JointBranch(nn.Module):
    """The hybrid head's 2D branch (module docstring).

    forward(list of three backbone maps (B, C_i, h_i, w_i), shallow first, and with
    ``embedding`` > 0 the backbone's embedding (B, embedding)) ->
    (B, 14, h_0, w_0) heatmap scores (logits) at the shallowest map's grid;
    ``soft_argmax`` of them is the 2D pose, (B, 14, 2) px in the 220 box.
    """

    def __init__(self, channels: tuple[int, ...], width: int = JOINT_BRANCH_WIDTH, context_blocks: int = 0,
                 embedding: int = 0, refine_blocks: int = 0) -> None:
        super().__init__()
        self.laterals = nn.ModuleList(nn.Conv2d(c, width, 1) for c in channels)
        self.embedding = _zero_start(nn.Linear(embedding, width)) if embedding > 0 else None
        self.context = None
        if context_blocks > 0:
            out = _zero_start(nn.Conv2d(width, width, 1))  # made first, as always: the same seeded weights
            self.context = nn.Sequential(*_dilated(width, context_blocks, CONTEXT_DILATIONS), out)
        self.mix = nn.Sequential(_conv_bn(width, width), _conv_bn(width, width))
        self.heatmaps = nn.Conv2d(width, NUM_JOINTS, 1)
        self.refine = None
        if refine_blocks > 0:
            out = _zero_start(nn.Conv2d(width, NUM_JOINTS, 1))
            self.refine = nn.Sequential(_conv_bn(width + NUM_JOINTS, width, kernel=1),
                                        *_dilated(width, refine_blocks, REFINE_DILATIONS), out)

    def forward(self, maps: list[torch.Tensor], embedding: torch.Tensor | None = None) -> torch.Tensor:
        def resize(x: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
            return nn.functional.interpolate(x, size=like.shape[-2:], mode="bilinear", align_corners=False)

        shallow, middle, deep = (lateral(m) for lateral, m in zip(self.laterals, maps))
        x = shallow + resize(middle, shallow) + resize(deep, shallow)
        if self.context is not None:
            x = x + resize(self.context(middle + resize(deep, middle)), shallow)
        if self.embedding is not None:
            x = x + self.embedding(embedding)[:, :, None, None]
        x = self.mix(x)
        scores = self.heatmaps(x)
        if self.refine is not None:
            scores = scores + self.refine(torch.cat([x, scores], dim=1))
        return scores


class PoseNet(nn.Module):
    """normalise -> backbone -> linear output layer (and, for ``hybrid``, the 2D branch).

    forward(image (B, 3, 220, 220) float32 RGB 0..255) -> (B, K) class logits
    (classifier), (B, 70) normalised poses (regressor), or (B, K + 28): K
    logits then the (14, 2) px 2D pose flattened (hybrid; ``split_hybrid``),
    the soft-argmax of the 2D branch's heatmaps. ``heatmaps=True``: the pair
    (the output layer's (B, K) or (B, 70), and for ``hybrid`` the 2D branch's
    (B, 14, h, w) heatmap scores, else None) instead; ``join_heads`` of it is
    the output above.
    ``backbone_blocks`` residual blocks follow each tapped layer (``blocks``,
    keyed by the layer's index).
    """

    def __init__(self, arch: str, head: str, num_classes: int, context_blocks: int = 0,
                 backbone_blocks: int = 0, global_context: int = 0, refine_blocks: int = 0) -> None:
        super().__init__()
        if arch not in ARCHS:
            raise ValueError(f"unknown architecture {arch!r}; choose one of {ARCHS}")
        if head not in HEADS:
            raise ValueError(f"unknown head {head!r}; choose one of {HEADS}")
        if (context_blocks or global_context or refine_blocks) and head != "hybrid":
            raise ValueError(f"the context path, the global context and the refinement stage belong to the "
                             f"hybrid head's 2D branch, not to a {head!r} head")
        self.arch, self.head_type, self.num_classes = arch, head, num_classes
        self.normalise = Normalise()
        self.features, width = _alexnet_features() if arch == "alexnet" else _compact_features()
        self.output = nn.Linear(width, num_classes if head in CLASS_HEADS else REGRESSION_DIM)
        self.blocks = nn.ModuleDict({str(i): nn.Sequential(*(Residual(c) for _ in range(backbone_blocks)))
                                     for i, c in TAPS[arch]} if backbone_blocks else {})
        self.taps = tuple(i for i, _ in TAPS[arch]) if head == "hybrid" else ()
        self.joints = JointBranch(tuple(c for _, c in TAPS[arch]), context_blocks=context_blocks,
                                  embedding=width if global_context else 0,
                                  refine_blocks=refine_blocks) if head == "hybrid" else None

    def forward(self, image: torch.Tensor, heatmaps: bool = False
                ) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor | None]:
        x = self.normalise(image)
        maps = []
        for i, layer in enumerate(self.features):
            x = layer(x)
            if str(i) in self.blocks:
                x = self.blocks[str(i)](x)
            if i in self.taps:
                maps.append(x)
        heads = self.output(x), None if self.joints is None else self.joints(maps, x)
        return heads if heatmaps else join_heads(*heads)


def join_heads(out: torch.Tensor, heatmaps: torch.Tensor | None) -> torch.Tensor:
    """``PoseNet``'s pair (``heatmaps=True``) -> its output: ``out``, and for the hybrid the soft-argmax
    of ``heatmaps`` after it, (B, K + 28)."""
    return out if heatmaps is None else torch.cat([out, soft_argmax(heatmaps).flatten(1)], dim=1)


def split_hybrid(out: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, K + 28) hybrid output -> (logits (B, K), pose_2d (B, 14, 2) px in the 220 box)."""
    n2 = NUM_JOINTS * 2
    return out[:, :-n2], out[:, -n2:].reshape(-1, NUM_JOINTS, 2)


def build_model(arch: str, head: str = "classifier", num_classes: int = 5000, context_blocks: int = 0,
                backbone_blocks: int = 0, global_context: int = 0, refine_blocks: int = 0) -> PoseNet:
    """The one constructor of every model (see the module docstring).

    ``compact`` keeps its convolution weights channels-last: oneDNN's CPU
    convolutions train 4-11 % more images/s that way (benchmarks/train_bench.py,
    2-core x86 VM, batch 64). AlexNet stays contiguous: with its local response
    normalisation it trained slower channels-last. The layout changes no value
    beyond float rounding, and checkpoints load into either layout.
    """
    net = PoseNet(arch, head, num_classes, context_blocks, backbone_blocks, global_context, refine_blocks)
    return net.to(memory_format=torch.channels_last) if arch == "compact" else net


def encode_regression_targets(pose_3d: torch.Tensor, pose_2d: torch.Tensor) -> torch.Tensor:
    """(B, 14, 3) mm and (B, 14, 2) px (220 box) -> (B, 70), each part in about [-1, 1]."""
    p3 = pose_3d / (1000.0 * POSE_3D_RANGE_M)
    p2 = pose_2d / CROP_SIZE * 2.0 - 1.0
    return torch.cat([p3.flatten(1), p2.flatten(1)], dim=1)


def decode_regression(out: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, 70) -> (pose_3d (B, 14, 3) mm, pose_2d (B, 14, 2) px); inverse of the encoding."""
    n3 = NUM_JOINTS * 3
    pose_3d = out[:, :n3].reshape(-1, NUM_JOINTS, 3) * (1000.0 * POSE_3D_RANGE_M)
    pose_2d = (out[:, n3:].reshape(-1, NUM_JOINTS, 2) + 1.0) * (CROP_SIZE / 2.0)
    return pose_3d, pose_2d


class ExportGraph(nn.Module):
    """A trained PoseNet plus the answer stage of the served graph.

    forward(image (B, 3, 220, 220) float32 RGB 0..255) -> (scores (B, T)
    float32 softmax probabilities, sorted descending; class_ids (B, T) int64;
    poses_3d (B, T, 14, 3) mm; poses_2d (B, T, 14, 2) px in the 220 box).
    Classifier: T = min(top_k, K) and the poses are the class means. Hybrid:
    the same classes, with the poses placed on the 2D branch's answer (module
    docstring) unless ``refine`` is False. Regressor: T = 1, scores 1.0,
    class_ids -1, and the poses are the de-normalised output. ``flip``: the
    test-time flip of the module docstring (class heads only). ``zoom``: the
    network sees the crop's centre enlarged that many times (rounded by
    ``zoomed_size``; ``self.zoom`` is the value served), and the 2D pose it
    answers is mapped back into the crop (the class means' are not: they live
    in the pose's own box).
    """

    def __init__(self, net: PoseNet, means_3d: torch.Tensor | None = None,
                 means_2d: torch.Tensor | None = None, top_k: int = 50, refine: bool = True,
                 flip: bool = False, zoom: float = 1.0) -> None:
        super().__init__()
        self.net = net
        self.zoomed_side = zoomed_size(zoom)
        self.zoom = self.zoomed_side / CROP_SIZE  # as served: rounded to a whole side
        self.classifier = net.head_type in CLASS_HEADS
        self.refine = refine and net.head_type == "hybrid"
        if flip and not self.classifier:
            raise ValueError("the test-time flip needs a class head")
        self.flip = flip
        if self.classifier:
            if means_3d is None or means_2d is None or len(means_3d) != net.num_classes:
                raise ValueError("a classifier export needs K class-mean 3D and 2D poses")
            self.register_buffer("means_3d", means_3d.to(torch.float32).clone())
            self.register_buffer("means_2d", means_2d.to(torch.float32).clone())
            if self.refine:
                scale, offset = weak_perspective_fit(means_3d.numpy(), means_2d.numpy())
                self.register_buffer("scale", torch.from_numpy(scale).to(torch.float32))
                self.register_buffer("offset", torch.from_numpy(offset).to(torch.float32))
        if flip:
            self.register_buffer("mirror", torch.from_numpy(mirror_classes(self.means_3d.numpy())))
            self.register_buffer("flip_shift", torch.tensor(FLIP_SHIFT_PX, dtype=torch.float32))
        self.top_k = min(top_k, net.num_classes) if self.classifier else 1

    def forward(self, image: torch.Tensor) -> tuple[torch.Tensor, ...]:
        image = self.seen(image)
        if not self.flip:
            return self.answer(*self.net(image, heatmaps=True), image)
        # The mirrored pass batched with the plain one: one run of the network over 2B images.
        out, heatmaps = self.net(torch.cat([image, torch.flip(image, dims=[3])]), heatmaps=True)
        out = out.reshape(2, -1, out.shape[1])
        if heatmaps is not None:
            heatmaps = heatmaps.reshape(2, -1, *heatmaps.shape[1:])
            return self.decode(out[0], heatmaps[0], (out[1], heatmaps[1]))
        return self.decode(out[0], None, (out[1], None))

    def seen(self, image: torch.Tensor) -> torch.Tensor:
        """(B, 3, 220, 220) -> the same as the net sees it: its centre enlarged by ``zoom`` (itself at 1)."""
        return zoom_centre(image, self.zoomed_side) if self.zoom != 1.0 else image

    def answer(self, out: torch.Tensor, heatmaps: torch.Tensor | None, image: torch.Tensor
               ) -> tuple[torch.Tensor, ...]:
        """``forward`` given the net's pair (``heatmaps=True``) for ``image`` (the flip runs it once more),
        ``image`` as the net saw it (zoomed, with ``zoom``)."""
        mirrored = self.net(torch.flip(image, dims=[3]), heatmaps=True) if self.flip else None
        return self.decode(out, heatmaps, mirrored)

    def decode(self, out: torch.Tensor, heatmaps: torch.Tensor | None,
               mirrored: tuple[torch.Tensor, torch.Tensor | None] | None) -> tuple[torch.Tensor, ...]:
        """``forward`` given the net's pair for the image and, with the flip, for its mirror image."""
        if not self.classifier:
            pose_3d, pose_2d = decode_regression(out)
            pose_2d = unzoom(pose_2d, self.zoom)
            scores = torch.ones_like(out[:, :1])
            class_ids = (torch.zeros_like(out[:, :1]) - 1.0).to(torch.int64)
            return scores, class_ids, pose_3d.unsqueeze(1), pose_2d.unsqueeze(1)
        probs = torch.softmax(out, dim=1)
        if mirrored is not None:
            out_m, heatmaps_m = mirrored
            # P(class k | image) from the mirror: P(mirror of k | mirrored image).
            probs = 0.5 * (probs + torch.softmax(out_m, dim=1)[:, self.mirror])
            if heatmaps is not None:
                heatmaps = 0.5 * (heatmaps + unmirror_heatmaps(heatmaps_m))
        scores, class_ids = torch.topk(probs, self.top_k, dim=1)
        if not self.refine:
            return scores, class_ids, self.means_3d[class_ids], self.means_2d[class_ids]
        pose_2d = unzoom(soft_argmax(heatmaps) + (self.flip_shift if self.flip else 0.0), self.zoom)
        poses_2d = pose_2d.unsqueeze(1).expand(-1, self.top_k, -1, -1)
        # shared.camera.place_on_image, in torch: x, y = (u - offset) / scale, z kept, re-centred on the torso.
        xy = (poses_2d - self.offset[class_ids].unsqueeze(2)) / self.scale[class_ids][..., None, None]
        poses_3d = torch.cat([xy, self.means_3d[class_ids][..., 2:]], dim=-1)
        poses_3d = poses_3d - poses_3d[:, :, list(TORSO_JOINTS)].mean(dim=2, keepdim=True)
        return scores, class_ids, poses_3d, poses_2d.contiguous()
