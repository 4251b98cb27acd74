#!/usr/bin/env python3
"""Offline test of tools/export_clip.py: save a tiny CLIP with save_pretrained, export it through the CLI, check.

    python tools/test_export_clip.py         # or: python -m pytest tools/test_export_clip.py

Two checkpoints go through the command line, one per exporter:
- "modern": eos_token_id 49407 (pooling at the first end token), image size 64 / patch 16, the dynamo exporter,
  --quantize and --fp16;
- "legacy": eos_token_id 2 as in openai/clip-vit-base-patch32's config (pooling at argmax(input_ids)), image
  size 224 / patch 32, the TorchScript exporter.
Each is checked for layout, input/output names, element types, dynamic axes, self-contained files, and against
torch on fresh inputs (batch sizes 1..5, lengths 2..77, 49407- and 0-padding): the fp32 graphs within 1e-4, the
int8 twins within cosine 0.9 and the fp16 twins within cosine 0.999. tools/test_export_fp16.py tests the
torch-free `--fp16-only` path.
"""

from __future__ import annotations

import atexit
import functools
import json
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

TOOLS = Path(__file__).resolve().parent
sys.path.insert(0, str(TOOLS))

import export_clip  # noqa: E402
import make_tiny_clip  # noqa: E402

START, END = export_clip.START_OF_TEXT, export_clip.END_OF_TEXT

CASES = {
    "modern": dict(image_size=64, patch_size=16, eos_token_id=END, exporter="dynamo", quantize=True, fp16=True),
    "legacy": dict(image_size=224, patch_size=32, eos_token_id=2, exporter="legacy", quantize=False, fp16=False),
}
PROJECTION_DIM = 24


def _config(case):
    from transformers import CLIPConfig

    c = CASES[case]
    text = dict(vocab_size=49408, max_position_embeddings=77, hidden_size=16, intermediate_size=32,
                num_hidden_layers=2, num_attention_heads=2, bos_token_id=START, eos_token_id=c["eos_token_id"],
                pad_token_id=1, projection_dim=PROJECTION_DIM)
    vision = dict(image_size=c["image_size"], patch_size=c["patch_size"], hidden_size=32, intermediate_size=64,
                  num_hidden_layers=2, num_attention_heads=2, projection_dim=PROJECTION_DIM)
    return CLIPConfig(text_config=text, vision_config=vision, projection_dim=PROJECTION_DIM)


_TMP = Path(tempfile.mkdtemp(prefix="test_export_clip_"))
atexit.register(shutil.rmtree, _TMP, ignore_errors=True)


@functools.lru_cache(maxsize=None)
def exported(case: str):
    """(checkpoint dir, model dir, CLI report) for a case, made once per process."""
    src, out, report = _TMP / f"{case}-src", _TMP / f"{case}-out", _TMP / f"{case}-report.json"
    make_tiny_clip.make_checkpoint(_config(case), src, seed=1)
    args = [sys.executable, str(TOOLS / "export_clip.py"), str(src), str(out), "--exporter",
            CASES[case]["exporter"], "--report", str(report)]
    if CASES[case]["quantize"]:
        args.append("--quantize")
    if CASES[case]["fp16"]:
        args.append("--fp16")
    run = subprocess.run(args, capture_output=True, text=True)
    if run.returncode != 0:
        raise AssertionError(f"export_clip.py failed ({run.returncode}):\n{run.stdout}\n{run.stderr}")
    assert "all checks passed" in run.stdout, run.stdout
    return src, out, json.loads(report.read_text())


def _torch_model(src: Path):
    import torch
    from transformers import CLIPModel

    return CLIPModel.from_pretrained(str(src), dtype=torch.float32).eval()


def _session(path: Path):
    import onnxruntime as ort

    return ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])


def _dims(value_info):
    return [d.dim_param if d.dim_param else d.dim_value for d in value_info.type.tensor_type.shape.dim]


def _check_layout(case):
    src, out, _ = exported(case)
    expected = {"onnx/vision_model.onnx", "onnx/text_model.onnx", "tokenizer.json", "preprocessor_config.json",
                "config.json"}
    if CASES[case]["quantize"]:
        expected |= {"onnx/vision_model_quantized.onnx", "onnx/text_model_quantized.onnx"}
    if CASES[case]["fp16"]:
        expected |= {"onnx/vision_model_fp16.onnx", "onnx/text_model_fp16.onnx"}
    got = {str(p.relative_to(out)) for p in out.rglob("*") if p.is_file()}
    assert got == expected, (got, expected)

    config = json.loads((out / "config.json").read_text())
    assert config["projection_dim"] == PROJECTION_DIM
    assert config["text_config"]["max_position_embeddings"] == 77
    assert config["vision_config"]["image_size"] == CASES[case]["image_size"]
    pre = json.loads((out / "preprocessor_config.json").read_text())
    size = CASES[case]["image_size"]
    assert pre["size"] == {"shortest_edge": size} and pre["crop_size"] == {"height": size, "width": size}, pre
    assert pre["resample"] == 3 and pre["image_mean"] == [0.48145466, 0.4578275, 0.40821073], pre
    from tokenizers import Tokenizer

    ids = Tokenizer.from_file(str(out / "tokenizer.json")).encode("a photo of a cat").ids
    assert ids == [START, 320, 1125, 539, 320, 2368, END], ids


def _check_graphs(case):
    import onnx

    _, out, _ = exported(case)
    size = CASES[case]["image_size"]
    names = ["vision_model", "text_model"] + (["vision_model_quantized", "text_model_quantized"]
                                              if CASES[case]["quantize"] else []) + (
        ["vision_model_fp16", "text_model_fp16"] if CASES[case]["fp16"] else [])
    for name in names:
        model = onnx.load(str(out / "onnx" / f"{name}.onnx"), load_external_data=False)
        onnx.checker.check_model(model)
        opset = {o.domain: o.version for o in model.opset_import}[""]
        assert opset >= 17, (name, opset)
        assert not any(t.data_location == onnx.TensorProto.EXTERNAL for t in model.graph.initializer), name
        inputs = {i.name: i for i in model.graph.input}
        outputs = {o.name: o for o in model.graph.output}
        if name.startswith("vision"):
            assert list(inputs) == ["pixel_values"] and list(outputs) == ["image_embeds"], (inputs, outputs)
            assert inputs["pixel_values"].type.tensor_type.elem_type == onnx.TensorProto.FLOAT
            batch, *rest = _dims(inputs["pixel_values"])
            assert isinstance(batch, str) and rest == [3, size, size], _dims(inputs["pixel_values"])
            out_dims = _dims(outputs["image_embeds"])
        else:
            assert list(inputs) == ["input_ids", "attention_mask"] and list(outputs) == ["text_embeds"]
            for i in inputs.values():
                assert i.type.tensor_type.elem_type == onnx.TensorProto.INT64, i
                batch, seq = _dims(i)
                assert isinstance(batch, str) and isinstance(seq, str) and batch != seq, _dims(i)
            out_dims = _dims(outputs["text_embeds"])
        assert outputs[list(outputs)[0]].type.tensor_type.elem_type == onnx.TensorProto.FLOAT
        assert isinstance(out_dims[0], str) and out_dims[1] == PROJECTION_DIM, out_dims
    assert sorted(p.name for p in (out / "onnx").iterdir()) == sorted(f"{n}.onnx" for n in names)


def _rows(rng, lengths):
    rows = []
    for n in lengths:
        row = rng.integers(0, START, size=n)
        row[0], row[-1] = START, END
        rows.append(row)
    return rows


def _padded(rows, length, pad):
    ids = np.full((len(rows), length), pad, np.int64)
    mask = np.zeros_like(ids)
    for i, r in enumerate(rows):
        ids[i, : len(r)], mask[i, : len(r)] = r, 1
    return ids, mask


def _check_numerics(case):
    import torch

    src, out, report = exported(case)
    assert report["vision onnx vs torch"] < 1e-4 and report["text onnx vs torch"] < 1e-4, report
    if CASES[case]["fp16"]:
        assert report["vision_model_fp16 cosine to float"] >= 0.999, report
        assert report["text_model_fp16 cosine to float"] >= 0.999, report
    model = _torch_model(src)
    rng = np.random.default_rng(7)
    size = CASES[case]["image_size"]
    suffixes = [""] + (["_quantized"] if CASES[case]["quantize"] else []) + (["_fp16"] if CASES[case]["fp16"] else [])
    least_cosine = {"_quantized": 0.9, "_fp16": 0.999}
    for suffix in suffixes:
        vision = _session(out / "onnx" / f"vision_model{suffix}.onnx")
        text = _session(out / "onnx" / f"text_model{suffix}.onnx")
        for n in (1, 2, 5):
            pixels = rng.standard_normal((n, 3, size, size)).astype(np.float32)
            got = vision.run(None, {"pixel_values": pixels})[0]
            with torch.no_grad():
                want = export_clip._pooled(model.get_image_features(pixel_values=torch.from_numpy(pixels))).numpy()
            assert got.shape == (n, PROJECTION_DIM) and got.dtype == np.float32
            if suffix:
                assert _min_cosine(got, want) >= least_cosine[suffix], (suffix, _min_cosine(got, want))
            else:
                assert np.abs(got - want).max() < 1e-4, np.abs(got - want).max()
        for lengths in ([2], [3, 9], [77, 4, 30, 12, 2]):
            rows = _rows(rng, lengths)
            for pad, length in ((END, max(lengths)), (0, max(lengths)), (END, 77), (0, 77)):
                ids, mask = _padded(rows, length, pad)
                got = text.run(None, {"input_ids": ids, "attention_mask": mask})[0]
                want = np.concatenate([_text_torch(model, r) for r in rows])  # each row alone, unpadded
                assert got.shape == (len(rows), PROJECTION_DIM) and got.dtype == np.float32
                if suffix:
                    assert _min_cosine(got, want) >= least_cosine[suffix], (suffix, _min_cosine(got, want))
                else:
                    assert np.abs(got - want).max() < 1e-4, (lengths, pad, length, np.abs(got - want).max())


def _text_torch(model, row):
    import torch

    ids = torch.from_numpy(np.asarray(row, np.int64)[None])
    with torch.no_grad():
        return export_clip._pooled(model.get_text_features(input_ids=ids, attention_mask=torch.ones_like(ids))).numpy()


def _min_cosine(a, b):
    a = a / np.linalg.norm(a, axis=1, keepdims=True)
    b = b / np.linalg.norm(b, axis=1, keepdims=True)
    return float(np.min(np.sum(a * b, axis=1)))


def test_layout_modern():
    _check_layout("modern")


def test_graphs_modern():
    _check_graphs("modern")


def test_numerics_modern():
    _check_numerics("modern")


def test_layout_legacy():
    _check_layout("legacy")


def test_graphs_legacy():
    _check_graphs("legacy")


def test_numerics_legacy():
    _check_numerics("legacy")


def test_check_catches_a_wrong_graph():
    """The export check must fail loudly when the graphs do not match the model."""
    src, out, _ = exported("modern")
    other = _torch_model(src)
    import torch

    with torch.no_grad():
        other.visual_projection.weight.mul_(1.5)
    try:
        export_clip.check(other, out)
    except export_clip.ExportCheckError as err:
        assert "vision onnx vs torch" in str(err), err
    else:
        raise AssertionError("check() accepted graphs that do not match the model")


if __name__ == "__main__":
    import selftest

    sys.exit(selftest.run(globals()))
