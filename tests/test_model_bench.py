"""langtable bench-model's profile: op names map to model parts, and a traced tiny step's time
lands in the parts it runs (no timing thresholds: the figures themselves are the bench's)."""

import pytest

from model.bench import bench_train, op_category
from model.tokenizer import Tokenizer
from model.vla import preset


def test_op_category_names_model_parts():
    assert op_category("jit(step)/jvp(VLA)/VLA._run/image/stem0/stem0/dot_general") == "forward image/stem0"
    assert op_category("jit(step)/transpose(jvp(VLA))/VLA._run/blocks_3/ln1/reduce_sum") == "backward ln1"
    assert (op_category("jit(step)/jvp(VLA)/VLA._run/blocks_0/bhtd,bhsd->bhts/dot_general")
            == "forward block: attention core, gelu, residuals")
    assert op_category("jit(step)/jvp(VLA)/VLA._logits/embed.attend/dot_general") == "forward embed.attend"
    assert op_category("jit(step)/jvp(VLA)/VLA._run/concatenate") == "forward VLA._run"
    assert op_category("jit(step)/jvp()/reduce") == "forward loss and optimizer"


def test_profiled_tiny_step_covers_the_model():
    tok = Tokenizer.build()
    cfg = preset("tiny", vocab_size=len(tok))
    res = bench_train(cfg, tok, batch=4, steps=2, profile=True)
    prof = res["profile_ms"]
    assert res["examples_per_s"] > 0
    for part in ("forward image/stem0", "backward image/stem0", "forward qkv", "backward fc1",
                 "forward block: attention core, gelu, residuals"):
        assert prof.get(part, 0) > 0, (part, sorted(prof))
    assert all(v >= 0 for v in prof.values())


def test_block_dense_shapes_follow_the_config():
    from model.bench import block_dense_shapes, dense_gflops

    cfg = preset("small", vocab_size=100)
    shapes = block_dense_shapes(cfg, rows=5120)
    assert shapes == {"qkv": (5120, 64, 192), "out": (5120, 64, 64), "fc1": (5120, 64, 128), "fc2": (5120, 128, 64)}
    rates = dense_gflops(preset("tiny", vocab_size=100), rows=16, reps=1)
    assert set(rates) == set(shapes) and all(v > 0 for v in rates.values())


def test_attention_timing_reports_both_parts():
    from model.bench import attention_timing

    res = attention_timing(preset("tiny", vocab_size=100), examples=2, tokens=8, reps=1)
    assert set(res) == {"attention_ms", "matmuls_ms", "attention_gflops", "matmuls_gflops"}
    assert all(v > 0 for v in res.values())


@pytest.mark.parametrize("flag", ["--batch", "--steps", "--iters"])
def test_bench_model_refuses_an_empty_timed_count(flag, capsys):
    from model.bench import main

    with pytest.raises(SystemExit) as e:  # --iters 0 was an IndexError after the whole training benchmark
        main(["--config", "tiny", flag, "0"])
    assert e.value.code == 2 and f"{flag} must be an integer >= 1, got 0" in capsys.readouterr().err
