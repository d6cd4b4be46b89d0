"""Does the simulator draw the frames the Push-T demonstrations store? Render recorded states at 96x96 with
rtidp.envs.PushTImageEnv and compare them with `data/img` pixel by pixel.

    python scripts/check_pusht_image.py [--n 500] [--seed 0] [--json results/pusht_image_frames.json]
"""

from __future__ import annotations

import argparse
import json
import warnings

import numpy as np

from rtidp.checkout import set_checkout_defaults
from rtidp.config import default_pusht_zarr
from rtidp.data.replay import ReplayBuffer
from rtidp.envs.pusht_image import PushTImageEnv


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=500)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json")
    args = ap.parse_args()
    warnings.simplefilter("ignore")
    set_checkout_defaults()
    buf = ReplayBuffer(default_pusht_zarr())
    state = buf.get("state")
    rows = np.sort(np.random.default_rng(args.seed).choice(len(state), args.n, replace=False))
    frames = buf.root["data"]["img"]  # read frame by frame: the whole array is 2.8 GB as float32
    env = PushTImageEnv()
    equal, mean_abs, max_abs, off32 = [], [], [], []
    for r in rows:
        env.reset(options={"state": state[r]})
        d = np.abs(env.frame().astype(np.float32) - np.asarray(frames[int(r)], dtype=np.float32))
        equal.append((d == 0).mean())
        mean_abs.append(d.mean())
        max_abs.append(d.max())
        off32.append((d > 32).mean())
    out = {"frames": int(args.n), "seed": args.seed, "equal_pixel_values": float(np.mean(equal)),
           "equal_worst_frame": float(np.min(equal)), "mean_abs_diff_0_255": float(np.mean(mean_abs)),
           "max_abs_diff_0_255": float(np.max(max_abs)), "share_off_by_more_than_32": float(np.mean(off32)),
           "frames_with_a_value_off_by_more_than_32": int(np.sum(np.array(max_abs) > 32))}
    for k, v in out.items():
        print(f"{k}: {v}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=2)


if __name__ == "__main__":
    main()
