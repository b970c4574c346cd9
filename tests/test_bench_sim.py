"""bench-sim's peer venv: made only where nothing would be lost."""

from __future__ import annotations

import subprocess

import pytest

from langtable import bench_sim


def _fake_env_tools(monkeypatch, made):
    def create(path, with_pip, clear):
        made.append(path)
        for f in path.glob("*"):  # what clear=True does to a folder's contents
            if f.is_file():
                f.unlink()
        path.mkdir(parents=True, exist_ok=True)

    def run(cmd, **kw):
        return subprocess.CompletedProcess(cmd, 1 if "-c" in cmd else 0)  # no gym_pusht yet; pip "works"

    monkeypatch.setattr(bench_sim.venv, "create", create)
    monkeypatch.setattr(bench_sim.subprocess, "run", run)


def test_peer_venv_is_made_only_in_a_new_or_its_own_folder(tmp_path, monkeypatch):
    made = []
    _fake_env_tools(monkeypatch, made)
    other = tmp_path / "project_venv"  # a folder of the user's, named by mistake
    (other / "bin").mkdir(parents=True)
    (other / "notes.txt").write_text("keep me")
    with pytest.raises(ValueError, match="exists and has no gym-pusht, and it was not made by bench-sim"):
        bench_sim.ensure_peer(other)
    assert (other / "notes.txt").read_text() == "keep me" and made == []
    new = tmp_path / "peer"
    assert bench_sim.ensure_peer(new) == new / "bin" / "python" and made == [new]
    assert (new / bench_sim.PEER_MARK).exists()
    assert bench_sim.ensure_peer(new) == new / "bin" / "python" and made == [new, new]  # its own: remade
    empty = tmp_path / "empty"
    empty.mkdir()
    bench_sim.ensure_peer(empty)
    assert made[-1] == empty


def test_bench_sim_cli_names_a_folder_it_will_not_clear(tmp_path, capsys):
    (tmp_path / "x.txt").write_text("")
    with pytest.raises(SystemExit) as e:
        bench_sim.main(["--peer-venv", str(tmp_path), "--seconds", "0.1", "--rounds", "1"])
    assert e.value.code == 2 and "was not made by bench-sim" in capsys.readouterr().err
    assert (tmp_path / "x.txt").exists()


def test_a_peer_python_that_cannot_run_gym_pusht_is_named(tmp_path, capsys):
    import sys

    for python in (tmp_path / "no" / "python", sys.executable):  # missing; a Python without gym-pusht
        with pytest.raises(SystemExit) as e:
            bench_sim.main(["--peer-python", str(python), "--seconds", "0.1", "--rounds", "1"])
        assert e.value.code == 2 and "cannot import gym_pusht" in capsys.readouterr().err
