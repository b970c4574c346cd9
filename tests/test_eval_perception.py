"""eval.perception: the misplacement scores of a VLA's answers, and a state policy shown misplaced states."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
from test_data_store import make_dataset

from data import prompts, store
from data.loader import build_pool
from eval import offline, perception
from eval.rollout import env_seed, make_env, split_config
from langtable import board
from langtable.objects import ALL_OBJECTS

PINNED_DRAW = -0.36766405486727133  # perception._rng("langtable", 1).normal() when the hashing was written


def test_exact_rate_and_its_inverse():
    assert perception.exact_rate(0.0, 9.0) == 1.0
    # a sigma far below the cell keeps nearly every truth in it; far above, about cell / (sigma sqrt(2 pi))
    assert perception.exact_rate(0.01, 9.0) > 0.99
    assert perception.exact_rate(90.0, 9.0) == pytest.approx(9.0 / (90.0 * np.sqrt(2 * np.pi)), rel=0.02)
    rates = [perception.exact_rate(s, 12.0) for s in (1.0, 3.0, 6.0)]
    assert rates[0] > rates[1] > rates[2]
    for s in (1.0, 3.0, 6.0):
        assert perception.sigma_for_exact(perception.exact_rate(s, 12.0), 12.0) == pytest.approx(s, rel=0.01)
    assert perception.sigma_for_exact(1.0, 9.0) == 0.0 and perception.sigma_for_exact(0.0, 9.0) == np.inf


@pytest.fixture(scope="module")
def pool(tmp_path_factory):
    root = tmp_path_factory.mktemp("ds")
    make_dataset(root, episodes=40, shard_size=20)
    man = store.load_manifest(root)
    shards = [store.read_shard(root, int(k), manifest=man) for k in man["shards"]]
    return build_pool(shards, "train", tuple(man["args"]["obs_size"]))  # any split: 40 episodes hold few val ones


class LookupDecoder:
    """Answers the true cells of the pool's frames (keyed by the current frame's bytes and the
    prompt); with other_for_named, the named block's question gets a third object's cell."""

    def __init__(self, pool, other_for_named: bool):
        self.cells = {}
        for f in range(pool.num_frames):
            e = int(pool.frame_ep[f])
            task, names = pool.tasks[e], pool.names[e]
            xy = {n: pool.obj_xy[f, i] for i, n in enumerate(names)}
            key = pool.frames[f].tobytes()
            named = xy[names[2]] if other_for_named else xy[task.block]  # names[2]: never named nor target
            self.cells[key, prompts.locate_prompt(ALL_OBJECTS[task.block].phrase)] = prompts.position_answer(named)
            if task.target is not None:
                self.cells[key, prompts.locate_prompt(ALL_OBJECTS[task.target].phrase)] = \
                    prompts.position_answer(xy[task.target])
            self.cells[key, prompts.position_prompt()] = prompts.position_answer(pool.effector[f])

        self.prev = {pool.frames[f].tobytes(): pool.frames[f - 1 if pool.frame_t[f] > 0 else f].tobytes()
                     for f in range(pool.num_frames)}
        self.history = None

    def __call__(self, frames, texts, forced=None):
        assert forced is None and frames.shape[0] == len(texts) == offline.BATCH
        for a, b in frames:  # the pair the model's locate prompt sees: (t-1, t), or (t, t) without history
            assert a.tobytes() == (self.prev[b.tobytes()] if self.history else b.tobytes())
        return [self.cells[f[1].tobytes(), t] for f, t in zip(frames, texts, strict=True)]


def test_true_answers_are_exact_and_another_objects_cell_is_a_confusion(pool):
    dec = LookupDecoder(pool, other_for_named=False)
    dec.history = False
    s = perception.misplacement(dec, pool, history=False, every=1)
    assert set(s) == {"named", "target", "arm"}  # the synthetic block2block episodes have a target
    for v in s.values():
        assert v["exact"] == [1.0, 1.0] and v["sigma_mm"] == [0.0, 0.0] and v["gross"] == 0.0
    assert s["named"]["n"] == s["arm"]["n"] > s["target"]["n"] > 0
    dec = LookupDecoder(pool, other_for_named=True)
    dec.history = True
    wrong = perception.misplacement(dec, pool, history=True, every=1)
    # the synthetic poses are metres apart, so naming another object is a gross error at that object
    v = wrong["named"]
    assert v["gross_n"] > 0 and v["gross_at_other"] == v["gross_n"] and wrong["target"]["gross"] == 0.0
    if v["gross_n"] == v["n"]:  # every named answer is off: every episode holds only gross ones
        assert v["episodes_gross"] == v["episodes"] and v["gross_share_in_those"] == 1.0
    assert v["episodes_gross"] >= 1 and 0 < v["gross_share_in_those"] <= 1 and v["unparsed"] == 0
    assert s["named"]["episodes_gross"] == 0 and s["named"]["episodes"] > 0
    assert "| named |" in perception.misplacement_markdown(wrong)


def test_near_misses_set_the_exact_rates_and_gross_ones_are_counted_apart(pool):
    """The named block answered off by a cycle over its episode's steps: exact, one row off, two
    columns off, a word. The exact rates and sigmas come from the three near answers per axis;
    the word is gross, unparsed, at no other object, and counted per episode."""
    cycle = [(0, 0), (1, 0), (0, 2), None]
    frame_of = {pool.frames[f].tobytes(): f for f in range(pool.num_frames)}

    class OffsetDecoder(LookupDecoder):
        def __call__(self, frames, texts, forced=None):
            out = []
            for (_, b), t in zip(frames, texts, strict=True):
                f, truth = frame_of[b.tobytes()], self.cells[b.tobytes(), t]
                off = cycle[int(pool.frame_t[f]) % 4]
                if t != prompts.locate_prompt(ALL_OBJECTS[pool.tasks[int(pool.frame_ep[f])].block].phrase):
                    out.append(truth)
                elif off is None:
                    out.append("moon")
                else:
                    r, c = (int(v) for v in truth.split(" ")[:2])
                    out.append(f"{r + off[0]} {c + off[1]}")
            return out

    dec = OffsetDecoder(pool, other_for_named=False)
    dec.history = False
    v = perception.misplacement(dec, pool, history=False, every=1)["named"]
    asked = [f for f in range(pool.num_frames)  # the frames whose named block is on the board
             if not np.isnan(pool.obj_xy[f, pool.names[int(pool.frame_ep[f])].index(
                 pool.tasks[int(pool.frame_ep[f])].block)]).any()]
    k = np.array([int(pool.frame_t[f]) % 4 for f in asked])
    n = np.bincount(k, minlength=4)
    assert v["n"] == len(asked) and v["l1_cells"] == {"0": n[0] / len(k), "1": n[1] / len(k), "2": n[2] / len(k), "3": 0.0}
    assert v["exact"] == [(n[0] + n[2]) / n[:3].sum(), (n[0] + n[1]) / n[:3].sum()]
    assert v["sigma_mm"] == [perception.sigma_for_exact(v["exact"][0], perception.CELL_MM[0]),
                             perception.sigma_for_exact(v["exact"][1], perception.CELL_MM[1])]
    assert (v["gross_n"], v["unparsed"], v["gross_at_other"]) == (n[3], n[3], 0) and v["gross"] == n[3] / len(k)
    eps = np.array([int(pool.frame_ep[f]) for f in asked])
    hit = sorted(set(eps[k == 3].tolist()))
    assert v["episodes_gross"] == len(hit) > 0
    assert v["gross_share_in_those"] == pytest.approx(np.mean([np.mean(k[eps == e] == 3) for e in hit]))


def _state(family="block2block"):
    env = make_env(family, split_config("seen", blocks="block4"))
    env.reset(seed=env_seed(family, 0, 0))
    s = env.unwrapped.get_state()
    env.close()
    return s


def test_misplaced_states_are_reproducible_and_per_episode_or_per_step():
    s = _state()
    assert perception.misplace_state(s, perception.Misplacement()) == s
    m = perception.Misplacement(objects_mm=5.0, arm_mm=5.0)
    a = perception.misplace_state(s, m)
    assert a == perception.misplace_state(s, m) and a != s and s == _state()  # the input is left alone
    later = {**s, "step": 7}
    assert perception.misplace_state(later, m)["objects"] == a["objects"]  # one draw per episode
    jitter = perception.Misplacement(objects_mm=5.0, per="step")
    assert perception.misplace_state(later, jitter)["objects"] != perception.misplace_state(s, jitter)["objects"]
    d = np.array(a["effector"]) - np.array(s["effector"])
    assert np.allclose(np.array(a["effector_target"]) - np.array(s["effector_target"]), d)  # motion stays true
    assert 0 < np.abs(d).max() < 0.05
    # the draws follow the episode's seed when given: same task, other episode, other draw
    assert perception.misplace_state(s, m, episode=1)["objects"] != a["objects"]
    assert perception.misplace_state(s, m, episode=1) == perception.misplace_state(s, m, episode=1)
    # pinned: a change of hashing (Python's salted hash(), another key layout) shows here
    assert perception._rng("langtable", 1).normal() == pytest.approx(PINNED_DRAW)
    swapped = perception.misplace_state(s, perception.Misplacement(swap=1.0))
    pos = {o["name"]: (o["x"], o["y"]) for o in s["objects"]}
    new = {o["name"]: (o["x"], o["y"]) for o in swapped["objects"]}
    block = s["task"]["block"]
    other = next(n for n in pos if n != block and new[n] != pos[n])
    assert new[block] == pos[other] and new[other] == pos[block]


@pytest.mark.parametrize("kw, message", [({"per": "frame"}, "per must be"), ({"objects_mm": -1.0}, "objects_mm"),
                                         ({"arm_mm": float("nan")}, "arm_mm"), ({"swap": 1.5}, "swap")])
def test_bad_misplacements_are_named(kw, message):
    with pytest.raises(ValueError, match=message):
        perception.Misplacement(**kw)


def test_noise_cli_refuses_a_policy_that_reads_no_state(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        perception.main(["noise", str(tmp_path)])
    assert e.value.code == 2 and "not a state-BC policy" in capsys.readouterr().err


def test_noise_cli_names_a_family_its_blocks_cannot_pose(tmp_path, capsys):
    from model import state_bc

    state_bc.save(tmp_path, [(np.ones((22, 4), np.float32), np.zeros(4, np.float32))], {"config": {}})
    with pytest.raises(SystemExit) as e:  # a traceback from inside the rollout before
        perception.main(["noise", str(tmp_path), "--blocks", "block1", "--tasks", "block2block"])
    assert e.value.code == 2 and "block1" in capsys.readouterr().err


def test_cell_centres_lie_in_their_cells():
    rng = np.random.default_rng(0)
    for xy in rng.uniform(board.BOUNDS[0], board.BOUNDS[1], (50, 2)):
        rc = prompts.position_cell(xy)
        assert prompts.position_cell(prompts.cell_centre(rc)) == rc
    assert prompts.position_cell(prompts.cell_centre((-3, 99))) == (0, prompts.POS_GRID - 1)  # clipped


class CellDecoder:
    """A VLA decoder that answers every locate question with one object's true cell, and a word
    for one object (an unparsed answer)."""

    def __init__(self, state, garble):
        self.cells = {prompts.locate_prompt(ALL_OBJECTS[o["name"]].phrase): prompts.position_answer(
            np.array([o["x"], o["y"]])) for o in state["objects"]}
        self.garble = prompts.locate_prompt(ALL_OBJECTS[garble].phrase)

    def __call__(self, frames, texts, forced=None):
        assert forced is None and frames.shape[0] == len(texts) == offline.BATCH
        assert (frames[:, 0] == frames[:, 1]).all()  # no history: the frame twice
        return ["moon" if t == self.garble else self.cells.get(t, "0 0") for t in texts]


class Recorder:
    needs_states = True

    def reset(self, n):
        pass

    def __call__(self, obs, states):
        self.seen = states
        return np.zeros((len(states), 2))


def test_modular_policy_acts_on_the_vlas_cells():
    s = _state()
    garble = s["objects"][-1]["name"]
    vla = SimpleNamespace(cfg=SimpleNamespace(history=False), decoder=CellDecoder(s, garble))
    rec = Recorder()
    pol = perception.PerceivedStatePolicy(vla, rec)
    rgb = np.zeros((2, 96, 128, 3), np.uint8)
    pol({"rgb": rgb}, [s, None])
    got, true = rec.seen[0], s
    assert rec.seen[1] is None and pol.asked == len(s["objects"]) and pol.unparsed == 1
    for o, t in zip(got["objects"], true["objects"], strict=True):
        want = board.CENTER if o["name"] == garble else prompts.cell_centre(prompts.position_cell(
            np.array([t["x"], t["y"]])))
        assert np.allclose([o["x"], o["y"]], want)
    assert got["effector"] == true["effector"] and got["task"] == true["task"] and s == _state()
    with pytest.raises(ValueError, match="history"):
        perception.PerceivedStatePolicy(SimpleNamespace(cfg=SimpleNamespace(history=True)), rec)


def test_misplaced_policy_keys_draws_on_the_rollouts_episode_seeds():
    rec = Recorder()
    pol = perception.MisplacedStatePolicy(rec, perception.Misplacement(objects_mm=5.0))
    s = _state()
    pol.reset(2, seeds=[11, 12])
    pol({"rgb": None}, [s, s])
    assert rec.seen[0] == perception.misplace_state(s, pol.m, 11) and rec.seen[1] != rec.seen[0]
    pol.reset_slots([1], [11])
    pol({"rgb": None}, [s, s])
    assert rec.seen[1] == rec.seen[0]


def test_misplace_cli_names_a_missing_checkpoint_and_a_dataset_without_validation_episodes(tmp_path, capsys):
    from model.checkpoint import export
    from model.tokenizer import Tokenizer
    from model.vla import preset

    ds = tmp_path / "ds"
    make_dataset(ds, episodes=4, shard_size=2)  # 4 episodes: no validation one (1 in 20)
    with pytest.raises(SystemExit) as e:
        perception.main(["misplace", str(tmp_path / "missing"), "--data", str(ds)])
    assert e.value.code == 2 and "missing" in capsys.readouterr().err
    tok = Tokenizer.build()
    cfg = preset("tiny", vocab_size=len(tok), image_size=tuple(store.load_manifest(ds)["args"]["obs_size"]), patch=8)
    from model.vla import init_params

    export(init_params(cfg), cfg, tok, tmp_path / "tiny")
    with pytest.raises(SystemExit) as e:
        perception.main(["misplace", str(tmp_path / "tiny"), "--data", str(ds)])
    err = capsys.readouterr().err
    assert e.value.code == 2 and "no validation episodes in the 2 shard(s)" in err and "generate more" in err
    with pytest.raises(SystemExit) as e:
        perception.main(["misplace", str(tmp_path / "tiny"), "--data", str(ds), "--shards", "1"])
    assert e.value.code == 2 and "give more --shards" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        perception.main(["modular", str(tmp_path / "tiny"), str(tmp_path / "tiny")])
    assert e.value.code == 2 and "not a state-BC policy" in capsys.readouterr().err
