import torch

from rtidp.config import ModelConfig, NoiseConfig
from rtidp.sampling.noise import ddpm_scheduler
from rtidp.model.unet1d import ConditionalUnet1D


def test_shapes_and_parameter_names():
    m = ConditionalUnet1D(input_dim=2, global_cond_dim=40, down_dims=(64, 128, 256))
    assert abs(sum(p.numel() for p in m.parameters()) - 5_412_162) == 0
    out = m(torch.randn(3, 16, 2), torch.tensor([0, 5, 99]), torch.randn(3, 40))
    assert out.shape == (3, 16, 2)
    assert m(torch.randn(1, 16, 2), 7, torch.randn(1, 40)).shape == (1, 16, 2)
    keys = set(m.state_dict())
    expected = [
        "diffusion_step_encoder.1.weight", "diffusion_step_encoder.3.bias",
        "down_modules.0.0.blocks.0.block.0.weight", "down_modules.0.0.blocks.1.block.1.bias",
        "down_modules.0.1.cond_encoder.1.weight", "down_modules.0.0.residual_conv.weight",
        "down_modules.0.2.conv.weight", "down_modules.1.2.conv.bias",
        "mid_modules.0.blocks.0.block.0.weight", "mid_modules.1.cond_encoder.1.bias",
        "up_modules.0.0.blocks.0.block.0.weight", "up_modules.0.0.residual_conv.weight",
        "up_modules.1.2.conv.weight", "final_conv.0.block.0.weight", "final_conv.1.weight",
    ]
    for k in expected:
        assert k in keys, k
    prefixes = {k.split(".")[0] for k in keys}
    assert prefixes == {"diffusion_step_encoder", "down_modules", "mid_modules", "up_modules", "final_conv"}
    assert "down_modules.2.2.conv.weight" not in keys  # last level has no downsample
    # ConvTranspose upsampling, as diffusion_policy
    assert isinstance(m.up_modules[0][2].conv, torch.nn.ConvTranspose1d)


def test_large_config_builds():
    cfg = ModelConfig(down_dims=(256, 512, 1024))
    m = ConditionalUnet1D.from_config(cfg, n_obs_steps=2)
    assert m(torch.randn(2, 16, 2), 3, torch.randn(2, 40)).shape == (2, 16, 2)


def test_determinism_under_seed():
    def build():
        torch.manual_seed(3)
        return ConditionalUnet1D(2, 40, down_dims=(16, 32), diffusion_step_embed_dim=16)

    a, b = build(), build()
    for (ka, va), (kb, vb) in zip(a.state_dict().items(), b.state_dict().items()):
        assert ka == kb and torch.equal(va, vb)
    x, c = torch.randn(2, 16, 2), torch.randn(2, 40)
    assert torch.equal(a(x, 4, c), b(x, 4, c))


def test_scheduler_configuration():
    s = ddpm_scheduler(NoiseConfig())
    c = s.config
    assert c.num_train_timesteps == 100
    assert c.beta_schedule == "squaredcos_cap_v2"
    assert c.prediction_type == "epsilon"
    assert c.clip_sample is True
    assert c.variance_type == "fixed_small"
    # squared-cosine schedule: alpha_bar(t) = cos^2(((t/T)+s)/(1+s) * pi/2), normalised, betas capped at 0.999
    T, sft = 100, 0.008
    f = lambda t: torch.cos(torch.tensor((t / T + sft) / (1 + sft) * torch.pi / 2, dtype=torch.float64)) ** 2
    betas = torch.tensor([min(1 - f(i + 1) / f(i), 0.999) for i in range(T)])
    torch.testing.assert_close(s.betas.double(), betas, rtol=1e-5, atol=1e-7)


def test_final_block_has_eight_groups_whatever_n_groups():
    """diffusion_policy and LeRobot build the final Conv1dBlock with its default 8 groups."""
    m = ConditionalUnet1D(input_dim=2, global_cond_dim=4, down_dims=(16, 32), n_groups=4, diffusion_step_embed_dim=8)
    assert m.final_conv[0].block[1].num_groups == 8 and m.down_modules[0][0].blocks[0].block[1].num_groups == 4
