import json
import struct

import pytest
import torch

from conftest import synthetic_dataset, tiny_config
from rtidp.model.checkpoint import CheckpointError, atomic_save, load_policy, read_file, save_policy
from rtidp.train.loop import Trainer


def test_training_lowers_loss_on_tiny_data(tmp_path):
    cfg = tiny_config(max_steps=60)
    cfg.train.lr = 3e-3
    tr = Trainer(cfg, tmp_path, data=synthetic_dataset(n_episodes=2))
    idx = torch.arange(16)
    obs, act = tr.data.batch(tr.data.train_windows, idx)

    def fixed_loss():
        with torch.no_grad():
            return tr.policy.compute_loss(obs, act, generator=torch.Generator().manual_seed(1)).item()

    before = fixed_loss()
    for _ in range(60):
        tr.train_step()
    assert fixed_loss() < 0.7 * before


def test_resume_is_exact(tmp_path):
    data = synthetic_dataset()
    a = Trainer(tiny_config(), tmp_path / "a", data=data)
    a.run(max_steps=20, progress=False)

    b = Trainer(tiny_config(), tmp_path / "b", data=data)
    b.run(max_steps=10, progress=False)
    c = Trainer(tiny_config(), tmp_path / "c", data=data)
    c.load(tmp_path / "b" / "latest.safetensors")
    assert c.step == 10
    c.run(max_steps=20, progress=False)

    for (k, va), vc in zip(a.policy.model.state_dict().items(), c.policy.model.state_dict().values()):
        assert torch.equal(va, vc), k
    for sa, sc in zip(a.ema.shadow_params, c.ema.shadow_params):
        assert torch.equal(sa, sc)
    assert a.lr_scheduler.get_last_lr() == c.lr_scheduler.get_last_lr()
    assert [e["loss"] for e in a.log] == [e["loss"] for e in c.log]
    assert (tmp_path / "c" / "loss.png").stat().st_size > 1000


def test_policy_checkpoint_round_trip_bit_exact(tmp_path):
    tr = Trainer(tiny_config(), tmp_path, data=synthetic_dataset())
    tr.train_step()
    path = tmp_path / "p.safetensors"
    save_policy(path, tr.policy, step=1)
    p = load_policy(path)
    for k, v in tr.policy.state_dict().items():
        assert torch.equal(v, p.state_dict()[k]), k
    assert p.cfg == tr.policy.cfg
    assert p.info["step"] == 1
    # a training checkpoint also loads as a policy (its EMA weights)
    tr.save(tmp_path / "t.safetensors")
    q = load_policy(tmp_path / "t.safetensors")
    ema = tr.ema_weights()
    for k, v in q.model.state_dict().items():
        assert torch.equal(v, ema["model"][k]), k


def _rewrite_meta(src, dst, edit):
    """Copy a safetensors file with its JSON header edited (format: u64 header size, header, data)."""
    raw = src.read_bytes()
    n = struct.unpack("<Q", raw[:8])[0]
    header = json.loads(raw[8 : 8 + n])
    edit(header)
    h = json.dumps(header).encode()
    dst.write_bytes(struct.pack("<Q", len(h)) + h + raw[8 + n :])


def test_corrupt_and_mismatched_checkpoints_raise_named_errors(tmp_path):
    tr = Trainer(tiny_config(), tmp_path, data=synthetic_dataset())
    path = tmp_path / "p.safetensors"
    save_policy(path, tr.policy)
    raw = path.read_bytes()

    (tmp_path / "trunc.safetensors").write_bytes(raw[: len(raw) // 2])
    with pytest.raises(CheckpointError, match="trunc.safetensors.*truncated or corrupt"):
        load_policy(tmp_path / "trunc.safetensors")

    with pytest.raises(CheckpointError, match="not found"):
        load_policy(tmp_path / "missing.safetensors")

    def wider(h):
        meta = json.loads(h["__metadata__"]["rtidp"])
        meta["config"]["model"]["down_dims"] = [16, 48]
        h["__metadata__"]["rtidp"] = json.dumps(meta)

    _rewrite_meta(path, tmp_path / "wide.safetensors", wider)
    with pytest.raises(CheckpointError, match=r"tensor 'model/[\w.]+' has shape"):
        load_policy(tmp_path / "wide.safetensors")

    def bad_field(h):
        meta = json.loads(h["__metadata__"]["rtidp"])
        meta["config"]["model"]["kernel"] = 5
        h["__metadata__"]["rtidp"] = json.dumps(meta)

    _rewrite_meta(path, tmp_path / "field.safetensors", bad_field)
    with pytest.raises(CheckpointError, match="unknown field.*kernel"):
        load_policy(tmp_path / "field.safetensors")

    tensors, meta = read_file(path)
    del tensors["model/final_conv.1.bias"]
    atomic_save(tensors, meta, tmp_path / "drop.safetensors")
    with pytest.raises(CheckpointError, match="missing tensor 'model/final_conv.1.bias'"):
        load_policy(tmp_path / "drop.safetensors")


def test_interrupted_save_leaves_existing_file_intact(tmp_path, monkeypatch):
    tr = Trainer(tiny_config(), tmp_path, data=synthetic_dataset())
    path = tmp_path / "p.safetensors"
    save_policy(path, tr.policy)
    before = path.read_bytes()

    import rtidp.model.checkpoint as ck

    def boom(tensors, filename, metadata=None):
        with open(filename, "wb") as f:
            f.write(b"partial")
        raise KeyboardInterrupt

    monkeypatch.setattr(ck, "save_file", boom)
    with pytest.raises(KeyboardInterrupt):
        save_policy(path, tr.policy)
    assert path.read_bytes() == before
    assert not list(tmp_path.glob(".*.tmp"))


def test_policy_files_follow_the_umask(tmp_path):
    """safetensors creates its files 0600; ours are readable as the user's umask says (0644 under 0022)."""
    import os

    from conftest import tiny_policy
    from rtidp.model.checkpoint import save_policy

    old = os.umask(0o022)
    try:
        save_policy(tmp_path / "p.safetensors", tiny_policy())
    finally:
        os.umask(old)
    assert (tmp_path / "p.safetensors").stat().st_mode & 0o777 == 0o644
