"""The source checkout rtidp runs from (an editable install): its root, the bundled policy and the defaults the
`rtidp` command, the scripts and the tests take from it. Light: imports nothing heavy."""

from __future__ import annotations

from pathlib import Path

CHECKOUT = Path(__file__).resolve().parents[2]  # the source checkout (with an editable install)


def bundled_checkpoint() -> Path:
    return CHECKOUT / "checkpoints" / "pusht_state.safetensors"


PUSHT_COPIES = (CHECKOUT.parent / "shared" / "data" / "pusht" / "pusht_cchi_v7_replay.zarr",  # this project's machines
                CHECKOUT / "data" / "pusht" / "pusht_cchi_v7_replay.zarr")  # where `rtidp data pusht` unzips it
"""Where a checkout finds the Push-T demonstrations when $RTIDP_PUSHT_ZARR names none: the first that exists."""


def set_checkout_defaults() -> None:
    """The command's defaults from the checkout: a Push-T zarr it holds or has beside it (PUSHT_COPIES; named even
    when absent, so errors say where it was looked for), relative data paths from its root."""
    import os

    from rtidp.config import DATA_ROOT_ENV, PUSHT_ZARR_ENV

    found = next((p for p in PUSHT_COPIES if p.exists()), PUSHT_COPIES[0])
    os.environ.setdefault(PUSHT_ZARR_ENV, str(found))
    os.environ.setdefault(DATA_ROOT_ENV, str(CHECKOUT))


BLOCKPUSH_DEMOS = CHECKOUT / "data" / "blockpush_demos.zarr"
"""Where `rtidp demos blockpush` writes by default: the file configs/blockpush.json's data.path names."""
