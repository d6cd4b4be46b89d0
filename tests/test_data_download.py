"""Getting Diffusion Policy's Push-T demonstrations: the checksum names the real data, a download is unzipped and
verified, and where the network does not reach the server the error says how to do it by hand."""

from __future__ import annotations

import socket
import zipfile
from pathlib import Path

import numpy as np
import pytest

from rtidp.config import PUSHT_ZARR_ENV
from rtidp.data import pusht_download as dl
from rtidp.data.replay import DatasetError


def _tiny_buffer(path: Path) -> Path:
    import zarr

    root = zarr.open(str(path), mode="w")
    rng = np.random.default_rng(0)
    for key, shape in (("action", (10, 2)), ("keypoint", (10, 9, 2)), ("n_contacts", (10, 1)), ("state", (10, 5))):
        root.create_dataset(f"data/{key}", data=rng.random(shape, dtype=np.float32))
    root.create_dataset("meta/episode_ends", data=np.array([4, 10]))
    return path


def _zip_of(buffer: Path, archive: Path) -> Path:
    with zipfile.ZipFile(archive, "w") as z:
        for f in buffer.rglob("*"):
            z.write(f, Path(dl.ZARR_IN_ZIP) / f.relative_to(buffer))
    return archive


def test_the_shared_copy_is_the_published_data(pusht_zarr):
    assert dl.verify(pusht_zarr) == Path(pusht_zarr)


def test_fetch_unzips_and_verifies(tmp_path):
    buffer = _tiny_buffer(tmp_path / "src.zarr")
    url = _zip_of(buffer, tmp_path / "pusht.zip").as_uri()
    with pytest.raises(DatasetError, match="is not the published Push-T data"):
        dl.fetch(tmp_path / "wrong", url, progress=False)
    assert not (tmp_path / "wrong" / dl.ZARR_IN_ZIP).exists()  # nothing unverified is left where it would be read
    got = dl.fetch(tmp_path / "data", url, expected=dl.lowdim_digest(buffer), progress=False)
    assert got == tmp_path / "data" / dl.ZARR_IN_ZIP and dl.lowdim_digest(got) == dl.lowdim_digest(buffer)
    assert dl.fetch(tmp_path / "data", "file:///nowhere.zip", expected=dl.lowdim_digest(buffer)) == got  # kept


def test_no_network_says_what_to_do(tmp_path):
    with socket.socket() as s:  # a loopback port nothing listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with pytest.raises(DatasetError) as e:
        dl.fetch(tmp_path, f"http://127.0.0.1:{port}/pusht.zip", timeout=5, progress=False)
    assert PUSHT_ZARR_ENV in str(e.value) and dl.PUSHT_URL in str(e.value) and "could not download" in str(e.value)
    with pytest.raises(DatasetError, match=f"not found.*{PUSHT_ZARR_ENV}"):
        dl.verify(tmp_path / "missing.zarr")
