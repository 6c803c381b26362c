"""The served graph: a trained network plus softmax, top-k and the class-mean poses, with its
test-time decodes (the flip and the zoom).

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
slightly larger person, at no extra network compute (the same weights on
the held-out LSPET photos: 21.49 -> 21.11 px at 1.055; docs/accuracy.md,
"Test-time zoom"; a blur of the crop instead gains nothing, so the gain is one
of scale, not of the resample's softness). The class means answer as they are: they live in the
pose's own box, the crop.
"""

from __future__ import annotations

import torch
from torch import nn

from services.train.models import CLASS_HEADS, POSE_3D_RANGE_M, PoseNet, soft_argmax
from shared.camera import CROP_SIZE, weak_perspective_fit
from shared.clustering import mirror_classes
from shared.skeleton import FLIP_PERM, NUM_JOINTS, TORSO_JOINTS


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
