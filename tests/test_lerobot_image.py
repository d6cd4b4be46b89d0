"""rtidp.interop.lerobot_image without LeRobot: LeRobot's encoder config and parameter names onto rtidp's encoder.
(The equivalence with LeRobot's own DiffusionRgbEncoder: plugins/lerobot_policy_rtidp/tests/test_image.py.)"""

from __future__ import annotations

import pytest
import torch

from rtidp.interop.fields import Fields
from rtidp.interop.lerobot_image import UnsupportedImagePolicy, encoder_key, image_affine, vision_config
from rtidp.model.vision import resnet18_gn

SHAPE = (3, 96, 96)


def test_lerobots_defaults_are_rtidps_resnet18_with_keypoint_features_and_relu():
    v = vision_config(Fields({"crop_shape": [84, 84]}, "config.json"), 2, SHAPE)
    assert (v.encoder, v.crop, v.num_kp, v.feature_dim, v.out_relu, v.lowdim_dim) == ("resnet18_gn", 84, 32, 64, True, 2)
    assert vision_config(Fields({"crop_shape": None, "spatial_softmax_num_keypoints": 16}, "c"), 2, SHAPE).crop == 96


@pytest.mark.parametrize("fields, message", [
    ({"vision_backbone": "resnet34"}, "'vision_backbone' is 'resnet34'"),
    ({"use_group_norm": False}, "'use_group_norm' is false"),
    ({"resize_shape": [64, 64]}, "'resize_shape' is set"),
    ({"crop_shape": [84, 80]}, r"'crop_shape' \[84, 80\] must be square"),
    ({"crop_shape": [85, 85]}, "even margin"),
    ({"crop_shape": [100, 100]}, "fit the 96x96 image"),
])
def test_encoders_rtidp_does_not_reproduce_are_named(fields, message):
    with pytest.raises(UnsupportedImagePolicy, match=message):
        vision_config(Fields(fields, "config.json"), 2, SHAPE)


def test_every_lerobot_encoder_name_lands_on_one_rtidp_parameter():
    """torchvision's nested layerN.M blocks (backbone.4..7) map onto rtidp's flat trunk, both shared and per-camera
    names; every rtidp encoder parameter is hit exactly once."""
    ours = {"encoder." + k for k in resnet18_gn(64, 32, True).state_dict()}
    lerobot = (["backbone.0.weight", "backbone.1.weight", "backbone.1.bias", "pool.nets.weight", "pool.nets.bias",
                "out.weight", "out.bias"]
               + [f"backbone.{s}.{b}.{n}.{p}" for s in range(4, 8) for b in (0, 1) for n in ("conv1", "conv2", "bn1", "bn2")
                  for p in (("weight",) if n.startswith("conv") else ("weight", "bias"))]
               + [f"backbone.{s}.0.downsample.{i}.{p}" for s in range(5, 8) for i, p in
                  ((0, "weight"), (1, "weight"), (1, "bias"))])
    for prefix in ("diffusion.rgb_encoder.", "diffusion.rgb_encoder.0."):
        mapped = [encoder_key(prefix + k) for k in lerobot]
        assert sorted(mapped) == sorted(ours) and len(set(mapped)) == len(mapped)
        assert encoder_key(prefix + "pool.pos_grid") is None
    assert encoder_key("diffusion.rgb_encoder.backbone.7.1.bn2.bias") == "encoder.trunk.11.bn2.bias"


def test_per_channel_statistics_become_a_flat_normaliser():
    stats = {"observation.image": {"mean": torch.tensor([0.5, 0.4, 0.3]).reshape(3, 1, 1), "std": torch.tensor([0.1, 0.2, 0.25])}}
    scale, offset = image_affine(stats, "MEAN_STD", (3, 4, 4), "p")
    x = torch.rand(3, 4, 4)
    want = (x - stats["observation.image"]["mean"]) / (stats["observation.image"]["std"].reshape(3, 1, 1) + 1e-8)
    torch.testing.assert_close((x.reshape(-1) * scale + offset).reshape(3, 4, 4), want)
    assert torch.equal(image_affine({}, "MEAN_STD", (3, 4, 4), "p")[0], torch.ones(48))
    with pytest.raises(Exception, match="per-channel mean and std"):
        image_affine({"observation.image": {"mean": torch.zeros(2)}}, "MEAN_STD", (3, 4, 4), "p")
