"""Export a FoodSeg checkpoint to ONNX with its I/O contract in metadata_props.

The file is self-describing: `labels` (JSON list, index = class id), `model_version`,
`input_name`, `input_size` (the internal resolution the graph resizes to), `mask_size` (`input`:
masks at the input's H x W; `features`: on the mask features' grid, for the caller to resize), `config`, and
`score_threshold` (the recommended operating threshold, chosen on a validation split with
models.evaluate.choose_score_threshold and written with set_metadata) when one was chosen.
After export, onnxruntime's outputs are checked against torch on a test image, and a
`labels.json` is written beside the file for loaders that do not read metadata.
"""

from __future__ import annotations

import hashlib
import json
import logging
import warnings
from pathlib import Path

import numpy as np
import onnx
import torch

from models.net import FoodSegConfig, FoodSegExport, FoodSegNet

log = logging.getLogger(__name__)

OUTPUT_NAMES = ("boxes", "labels", "scores", "masks")
CLASS_SCORES = "class_scores"  # the agnostic head's fifth output (models/net.py)


def output_names(cfg: FoodSegConfig) -> tuple[str, ...]:
    return OUTPUT_NAMES + ((CLASS_SCORES,) if cfg.agnostic else ())


def load_checkpoint(path: str | Path) -> tuple[FoodSegNet, dict]:
    """Rebuild the network from a checkpoint written by models.train (config inside)."""
    ckpt = torch.load(path, map_location="cpu", weights_only=False)
    if "config" not in ckpt or "model" not in ckpt:
        raise ValueError(
            f"{path} is not a FoodSeg checkpoint (no 'config'/'model'); write one with `foodvol model train`"
        )
    cfg = FoodSegConfig.from_dict(ckpt["config"])
    net = FoodSegNet(cfg)
    net.load_state_dict(ckpt["model"])
    return net.eval(), ckpt


def export_onnx(
    net: FoodSegNet,
    out_path: str | Path,
    *,
    model_version: str,
    extra_metadata: dict[str, str] | None = None,
    check_size: tuple[int, int] = (480, 640),
    atol: float = 1e-3,
    full_size_masks: bool = False,
    score_floor: float = 0.0,
) -> Path:
    """Trace `net` with its post-processing into `out_path` and verify it with onnxruntime.

    check_size : (H, W) of the random test image used for the torch-vs-onnxruntime check.
    full_size_masks : masks at the input's (H, W), as a torchvision export gives them; by default
        they come on the mask features' grid and OnnxSegmenter resizes the ones it keeps.
    score_floor : the graph leaves out detections scoring below it (written as metadata
        `score_floor`; OnnxSegmenter never asks for fewer); 0 keeps all `max_detections` rows.
    Raises RuntimeError if the two disagree by more than `atol` on scores or masks.
    """
    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    cfg = net.cfg
    wrapper = FoodSegExport(net, full_size_masks=full_size_masks, score_floor=score_floor).eval()
    example = torch.rand(3, cfg.input_h, cfg.input_w, generator=torch.Generator().manual_seed(0))
    with torch.no_grad(), warnings.catch_warnings():
        # The TorchScript exporter (dynamo=False) is deprecated but traces this graph exactly.
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.onnx.export(
            wrapper,
            (example,),
            str(out_path),
            input_names=["image"],
            output_names=list(output_names(cfg)),
            dynamic_axes={
                "image": {1: "height", 2: "width"},
                **{name: {0: "detections"} for name in output_names(cfg)},
                "masks": {0: "detections", **({2: "height", 3: "width"} if full_size_masks else {})},
            },
            opset_version=17,
            dynamo=False,
        )
    model = onnx.load(str(out_path))
    meta = {
        "labels": json.dumps(list(cfg.labels)),
        "model_version": model_version,
        "input_name": "image",
        "input_size": json.dumps([cfg.input_h, cfg.input_w]),
        "input_format": "float32 (3, H, W) RGB in 0..1, any H and W",
        "mask_size": "input" if full_size_masks else "features",
        **({"score_floor": repr(float(score_floor))} if score_floor > 0 else {}),
        "config": cfg.to_json(),
        "architecture": "FoodSeg: CenterNet heatmap + CondInst dynamic masks, Matrix NMS in graph"
        + (", class-agnostic detection with a mask-pooled food classifier" if cfg.agnostic else ""),
    }
    meta.update(extra_metadata or {})
    del model.metadata_props[:]
    for key, value in meta.items():
        entry = model.metadata_props.add()
        entry.key, entry.value = key, value
    model.producer_name = "foodvol"
    onnx.checker.check_model(model)
    onnx.save(model, str(out_path))
    (out_path.parent / "labels.json").write_text(json.dumps(list(cfg.labels), indent=1) + "\n")
    check_against_torch(wrapper, out_path, check_size, atol)
    return out_path


def set_metadata(onnx_path: str | Path, entries: dict[str, str]) -> None:
    """Add or replace metadata_props entries of an ONNX file in place (the graph is untouched)."""
    model = onnx.load(str(onnx_path))
    keep = [(p.key, p.value) for p in model.metadata_props if p.key not in entries]
    del model.metadata_props[:]
    for key, value in keep + list(entries.items()):
        entry = model.metadata_props.add()
        entry.key, entry.value = key, str(value)
    onnx.save(model, str(onnx_path))


def check_against_torch(wrapper: FoodSegExport, onnx_path: Path, size: tuple[int, int], atol: float) -> None:
    """Run torch and onnxruntime on one image of `size` and compare every output."""
    import onnxruntime as ort

    names = output_names(wrapper.cfg)
    image = torch.rand(3, *size, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        ref = [t.numpy() for t in wrapper(image)]
    sess = ort.InferenceSession(str(onnx_path), providers=["CPUExecutionProvider"])
    got = sess.run(list(names), {"image": image.numpy()})
    for name, a, b in zip(names, ref, got):
        if a.shape != b.shape:
            raise RuntimeError(f"ONNX export mismatch: {name} shape torch {a.shape} vs onnxruntime {b.shape}")
    if not np.array_equal(ref[1], got[1]):
        raise RuntimeError("ONNX export mismatch: labels differ between torch and onnxruntime")
    for name, a, b in zip(names, ref, got):
        if name in ("scores", "masks", CLASS_SCORES):
            err = float(np.abs(a - b).max()) if a.size else 0.0
            if err > atol:
                raise RuntimeError(f"ONNX export mismatch: {name} differ by {err:.2e} > {atol:.0e}")
    log.info("onnxruntime matches torch on a %dx%d image", *size)


def file_sha256(path: str | Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()
