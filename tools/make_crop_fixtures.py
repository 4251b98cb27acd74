"""Writes PIL's bicubic resize-and-centre-crop of test patterns to tests/fixtures/crop_WxH.png.

The server resizes only the part of an image that survives CLIP's centre crop. These fixtures are
the reference for that, for aspect ratios from square to 1:10000: PIL's bicubic resize of the
whole image followed by the centre crop (OpenAI's transform). It needs about 3 GB of memory.
The pattern is the one in `src/resize.rs` (`pattern`), so the Rust test can rebuild the source.

Usage: python tools/make_crop_fixtures.py   (needs Pillow and numpy)
"""

from pathlib import Path

import numpy as np
from PIL import Image

SHAPES = [(112, 107), (640, 480), (97, 1003), (3, 2000), (2000, 7), (1, 10000), (10000, 1)]
S = 224
OUT = Path(__file__).resolve().parent.parent / "tests" / "fixtures"


def pattern(w: int, h: int) -> np.ndarray:
    y, x = np.mgrid[0:h, 0:w].astype(np.int64)
    r = (x * 37 + y * 11) % 256
    g = (x ^ y) * 5 % 256
    b = (x * x + 3 * y) % 251
    return np.stack([r, g, b], axis=-1).astype(np.uint8)


def resized(w: int, h: int) -> tuple[int, int]:
    """torchvision's int resize: shortest edge to S, long edge int(S * long / short)."""
    return (S, S * h // w) if w <= h else (S * w // h, S)


def crop_reference(w: int, h: int) -> np.ndarray:
    """OpenAI's transform in PIL, literally: resize the whole image, then crop.

    At 1:10000 the full resize takes 1.5 GB, which is the point of the server's crop-first
    resize, but it is the reference. (PIL's own `box=` resize is no substitute: it keeps box
    coordinates in single precision, and at 3x2000 it lands 20 grey levels away.)
    """
    nw, nh = resized(w, h)
    left, top = round((nw - S) / 2), round((nh - S) / 2)
    full = np.asarray(Image.fromarray(pattern(w, h)).resize((nw, nh), Image.BICUBIC))
    return full[top : top + S, left : left + S]


def main() -> None:
    for w, h in SHAPES:
        ref = crop_reference(w, h)
        path = OUT / f"crop_{w}x{h}.png"
        Image.fromarray(np.ascontiguousarray(ref)).save(path, optimize=True)
        print(f"wrote {path.relative_to(OUT.parent.parent)} ({path.stat().st_size} bytes)")


if __name__ == "__main__":
    main()
