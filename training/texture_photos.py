"""Photos for the training retexture (``sdlmvs train --retexture P --texture-photos DIR``).

    .venv/bin/python training/texture_photos.py data/texture_photos

scikit-image's wheel bundles 20 sample photos (astronaut, brick, grass, gravel, coffee, a
cat, a rocket, text pages, micrographs, ...; public domain or CC0, see
https://scikit-image.org/docs/stable/api/skimage.data.html): unrelated to aerial scenes, and
to the Brighton photos that texture the held-out family B, which is what a FlyingThings-style
texture source should be. pip downloads the pinned wheel (no dependencies, nothing
installed) and the photos are unpacked into DIR. Rerunning with the files present does nothing.
"""
from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import zipfile
from pathlib import Path

WHEEL = "scikit-image==0.26.0"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", type=Path)
    args = ap.parse_args()
    if args.out.is_dir() and len(list(args.out.glob("*.png"))) + len(list(args.out.glob("*.jpg"))) >= 20:
        return 0
    with tempfile.TemporaryDirectory() as tmp:
        subprocess.run([sys.executable, "-m", "pip", "download", WHEEL, "--no-deps", "--only-binary", ":all:",
                        "-d", tmp, "-q"], check=True)
        wheel = next(Path(tmp).glob("scikit_image-*.whl"))
        args.out.mkdir(parents=True, exist_ok=True)
        with zipfile.ZipFile(wheel) as z:
            for name in z.namelist():
                if name.startswith("skimage/data/") and name.endswith((".png", ".jpg")) and z.getinfo(name).file_size > 40_000:
                    (args.out / Path(name).name).write_bytes(z.read(name))
    print(len(list(args.out.iterdir())), "photos in", args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
