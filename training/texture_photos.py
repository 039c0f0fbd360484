"""Photos for the training retexture (``sdlmvs train --retexture P --texture-photos DIR``).

    .venv/bin/python training/texture_photos.py data/texture_photos
    .venv/bin/python training/texture_photos.py data/texture_photos2 --sources skimage,flightgear,mate,plasma

Sources, each pinned by version and checksum; nothing is installed, the archives are only unpacked:
* ``skimage`` (the default): the 20 sample photos in scikit-image 0.26.0's wheel (astronaut,
  brick, grass, gravel, coffee, a cat, a rocket, text pages, micrographs, ...; public domain or
  CC0, https://scikit-image.org/docs/stable/api/skimage.data.html), fetched by pip.
* ``flightgear``: FlightGear 2020.3's terrain textures (Debian ``flightgear-data-base``, GPL-2):
  about 200 tiles of aerial photography (farmland, towns, forest, scrub, rock, sand), without
  the masks and overlays and the near-flat tiles (high-pass contrast under 4 grey levels).
* ``mate``: the 12 nature photos of Debian ``mate-backgrounds`` 1.26 (GPL-2+).
* ``plasma``: the 8 photographs among KDE Plasma 5.27's wallpapers (Debian
  ``plasma-workspace-wallpapers``, GPL-2+); the rest are renders.
None is related to the Brighton photos that texture the held-out family B, which is what a
FlyingThings-style texture source should be. Debian packages come from deb.debian.org's pool.
Rerunning skips the sources already unpacked into DIR.
"""
from __future__ import annotations

import argparse
import hashlib
import subprocess
import sys
import tarfile
import tempfile
import urllib.request
import zipfile
from pathlib import Path

import cv2
import numpy as np

WHEEL = "scikit-image==0.26.0"
POOL = "http://deb.debian.org/debian/pool/main/"
DEBS = {  # source: (pool path, sha256, members wanted)
    "flightgear": ("f/flightgear-data/flightgear-data-base_2020.3.16%2bdfsg-1_all.deb",
                   "f37bdab5ebc52c0dc622f9feead4301410a97bf6ec47bd595d3253c7681f0332",
                   "./usr/share/games/flightgear/Textures/Terrain/"),
    "mate": ("m/mate-backgrounds/mate-backgrounds_1.26.0-1_all.deb",
             "7bf4c2209f34b4f61ba6d24c8b58c28b361e82e4b943aae6d42c030169af9e04",
             "./usr/share/backgrounds/mate/nature/"),
    "plasma": ("p/plasma-workspace-wallpapers/plasma-workspace-wallpapers_5.27.5-2_all.deb",
               "32cd18b71c8c938a18b3b351f217c02ac590e323caa3cf322fbb875ce8892f8b",
               "./usr/share/wallpapers/"),
}
PLASMA_PHOTOS = ("BytheWater", "ColdRipple", "ColorfulCups", "EveningGlow", "FallenLeaf", "Grey",
                 "OneStandsOut", "Path")
FLIGHTGEAR_SKIP = ("mask", "relief", "overlay", "structure", "normal", "_nm", "bump", "gradient", "noise", "void")


def _skimage(out: Path, tmp: Path) -> None:
    subprocess.run([sys.executable, "-m", "pip", "download", WHEEL, "--no-deps", "--only-binary", ":all:",
                    "-d", str(tmp), "-q"], check=True)
    wheel = next(tmp.glob("scikit_image-*.whl"))
    with zipfile.ZipFile(wheel) as z:
        for name in z.namelist():
            if name.startswith("skimage/data/") and name.endswith((".png", ".jpg")) and z.getinfo(name).file_size > 40_000:
                (out / Path(name).name).write_bytes(z.read(name))


def _deb_members(source: str, tmp: Path) -> dict[str, bytes]:
    """The wanted image files of a pinned Debian package, by their path in it."""
    path, sha, prefix = DEBS[source]
    deb = tmp / f"{source}.deb"
    with urllib.request.urlopen(POOL + path) as r, open(deb, "wb") as f:
        digest = hashlib.sha256()
        while chunk := r.read(1 << 20):
            digest.update(chunk)
            f.write(chunk)
    if digest.hexdigest() != sha:
        raise SystemExit(f"{source}: checksum mismatch for {path}")
    # dpkg-deb reads any compression a Debian package uses; tarfile streams its output.
    proc = subprocess.Popen(["dpkg-deb", "--fsys-tarfile", str(deb)], stdout=subprocess.PIPE)
    files = {}
    with tarfile.open(fileobj=proc.stdout, mode="r|") as tar:
        for m in tar:
            if m.isfile() and m.name.startswith(prefix) and m.name.lower().endswith((".png", ".jpg")):
                files[m.name[len(prefix):]] = tar.extractfile(m).read()
    proc.wait()
    return files


def _contrast(data: bytes) -> float:
    """High-pass grey-level spread of an image at 256 px (0 if unreadable)."""
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_GRAYSCALE)
    if img is None or min(img.shape) < 128:
        return 0.0
    g = cv2.resize(img, (256, 256), interpolation=cv2.INTER_AREA).astype(np.float32)
    return float((g - cv2.GaussianBlur(g, (0, 0), 4)).std())


def _debian(source: str, out: Path, tmp: Path) -> None:
    keep: dict[str, bytes] = {}  # output name -> file
    for name, data in sorted(_deb_members(source, tmp).items()):
        if source == "flightgear":
            if any(s in name.lower() for s in FLIGHTGEAR_SKIP) or _contrast(data) < 4.0:
                continue
            dest = name.replace("/", "_")
        elif source == "plasma":
            wall = name.split("/")[0]
            if wall not in PLASMA_PHOTOS or "/contents/images/" not in name:
                continue
            dest = wall + Path(name).suffix  # one file per wallpaper: its largest size
            if len(keep.get(dest, b"")) >= len(data):
                continue
        else:
            dest = Path(name).name
        keep[dest] = data
    for dest, data in keep.items():
        (out / f"{source}_{dest}").write_bytes(data)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", type=Path)
    ap.add_argument("--sources", default="skimage", help="comma-separated: skimage, flightgear, mate, plasma")
    args = ap.parse_args()
    sources = [s for s in args.sources.split(",") if s]
    unknown = sorted(set(sources) - {"skimage", *DEBS})
    if unknown:
        raise SystemExit(f"unknown source(s): {', '.join(unknown)}")
    args.out.mkdir(parents=True, exist_ok=True)
    for source in sources:
        done = args.out / f".done-{source}"
        if done.exists():
            continue
        with tempfile.TemporaryDirectory() as tmp:
            if source == "skimage":
                _skimage(args.out, Path(tmp))
            else:
                _debian(source, args.out, Path(tmp))
        done.touch()
    n = sum(1 for p in args.out.iterdir() if p.suffix.lower() in (".png", ".jpg"))
    print(n, "photos in", args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
