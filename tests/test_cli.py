"""langtable.cli: every subcommand that writes a folder refuses an --out that is a file, up front."""

import importlib

import pytest

from langtable import cli
from langtable.cli import SUBCOMMANDS

# subcommand -> the other arguments it needs to get as far as parsing --out
WRITERS = {
    "generate": ["--episodes", "1"],
    "inspect": ["DIR"],
    "train": ["--data", "DIR"],
    "state-bc": ["--data", "DIR"],
    "eval": ["--policy", "oracle"],
    "demo": [],
}


@pytest.mark.parametrize("name", sorted(WRITERS))
@pytest.mark.parametrize("below", [False, True])
def test_an_out_that_is_a_file_is_refused_before_anything_runs(name, below, tmp_path, capsys):
    afile = tmp_path / "afile"
    afile.write_text("not a folder")
    out = afile / "sub" if below else afile
    module = importlib.import_module(SUBCOMMANDS[name][0])
    argv = [str(tmp_path) if a == "DIR" else a for a in WRITERS[name]]
    with pytest.raises(SystemExit) as e:
        module.main([*argv, "--out", str(out)])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "exists and is not a folder" in err and "Traceback" not in err
    assert afile.read_text() == "not a folder"


def test_the_recipe_refuses_it_too(tmp_path, capsys):
    from model import recipe

    afile = tmp_path / "afile"
    afile.write_text("x")
    with pytest.raises(SystemExit):
        recipe.main(["--out", str(afile), "--dry-run"])
    assert "exists and is not a folder" in capsys.readouterr().err


def test_the_export_refuses_it_too(tmp_path, capsys):
    from model import checkpoint

    afile = tmp_path / "afile"
    afile.write_text("x")
    with pytest.raises(SystemExit):
        checkpoint.main([str(tmp_path), str(afile / "sub")])
    assert "above it) exists and is not a folder" in capsys.readouterr().err


def test_the_demos_default_out_is_checked_too(tmp_path, capsys, monkeypatch):
    from eval import demo

    monkeypatch.chdir(tmp_path)
    (tmp_path / "runs").write_text("a file where the demo's default folder would go")
    with pytest.raises(SystemExit):
        demo.main(["--policy", "oracle", "--episodes", "1"])
    assert "langtable demo: error: argument --out: 'runs/demo'" in capsys.readouterr().err


@pytest.mark.parametrize("argv, message", [
    (["bench-oracle", "--episodes", "1", "--max-steps", "0"], "--max-steps must be at least 1, got 0"),
    (["bench-oracle", "--episodes", "1", "--blocks", "nope"], "unknown block mode 'nope'"),
    (["bench-oracle", "--episodes", "1", "--blocks", "block1", "--tasks", "block2block"], "block1"),
    (["bench-data", "--data", "nowhere", "--seconds", "0"], "--seconds must be positive, got 0.0"),
    (["bench-data", "--data", "nowhere", "--batch-size", "0"], "--batch-size must be positive, got 0"),
])
def test_benchmarks_name_a_bad_setting_before_any_work(argv, message, capsys):
    with pytest.raises(SystemExit) as e:
        cli.main(argv)
    assert e.value.code == 2 and message in capsys.readouterr().err
