"""The shipped policy (model/checkpoints/default) loads, and its actions parse on a live env."""

import gymnasium as gym
import numpy as np
import pytest

import langtable
from langtable import codec
from model.checkpoint import load
from model.policy import DEFAULT_CHECKPOINT, load_policy


def test_shipped_checkpoint_is_small_and_loads():
    assert DEFAULT_CHECKPOINT.is_dir(), f"no shipped policy at {DEFAULT_CHECKPOINT}"
    size = sum(p.stat().st_size for p in DEFAULT_CHECKPOINT.rglob("*") if p.is_file())
    assert size <= 20 * 2**20
    params, cfg, tok = load(DEFAULT_CHECKPOINT)
    assert cfg.vocab_size == len(tok)


def test_shipped_policy_actions_parse_on_a_live_env():
    policy = load_policy(DEFAULT_CHECKPOINT)
    env = gym.make(langtable.ENV_ID, task="all", blocks="block8")
    obs, _ = env.reset(seed=0)
    policy.reset(1)
    for _ in range(3):
        batch = {k: (np.asarray(v)[None] if k != "instruction" else [v]) for k, v in obs.items()}
        action = policy(batch)[0]
        # every action is exactly a decoded "X Y" text, to the bit
        np.testing.assert_array_equal(codec.decode(codec.encode(action)), action)
        assert np.all(np.abs(action) <= codec.ACTION_MAX)
        obs, *_ = env.step(action)
    # a frame that is not uint8 0..255 (a float image) is refused, not cast to black
    batch = {k: (np.asarray(v)[None] if k != "instruction" else [v]) for k, v in obs.items()}
    for bad in (batch["rgb"] / 255.0, batch["rgb"][..., :2]):
        with pytest.raises(ValueError, match="observation rgb must be uint8"):
            policy({**batch, "rgb": bad})


def test_the_shipped_policy_carries_its_decoding_and_a_bad_one_is_refused(tmp_path):
    """load_policy takes the export's decode.escape unless told otherwise; older checkpoints
    (no "decode" section) decode greedily; a malformed section names the problem."""
    import json
    import shutil

    import pytest

    from model.checkpoint import CheckpointError
    from model.policy import decode_defaults

    assert load_policy(DEFAULT_CHECKPOINT).escape == 1.0
    assert load_policy(DEFAULT_CHECKPOINT, escape=0.0).escape == 0.0
    stage12 = DEFAULT_CHECKPOINT.parent / "stage12"
    assert decode_defaults(stage12) == {"escape": 0.0}
    bad = tmp_path / "bad"
    shutil.copytree(DEFAULT_CHECKPOINT, bad)
    conf = json.loads((bad / "config.json").read_text())
    (bad / "config.json").write_text(json.dumps({**conf, "decode": {"escape": 0.5}}))
    with pytest.raises(CheckpointError, match="config.json differs from the one exported"):
        load_policy(bad)  # the export pins its config: an edit is refused, not run
    manifest = json.loads((bad / "manifest.json").read_text())
    del manifest["config_sha256"]  # as an export from before the pin: the section is checked
    (bad / "manifest.json").write_text(json.dumps(manifest))
    for section, message in (({"escape": -1}, "decode.escape must be finite and >= 0"),
                             ({"escape": "1"}, "decode.escape must be finite and >= 0"),
                             ({"temperature": 1.0}, "keys from \\['escape'\\]"),
                             ([1.0], "must be an object")):
        (bad / "config.json").write_text(json.dumps({**conf, "decode": section}))
        with pytest.raises(CheckpointError, match=message):
            load_policy(bad)


def test_the_readmes_python_example_runs_as_written(tmp_path):
    """The README's "shipped policy and the oracle from Python" block, run as it stands (in a
    subprocess, from an empty folder): the shipped policy's five block2block episodes and one
    oracle step, whose text parses."""
    import re
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    readme = (root / "README.md").read_text()
    block = re.search(r"The shipped policy and the oracle from Python.*?```python\n(.*?)```", readme, re.S)
    assert block, "the README's Python example is gone"
    r = subprocess.run([sys.executable, "-c", block.group(1)], capture_output=True, text=True, timeout=600,
                       cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    outcomes = [line.rsplit(" -> ", 1)[1] for line in lines[:5]]
    stated = re.search(r"runs this block as it stands,\s+(\d) of 5 succeed", readme)
    assert stated, "the README no longer says how many of the five succeed"
    # the count the README states (a fixed checkpoint's rollouts reproduce across CPUs)
    assert set(outcomes) <= {"True", "False"} and outcomes.count("True") == int(stated.group(1)), outcomes
    assert codec.parse(lines[5]).shape == (2,)  # the oracle's "X Y"
