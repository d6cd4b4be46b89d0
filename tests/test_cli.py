from rtidp.cli import main
from rtidp.cli import CHECKOUT as REPO_ROOT


def test_missing_dataset_and_checkpoint_are_named_errors(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("RTIDP_PUSHT_ZARR", str(tmp_path / "missing.zarr"))
    cfg = str(REPO_ROOT / "configs" / "pusht_state.json")
    assert main(["train", "--config", cfg, "--out", str(tmp_path / "run"), "--max-steps", "1"]) == 2
    err = capsys.readouterr().err
    assert "dataset not found" in err and "missing.zarr" in err and "RTIDP_PUSHT_ZARR" in err  # and how to get it
    assert not (tmp_path / "run").exists()  # checked before anything was written
    assert main(["tune-k", "--checkpoint", str(tmp_path / "none.safetensors")]) == 2
    assert "checkpoint not found" in capsys.readouterr().err
    bad = tmp_path / "steps.json"
    bad.write_text('{"rti_steps": [1, 2]}')
    assert main(["eval", "--checkpoint", str(tmp_path / "none.safetensors"), "--sampler", "rti",
                 "--rti-steps-file", str(bad)]) == 2
    assert "descending" in capsys.readouterr().err


def test_help_is_fast_and_shows_defaults():
    """`rtidp --help` and each command's help build the parser only: no torch (a generous bound, a busy machine)."""
    import subprocess
    import sys
    import time

    for argv in (["--help"], ["eval", "--help"], ["compare", "--help"]):
        t0 = time.perf_counter()
        out = subprocess.run([sys.executable, "-m", "rtidp.cli", *argv], capture_output=True, text=True, check=True)
        assert time.perf_counter() - t0 < 3.0, argv
    text = " ".join(out.stdout.split())  # argparse wraps lines at the terminal width
    assert "(default: 100000)" in text and "(default: runs/compare)" in text
    code = "import sys, rtidp.cli; rtidp.cli.build_parser(); print('torch' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, text=True).stdout.strip() == "False"


def test_ctrl_c_is_one_line_and_exit_130(monkeypatch, capsys):
    def interrupted(args):
        raise KeyboardInterrupt

    monkeypatch.setattr("rtidp.cli.eval.run", interrupted)  # the parser is built with the command's run
    assert main(["eval"]) == 130
    assert capsys.readouterr().err == "interrupted\n"


def test_a_file_of_another_format_is_named(tmp_path, capsys):
    f = tmp_path / "weights.npz"
    f.write_bytes(b"PK\x03\x04")
    assert main(["eval", "--checkpoint", str(f), "--sampler", "ddpm"]) == 2
    assert "not a policy rtidp reads" in capsys.readouterr().err
