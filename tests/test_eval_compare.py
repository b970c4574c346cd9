"""`langtable compare`: the exact McNemar p-value, pairing by scene, the refusals (other env
settings, other scenes, nothing in common) and the command on two real tiny evals."""

from __future__ import annotations

import json
import math

import pytest

from eval import compare, run

ENV = {"task": "all", "blocks": "block8", "obs_size": [96, 128], "max_steps": 200,
       "odd_objects": False, "instruction_split": "train", "block_split": "train"}


def _result(outcomes: dict[str, list[bool]], seeds: int = 1, env: dict | None = None, sha: str = "s") -> dict:
    """A results dict: outcomes[family][i] is episode i % per-seed count of seed i // count."""
    eps = []
    for fam, succ in outcomes.items():
        per = len(succ) // seeds
        eps += [{"family": fam, "seed": i // per, "episode": i % per, "success": ok,
                 "scene_sha": f"{sha}-{fam}-{i}"} for i, ok in enumerate(succ)]
    return {"schema": "langtable.eval/1", "policy": {"spec": "p"}, "split": "seen",
            "env": env or ENV, "episodes": eps}


def test_mcnemar_exact_against_hand_counts():
    # 2 vs 8 discordant: 2 * (C(10,0) + C(10,1) + C(10,2)) / 2^10
    assert compare.mcnemar_exact(2, 8) == pytest.approx(2 * (1 + 10 + 45) / 1024)
    assert compare.mcnemar_exact(8, 2) == compare.mcnemar_exact(2, 8)
    assert compare.mcnemar_exact(0, 0) == 1.0 and compare.mcnemar_exact(5, 5) == 1.0
    assert compare.mcnemar_exact(0, 6) == pytest.approx(2 / 64)
    # large counts stay exact and finite (2^2000 would overflow a float)
    p = compare.mcnemar_exact(900, 1100)
    assert 0 < p < 1e-4 and math.isfinite(p)


def test_paired_counts_interval_and_family_weighting():
    a = _result({"x": [True] * 6 + [False] * 4, "y": [False] * 20})
    b = _result({"x": [True] * 4 + [False] * 2 + [True] * 4, "y": [True] * 2 + [False] * 18})
    r = compare.compare(a, b)
    x, y, o = r["families"]["x"], r["families"]["y"], r["overall"]
    assert (x["a_only"], x["b_only"], x["a_successes"], x["b_successes"]) == (2, 4, 6, 8)
    assert x["diff"] == pytest.approx(0.2) and y["diff"] == pytest.approx(0.1)
    assert (o["episodes"], o["a_only"], o["b_only"]) == (30, 2, 6)
    # the overall rates are the mean of the family rates (families weigh equally), not pooled
    assert o["a_rate"] == pytest.approx((0.6 + 0.0) / 2) and o["diff"] == pytest.approx(0.15)
    assert o["p_mcnemar"] == pytest.approx(compare.mcnemar_exact(2, 6))
    for row in (x, y, o):
        assert row["ci95"][0] <= row["diff"] <= row["ci95"][1]
    assert compare.compare(a, b) == r  # the bootstrap has a fixed seed


def test_the_bootstrap_interval_is_the_normal_one_at_large_n():
    """At 400 scenes a family the bootstrap's 95% interval is the normal one, mean +- 1.96 se,
    per family and for the mean of the families (whose se is theirs combined, halved)."""
    n = 400
    # x: B alone succeeds on 60 scenes, A alone on 20 (+0.1); y: 40 each way (0)
    a = _result({"x": [False] * 60 + [True] * 20 + [False] * 320, "y": [False] * 40 + [True] * 40 + [False] * 320})
    b = _result({"x": [True] * 60 + [False] * 20 + [False] * 320, "y": [True] * 40 + [False] * 40 + [False] * 320})
    r = compare.compare(a, b)

    def se(plus, minus):  # the standard error of the mean of n differences in {-1, 0, +1}
        mean = (plus - minus) / n
        return math.sqrt(((plus + minus) / n - mean ** 2) / n)

    want = {"x": (0.1, se(60, 20)), "y": (0.0, se(40, 40)),
            "overall": (0.05, math.hypot(se(60, 20), se(40, 40)) / 2)}
    for name, (mean, s) in want.items():
        row = r["overall"] if name == "overall" else r["families"][name]
        assert row["diff"] == pytest.approx(mean)
        lo, hi = row["ci95"]
        assert lo == pytest.approx(mean - 1.96 * s, abs=0.15 * s), (name, lo, mean - 1.96 * s)
        assert hi == pytest.approx(mean + 1.96 * s, abs=0.15 * s), (name, hi, mean + 1.96 * s)


def test_identical_runs_differ_by_nothing():
    a = _result({"x": [True, False, True, True]})
    o = compare.compare(a, a)["overall"]
    assert o["diff"] == 0 and o["ci95"] == [0.0, 0.0] and o["p_mcnemar"] == 1.0


def test_seed_filter_keeps_only_those_repeats():
    a = _result({"x": [True, True, False, False]}, seeds=2)
    b = _result({"x": [True, True, True, True]}, seeds=2)
    assert compare.compare(a, b, seeds={0})["overall"]["b_only"] == 0
    assert compare.compare(a, b, seeds={1})["overall"]["b_only"] == 2
    assert compare._parse_seeds("6-8,10") == {6, 7, 8, 10}
    for bad in ("6..8", "8-6", "x"):
        with pytest.raises(ValueError, match="--seeds"):
            compare._parse_seeds(bad)


def test_refusals_name_the_problem():
    a = _result({"x": [True, False]})
    with pytest.raises(ValueError, match="max_steps 200 vs 100"):
        compare.compare(a, _result({"x": [True, False]}, env={**ENV, "max_steps": 100}))
    with pytest.raises(ValueError, match="different scenes"):
        compare.compare(a, _result({"x": [True, False]}, sha="other"))
    with pytest.raises(ValueError, match="share no episode"):
        compare.compare(a, _result({"z": [True, False]}))
    with pytest.raises(ValueError, match="among seeds"):
        compare.compare(a, a, seeds={5})
    # the families run may differ: only the ones in both are compared
    both = compare.compare(_result({"x": [True], "y": [False]}), _result({"y": [True]}))
    assert list(both["families"]) == ["y"] and both["unpaired"] == {"a": 1, "b": 0}
    no_sha = _result({"x": [True, False]})
    no_sha["episodes"][1]["scene_sha"] = None
    with pytest.raises(ValueError, match="no scene_sha"):
        compare.compare(no_sha, a)
    twice = _result({"x": [True, False]})
    twice["episodes"].append(dict(twice["episodes"][0]))
    with pytest.raises(ValueError, match="twice"):
        compare.compare(a, twice)
    with pytest.raises(ValueError, match="not a complete"):
        compare.compare(a, {"env": ENV})
    from eval.metrics import check_episode

    good = {**_result({"x": [True]})["episodes"][0], "steps": 12}
    check_episode(good, "ok")
    for key, bad in (("seed", True), ("success", 1), ("episode", 0.0), ("steps", -1)):  # true is an int in Python
        with pytest.raises(ValueError, match=f"{key}|negative"):
            check_episode({**good, key: bad}, "edited")


def test_unequal_families_are_flagged():
    """The mean row weighs families equally while McNemar pools episodes: flagged when they can disagree."""
    a = _result({"x": [False] * 10, "y": [True] * 100})
    b = _result({"x": [True] * 10, "y": [True] * 80 + [False] * 20})
    r = compare.compare(a, b)
    assert not r["equal_families"]
    assert r["overall"]["diff"] > 0 and r["overall"]["a_only"] > r["overall"]["b_only"]
    assert compare.compare(a, a)["equal_families"] is False
    assert compare.compare(b, b, seeds={0})["unpaired"] == {"a": 0, "b": 0}


def test_command_on_two_real_evals(tmp_path, capsys):
    outs = []
    for policy in ("oracle", "random"):
        out = tmp_path / policy
        assert run.main(["--policy", policy, "--tasks", "block2block,separate", "--episodes", "3", "--seeds", "1",
                         "--max-steps", "30", "--num-envs", "3", "--out", str(out), "--no-progress"]) == 0
        outs.append(out)
    capsys.readouterr()
    js = tmp_path / "cmp.json"
    assert compare.main([str(outs[0]), str(outs[1]), "--labels", "oracle,random", "--json", str(js)]) == 0
    text = capsys.readouterr().out
    assert "| A: oracle | B: random |" in text and "| **mean** | 6 |" in text
    saved = json.loads(js.read_text())
    assert saved["labels"] == ["oracle", "random"] and saved["overall"]["episodes"] == 6
    oracle = json.loads((outs[0] / "results.json").read_text())["overall"]["successes"]
    assert saved["overall"]["a_successes"] == oracle
    with pytest.raises(SystemExit):
        compare.main([str(outs[0]), str(tmp_path / "missing")])
    assert "no eval results" in capsys.readouterr().err
