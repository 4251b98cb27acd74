#!/usr/bin/env python3
"""Make the reference pictures that `tools/tune_prompt.py` tunes the five Table 1 prompts on.

    python tools/make_prompt_references.py [--snake-ppo target/release/snake-ppo] [--out assets/prompt_references]
    python tools/make_prompt_references.py --check        # regenerate into a temp dir, compare byte for byte

CLIP Snake's prompt tuning needs K = 10 reference pictures per goal. They come from the Snake world's own
renderer with the dataset's augmentations (backgrounds, jitter, blur, colour noise), through one seeded command:

    snake-ppo dataset --out TMP --count 3000 --seed 1313

Every picture of that dataset carries its captions (`captions.jsonl`), and a picture is a reference of a goal when
the goal text is one of its captions, verbatim: "a green L" is a caption of exactly the green snakes in an L
pose, "a red W" of the red zigzags, "a blue circle" of the blue snakes curled into a circle, "a vertical line" of
the vertical snakes of any colour (the goal names no colour) and "a rainbow" of the rainbow-coloured snakes in any
pose (it names no shape). The first K matches in file order are taken, and their PNG bytes are copied unchanged
(64 x 64, the renderer's native size) into OUT/<goal_slug>/NN.png, with OUT/manifest.json saying where each came
from. The seed is not 0, the seed of models/snake-clip's training data, so none of these pictures was trained on.

The generator is deterministic for a seed, so the same command writes the same bytes; `--check` proves it.
"""

from __future__ import annotations

import argparse
import filecmp
import json
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

# The five prompts of the study's Table 1 (README, "CLIP Snake"; `snake-ppo table`).
GOALS = ["a vertical line", "a green L", "a red W", "a blue circle", "a rainbow"]
K = 10
SEED = 1313
COUNT = 3000


def slug(goal: str) -> str:
    """'a green L' -> 'a_green_L' (the names of assets/table1_references)."""
    return re.sub(r"[^A-Za-z0-9]+", "_", goal).strip("_")


def generate(snake_ppo: Path, out: Path, count: int = COUNT, seed: int = SEED, k: int = K) -> dict:
    """Render the dataset into a temp dir, pick the first `k` pictures of each goal, copy them into `out`."""
    with tempfile.TemporaryDirectory(prefix="prompt_refs_") as tmp:
        data = Path(tmp) / "data"
        cmd = [str(snake_ppo), "dataset", "--out", str(data), "--count", str(count), "--seed", str(seed)]
        run = subprocess.run(cmd, capture_output=True, text=True)
        if run.returncode != 0:
            raise SystemExit(f"snake-ppo dataset failed ({run.returncode}):\n{run.stdout}\n{run.stderr}")
        rows = [json.loads(line) for line in (data / "captions.jsonl").read_text().splitlines() if line.strip()]
        manifest = {
            "command": f"snake-ppo dataset --out TMP --count {count} --seed {seed}",
            "rule": "a picture is a reference of a goal when the goal text is one of its captions; "
                    "the first k matches in file order",
            "k": k,
            "goals": {},
        }
        out.mkdir(parents=True, exist_ok=True)
        for goal in GOALS:
            matches = [r for r in rows if goal in r["captions"]][:k]
            if len(matches) < k:
                raise SystemExit(f"only {len(matches)} pictures of {goal!r} in {count}; raise --count")
            folder = out / slug(goal)
            if folder.exists():
                shutil.rmtree(folder)
            folder.mkdir(parents=True)
            entries = []
            for j, r in enumerate(matches):
                name = f"{j:02d}.png"
                shutil.copyfile(data / r["image"], folder / name)
                entries.append({"file": f"{slug(goal)}/{name}", "source": r["image"], "shape": r["shape"],
                                "colors": r["colors"], "rainbow": r["rainbow"], "captions": r["captions"]})
            manifest["goals"][goal] = {"slug": slug(goal), "references": entries}
        (out / "manifest.json").write_text(json.dumps(manifest, indent=1) + "\n")
    return manifest


def same_tree(a: Path, b: Path) -> list[str]:
    """Relative paths that differ between two trees (missing on either side or different bytes)."""
    fa = {str(p.relative_to(a)) for p in a.rglob("*") if p.is_file()}
    fb = {str(p.relative_to(b)) for p in b.rglob("*") if p.is_file()}
    diff = sorted(fa ^ fb)
    diff += [p for p in sorted(fa & fb) if not filecmp.cmp(a / p, b / p, shallow=False)]
    return diff


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--snake-ppo", type=Path, default=ROOT / "target" / "release" / "snake-ppo",
                    help="the snake-ppo binary (cargo build --release -p reward-train)")
    ap.add_argument("--out", type=Path, default=ROOT / "assets" / "prompt_references")
    ap.add_argument("--count", type=int, default=COUNT)
    ap.add_argument("--seed", type=int, default=SEED)
    ap.add_argument("--k", type=int, default=K)
    ap.add_argument("--check", action="store_true",
                    help="regenerate into a temp dir and compare with --out byte for byte; write nothing")
    args = ap.parse_args(argv)
    if args.check:
        with tempfile.TemporaryDirectory(prefix="prompt_refs_check_") as tmp:
            generate(args.snake_ppo, Path(tmp), args.count, args.seed, args.k)
            diff = same_tree(Path(tmp), args.out)
        readme = [d for d in diff if d != "README.md"]  # the folder's README is written by hand
        if readme:
            print(f"DIFFERENT: {len(readme)} file(s): {', '.join(readme[:10])}")
            return 1
        print(f"identical: {args.out.name}/ is what the seeded command writes")
        return 0
    manifest = generate(args.snake_ppo, args.out, args.count, args.seed, args.k)
    for goal, g in manifest["goals"].items():
        print(f"{goal!r}: {len(g['references'])} pictures -> {g['slug']}/")
    return 0


if __name__ == "__main__":
    sys.exit(main())
