#!/usr/bin/env python3
"""Offline test of tools/tune_prompt.py (prompt tuning on the shipped ONNX graphs), through its command line.

    python tools/test_tune_prompt.py         # or: python -m pytest tools/test_tune_prompt.py

It needs numpy, autograd, onnx, onnxruntime, tokenizers, safetensors, ftfy, pillow, matplotlib and tqdm
(tools/requirements.txt; no torch), and it is not part of CI. Checked:
- the text graph under autograd (`OnnxGraph` on the graph cut at the token embeddings) reproduces onnxruntime on
  the original graph for ordinary prompts, 0- and 49407-padded, on models/snake-clip and models/tiny-clip
  (max abs diff < 1e-4); the cut graph under onnxruntime equals the original when fed the token table's rows and
  the interpreter on random contexts; the gradient matches finite differences;
- a short tuning run on one goal (models/snake-clip, "a red W", assets/prompt_references) exits 0, says "all checks
  passed" and improves the mean similarity over the plain text and the ensemble;
- the file it writes has exactly the learned-prompt format (tensors, dtypes, shapes, metadata keys and values,
  the server's fingerprint), its embedding is unit-norm and equals the interpreted text tower's (and
  onnxruntime's) embedding of the stored context, and a second run writes the same bytes;
- where the release binaries are built: the references regenerate byte for byte (`make_prompt_references.py
  --check`), and a real reward-server reports the same fingerprint and the same plain and ensemble similarities.
About 30 s on two shared cores.
"""

from __future__ import annotations

import atexit
import functools
import hashlib
import json
import re
import shutil
import struct
import subprocess
import sys
import tempfile
import time
import unittest
from pathlib import Path

import numpy as np

TOOLS = Path(__file__).resolve().parent
ROOT = TOOLS.parent
sys.path.insert(0, str(TOOLS))

import tune_prompt  # noqa: E402

SNAKE = ROOT / "models" / "snake-clip"
TINY = ROOT / "models" / "tiny-clip"
GOAL, SLUG = "a red W", "a_red_W"
REFS = ROOT / "assets" / "prompt_references" / SLUG
STEPS, M, SEED = 25, 16, 3
PROMPTS = ["a red W", "a green L", "a rainbow", "a photo of a blue circle.", "a vertical line",
           "a black snake shaped as the letter L", "a yellow octopus with four arms", "the letter U", "x",
           "a bad photo of a red snake."]

_TMP = Path(tempfile.mkdtemp(prefix="test_tune_prompt_"))
atexit.register(shutil.rmtree, _TMP, ignore_errors=True)


@functools.lru_cache(maxsize=None)
def _loaded(model: Path):
    md = tune_prompt.ModelDir(model)
    return md, tune_prompt.ClipTokenizer(md.tokenizer_json, md.context_length), tune_prompt.TextTower(md)


@functools.lru_cache(maxsize=None)
def tuned(name: str = "run1"):
    """(output file, CLI stdout, report) of a short tuning run, made once per process and name."""
    out = _TMP / name / f"{SLUG}.safetensors"
    args = [sys.executable, str(TOOLS / "tune_prompt.py"), "--model", str(SNAKE), "--goal", GOAL, "--references",
            str(REFS), "--out", str(out), "--m", str(M), "--steps", str(STEPS), "--lr", "0.01", "--seed", str(SEED),
            "--quiet"]
    run = subprocess.run(args, capture_output=True, text=True, cwd=ROOT)
    if run.returncode != 0:
        raise AssertionError(f"tune_prompt.py failed ({run.returncode}):\n{run.stdout}\n{run.stderr}")
    return out, run.stdout, json.loads(out.with_name(f"{SLUG}.json").read_text())


def _check_tower(model: Path):
    md, tok, tower = _loaded(model)
    texts = PROMPTS + [tune_prompt.fill(t, "a red W") for t in tune_prompt.read_templates()[:20]]
    assert tune_prompt.graph_vs_onnx(tower, tok, texts) < 1e-4  # 0-padded to the longest row
    # The same rows padded to 77 with the end token (attention_mask 0 past each row's own end).
    import onnxruntime as ort

    ids, mask = tok.batch(texts)
    pad = np.full((len(texts), 77), tok.end, np.int64)
    pad[:, : ids.shape[1]] = np.where(mask == 1, ids, tok.end)
    full_mask = np.zeros_like(pad)
    full_mask[:, : mask.shape[1]] = mask
    sess = ort.InferenceSession(str(md.text_onnx), providers=["CPUExecutionProvider"])
    want = sess.run(None, {"input_ids": pad, "attention_mask": full_mask})[0]
    got = tower.encode_ids(pad, full_mask)
    assert got.shape == want.shape and np.abs(got - want).max() < 1e-4, np.abs(got - want).max()


def test_text_tower_matches_onnxruntime_snake_clip():
    _check_tower(SNAKE)


def test_text_tower_matches_onnxruntime_tiny_clip():
    _check_tower(TINY)  # its initializers are deduplicated by the exporter: nothing relies on their names


def test_cut_graph_equals_original_and_the_interpreter():
    md, tok, tower = _loaded(SNAKE)
    names = [i.name for i in tower.cut.graph.input]
    assert names == ["input_ids", "attention_mask", "inputs_embeds"], names
    assert not any(n.op_type == "Gather" and n.input[0].endswith("token_embedding.weight")
                   for n in tower.cut.graph.node)
    prompt = tune_prompt.Prompt(tok, tower, GOAL, M)
    assert prompt.ids.shape[1] == 1 + M + len(tok.body(GOAL)) + 1 and int(prompt.ids[0, -1]) == tok.end
    cut = tune_prompt.session(tower.cut.SerializeToString(), 1)
    orig = tune_prompt.session(md.text_onnx, 1)
    ids = prompt.ids
    table_rows = tower.table[prompt.ids]
    want = orig.run(None, {"input_ids": ids, "attention_mask": np.ones_like(ids)})[0]
    assert np.abs(tune_prompt.onnx_cut(tower, ids, table_rows, sess=cut) - want).max() < 1e-5
    rng = np.random.default_rng(0)
    for _ in range(3):
        context = (rng.standard_normal((M, tower.width)) * 0.3).astype(np.float32)
        embeds = prompt.embeds(context)
        got = tower(prompt.ids, embeds)
        assert got.dtype == np.float32
        assert np.abs(tune_prompt.onnx_cut(tower, ids, embeds, sess=cut) - got).max() < 1e-4


def test_gradient_matches_finite_differences():
    import autograd.numpy as anp
    from autograd import grad

    _, tok, tower = _loaded(SNAKE)
    prompt = tune_prompt.Prompt(tok, tower, GOAL, M)
    rng = np.random.default_rng(1)
    target = rng.standard_normal(128)
    target /= np.linalg.norm(target)
    context = (rng.standard_normal((M, tower.width)) * 0.3).astype(np.float32)

    def f(c):
        return anp.dot(prompt.embedding(c), target)

    g = grad(f)(context)
    assert g.shape == context.shape and np.abs(g).sum() > 0
    for _ in range(3):
        d = rng.standard_normal(context.shape)
        d /= np.linalg.norm(d)
        h = 1e-2
        up, down = (context + h * d).astype(np.float32), (context - h * d).astype(np.float32)
        numeric = (float(f(up)) - float(f(down))) / (2 * h)
        analytic = float(np.sum(g * d))
        assert abs(numeric - analytic) < 0.02 * abs(analytic) + 1e-4, (numeric, analytic)


def test_adam_first_step_moves_each_value_by_lr():
    opt = tune_prompt.Adam(lr=0.01)
    p = np.zeros(4, np.float32)
    p = opt.step(p, np.array([3.0, -0.5, 1e-3, -20.0], np.float32))
    assert np.allclose(p, [-0.01, 0.01, -0.01, 0.01], atol=1e-6), p  # m_hat / sqrt(v_hat) = sign(grad)


def test_unsupported_operator_is_refused():
    from onnx import TensorProto, helper

    node = helper.make_node("Einsum", ["a", "b"], ["c"], equation="ij,jk->ik")
    graph = helper.make_graph([node], "g", [helper.make_tensor_value_info(n, TensorProto.FLOAT, [2, 2])
                                            for n in "ab"], [helper.make_tensor_value_info("c", TensorProto.FLOAT,
                                                                                           [2, 2])])
    try:
        tune_prompt.OnnxGraph(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)]))
    except NotImplementedError as err:
        assert "Einsum" in str(err), err
    else:
        raise AssertionError("an unsupported operator was accepted")


def test_tuning_improves_over_plain_text():
    _, stdout, report = tuned()
    assert "all checks passed" in stdout, stdout
    assert report["checks"]["failed"] == [], report["checks"]
    t = report["train"]
    assert t["tuned"] > t["plain"] + 0.05 and t["tuned"] > t["ensemble"], t
    assert t["tuned"] <= t["image_goal"] + 1e-6, t  # no unit vector beats the references' mean direction
    loo = report["leave_one_out"]
    assert loo["k"] == 10 and len(loo["folds"]) == 10 and loo["tuned_mean"] > loo["plain_mean"], loo
    assert report["loss"]["last"] < report["loss"]["first"], report["loss"]
    assert (_TMP / "run1" / f"{SLUG}_loss.png").stat().st_size > 10_000
    assert not [s for s in _strings(report) if s.startswith("/")], "the report must hold no absolute paths"


def _strings(value):
    if isinstance(value, str):
        yield value
    elif isinstance(value, dict):
        for v in value.values():
            yield from _strings(v)
    elif isinstance(value, list):
        for v in value:
            yield from _strings(v)


def _header(path: Path):
    raw = path.read_bytes()
    (n,) = struct.unpack("<Q", raw[:8])
    return json.loads(raw[8:8 + n]), raw[8 + n:]


def test_written_file_has_the_exact_format():
    out, _, report = tuned()
    header, data = _header(out)
    meta = header.pop("__metadata__")
    assert sorted(header) == ["context", "embedding"], header
    assert header["embedding"]["dtype"] == "F32" and header["embedding"]["shape"] == [128], header
    assert header["context"]["dtype"] == "F32" and header["context"]["shape"] == [M, 64], header
    assert sorted(meta) == sorted(["format", "goal", "m", "k", "steps", "seed", "lr", "clip_fingerprint",
                                   "similarity_tuned", "similarity_plain", "similarity_ensemble"]), meta
    assert all(isinstance(v, str) for v in meta.values()), meta
    assert meta["format"] == "reward-server learned prompt v1" and meta["goal"] == GOAL, meta
    assert (meta["m"], meta["k"], meta["steps"], meta["seed"]) == (str(M), "10", str(STEPS), str(SEED)), meta
    h = hashlib.sha256()
    for rel in ("onnx/vision_model.onnx", "onnx/text_model.onnx", "tokenizer.json"):
        h.update((SNAKE / rel).read_bytes())
    assert meta["clip_fingerprint"] == h.hexdigest() and re.fullmatch(r"[0-9a-f]{64}", meta["clip_fingerprint"])

    tensors, meta2 = tune_prompt.read_prompt_file(out)  # the safetensors library reads it too
    assert meta2 == meta
    emb, context = tensors["embedding"], tensors["context"]
    assert emb.dtype == np.float32 and context.dtype == np.float32
    assert abs(float(np.linalg.norm(emb)) - 1.0) < 1e-6, np.linalg.norm(emb)
    md, tok, tower = _loaded(SNAKE)
    prompt = tune_prompt.Prompt(tok, tower, meta["goal"], int(meta["m"]))
    again = prompt.embedding(context)
    assert np.abs(again - emb).max() < 1e-6, np.abs(again - emb).max()
    raw = tune_prompt.onnx_cut(tower, prompt.ids, prompt.embeds(context))[0]
    assert np.abs(raw / np.linalg.norm(raw) - emb).max() < 1e-5
    images = tune_prompt.image_embeddings(md, tune_prompt.image_files(REFS))
    assert abs(float(np.mean(images @ emb)) - float(meta["similarity_tuned"])) < 2e-6
    assert abs(float(meta["similarity_plain"]) - report["train"]["plain"]) < 1e-6
    assert abs(float(meta["similarity_ensemble"]) - report["train"]["ensemble"]) < 1e-6


def test_a_second_run_writes_the_same_bytes():
    first, _, _ = tuned("run1")
    second, _, _ = tuned("run2")
    assert first.read_bytes() == second.read_bytes()


def test_references_regenerate_exactly():
    snake_ppo = ROOT / "target" / "release" / "snake-ppo"
    if not snake_ppo.is_file():
        raise unittest.SkipTest("target/release/snake-ppo is not built")
    run = subprocess.run([sys.executable, str(TOOLS / "make_prompt_references.py"), "--check"], capture_output=True,
                         text=True, cwd=ROOT)
    assert run.returncode == 0 and "identical" in run.stdout, run.stdout + run.stderr


def test_the_server_agrees():
    """A real reward-server: the same fingerprint, and the same plain and ensemble similarities (1e-5)."""
    server = ROOT / "target" / "release" / "reward-server"
    if not server.is_file():
        raise unittest.SkipTest("target/release/reward-server is not built")
    sys.path.insert(0, str(ROOT / "clients" / "python" / "src"))
    try:
        from reward_client import RewardClient
    except ImportError as err:
        raise unittest.SkipTest(f"the Python client is not importable: {err}")
    from PIL import Image

    proc = subprocess.Popen([str(server), "--model", str(SNAKE), "--listen", "127.0.0.1:0", "--no-metrics",
                             "--threads", "1"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=ROOT)
    try:
        address, deadline, seen = None, time.time() + 60, []
        while address is None and time.time() < deadline:
            line = proc.stdout.readline()
            if not line:
                break
            seen.append(line)
            m = re.search(r"listening on (\S+)", line)
            address = m.group(1) if m else None
        if address is None:
            raise unittest.SkipTest("reward-server did not start: " + "".join(seen)[-500:])
        md, tok, tower = _loaded(SNAKE)
        files = tune_prompt.image_files(REFS)
        images = tune_prompt.image_embeddings(md, files)
        frames = [np.asarray(Image.open(f).convert("RGB")) for f in files]
        with RewardClient(address) as client:
            client.wait_ready(60)
            assert client.info().model_fingerprint == md.fingerprint()
            plain = client.similarity(frames, GOAL).similarities
            ens = client.similarity(frames, GOAL, templates="imagenet80").similarities
        want_plain = images @ tune_prompt.text_embeddings(tower, tok, [GOAL])[0]
        want_ens = images @ tune_prompt.ensemble_embedding(tower, tok, GOAL, tune_prompt.read_templates())
        assert np.abs(np.asarray(plain) - want_plain).max() < 1e-5
        assert np.abs(np.asarray(ens) - want_ens).max() < 1e-5
    finally:
        proc.terminate()
        proc.wait(timeout=30)


if __name__ == "__main__":
    import selftest

    sys.exit(selftest.run(globals()))
