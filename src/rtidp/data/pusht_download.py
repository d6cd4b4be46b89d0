"""Diffusion Policy's public Push-T demonstrations (`pusht.zip`): where they come from, how to fetch them, and a
checksum over their low-dimensional arrays that says a copy is the real one (206 human episodes, 25,650 steps)."""

from __future__ import annotations

import hashlib
import shutil
import tempfile
import urllib.error
import urllib.request
import zipfile
from pathlib import Path

import numpy as np

from rtidp.config import PUSHT_ZARR_ENV
from rtidp.data.replay import DatasetError

PUSHT_URL = "https://diffusion-policy.cs.columbia.edu/data/training/pusht.zip"
ZARR_IN_ZIP = "pusht/pusht_cchi_v7_replay.zarr"
LOWDIM_KEYS = ("meta/episode_ends", "data/action", "data/keypoint", "data/n_contacts", "data/state")
LOWDIM_SHA256 = "6f9c3a1ac67f13aac7fde8601a4363f419300835f8e8353e49c0cf964c2c17bc"
"""sha256 of LOWDIM_KEYS' names, dtypes, shapes and bytes, in that order (the images are left out: 2.8 GB to decode)."""
HOW = (f"download {PUSHT_URL}, unzip it, and point rtidp at {ZARR_IN_ZIP} inside it: "
       f"export {PUSHT_ZARR_ENV}=/path/to/{ZARR_IN_ZIP} (or --dataset PATH)")
"""What to do by hand; every missing-dataset error says it."""


def lowdim_digest(path: str | Path) -> str:
    """The checksum of a replay buffer's low-dimensional arrays (see LOWDIM_SHA256)."""
    import zarr

    try:
        root = zarr.open(str(path), mode="r")
        h = hashlib.sha256()
        for key in LOWDIM_KEYS:
            a = np.ascontiguousarray(root[key][:])
            h.update(key.encode())
            h.update(str(a.dtype).encode())
            h.update(str(a.shape).encode())
            h.update(a.tobytes())
    except (KeyError, ValueError, OSError) as e:
        raise DatasetError(f"{path}: not a Push-T replay buffer ({e})") from None
    return h.hexdigest()


def verify(path: str | Path, expected: str = LOWDIM_SHA256) -> Path:
    """`path` if it holds the real demonstrations; else a DatasetError that says what differs and what to do."""
    p = Path(path)
    if not p.exists():
        raise DatasetError(f"Push-T dataset not found: {p}; {HOW}")
    got = lowdim_digest(p)
    if got != expected:
        raise DatasetError(f"{p}: checksum {got[:12]}... is not the published Push-T data's ({expected[:12]}...)")
    return p


def fetch(dest: str | Path, url: str = PUSHT_URL, timeout: float = 30.0, expected: str = LOWDIM_SHA256,
          progress: bool = True) -> Path:
    """Download `url` (DP's pusht.zip), unzip it into `dest` and verify it; returns the zarr's path. A copy already
    there and verified is kept. Where the network does not reach the server the error says how to do it by hand."""
    from tqdm import tqdm

    dest = Path(dest)
    target = dest / ZARR_IN_ZIP
    if target.exists():
        return verify(target, expected)
    dest.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=dest, prefix=".pusht-download-") as tmp:
        archive = Path(tmp) / "pusht.zip"
        try:
            with urllib.request.urlopen(url, timeout=timeout) as r, archive.open("wb") as f:
                total = int(r.headers.get("Content-Length") or 0) or None
                with tqdm(total=total, unit="B", unit_scale=True, desc="pusht.zip", disable=not progress) as bar:
                    while chunk := r.read(1 << 20):
                        f.write(chunk)
                        bar.update(len(chunk))
        except (urllib.error.URLError, TimeoutError, OSError) as e:
            raise DatasetError(f"could not download {url} ({getattr(e, 'reason', e)}); {HOW}") from None
        try:
            with zipfile.ZipFile(archive) as z:
                z.extractall(tmp)
        except zipfile.BadZipFile as e:
            raise DatasetError(f"{url} did not give a zip archive ({e})") from None
        verify(Path(tmp) / ZARR_IN_ZIP, expected)
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.move(str(Path(tmp) / ZARR_IN_ZIP), str(target))
    return target
