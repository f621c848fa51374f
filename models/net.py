"""FoodSeg: a compact single-stage instance segmenter for CPU inference.

The network follows CenterNet for detection and CondInst for masks:

    image (3, H, W) in 0..1
      -> resize to cfg.input_h x cfg.input_w, normalise          (inside the graph)
      -> small residual CNN, strides 2..32, top-down FPN
      -> heatmap (C, h4, w4) sigmoid, one channel per class      (stride 4)
      -> controller (P, h4, w4): the weights of a tiny per-instance mask head
      -> mask features (M, h2, w2)                               (stride 2)
    post-processing (also inside the graph, so the ONNX file is self-contained):
      3x3 max-pool peak extraction, TopK over classes x locations,
      per-peak dynamic mask head on [mask features, relative coordinates],
      each detection's class the channel of its peak (cfg.class_source = "peak") or the
      channel with the most heat pooled over its own mask ("mask"), its score the peak's,
      class-aware Matrix NMS (SOLOv2) on the score, masks on the mask features' grid
      (or resized to (H, W): FoodSegExport(full_size_masks=True)), boxes from the
      thresholded masks in input pixels.

Outputs follow torchvision's Mask R-CNN export, with N = cfg.max_detections fixed:
    boxes (N, 4) x0 y0 x1 y1 input pixels, labels (N) int64 (0 = background),
    scores (N) float32, masks (N, 1, h2, w2) float32 probabilities (N, 1, H, W) with
    full_size_masks; the caller resizes the ones it keeps.
Low-score rows are kept; the caller thresholds.

Class-agnostic head (cfg.head = "agnostic", the v4 model): the heatmap has one channel per
entry of cfg.detect_labels ("food", "plate", "bowl"), so a food is detected as food whatever
it is, and a separate classifier (stride 4, one channel per named food plus "unknown") names
it: its softmax is pooled over the detection's own mask, and the detection carries the named
food's label only when that food's pooled probability is >= cfg.name_threshold, else the
generic label "food". A fifth output, class_scores (N, len(labels)) float32, holds the pooled
probabilities in label space (the "unknown" share on the "food" label; a plate or bowl row is
one-hot); loaders that know only the four-output contract ignore it.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass

import torch
import torch.nn.functional as F
from torch import nn

from core.food_classes import LABELS

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


@dataclass
class FoodSegConfig:
    labels: tuple[str, ...] = LABELS  # index = class id, 0 = background
    input_h: int = 240  # internal resolution; the graph resizes any input to it
    input_w: int = 320
    widths: tuple[int, ...] = (16, 24, 48, 80, 112)  # channels at strides 2, 4, 8, 16, 32
    fpn_channels: int = 48
    mask_channels: int = 8  # M, mask-feature channels fed to the dynamic head
    mask_hidden: int = 8  # hidden width of the dynamic mask head
    max_detections: int = 20  # N of the ONNX outputs
    mask_threshold: float = 0.5  # for the boxes computed from the masks
    nms_sigma: float = 2.0  # Matrix NMS gaussian kernel
    # "peak": a detection's class is the channel of its peak (one cell decides);
    # "mask": the channel with the most heat over its mask. v3 was trained with the mask-pooled
    # class loss and on validation classifies better by its peak (MODEL_CARD.md), so "peak".
    class_source: str = "peak"
    # "class": one heatmap channel per class (v1-v3); "agnostic": heatmap channels are
    # detect_labels and a classifier names the foods (module docstring).
    head: str = "class"
    detect_labels: tuple[str, ...] = ()
    name_threshold: float = 0.5

    @property
    def num_classes(self) -> int:
        """Foreground classes; with head "class" also the heatmap channels (class id = channel + 1)."""
        return len(self.labels) - 1

    @property
    def agnostic(self) -> bool:
        return self.head == "agnostic"

    @property
    def num_heat(self) -> int:
        """Heatmap channels."""
        return len(self.detect_labels) if self.agnostic else self.num_classes

    @property
    def named_foods(self) -> tuple[str, ...]:
        """Agnostic head: the foods the classifier names (labels other than background and detect_labels)."""
        return tuple(x for x in self.labels[1:] if x not in self.detect_labels)

    @property
    def num_food_classes(self) -> int:
        """Agnostic head: classifier channels, the named foods plus "unknown" (the last)."""
        return len(self.named_foods) + 1

    @property
    def num_dynamic_params(self) -> int:
        m, h = self.mask_channels, self.mask_hidden
        return (m + 2) * h + h + h * h + h + h + 1

    def to_json(self) -> str:
        return json.dumps(asdict(self))

    @classmethod
    def from_dict(cls, d: dict) -> FoodSegConfig:
        d = dict(d)
        for key in ("labels", "widths", "detect_labels"):
            if key in d:
                d[key] = tuple(d[key])
        return cls(**d)


def conv_bn(c_in: int, c_out: int, stride: int = 1, k: int = 3) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, k, stride, k // 2, bias=False),
        nn.BatchNorm2d(c_out),
        nn.ReLU(inplace=True),
    )


class Block(nn.Module):
    """Residual block: stride-s 3x3 conv, depthwise 3x3, pointwise 1x1."""

    def __init__(self, c_in: int, c_out: int, stride: int) -> None:
        super().__init__()
        self.down = conv_bn(c_in, c_out, stride)
        self.body = nn.Sequential(
            nn.Conv2d(c_out, c_out, 3, 1, 1, groups=c_out, bias=False),
            nn.BatchNorm2d(c_out),
            nn.ReLU(inplace=True),
            nn.Conv2d(c_out, c_out, 1, bias=False),
            nn.BatchNorm2d(c_out),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.down(x)
        return F.relu(x + self.body(x))


class FoodSegNet(nn.Module):
    """Dense outputs for training; `FoodSegExport` wraps it with the post-processing."""

    def __init__(self, cfg: FoodSegConfig) -> None:
        super().__init__()
        self.cfg = cfg
        w = cfg.widths
        stages, c_prev = [], 3
        for c in w:
            stages.append(Block(c_prev, c, 2))
            c_prev = c
        self.stages = nn.ModuleList(stages)
        f = cfg.fpn_channels
        self.lateral = nn.ModuleList(nn.Conv2d(c, f, 1) for c in w[1:])  # strides 4..32
        self.global_ctx = nn.Conv2d(w[-1], f, 1)
        self.smooth = conv_bn(f, f)
        self.head = nn.Sequential(conv_bn(f, f), conv_bn(f, f))
        self.heatmap = nn.Conv2d(f, cfg.num_heat, 3, padding=1)
        if cfg.agnostic:
            if cfg.detect_labels[0] != "food" or any(x not in cfg.labels for x in cfg.detect_labels):
                raise ValueError(f"detect_labels {cfg.detect_labels} must start with 'food' and be labels")
            self.classifier = nn.Conv2d(f, cfg.num_food_classes, 3, padding=1)
        self.controller = nn.Conv2d(f, cfg.num_dynamic_params, 3, padding=1)
        self.mask_lateral = nn.Conv2d(w[0], f, 1)
        self.mask_branch = nn.Sequential(conv_bn(f, f), nn.Conv2d(f, cfg.mask_channels, 1))
        # CenterNet's prior: start with every class at p = 0.01 so focal loss is stable.
        nn.init.constant_(self.heatmap.bias, -4.6)
        nn.init.normal_(self.controller.weight, std=0.01)
        nn.init.zeros_(self.controller.bias)

    def forward(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        """x : (B, 3, input_h, input_w) float32, normalised.

        Returns heatmap logits (B, C, h4, w4), controller (B, P, h4, w4), mask features
        (B, M, h2, w2) and, with the agnostic head, class_logits (B, F, h4, w4).
        """
        out = self.trunk(x)
        out["controller"] = self.controller(out.pop("head"))
        return out

    def trunk(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        """forward's outputs but the controller's: in its place the head features (B, f, h4, w4)
        the controller reads, so the export can evaluate it at the peaks alone."""
        feats = []
        for stage in self.stages:
            x = stage(x)
            feats.append(x)
        top = self.lateral[-1](feats[-1]) + self.global_ctx(feats[-1].mean((2, 3), keepdim=True))
        for lat, feat in zip(reversed(self.lateral[:-1]), reversed(feats[1:-1])):
            top = lat(feat) + F.interpolate(top, size=feat.shape[-2:], mode="bilinear", align_corners=False)
        p4 = self.smooth(top)
        h = self.head(p4)
        m = self.mask_lateral(feats[0]) + F.interpolate(
            p4, size=feats[0].shape[-2:], mode="bilinear", align_corners=False
        )
        out = {"heatmap": self.heatmap(h), "head": h, "mask_feats": self.mask_branch(m)}
        if self.cfg.agnostic:
            out["class_logits"] = self.classifier(h)
        return out

    def controller_at(self, h: torch.Tensor, py: torch.Tensor, px: torch.Tensor) -> torch.Tensor:
        """The controller's 3x3 conv at K cells only: (K, P) for head features h (f, h4, w4).

        The same numbers as self.controller(h)[:, py, px].T (zero padding included) for a
        fraction of the work: the conv's output is read at the peaks alone.
        """
        f, h4, w4 = h.shape
        padded = F.pad(h, (1, 1, 1, 1))
        taps = [padded[:, py + dy, px + dx] for dy in range(3) for dx in range(3)]  # 9 x (f, K)
        patches = torch.stack(taps, dim=1).reshape(f * 9, -1)  # (f * 9, K), the conv weight's order
        weight = self.controller.weight.reshape(self.controller.out_channels, f * 9)
        return (weight @ patches).transpose(0, 1) + self.controller.bias


def relative_coords(centers_xy: torch.Tensor, h: int, w: int, stride_ratio: float, device=None) -> torch.Tensor:
    """Coordinates of the (h, w) mask grid relative to each centre.

    centers_xy : (K, 2) float32, centres in heatmap cells (stride 4)
    stride_ratio : heatmap stride / mask-feature stride (2)
    Returns (K, 2, h * w) float32, in units of 32 mask cells (about the size of a food item).
    """
    ys = torch.arange(h, dtype=torch.float32, device=device)
    xs = torch.arange(w, dtype=torch.float32, device=device)
    gy = ys.view(h, 1).expand(h, w).reshape(1, -1)
    gx = xs.view(1, w).expand(h, w).reshape(1, -1)
    cx = centers_xy[:, 0:1] * stride_ratio + (stride_ratio - 1) / 2
    cy = centers_xy[:, 1:2] * stride_ratio + (stride_ratio - 1) / 2
    return torch.stack([(gx - cx) / 32.0, (gy - cy) / 32.0], dim=1)


def dynamic_mask_logits(
    params: torch.Tensor, mask_feats: torch.Tensor, rel: torch.Tensor, cfg: FoodSegConfig
) -> torch.Tensor:
    """Run each instance's tiny mask head (three 1x1 convs) on the shared mask features.

    params : (K, P) float32, per-instance weights (cfg.num_dynamic_params)
    mask_feats : (M, S) float32, mask features flattened over S = h2 * w2
    rel : (K, 2, S) float32, relative coordinates
    Returns (K, S) mask logits.
    """
    m, hd = cfg.mask_channels, cfg.mask_hidden
    k = params.shape[0]
    sizes = [(m + 2) * hd, hd, hd * hd, hd, hd, 1]
    w1, b1, w2, b2, w3, b3 = torch.split(params, sizes, dim=1)
    w1 = w1.reshape(k, hd, m + 2)
    # The first layer reads [features; coordinates]: its feature part is one product with the
    # shared features, without copying them once per instance.
    x = torch.matmul(w1[:, :, :m], mask_feats) + torch.bmm(w1[:, :, m:], rel)
    x = F.relu(x + b1.reshape(k, hd, 1))
    x = F.relu(torch.bmm(w2.reshape(k, hd, hd), x) + b2.reshape(k, hd, 1))
    x = torch.bmm(w3.reshape(k, 1, hd), x) + b3.reshape(k, 1, 1)
    return x.reshape(k, -1)


def normalise(x: torch.Tensor) -> torch.Tensor:
    """x (B, 3, h, w) float32 RGB 0..1 -> ImageNet-normalised, as the backbone expects."""
    mean = x.new_tensor(IMAGENET_MEAN).view(1, 3, 1, 1)
    std = x.new_tensor(IMAGENET_STD).view(1, 3, 1, 1)
    return (x - mean) / std


def preprocess(image: torch.Tensor, cfg: FoodSegConfig) -> torch.Tensor:
    """image (3, H, W) float32 0..1 -> (1, 3, input_h, input_w) normalised.

    Training resizes with the same call, so the graph and the data loader agree.
    """
    x = F.interpolate(image.unsqueeze(0), size=(cfg.input_h, cfg.input_w), mode="bilinear", align_corners=False)
    return normalise(x)


class FoodSegExport(nn.Module):
    """FoodSegNet plus post-processing: the graph that goes into the ONNX file.

    full_size_masks : masks upsampled to the input's (H, W) inside the graph, as torchvision's
        export gives them; otherwise on the mask features' own grid (stride 2 of the internal
        resolution), which the caller resizes for the few detections it keeps. Upsampling all
        `max_detections` masks to the input's size is most of the graph's time and memory.
    score_floor : detections whose peak scores below it are left out (0 = keep all
        `max_detections`); those above come out exactly as without the floor.
    """

    def __init__(self, net: FoodSegNet, *, full_size_masks: bool = False, score_floor: float = 0.0) -> None:
        super().__init__()
        self.net = net.eval()
        self.cfg = net.cfg
        self.full_size_masks = bool(full_size_masks)
        self.score_floor = float(score_floor)
        if self.cfg.agnostic:  # constants of the graph, built once (not traced as Python values)
            for name, t in zip(("named_ids", "detect_ids", "to_labels"), label_maps(self.cfg)):
                self.register_buffer(name, t, persistent=False)

    def forward(self, image: torch.Tensor):
        cfg = self.cfg
        in_h, in_w = image.shape[-2], image.shape[-1]
        out = self.net.trunk(preprocess(image, cfg))
        heat = torch.sigmoid(out["heatmap"][0])  # (C, h4, w4)
        c, h4, w4 = heat.shape
        peaks = heat * (F.max_pool2d(heat.unsqueeze(0), 3, 1, 1)[0] == heat).to(heat.dtype)
        scores, idx = torch.topk(peaks.reshape(-1), cfg.max_detections)
        if self.score_floor > 0:
            # Matrix NMS only lowers a score, and only by a better-scored detection, so a peak
            # below the floor can neither be reported nor lower one that is: its mask is not
            # computed. The best peak always stays, so no output is empty.
            rank = torch.arange(scores.shape[0])
            kept = torch.nonzero((scores >= self.score_floor) | (rank == 0))[:, 0]
            scores, idx = scores[kept], idx[kept]
        cls = torch.div(idx, h4 * w4, rounding_mode="floor")
        loc = idx - cls * (h4 * w4)
        py = torch.div(loc, w4, rounding_mode="floor")
        px = loc - py * w4
        params = self.net.controller_at(out["head"][0], py, px)  # (K, P)
        mf = out["mask_feats"][0]
        mh, mw = mf.shape[-2], mf.shape[-1]
        centers = torch.stack([px, py], dim=1).to(torch.float32)
        rel = relative_coords(centers, mh, mw, mw / w4)
        logits = dynamic_mask_logits(params, mf.reshape(cfg.mask_channels, -1), rel, cfg).reshape(-1, 1, mh, mw)
        small = torch.sigmoid(logits)[:, 0]
        if cfg.class_source == "mask" and not cfg.agnostic:
            cls = mask_pooled_class(heat, small)
        scores = matrix_nms(small > cfg.mask_threshold, cls, scores, cfg.nms_sigma)
        if self.full_size_masks:
            masks = torch.sigmoid(F.interpolate(logits, size=(in_h, in_w), mode="bilinear", align_corners=False))
            boxes = boxes_from_masks(masks[:, 0] > cfg.mask_threshold)
        else:
            masks = small.unsqueeze(1)
            hw = torch._shape_as_tensor(image)[-2:].to(torch.float32)  # traced, so H and W stay dynamic
            sy, sx = hw[0] / mh, hw[1] / mw
            to_input = torch.stack([sx, sy, sx, sy])
            boxes = boxes_from_masks(small > cfg.mask_threshold) * to_input
        if not cfg.agnostic:
            return boxes, cls + 1, scores, masks
        maps = (self.named_ids, self.detect_ids, self.to_labels)
        labels, class_scores = name_detections(torch.softmax(out["class_logits"][0], 0), small, cls, cfg, maps)
        return boxes, labels, scores, masks, class_scores


def label_maps(cfg: FoodSegConfig) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Agnostic head: label ids of the named foods (F-1,), of the heatmap channels (C,), and the
    (F, L) matrix that moves classifier probabilities into label space ("unknown" -> "food")."""
    index = {name: i for i, name in enumerate(cfg.labels)}
    named = torch.tensor([index[x] for x in cfg.named_foods], dtype=torch.int64)
    detect = torch.tensor([index[x] for x in cfg.detect_labels], dtype=torch.int64)
    to_labels = torch.zeros(cfg.num_food_classes, len(cfg.labels))
    to_labels[torch.arange(len(named)), named] = 1.0
    to_labels[-1, index["food"]] = 1.0
    return named, detect, to_labels


def name_detections(
    probs: torch.Tensor,
    mask_prob: torch.Tensor,
    channel: torch.Tensor,
    cfg: FoodSegConfig,
    maps: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Labels and label-space class scores of agnostic detections.

    probs : (F, h4, w4) float32 classifier softmax (named foods, then "unknown")
    mask_prob : (K, h2, w2) float32 mask probabilities; channel : (K,) int64 heatmap channel
    A food detection (channel 0) is named when its best named food's probability, averaged
    over its mask, is >= cfg.name_threshold, else it is "food"; plates and bowls keep their
    channel's label. maps : label_maps(cfg), if already built.
    Returns labels (K,) int64 and class_scores (K, L) float32.
    """
    named, detect, to_labels = maps if maps is not None else label_maps(cfg)
    f = probs.shape[0]
    weights = F.interpolate(mask_prob.unsqueeze(1), size=probs.shape[-2:], mode="bilinear", align_corners=False)
    weights = weights.flatten(1)
    pooled = (weights @ probs.reshape(f, -1).transpose(0, 1)) / weights.sum(1, keepdim=True).clamp(min=1e-6)
    best, which = pooled[:, :-1].max(1)
    is_food = channel == 0
    food_label = torch.where(best >= cfg.name_threshold, named[which], detect[0])
    labels = torch.where(is_food, food_label, detect[channel])
    onehot = F.one_hot(detect[channel], len(cfg.labels)).to(torch.float32)
    class_scores = torch.where(is_food.unsqueeze(1), pooled @ to_labels, onehot)
    return labels, class_scores


def mask_pooled_class(heat: torch.Tensor, mask_prob: torch.Tensor) -> torch.Tensor:
    """The class with the most heatmap evidence over each detection's own mask.

    A peak is one cell, and on textures that two foods share (rice grains and egg white, soup
    and tea) the wrong channel's peak can top the right one by a hair; the whole object votes
    more reliably. Each class's heat is averaged over the mask, weighted by its probability.
    heat : (C, h4, w4) float32 sigmoid class heatmaps (stride 4)
    mask_prob : (K, h2, w2) float32 mask probabilities (stride 2, twice the heatmap's size)
    Returns (K,) int64 class channels (class id - 1).
    """
    c = heat.shape[0]
    # Bilinear at half size averages each 2x2 block (and, unlike adaptive pooling, exports to ONNX).
    weights = F.interpolate(mask_prob.unsqueeze(1), size=heat.shape[-2:], mode="bilinear", align_corners=False).flatten(
        1
    )
    evidence = weights @ heat.reshape(c, -1).transpose(0, 1)  # (K, C); the common mask weight cancels in argmax
    return evidence.argmax(1)


def matrix_nms(masks: torch.Tensor, cls: torch.Tensor, scores: torch.Tensor, sigma: float) -> torch.Tensor:
    """SOLOv2 Matrix NMS, class-aware, gaussian kernel.

    masks : (K, h, w) bool, sorted by descending score; cls : (K,) int64; scores : (K,)
    Returns the decayed scores (K,), still aligned with the inputs.
    """
    k = masks.shape[0]
    flat = masks.reshape(k, -1).to(torch.float32)
    inter = flat @ flat.transpose(0, 1)
    area = flat.sum(1)
    union = area.view(-1, 1) + area.view(1, -1) - inter
    iou = inter / union.clamp(min=1.0)
    same = (cls.view(-1, 1) == cls.view(1, -1)).to(torch.float32)
    # Entry (i, j) for i higher-scored than j: how much i overlaps j.
    upper = torch.triu(torch.ones(k, k, dtype=torch.float32), diagonal=1)
    decay_iou = iou * same * upper
    comp = decay_iou.max(0).values  # the largest overlap each i has with a better one
    decay = torch.exp(-sigma * (decay_iou**2 - comp.view(-1, 1) ** 2)).min(0).values
    return scores * decay


def boxes_from_masks(binary: torch.Tensor) -> torch.Tensor:
    """binary (K, H, W) bool -> (K, 4) float32 x0 y0 x1 y1 in pixels; zeros for empty masks."""
    m = binary.to(torch.float32)
    h, w = m.shape[-2], m.shape[-1]
    cols = m.amax(1)  # (K, W)
    rows = m.amax(2)  # (K, H)
    xs = torch.arange(w, dtype=torch.float32).view(1, -1)
    ys = torch.arange(h, dtype=torch.float32).view(1, -1)
    big = torch.full_like(cols, 1e9)
    x0 = torch.where(cols > 0, xs.expand_as(cols), big).amin(1)
    x1 = (cols * (xs + 1)).amax(1)
    bigr = torch.full_like(rows, 1e9)
    y0 = torch.where(rows > 0, ys.expand_as(rows), bigr).amin(1)
    y1 = (rows * (ys + 1)).amax(1)
    nonempty = (x1 > 0).to(torch.float32)
    return torch.stack([x0 * nonempty, y0 * nonempty, x1, y1], dim=1)
