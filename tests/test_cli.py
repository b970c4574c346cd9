"""langtable.cli: every subcommand that writes a folder refuses an --out that is a file, up front."""

import importlib

import pytest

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
