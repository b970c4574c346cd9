import gymnasium as gym
import numpy as np
import pytest

import langtable
from langtable import board, codec
from langtable.oracle import Oracle, plan_next
from langtable.tasks import FAMILIES


def _rollout(family: str, seed: int, oracle: Oracle, max_steps: int = 200):
    env = gym.make(langtable.ENV_ID, task=family, blocks="block8", max_steps=max_steps)
    env.reset(seed=seed)
    texts, info = [], {"success": False}
    for _ in range(max_steps):
        text = oracle.act_text(env.unwrapped.get_state())
        texts.append(text)
        _, _, terminated, truncated, info = env.step(codec.decode(text))
        if terminated or truncated:
            break
    env.close()
    return bool(info["success"]), texts


@pytest.mark.parametrize("family", FAMILIES)
def test_oracle_solves_fixed_seeds(family):
    wins = [_rollout(family, seed, Oracle())[0] for seed in range(6)]
    assert sum(wins) >= 5, f"{family}: {wins}"


def test_oracle_actions_are_valid_text_and_deterministic():
    ok1, a = _rollout("block2block", 3, Oracle())
    ok2, b = _rollout("block2block", 3, Oracle())
    assert a == b
    for text in a:
        assert codec.parse(text).shape == (2,)


def test_oracle_is_stateless():
    """The same state gives the same action whatever the oracle saw before."""
    env = gym.make(langtable.ENV_ID, task="separate", blocks="block8")
    env.reset(seed=1)
    seasoned = Oracle()
    for _ in range(5):
        env.step(codec.from_bins(seasoned.act(env.unwrapped.get_state())))
    state = env.unwrapped.get_state()
    assert seasoned.act(state).tolist() == Oracle().act(state).tolist()


def test_noise_is_seeded():
    """The same seed gives the same noisy actions; another seed, or no noise, others."""
    env = gym.make(langtable.ENV_ID, task="block2block", blocks="block8")
    env.reset(seed=0)
    states = []
    for _ in range(6):
        states.append(env.unwrapped.get_state())
        env.step(codec.from_bins(Oracle().act(states[-1])))

    def acts(oracle):
        return [oracle.act(s).tolist() for s in states]

    assert acts(Oracle(noise=0.01, seed=7)) == acts(Oracle(noise=0.01, seed=7))
    assert acts(Oracle(noise=0.01, seed=7)) != acts(Oracle(noise=0.01, seed=8))
    assert acts(Oracle(noise=0.01, seed=7)) != acts(Oracle())


def test_plan_goes_around_a_disc_and_straight_when_free():
    start, goal = np.array([0.3, -0.1]), np.array([0.3, 0.1])
    free = plan_next(start, goal, np.array([[0.5, 0.0]]), np.array([0.03]))
    assert np.allclose(free, goal)
    way = plan_next(start, goal, np.array([[0.3, 0.0]]), np.array([0.03]))
    assert abs(way[0] - 0.3) > 0.03  # steps sideways around the disc


def test_noise_perturbs_the_executed_action_but_never_the_label():
    env = gym.make(langtable.ENV_ID, task="block2block", blocks="block8")
    env.reset(seed=2)
    s = env.unwrapped.get_state()
    noisy = Oracle(noise=0.02, seed=3)
    pairs = [noisy.act_and_label(s) for _ in range(20)]
    clean = Oracle().act(s).tolist()
    assert all(label.tolist() == clean for _, label in pairs)
    assert any(executed.tolist() != clean for executed, _ in pairs)


def _reference_d2(a, b, centres):
    """Squared distances (n, k, m) from discs to segments a[i] -> b[j], as one broadcast
    expression (the oracle's code before session 17, commit 81e8dc7)."""
    ab = b[None, :, :] - a[:, None, :]
    length2 = np.maximum((ab**2).sum(-1), 1e-12)
    rel = centres[None, None, :, :] - a[:, None, None, :]
    s = np.clip((rel * ab[:, :, None, :]).sum(-1) / length2[:, :, None], 0.0, 1.0)
    closest = a[:, None, None, :] + s[..., None] * ab[:, :, None, :]
    return ((closest - centres[None, None]) ** 2).sum(-1)


def _reference_blocked(a, b, centres, radii, per_disc=False):
    hit = _reference_d2(a, b, centres) < radii[None, None] ** 2
    return hit if per_disc else hit.any(-1)


def _reference_plan_next(start, goal, centres, radii):
    """plan_next written with whole-array numpy and a numpy Dijkstra (the oracle's code before
    session 17, commit 81e8dc7, which made the datasets before): the fast one must agree to the
    bit."""
    ring_n = 8
    dirs = np.stack([np.cos(np.arange(ring_n) * 2 * np.pi / ring_n), np.sin(np.arange(ring_n) * 2 * np.pi / ring_n)], 1)
    near = np.minimum(np.hypot(*(centres - start).T), np.hypot(*(centres - goal).T))
    radii = np.minimum(radii, (near - 2e-3) * np.cos(np.pi / ring_n) - 1e-3)
    keep = (radii > 0.005) & (_reference_blocked(start[None], goal[None], centres, radii + 0.08, per_disc=True)[0, 0])
    centres, radii = centres[keep], radii[keep]
    if len(centres) == 0 or not _reference_blocked(start[None], goal[None], centres, radii)[0, 0]:
        return goal
    ring = (centres[:, None, :] + (radii[:, None, None] / np.cos(np.pi / ring_n) + 1e-3) * dirs[None]).reshape(-1, 2)
    outside = (np.hypot(ring[:, None, 0] - centres[None, :, 0], ring[:, None, 1] - centres[None, :, 1]) >= radii[None]).all(1)
    ring = ring[outside & board.inside(ring)]
    nodes = np.concatenate([start[None], goal[None], ring])
    weight = np.hypot(nodes[:, None, 0] - nodes[None, :, 0], nodes[:, None, 1] - nodes[None, :, 1])
    weight[_reference_blocked(nodes, nodes, centres, radii)] = np.inf
    hop = _reference_first_hop(weight)
    return goal if hop is None else nodes[hop]


def _reference_first_hop(weight):
    """The numpy Dijkstra and first-hop choice of the code before session 17."""
    n = len(weight)
    dist = np.full(n, np.inf)
    dist[1] = 0.0
    done = np.zeros(n, dtype=bool)
    for _ in range(n):
        u = int(np.argmin(np.where(done, np.inf, dist)))
        if not np.isfinite(dist[u]) or u == 0:
            break
        done[u] = True
        dist = np.minimum(dist, dist[u] + weight[u])
    if not np.isfinite(dist[0]):
        return None
    cost = weight[0] + dist
    cost[2:][weight[0, 2:] < 1.2 * codec.BIN] = np.inf
    cost[0] = np.inf
    return int(np.argmin(cost))


def _plan_cases():
    """Random scenes on the board (0-8 discs of block-like radii, start and goal anywhere, some
    inside discs or on top of each other), then the planning queries of real oracle rollouts."""
    rng = np.random.default_rng(0)
    cases = []
    for i in range(300):
        m = int(rng.integers(0, 9))
        centres = rng.uniform(board.BOUNDS[0], board.BOUNDS[1], size=(m, 2))
        radii = rng.uniform(0.02, 0.09, size=m)
        start, goal = rng.uniform(board.BOUNDS[0], board.BOUNDS[1], size=(2, 2))
        if m and i % 5 == 0:
            start = centres[0] + rng.normal(0, 0.01, 2)  # start inside a disc
        if m and i % 7 == 0:
            goal = centres[-1].copy()  # goal on a disc's centre
        if i % 11 == 0:
            goal = start.copy()
        cases.append((start, goal, centres, radii))
    return cases


def test_plan_next_matches_the_reference_to_the_bit(monkeypatch):
    """The fast planner reorders no arithmetic: on random scenes and on every query of a few
    oracle rollouts (all families), its waypoint equals the whole-array version's bit for bit,
    so the oracle's labels, and datasets made before it, are unchanged."""
    from langtable import oracle as oracle_module

    cases = _plan_cases()
    real = oracle_module.plan_next

    def record(start, goal, centres, radii):
        cases.append((start.copy(), goal.copy(), centres.copy(), radii.copy()))
        return real(start, goal, centres, radii)

    monkeypatch.setattr(oracle_module, "plan_next", record)
    for seed, family in enumerate(FAMILIES):
        _rollout(family, seed, Oracle(noise=0.01, seed=seed), max_steps=40)
    assert len(cases) > 400
    detours = 0
    for start, goal, centres, radii in cases:
        want = _reference_plan_next(start, goal, centres, radii)
        got = real(start, goal, centres, radii)
        assert got.tobytes() == want.tobytes(), (start, goal, centres, radii)
        detours += not np.array_equal(want, goal)
    assert detours > 50  # the graph search itself was exercised, not only the straight path


def test_segment_distances_match_the_reference_to_the_bit():
    """The scalar and the pairwise squared distances equal the broadcast expression's, bit for bit
    (any reordering of their arithmetic shows here, where a hit test would rarely flip)."""
    from langtable.oracle import _pairs_d2, _segment_d2

    rng = np.random.default_rng(1)
    for _ in range(50):
        n, m = int(rng.integers(1, 12)), int(rng.integers(1, 9))
        nodes = rng.uniform(board.BOUNDS[0], board.BOUNDS[1], size=(n, 2))
        nodes[rng.random(n) < 0.2] = nodes[0]  # zero-length segments too
        centres = rng.uniform(board.BOUNDS[0], board.BOUNDS[1], size=(m, 2))
        want = _reference_d2(nodes, nodes, centres)  # (n, n, m)
        got = _pairs_d2(nodes, centres).reshape(m, n, n).transpose(1, 2, 0)
        assert got.tobytes() == np.ascontiguousarray(want).tobytes()
        a, b = tuple(nodes[0].tolist()), tuple(nodes[-1].tolist())
        scalar = _segment_d2(a, b, centres[:, 0].tolist(), centres[:, 1].tolist())
        assert np.array(scalar).tobytes() == want[0, n - 1].tobytes()


def test_first_hop_breaks_ties_as_the_reference_does():
    """On graphs whose edge lengths are whole multiples of the reach radius, ties are everywhere
    (equal distances, equal first-hop costs, hops exactly at the reach radius); the list
    Dijkstra must pick as numpy's argmin does, and agree on no path (None) and on node 0 when
    every first hop is excluded."""
    from langtable.oracle import _REACHED, _first_hop

    rng = np.random.default_rng(2)
    seen = {"none": 0, "start": 0, "goal": 0, "waypoint": 0}
    for _ in range(3000):
        n = int(rng.integers(2, 9))
        w = rng.integers(0, 4, size=(n, n)) * _REACHED
        if rng.random() < 0.5:
            w = np.minimum(w, w.T)  # symmetric, as the planner's lengths are
        w[rng.random((n, n)) < 0.3] = np.inf
        want = _reference_first_hop(w)
        assert _first_hop(w.tolist()) == want, w
        seen["none" if want is None else "start" if want == 0 else "goal" if want == 1 else "waypoint"] += 1
    assert min(seen.values()) > 50, seen


def test_the_push_window_and_contact_tolerance_are_the_configs():
    """OracleConfig's push window and contact tolerance are what the oracle reads: with an
    empty window it never pushes, and a contact tolerance that counts no state as in contact
    (so the stricter lateral tolerance always applies) relabels some states of its episode."""
    from langtable.oracle import OracleConfig

    ok, texts = _rollout("block2block", 3, Oracle())
    assert ok
    never = OracleConfig(push_near=-1.0)  # pushing would need the pusher 1 m nearer than contact
    assert not _rollout("block2block", 3, Oracle(never), max_steps=60)[0]
    env = gym.make(langtable.ENV_ID, task="block2block", blocks="block8")
    env.reset(seed=3)
    states = []
    for text in texts[:-1]:
        states.append(env.unwrapped.get_state())
        env.step(codec.decode(text))
    default, strict = Oracle(), Oracle(OracleConfig(contact_tol=-1.0))
    assert [default.act_text(s) for s in states] == texts[:-1]
    assert any(default.act_text(s) != strict.act_text(s) for s in states)
