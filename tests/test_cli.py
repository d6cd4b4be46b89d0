from rtidp.cli import main
from rtidp.cli import CHECKOUT as REPO_ROOT


def test_missing_dataset_and_checkpoint_are_named_errors(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("RTIDP_PUSHT_ZARR", str(tmp_path / "missing.zarr"))
    cfg = str(REPO_ROOT / "configs" / "pusht_state.json")
    assert main(["train", "--config", cfg, "--out", str(tmp_path / "run"), "--max-steps", "1"]) == 2
    err = capsys.readouterr().err
    assert "replay buffer not found" in err and "missing.zarr" in err
    assert main(["tune-k", "--checkpoint", str(tmp_path / "none.safetensors")]) == 2
    assert "checkpoint not found" in capsys.readouterr().err
    bad = tmp_path / "steps.json"
    bad.write_text('{"rti_steps": [1, 2]}')
    assert main(["eval", "--checkpoint", str(tmp_path / "none.safetensors"), "--sampler", "rti",
                 "--rti-steps-file", str(bad)]) == 2
    assert "descending" in capsys.readouterr().err
